"""Stage I objective: clipped PPO + lambda * next-observation consistency (docs/method.md §4).

- :class:`TeacherLoss`: TorchRL ``ClipPPOLoss`` (clip 0.2, entropy 0.01, value coef 1.0,
  clipped L2 value loss) plus ``loss_consistency``. The consistency prediction comes from
  the actor forward PPO already runs (same parameters, same graph): no second backbone
  pass when the actor writes ``pred_next_obs``; otherwise a given ``consistency_module``
  is run on the same data.
- :func:`compute_advantages`: GAE (gamma 0.99, lambda 0.95) on the *unflattened*
  ``[*B, T]`` batch, then advantage normalisation over the whole batch (rsl_rl).
- :func:`ppo_update`: epochs x minibatches with gradient clipping, then the exact Gaussian
  KL between the collecting and the updated policy over the batch, and one step of the
  KL-adaptive learning rate (:class:`~robodreamer.objectives.lr_schedule.KLAdaptiveLR`).
- :func:`minibatch_update` (the loop alone, for any loss) and :func:`total_loss`.
"""

from __future__ import annotations

import math
from collections import defaultdict

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import ValueEstimators

from robodreamer import keys
from robodreamer.modules.precision import check_update_precision, loss_autocast
from robodreamer.objectives.consistency import ConsistencyLoss, lambda_cons_property, zero_consistency
from robodreamer.objectives.lr_schedule import KLAdaptiveLR, gaussian_kl

__all__ = ["TeacherLoss", "compute_advantages", "ppo_update", "minibatch_update", "policy_kl", "total_loss"]

_ADV_NORMS = ("batch", "minibatch", "none")


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of every top-level entry whose name starts with ``loss_``."""
    terms = [v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_")]
    if not terms:
        raise KeyError(f"no 'loss_*' entry in {list(losses.keys())}")
    return torch.stack([t.reshape(()) for t in terms]).sum()


class TeacherLoss(ClipPPOLoss):
    """``ClipPPOLoss`` + ``lambda_cons * L_cons``; output keys ``loss_*`` (sum them).

    Args:
        actor_network: probabilistic actor (``ProbabilisticActor`` with an
            ``IndependentNormal`` head, log-prob key ``action_log_prob``) whose module
            sequence writes ``pred_next_obs`` next to ``loc`` / ``scale``.
        critic_network: value module writing ``state_value``.
        lambda_cons: weight of the consistency term (1.0); 0 skips it (the output then
            holds a zero ``loss_consistency``).
        consistency_module: module writing ``pred_next_obs`` from the data, used only when
            the actor's forward does not write it (or ``share_actor_forward=False``). It
            must share its parameters with the actor for the gradient to train the actor.
        consistency: a :class:`ConsistencyLoss` to take keys / feature reduction from
            (its ``coeff`` is overwritten by ``lambda_cons``); default: teacher keys
            (clean target = ``teacher_window[..., :154]``, next = ``("next", "teacher_obs")``).
        share_actor_forward: reuse the prediction of PPO's own actor pass (default).
        clip_epsilon, entropy_coeff, critic_coeff: 0.2, 0.01 (docs/method.md; the BeyondMimic
            spec uses 0.005), 1.0.
        clip_value: clip the value loss around the stored ``state_value`` (True = with
            ``clip_epsilon``, or a float).
        loss_critic_type: ``"l2"`` (rsl_rl's plain squared error), ``"smooth_l1"``, ``"l1"``.
        gamma, lmbda: GAE parameters of the value estimator built here (0.99, 0.95).
        update_precision: ``"float32"`` or ``"bfloat16"``: the forward runs under a bf16
            autocast (``robodreamer.modules.precision``: bf16 matmuls in the token projection,
            backbone and critic body; heads, log-probabilities, values and losses in fp32).
        advantage_normalization: ``"batch"`` (in :func:`compute_advantages`, over the whole
            batch, rsl_rl), ``"minibatch"`` (TorchRL's per-minibatch normalisation) or
            ``"none"``.
        **kwargs: passed to ``ClipPPOLoss``.
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        *,
        lambda_cons: float = 1.0,
        consistency_module: TensorDictModuleBase | None = None,
        consistency: ConsistencyLoss | None = None,
        share_actor_forward: bool = True,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.01,
        critic_coeff: float = 1.0,
        clip_value: bool | float = True,
        loss_critic_type: str = "l2",
        gamma: float = 0.99,
        lmbda: float = 0.95,
        advantage_normalization: str = "batch",
        update_precision: str = "float32",
        **kwargs,
    ):
        check_update_precision(update_precision)
        if advantage_normalization not in _ADV_NORMS:
            raise ValueError(f"advantage_normalization must be one of {_ADV_NORMS}, got {advantage_normalization!r}")
        super().__init__(
            actor_network,
            critic_network,
            clip_epsilon=clip_epsilon,
            entropy_bonus=entropy_coeff > 0,
            entropy_coeff=entropy_coeff,
            critic_coeff=critic_coeff,
            loss_critic_type=loss_critic_type,
            normalize_advantage=advantage_normalization == "minibatch",
            clip_value=clip_value,
            **kwargs,
        )
        if consistency is None:
            consistency = ConsistencyLoss(consistency_module)
        elif consistency_module is not None:
            consistency.module = consistency_module
        consistency.coeff = float(lambda_cons)
        self.consistency = consistency
        self._in_keys = None  # recomputed with the consistency keys
        self.share_actor_forward = bool(share_actor_forward)
        self.advantage_normalization = advantage_normalization
        self.update_precision = update_precision
        self.gae_gamma, self.gae_lmbda = float(gamma), float(lmbda)
        self.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
        self.__dict__["_actor_outputs"] = None

    lambda_cons = lambda_cons_property

    def _set_in_keys(self):
        super()._set_in_keys()
        consistency = self.__dict__.get("_modules", {}).get("consistency", None)
        if consistency is not None:
            pred = consistency.tensor_keys.pred
            self._in_keys = list(self._in_keys) + [
                k for k in consistency.in_keys if k != pred and k not in self._in_keys
            ]

    @property
    def out_keys(self):
        return [*super().out_keys, "loss_consistency", "consistency"]

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        # ``tensordict`` is PPO's shallow clone: it now holds this forward's actor outputs
        self.__dict__["_actor_outputs"] = tensordict
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with loss_autocast(self.update_precision, tensordict):
            return self._forward(tensordict)

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pred_key = self.consistency.tensor_keys.pred
        # drop the prediction stored at collection time, so that whatever is found after
        # the actor pass was computed by it (with gradients)
        self.__dict__["_actor_outputs"] = None
        try:
            td_out = super().forward(tensordict.exclude(pred_key))
            actor_td = self.__dict__["_actor_outputs"]
        finally:
            self.__dict__["_actor_outputs"] = None
        if actor_td is not None:
            td_out.set("kl_exact", _exact_kl(tensordict, actor_td))
        coeff = self.consistency.coeff
        if coeff == 0.0:
            return zero_consistency(td_out, td_out.device)
        pred = None
        if self.share_actor_forward and actor_td is not None:
            pred = actor_td.get(pred_key, None)
        if pred is None:
            if self.consistency.module is None:
                raise KeyError(
                    f"TeacherLoss: the actor did not write {pred_key!r}; pass consistency_module= "
                    "(a module writing it, sharing the actor's parameters)"
                )
            pred = self.consistency.predict(tensordict)
        value = self.consistency.value(tensordict, pred)
        td_out.set("loss_consistency", coeff * value)
        td_out.set("consistency", value.detach())
        return td_out


def _exact_kl(stored: TensorDictBase, current: TensorDictBase) -> torch.Tensor:
    """Mean exact Gaussian ``KL(collecting || current)`` of a minibatch (0-d, no gradient);
    NaN when the batch holds no stored ``loc`` / ``scale``."""
    old_loc, old_scale = stored.get(keys.LOC, None), stored.get(keys.SCALE, None)
    new_loc, new_scale = current.get(keys.LOC, None), current.get(keys.SCALE, None)
    if old_loc is None or old_scale is None or new_loc is None or new_scale is None or new_loc is old_loc:
        return torch.full((), float("nan"))
    with torch.no_grad():
        return gaussian_kl(old_loc, old_scale, new_loc, new_scale).mean()


def compute_advantages(loss: ClipPPOLoss, batch: TensorDictBase, normalize: bool | None = None) -> TensorDictBase:
    """GAE on the ``[*B, T]`` batch (in place) and optional whole-batch normalisation.

    Call it *before* flattening: GAE runs its lambda-recursion along the dim named
    ``"time"`` (collectors name it), or the last dim; on a flattened batch it would run
    across env boundaries. Writes ``advantage``, ``value_target`` and ``state_value``
    (the latter is the reference of the clipped value loss).

    Args:
        loss: a PPO loss with a value estimator (``TeacherLoss`` builds GAE).
        batch: ``[*B, T]`` collected data (a 1-d batch must be named ``"time"``).
        normalize: ``True``/``False`` forces whole-batch normalisation of the advantage;
            ``None`` follows ``loss.advantage_normalization == "batch"``.
    """
    names = batch.names if batch.batch_dims else []
    if batch.batch_dims < 2 and (not names or names[-1] != "time"):
        raise ValueError(
            f"compute_advantages needs the unflattened [*B, T] batch, got batch_size {tuple(batch.batch_size)}; "
            "for a single trajectory name its dim: batch.refine_names('time')"
        )
    with torch.no_grad():
        loss.value_estimator(batch)
    if normalize is None:
        normalize = getattr(loss, "advantage_normalization", "none") == "batch"
    if normalize:
        key = loss.tensor_keys.advantage
        adv = batch.get(key)
        batch.set(key, (adv - adv.mean()) / (adv.std() + 1e-8))
    return batch


def _flat_key(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else str(key)


def minibatch_update(
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorDictBase,
    epochs: int = 5,
    minibatches: int = 4,
    max_grad_norm: float | None = 1.0,
    generator: torch.Generator | None = None,
    minibatch_schedule: KLAdaptiveLR | None = None,
    samples_per_epoch: int | None = None,
) -> dict[str, float]:
    """``epochs`` passes over a random split of the flattened batch into ``minibatches``.

    ``samples_per_epoch``: each pass takes only the first ``samples_per_epoch`` samples of
    its random permutation (without replacement; None: all of them). A DAgger student that
    keeps a replay of recent batches uses it to take as many optimiser steps of the same
    size as on one batch, drawn from all of them.

    Each minibatch: ``loss_module(mb)`` -> :func:`total_loss` -> backward -> clip the
    gradient norm of the optimiser's parameters to ``max_grad_norm`` (None: no clipping)
    -> ``optimizer.step()``. With ``minibatch_schedule`` (rsl_rl's rule), the rate is
    adapted before each step on the minibatch's exact KL between the collecting policy and
    the policy of this forward pass (the loss's ``kl_exact`` output). Returns the mean over
    minibatches of every scalar output entry, plus ``loss`` (the total) and ``grad_norm``
    (before clipping).
    """
    if epochs < 1 or minibatches < 1:
        raise ValueError(f"epochs and minibatches must be >= 1, got {epochs}, {minibatches}")
    flat = batch.reshape(-1)
    n = flat.numel()
    if minibatches > n:
        raise ValueError(f"cannot split {n} samples into {minibatches} minibatches")
    if samples_per_epoch is not None:
        if samples_per_epoch < minibatches:
            raise ValueError(f"samples_per_epoch={samples_per_epoch} cannot be split into {minibatches} minibatches")
        samples_per_epoch = min(int(samples_per_epoch), n)
    params = [p for group in optimizer.param_groups for p in group["params"] if p.requires_grad]
    sums: dict[str, float] = defaultdict(float)
    count = 0
    for _ in range(epochs):
        perm = torch.randperm(n, generator=generator).to(flat.device)
        if samples_per_epoch is not None:
            perm = perm[:samples_per_epoch]
        for idx in perm.tensor_split(minibatches):
            out = loss_module(flat[idx])
            loss = total_loss(out)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if max_grad_norm is not None:
                grad_norm = torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            else:
                grads = [p.grad.norm() for p in params if p.grad is not None]
                grad_norm = torch.stack(grads).norm() if grads else torch.zeros(())
            if minibatch_schedule is not None:
                if "kl_exact" not in out.keys():
                    raise KeyError("minibatch KL adaptation needs a loss that writes 'kl_exact' (TeacherLoss)")
                minibatch_schedule.step(out.get("kl_exact"))
            optimizer.step()
            for key, value in out.items(include_nested=True, leaves_only=True):
                if value.numel() == 1:
                    sums[_flat_key(key)] += float(value.detach())
            sums["loss"] += float(loss.detach())
            sums["grad_norm"] += float(grad_norm)
            count += 1
    return {k: v / count for k, v in sums.items()}


@torch.no_grad()
def policy_kl(
    loss_module: ClipPPOLoss,
    batch: TensorDictBase,
    loc_key=keys.LOC,
    scale_key=keys.SCALE,
    chunk_size: int | None = None,
) -> float:
    """Mean over the batch of ``KL(stored policy || current policy)`` (exact, Gaussian).

    The stored ``loc`` / ``scale`` are those the collecting policy wrote; the current ones
    come from re-running ``loss_module.actor_network`` on the stored inputs (in chunks of
    ``chunk_size`` samples). For a ``TanhNormal`` actor these are the pre-tanh Gaussian's
    parameters (the KL is invariant under the tanh bijection).
    """
    flat = batch.reshape(-1)
    old_loc, old_scale = flat.get(loc_key, None), flat.get(scale_key, None)
    if old_loc is None or old_scale is None:
        raise KeyError(f"policy_kl: the batch has no stored {loc_key!r} / {scale_key!r}")
    actor = loss_module.actor_network
    n = flat.numel()
    chunk_size = n if chunk_size is None else max(1, int(chunk_size))
    total = 0.0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for start in range(0, n, chunk_size):
            sub = flat[start : start + chunk_size].exclude(loc_key, scale_key)
            actor.get_dist(sub)
            kl = gaussian_kl(
                old_loc[start : start + chunk_size],
                old_scale[start : start + chunk_size],
                sub.get(loc_key),
                sub.get(scale_key),
            )
            total += float(kl.sum())
    return total / n


def ppo_update(
    loss_module: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    batch: TensorDictBase,
    epochs: int = 5,
    minibatches: int = 4,
    max_grad_norm: float | None = 1.0,
    lr_schedule: KLAdaptiveLR | None = None,
    *,
    kl_adapt: str = "iteration",
    generator: torch.Generator | None = None,
    loc_key=keys.LOC,
    scale_key=keys.SCALE,
) -> dict[str, float]:
    """One PPO iteration on a batch that already holds advantages.

    Runs :func:`minibatch_update`, then measures the exact KL between the collecting
    policy (stored ``loc`` / ``scale``) and the updated one over the whole batch
    (:func:`policy_kl`). With ``lr_schedule`` the learning rate is adapted once on that KL
    (``kl_adapt="iteration"``) or before every minibatch step on the minibatch's KL
    (``kl_adapt="minibatch"``, rsl_rl).

    Returns the mean loss terms and diagnostics of the minibatches plus ``kl``, ``lr``
    (the rate used by this update) and, with a schedule, ``lr_next``. ``kl`` is NaN when
    the batch has no stored ``loc`` / ``scale`` (an error with a schedule).
    """
    adv_key = loss_module.tensor_keys.advantage
    if batch.get(adv_key, None) is None:
        raise KeyError(
            f"ppo_update: no {adv_key!r} in the batch; call compute_advantages(loss, batch) on the "
            "unflattened [*B, T] batch first"
        )
    if kl_adapt not in ("iteration", "minibatch"):
        raise ValueError(f"kl_adapt must be 'iteration' or 'minibatch', got {kl_adapt!r}")
    group = lr_schedule.groups[0] if lr_schedule is not None else 0
    lr_used = float(optimizer.param_groups[group]["lr"])
    per_minibatch = lr_schedule if kl_adapt == "minibatch" else None
    stats = minibatch_update(
        loss_module, optimizer, batch, epochs, minibatches, max_grad_norm, generator, per_minibatch
    )
    has_params = batch.get(loc_key, None) is not None and batch.get(scale_key, None) is not None
    if has_params:
        kl = policy_kl(loss_module, batch, loc_key, scale_key, chunk_size=math.ceil(batch.numel() / minibatches))
    elif lr_schedule is not None:
        raise KeyError(f"ppo_update: the KL-adaptive rate needs the stored {loc_key!r} / {scale_key!r}")
    else:
        kl = float("nan")
    stats["kl"] = kl
    stats["lr"] = lr_used
    if lr_schedule is not None:
        stats["lr_next"] = lr_schedule.step(kl) if kl_adapt == "iteration" else lr_schedule.lr
    return stats
