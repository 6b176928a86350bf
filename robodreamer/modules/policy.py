"""The temporal policy (docs/method.md §3) and its TorchRL wrappers.

``TemporalPolicy.forward(window (..., L, obs_dim), valid (..., L) bool, mask (..., L) bool)
-> (action_mean (..., L, action_dim), pred_next_obs (..., L, pred_obs_dim))``:

1. ``obs_norm`` (:class:`RunningNorm`) normalises the raw window (before any masking);
2. masked and invalid observation values are replaced by exact zeros (``torch.where``,
   so even NaN / inf in hidden slots cannot leak) *before* the token projection;
3. token projection Linear(obs_dim -> d_model); masked slots become the learnable
   ``mask_token`` [M]; invalid slots (before the episode start) become zero tokens;
4. backbone (causal except the MLP baseline), per-position heads: ``action_head``
   (action means) and ``obs_head`` (Psi, prediction of the next clean policy observation);
   a state-independent ``log_std`` parameter gives the PPO scale.

``reference_action=True`` (the CPU real-motion teacher): each position's action mean is a
residual on the reference's own action, ``(q_ref - q_default) / action_scale`` with ``q_ref``
the raw command joint positions of that slot (its first 29 values; zero on hidden slots),
so a zero head output replays the reference through the PD controllers. The env, its
action convention and every consumer of the action stay as they are.

``mask_scope="proprio"`` (docs/method.md §4 variant): a masked slot keeps its first
``command_dims`` observation values (the reference command) visible and hides the rest;
its token is proj(command part) + [M].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from robodreamer import keys as K
from robodreamer.modules.backbones import ROLE_D_MODEL, make_backbone
from robodreamer.modules.normalization import RunningNorm
from robodreamer.modules.precision import full_precision_head

__all__ = [
    "TemporalPolicy",
    "make_policy_module",
    "make_acting_module",
    "make_ppo_actor",
    "make_ppo_collection_actor",
    "DEFAULT_IN_KEYS",
]

DEFAULT_IN_KEYS = (K.POLICY_WINDOW, K.POLICY_WINDOW_VALID, K.POLICY_WINDOW_MASK)


def _visible(valid: torch.Tensor | None, mask: torch.Tensor | None) -> torch.Tensor | None:
    """(..., L) bool: the slots that are valid and not masked (None: every slot)."""
    return valid if mask is None else (~mask if valid is None else valid & ~mask)


class TemporalPolicy(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        action_dim: int = 29,
        backbone: str = "mamba",
        role: str = "student",
        d_model: int | None = None,
        pred_obs_dim: int = 154,
        init_log_std: float = math.log(0.5),
        window: int = 35,
        mask_scope: str = "token",
        command_dims: int = 64,
        psi_hidden: Sequence[int] = (),
        norm_clip: float | None = None,
        backbone_kwargs: dict | None = None,
        reference_action: bool = False,
    ):
        super().__init__()
        if mask_scope not in ("token", "proprio"):
            raise ValueError("mask_scope must be 'token' or 'proprio'")
        self.obs_dim, self.action_dim, self.pred_obs_dim = obs_dim, action_dim, pred_obs_dim
        self.role, self.window, self.mask_scope, self.command_dims = role, window, mask_scope, command_dims
        self.backbone_name = backbone
        self.d_model = ROLE_D_MODEL[role] if d_model is None else d_model
        self.obs_norm = RunningNorm(obs_dim, clip=norm_clip)
        self.token_proj = nn.Linear(obs_dim, self.d_model)
        self.mask_token = nn.Parameter(torch.randn(self.d_model) * 0.02)
        self.backbone = make_backbone(backbone, role=role, d_in=self.d_model, window=window, **(backbone_kwargs or {}))
        F_ = self.backbone.out_dim
        self.action_head = nn.Linear(F_, action_dim)
        with torch.no_grad():  # small initial action means (PPO practice)
            self.action_head.weight.mul_(0.01)
            self.action_head.bias.zero_()
        dims = [F_, *psi_hidden]
        psi: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            psi += [nn.Linear(a, b), nn.ELU()]
        psi.append(nn.Linear(dims[-1], pred_obs_dim))
        self.obs_head = psi[0] if len(psi) == 1 else nn.Sequential(*psi)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))
        self.reference_action = bool(reference_action)
        if self.reference_action:
            from robodreamer.assets import g1_constants as C

            if action_dim != C.NUM_JOINTS or obs_dim < C.NUM_JOINTS:
                raise ValueError(
                    f"reference_action needs action_dim = {C.NUM_JOINTS} and the command joint positions "
                    f"in the first {C.NUM_JOINTS} observation values, got action_dim={action_dim}, obs_dim={obs_dim}"
                )
            self.register_buffer(
                "_ref_default", torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32), persistent=False
            )
            self.register_buffer(
                "_ref_inv_scale", 1.0 / torch.tensor(C.ACTION_SCALE, dtype=torch.float32), persistent=False
            )
        if mask_scope == "proprio":
            hide = torch.ones(obs_dim, dtype=torch.bool)
            hide[:command_dims] = False
            self.register_buffer("_proprio_cols", hide, persistent=False)

    def heads(self, feats: torch.Tensor):
        """Per-position heads: feats (..., F) -> (action_mean, pred_next_obs), without the
        reference action of ``reference_action`` (:meth:`reference_prior` adds it). Under a
        bf16 autocast (``robodreamer.modules.precision``) both heads run in full precision."""
        return full_precision_head(self.action_head, feats), full_precision_head(self.obs_head, feats)

    def reference_prior(
        self, obs: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor | float:
        """(..., action_dim) the reference's own action ``(q_ref - q_default) / action_scale`` of
        raw observations (..., obs_dim) (exact zeros on hidden slots), or 0.0 without
        ``reference_action``."""
        if not self.reference_action:
            return 0.0
        prior = (obs[..., : self.action_dim] - self._ref_default.to(obs.dtype)) * self._ref_inv_scale.to(obs.dtype)
        keep = _visible(valid, mask)
        if keep is not None:
            prior = torch.where(keep.unsqueeze(-1), prior, prior.new_zeros(()))
        return prior

    # ------------------------------------------------------------------ tokens
    def tokens(
        self, window: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(..., L, obs_dim) raw window -> (..., L, d_model) backbone input tokens."""
        zero = window.new_zeros(())
        if self.mask_scope == "token" and self.obs_norm.clip is None:
            # Hidden slots are zeroed first (NaN-safe where); their projection is discarded
            # anyway (-> [M] or zero token), so no value of a hidden slot reaches the output or
            # any gradient. For big batches the normalisation is folded into the projection:
            # proj(norm(x)) = x @ (W diag(s))^T + b - W diag(s) mean, s = 1/sqrt(var + eps)
            # (same values, two passes fewer over the raw window).
            keep = _visible(valid, mask)
            x = window if keep is None else torch.where(keep.unsqueeze(-1), window, zero)
            n, lin = self.obs_norm, self.token_proj
            # (not under a bf16 autocast: the folded bias cancels the raw mean, which bf16 cannot resolve)
            if x.numel() > lin.weight.numel() and not torch.is_autocast_enabled(x.device.type):
                w = lin.weight * torch.rsqrt(n.var + n.eps).to(lin.weight.dtype)
                tok = torch.nn.functional.linear(x, w, lin.bias - w @ n.mean.to(w.dtype))
            else:
                tok = lin(n(x))
        else:
            x = self.obs_norm(window)
            if valid is not None:
                x = torch.where(valid.unsqueeze(-1), x, zero)
            if mask is not None:
                hide = self._proprio_cols if self.mask_scope == "proprio" else True
                x = torch.where(mask.unsqueeze(-1) & hide, zero, x)
            tok = self.token_proj(x)
        if mask is not None:
            if self.mask_scope == "token":
                tok = torch.where(mask.unsqueeze(-1), self.mask_token.to(tok.dtype), tok)
            else:
                tok = tok + mask.unsqueeze(-1).to(tok.dtype) * self.mask_token
        if valid is not None:
            tok = torch.where(valid.unsqueeze(-1), tok, tok.new_zeros(()))
        return tok

    def embed(self, obs: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """One token per observation (..., obs_dim) -> (..., d_model), exactly as the window
        forward builds it ([M] where ``mask`` (...) is True); used by recurrent deployment."""
        return self.tokens(obs, None, mask)

    def features(
        self, window: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The backbone's output over the window: (..., L, obs_dim) -> (..., L, F).

        The tokens enter the backbone in the parameters' dtype (under a bf16 autocast the
        projection computes in bf16, the backbone's residual stream stays full precision)."""
        tok = self.tokens(window, valid, mask)
        dtype = self.token_proj.weight.dtype
        return self.backbone(tok if tok.dtype == dtype else tok.to(dtype), valid)

    def forward(self, window: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None):
        """-> (action_mean (..., L, action_dim), pred_next_obs (..., L, pred_obs_dim))."""
        action, pred = self.heads(self.features(window, valid, mask))
        return action + self.reference_prior(window, valid, mask), pred

    def act(
        self, window: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The last slot's action mean only, (..., action_dim): the same value as
        ``forward(...)[0][..., -1, :]`` without the other slots' action head and the
        next-observation head (collection, where only the executed action is needed)."""
        action = full_precision_head(self.action_head, self.features(window, valid, mask)[..., -1, :])
        if not self.reference_action:
            return action
        last = lambda x: None if x is None else x[..., -1]  # noqa: E731
        return action + self.reference_prior(window[..., -1, :], last(valid), last(mask))

    def action_scale(self) -> torch.Tensor:
        return self.log_std.exp()

    @torch.no_grad()
    def update_normalizer(self, obs: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Fold raw observations (..., obs_dim) into ``obs_norm`` (training mode, not frozen).
        Pass each environment step once (e.g. the newest window slot), not whole windows."""
        self.obs_norm.update(obs, mask)

    # ------------------------------------------------------------------ recurrent (Mamba only)
    def _require_recurrent(self):
        if not hasattr(self.backbone, "step"):
            raise NotImplementedError(f"backbone {self.backbone_name!r} has no recurrent step")

    def init_state(self, batch_size, device=None, dtype=None):
        """Zero recurrent state (Mamba backbone); equals a window whose earlier slots are invalid."""
        self._require_recurrent()
        return self.backbone.init_state(batch_size, device, dtype)

    def encode_with_state(self, window, valid=None, mask=None):
        """Window forward that also returns the recurrent state after the last slot (Mamba):
        -> (action_mean, pred_next_obs, state); continue with :meth:`step`."""
        self._require_recurrent()
        feats, state = self.backbone.mamba(
            self.tokens(window, valid, mask), valid=valid, scan=self.backbone.scan, return_state=True
        )
        action, pred = self.heads(feats)
        return action + self.reference_prior(window, valid, mask), pred, state

    def step(self, obs_t: torch.Tensor, state, masked_t: torch.Tensor | None = None):
        """One new observation (..., obs_dim) (``masked_t`` (...) bool: feed [M] instead)
        -> (action_mean (..., A), pred_next_obs (..., pred_obs_dim), new_state)."""
        self._require_recurrent()
        feat, state = self.backbone.step(self.embed(obs_t, masked_t), state)
        action, pred = self.heads(feat)
        return action + self.reference_prior(obs_t, None, masked_t), pred, state


class _Deterministic(nn.Module):
    """(window, valid[, mask]) -> (last action mean, action sequence, pred_next_obs)."""

    def __init__(self, policy: TemporalPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, window, valid, mask=None):
        seq, pred = self.policy(window, valid, mask)
        return seq[..., -1, :], seq, pred


class _LastSlotAction(nn.Module):
    """(window, valid[, mask]) -> :meth:`TemporalPolicy.act`, the last slot's action mean
    (..., A) only (the losses recompute every head from the stored inputs)."""

    def __init__(self, policy: TemporalPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, window, valid, mask=None):
        return self.policy.act(window, valid, mask)


class _Gaussian(nn.Module):
    """(window, valid[, mask]) -> (loc, scale, action sequence, pred_next_obs)."""

    def __init__(self, policy: TemporalPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, window, valid, mask=None):
        seq, pred = self.policy(window, valid, mask)
        loc = seq[..., -1, :]
        scale = self.policy.log_std.exp().expand_as(loc)
        return loc, scale, seq, pred


class _LastSlotGaussian(nn.Module):
    """(window, valid[, mask]) -> (loc, scale) of the last slot only (:meth:`TemporalPolicy.act`)."""

    def __init__(self, policy: TemporalPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, window, valid, mask=None):
        loc = self.policy.act(window, valid, mask)
        return loc, self.policy.log_std.exp().expand_as(loc)


def make_policy_module(
    policy: TemporalPolicy,
    in_keys: Sequence = DEFAULT_IN_KEYS,
    out_keys: Sequence = (K.ACTION, K.ACTION_SEQUENCE, K.PRED_NEXT_OBS),
) -> TensorDictModule:
    """Deterministic TensorDictModule: in_keys [window, valid(, mask)] -> [ACTION (last-slot
    mean), ACTION_SEQUENCE, PRED_NEXT_OBS]. Two in_keys (e.g. the teacher's
    [TEACHER_WINDOW, TEACHER_WINDOW_VALID]) mean no masking."""
    return TensorDictModule(_Deterministic(policy), in_keys=list(in_keys), out_keys=list(out_keys))


def make_acting_module(
    policy: TemporalPolicy, in_keys: Sequence = DEFAULT_IN_KEYS, action_key=K.ACTION
) -> TensorDictModule:
    """Deterministic TensorDictModule that writes only ``action_key`` (the last slot's action
    mean, as :func:`make_policy_module`'s ACTION) from in_keys [window, valid(, mask)].

    For collection, where only the executed action is needed (DAgger's student and its
    frozen teacher label): it skips the other slots' action head, the next-observation head
    and their per-step TensorDict entries (``docs/experiment_log.md``, "2026-12-21, commit d805ff7"). The losses
    take :func:`make_policy_module` of the same policy, so the two share weights."""
    return TensorDictModule(_LastSlotAction(policy), in_keys=list(in_keys), out_keys=[action_key])


def make_ppo_actor(
    policy: TemporalPolicy,
    in_keys: Sequence = DEFAULT_IN_KEYS,
    action_key=K.ACTION,
    log_prob_key=K.ACTION_LOG_PROB,
    spec=None,
):
    """ProbabilisticActor with an IndependentNormal over the last slot's action: writes LOC,
    SCALE, ACTION_SEQUENCE, PRED_NEXT_OBS, ACTION and ACTION_LOG_PROB (summed over action
    dims: shape = batch shape)."""
    module = TensorDictModule(
        _Gaussian(policy), in_keys=list(in_keys), out_keys=[K.LOC, K.SCALE, K.ACTION_SEQUENCE, K.PRED_NEXT_OBS]
    )
    return _gaussian_actor(module, action_key, log_prob_key, spec)


def make_ppo_collection_actor(
    policy: TemporalPolicy,
    in_keys: Sequence = DEFAULT_IN_KEYS,
    action_key=K.ACTION,
    log_prob_key=K.ACTION_LOG_PROB,
    spec=None,
):
    """The PPO actor for collection: :func:`make_ppo_actor`'s LOC, SCALE, ACTION and
    ACTION_LOG_PROB (the same distribution, the same draws from the same generator state),
    computed from the last slot only (:meth:`TemporalPolicy.act`), without ACTION_SEQUENCE and
    PRED_NEXT_OBS. The PPO loss takes :func:`make_ppo_actor` of the same policy and recomputes
    every head from the stored inputs (it drops a stored PRED_NEXT_OBS), so the two share
    weights. At 64 envs x 4 tokens (the CPU teacher) it costs 0.9x the full actor's forward
    (``docs/experiment_log.md``, "2026-12-22, commit 964ff5a")."""
    module = TensorDictModule(_LastSlotGaussian(policy), in_keys=list(in_keys), out_keys=[K.LOC, K.SCALE])
    return _gaussian_actor(module, action_key, log_prob_key, spec)


def _gaussian_actor(module: TensorDictModule, action_key, log_prob_key, spec):
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    return ProbabilisticActor(
        module,
        in_keys=[K.LOC, K.SCALE],
        out_keys=[action_key],
        spec=spec,
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
        log_prob_key=log_prob_key,
    )
