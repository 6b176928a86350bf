"""Next-observation consistency loss (docs/method.md §4, paper eq. L_cons).

The observation head Psi of a TemporalPolicy predicts, at every window position ``j``,
the next *clean* policy observation ``o_{j+1}``. The loss is the squared error of that
prediction, averaged over the positions whose next observation is known and belongs to
the same episode:

- position ``j < L-1``: target = slot ``j+1`` of the clean window; counted when slots
  ``j`` and ``j+1`` are both valid (the validity mask marks the slots before the episode
  start, so a valid pair never straddles a reset);
- position ``L-1``: target = the next step's clean observation (``("next", key)``);
  counted when slot ``L-1`` is valid and the step is not ``done`` (after a ``done`` the
  next observation belongs to another episode, or to a re-initialised world).

The target must come from a *clean* window: in the student the policy window is noisy
and masked, so the default target is the teacher window (each teacher token starts with
the clean 154-d policy observation, ``teacher_obs = policy ++ privileged``), cut to the
first ``P`` features, ``P`` = the prediction size. When the clean window is longer than
the prediction (a teacher with a longer history), its trailing ``L`` slots are used.

Reduction over the features: ``"mean"`` (default, per-element MSE, the same scale as the
distillation MSE) or ``"sum"`` (the literal squared norm, ``P`` times larger).

Target space: raw observations by default. ``ConsistencyLoss(target_transform=f)`` maps the
clean window and the next observation through ``f`` (e.g. the policy's observation
normaliser, applied to the full token before it is cut to ``P`` features) when Psi should
predict normalised observations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from robodreamer import keys

__all__ = ["consistency_targets", "consistency_loss", "ConsistencyLoss", "masked_mean"]

_FEATURE_REDUCTIONS = ("mean", "sum")


def masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the entries where ``weight`` is True (0 when there are none).

    ``values`` and ``weight`` have the same shape. Masked entries are *selected out*
    (``where``), so non-finite values there do not leak into the result or its gradient.
    """
    weight = weight.to(torch.bool)
    picked = torch.where(weight, values, torch.zeros_like(values))
    return picked.sum() / weight.sum().clamp_min(1)


def consistency_targets(
    target_window: torch.Tensor,
    target_valid: torch.Tensor,
    next_obs: torch.Tensor | None = None,
    not_done: torch.Tensor | None = None,
    length: int | None = None,
    dim: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-position targets ``o_{j+1}`` and their weights.

    Args:
        target_window: ``(..., L_t, D_t)`` clean window, oldest slot first.
        target_valid: ``(..., L_t)`` bool, False for the slots before the episode start.
        next_obs: ``(..., D_t)`` (or ``(..., D)``) clean observation of the next step, the
            target of the last position; ``None`` leaves the last position out.
        not_done: ``(...)`` or ``(..., 1)`` bool, True where the step did not end the
            episode; ``None`` = never done.
        length: number ``L`` of window positions of the prediction (``L <= L_t``; the
            trailing ``L`` slots of the clean window are used). Default ``L_t``.
        dim: number ``P`` of leading features to keep (default all).

    Returns:
        ``targets (..., L, P)`` and ``weight (..., L)`` bool.
    """
    lt = target_window.shape[-2]
    L = lt if length is None else int(length)
    if not 1 <= L <= lt:
        raise ValueError(f"the clean window has {lt} slots, cannot align {L} prediction positions")
    P = target_window.shape[-1] if dim is None else int(dim)
    if P > target_window.shape[-1]:
        raise ValueError(f"the clean window has {target_window.shape[-1]} features, the prediction {P}")
    win = target_window[..., lt - L :, :P]
    valid = target_valid[..., lt - L :].to(torch.bool)
    if valid.shape != win.shape[:-1]:
        raise ValueError(
            f"validity mask {tuple(target_valid.shape)} does not match the window {tuple(target_window.shape)}"
        )
    batch = win.shape[:-2]
    if next_obs is None:
        last = win.new_zeros((*batch, 1, P))
        last_ok = torch.zeros((*batch, 1), dtype=torch.bool, device=win.device)
    else:
        if next_obs.shape[-1] < P:
            raise ValueError(f"next observation has {next_obs.shape[-1]} features, the prediction {P}")
        last = next_obs[..., :P].unsqueeze(-2).to(win.dtype)
        last_ok = valid[..., -1:]
        if not_done is not None:
            nd = not_done.to(torch.bool).reshape(*batch, -1)
            if nd.shape[-1] != 1:
                raise ValueError(
                    f"not_done must have shape {tuple(batch)} or {tuple(batch) + (1,)}, got {tuple(not_done.shape)}"
                )
            last_ok = last_ok & nd
    targets = torch.cat([win[..., 1:, :], last.expand(*batch, 1, P)], dim=-2)
    weight = torch.cat([valid[..., :-1] & valid[..., 1:], last_ok], dim=-1)
    return targets, weight


def consistency_loss(
    pred: torch.Tensor,
    target_window: torch.Tensor,
    target_valid: torch.Tensor,
    next_obs: torch.Tensor | None = None,
    not_done: torch.Tensor | None = None,
    feature_reduction: str = "mean",
) -> torch.Tensor:
    """Mean over known positions of the squared prediction error (pure function).

    Args:
        pred: ``(..., L, P)`` predictions ``Psi(h_j)``.
        target_window, target_valid, next_obs, not_done: see :func:`consistency_targets`
            (the clean window may be longer than ``L`` and wider than ``P``).
        feature_reduction: ``"mean"`` (MSE per element) or ``"sum"`` (squared norm).

    Returns:
        a scalar; 0 (still attached to ``pred``'s graph) when no position is known.
    """
    if feature_reduction not in _FEATURE_REDUCTIONS:
        raise ValueError(f"feature_reduction must be one of {_FEATURE_REDUCTIONS}, got {feature_reduction!r}")
    L, P = pred.shape[-2], pred.shape[-1]
    targets, weight = consistency_targets(target_window, target_valid, next_obs, not_done, length=L, dim=P)
    if targets.shape != pred.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and targets {tuple(targets.shape)} do not match")
    sq = (pred - targets.detach()).pow(2)
    err = sq.mean(-1) if feature_reduction == "mean" else sq.sum(-1)
    return masked_mean(err, weight)


class ConsistencyLoss(LossModule):
    """:func:`consistency_loss` on tensordict keys; returns ``TensorDict(loss_consistency=...)``.

    Args:
        module: optional module that writes the prediction (``pred`` key) from the
            tensordict; when given it is run on a shallow copy of the input at every call
            (fresh prediction, with gradients). Without it the prediction is read from the
            input.
        coeff: weight ``lambda`` of the term (the output ``loss_consistency`` is
            ``coeff * L_cons``; the unweighted value is logged as ``consistency``).
        feature_reduction: ``"mean"`` or ``"sum"`` over the features.
        use_last_position: supervise the last position with ``next_obs`` (needs the
            ``("next", ...)`` entries; set False for ``compact_obs`` batches).
        target_transform: optional map applied (without gradient) to the clean window
            ``(..., L_t, D_t)`` and the next observation ``(..., D_t)`` before they are cut
            to the prediction's ``P`` features, e.g. ``policy.obs_norm``. Not registered as
            a submodule (it belongs to the policy).

    Keys (``set_keys``): ``pred`` (PRED_NEXT_OBS), ``target_window`` (TEACHER_WINDOW),
    ``target_valid`` (TEACHER_WINDOW_VALID), ``next_obs`` (("next", TEACHER_OBS)),
    ``done`` (("next", "done")).
    """

    @dataclass
    class _AcceptedKeys:
        pred: NestedKey = keys.PRED_NEXT_OBS
        target_window: NestedKey = keys.TEACHER_WINDOW
        target_valid: NestedKey = keys.TEACHER_WINDOW_VALID
        next_obs: NestedKey = ("next", keys.TEACHER_OBS)
        done: NestedKey = ("next", keys.DONE)

    default_keys = _AcceptedKeys

    def __init__(
        self,
        module: TensorDictModuleBase | None = None,
        *,
        coeff: float = 1.0,
        feature_reduction: str = "mean",
        use_last_position: bool = True,
        target_transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ):
        super().__init__()
        if feature_reduction not in _FEATURE_REDUCTIONS:
            raise ValueError(f"feature_reduction must be one of {_FEATURE_REDUCTIONS}, got {feature_reduction!r}")
        self.module = module
        self.coeff = float(coeff)
        self.feature_reduction = feature_reduction
        self.use_last_position = bool(use_last_position)
        self.__dict__["target_transform"] = target_transform

    @property
    def in_keys(self):
        k = self.tensor_keys
        ks = [k.target_window, k.target_valid]
        if self.use_last_position:
            ks += [k.next_obs, k.done]
        if self.module is not None:
            ks += [key for key in self.module.in_keys if key not in ks]
        else:
            ks.append(k.pred)
        return ks

    @property
    def out_keys(self):
        return ["loss_consistency", "consistency"]

    def value(self, tensordict: TensorDictBase, pred: torch.Tensor) -> torch.Tensor:
        """Unweighted ``L_cons`` for the prediction ``pred`` on the data ``tensordict``."""
        k = self.tensor_keys
        next_obs = not_done = None
        if self.use_last_position:
            next_obs = tensordict.get(k.next_obs, None)
            if next_obs is None:
                raise KeyError(
                    f"ConsistencyLoss: {k.next_obs!r} not found (needed for the last window position); "
                    "pass use_last_position=False for batches without the 'next' observations"
                )
            done = tensordict.get(k.done, None)
            not_done = None if done is None else ~done.to(torch.bool)
        window = tensordict.get(k.target_window)
        f = self.target_transform
        if f is not None:
            with torch.no_grad():
                window = f(window)
                next_obs = None if next_obs is None else f(next_obs)
        return consistency_loss(
            pred,
            window,
            tensordict.get(k.target_valid),
            next_obs,
            not_done,
            feature_reduction=self.feature_reduction,
        )

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Run ``module`` (if any) on a shallow copy without the stored prediction."""
        pred_key = self.tensor_keys.pred
        if self.module is None:
            pred = tensordict.get(pred_key, None)
            if pred is None:
                raise KeyError(f"ConsistencyLoss: no module given and {pred_key!r} not in the input")
            return pred
        out = self.module(tensordict.exclude(pred_key))
        pred = out.get(pred_key, None)
        if pred is None:
            raise KeyError(f"ConsistencyLoss: the module did not write {pred_key!r}")
        return pred

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = self.value(tensordict, self.predict(tensordict))
        return TensorDict({"loss_consistency": self.coeff * value, "consistency": value.detach()})


def zero_consistency(td_out: TensorDictBase, device) -> TensorDictBase:
    """Write the zero ``loss_consistency`` / ``consistency`` entries of a loss whose
    ``lambda_cons`` is 0 (the prediction is then neither needed nor computed)."""
    zero = torch.zeros((), device=device)
    td_out.set("loss_consistency", zero)
    td_out.set("consistency", zero)
    return td_out


def _get_lambda_cons(loss) -> float:
    return loss.consistency.coeff


def _set_lambda_cons(loss, value: float) -> None:
    loss.consistency.coeff = float(value)


#: The ``lambda_cons`` attribute of the losses that own a ``consistency`` ConsistencyLoss
#: (TeacherLoss, DistillationLoss): the weight is that module's ``coeff``, so setting it (e.g.
#: from a schedule) changes the term that uses it, and there is one number to keep.
lambda_cons_property = property(
    _get_lambda_cons, _set_lambda_cons, doc="Weight of the consistency term (the ``consistency`` module's ``coeff``)."
)
