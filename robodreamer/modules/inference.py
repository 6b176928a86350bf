"""Inference modes that reuse the [M] token (docs/method.md §5), as TorchRL policies.

All three wrap a *TemporalPolicy*, i.e. a module with the windowed contract::

    policy(window (..., L, D), valid (..., L) bool, mask (..., L) bool)
        -> (action_mean (..., L, A), pred_next_obs (..., L, P))

where the output at window position ``j`` is the action for the time of slot ``j``
(causal: it depends only on slots ``<= j``). A module returning only the action tensor
is accepted too.

- :class:`ChunkedPolicy` (explicit action chunking, chunk size ``K``): every ``K``
  control steps it builds ``[o_{t-h+K}, ..., o_t, M x (K-1)]`` (the stored window shifted
  left by ``K-1``, the trailing ``K-1`` slots masked), runs the policy once and executes
  the ``K`` outputs of the last ``K`` positions (``a_t .. a_{t+K-1}``) over the next ``K``
  steps without looking at new observations. ``K = 1`` is plain inference.
- :class:`RefinedPolicy` (implicit refinement): window ``[o_{t-h+2}, ..., o_t, M]``;
  executes the element-wise mean of the outputs at the last three positions
  ``(a_{t-1}, a_t, a_{t+1})``; replans every step.
- :class:`RecurrentMambaPolicy`: O(1) per step with the Mamba recurrent state carried
  between steps.

Where the state lives: :class:`ChunkedPolicy` and :class:`RecurrentMambaPolicy` keep their
per-env state (pending actions and counters; Mamba conv/SSM states) **in the module**,
shaped like the env batch of the tensordicts they are called on. Reason: these are
evaluation/deployment modes run in the process that calls the policy, and
``ParallelEnv.step_and_maybe_reset`` rebuilds the root tensordict from its shared buffers,
so policy-written root keys would not survive a step there without a primer transform on
the env. Resets are detected per env from the data: ``is_init`` (from
:class:`~torchrl.envs.InitTracker`) when present in the tensordict, otherwise "the window
holds at most one valid slot" (the first observation of an episode). A new batch shape
(or :meth:`reset_state`) drops all state. They are inference-only (run under
``torch.no_grad``). :class:`RefinedPolicy` is stateless.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from robodreamer import keys

__all__ = ["ChunkedPolicy", "RefinedPolicy", "RecurrentMambaPolicy", "shift_and_mask"]


def shift_and_mask(window: torch.Tensor, valid: torch.Tensor, mask: torch.Tensor, n: int):
    """Shift a window left by ``n`` slots and append ``n`` masked (valid) future slots.

    ``window (..., h, D)``, ``valid``/``mask`` ``(..., h)``; the new trailing slots hold
    zeros, are valid and masked. ``n = 0`` returns the inputs unchanged.
    """
    if n == 0:
        return window, valid, mask
    h = window.shape[-2]
    if not 0 < n < h:
        raise ValueError(f"cannot shift a window of {h} slots by {n}")
    window = torch.cat([window[..., n:, :], window.new_zeros((*window.shape[:-2], n, window.shape[-1]))], -2)
    valid = torch.cat([valid[..., n:], valid.new_ones((*valid.shape[:-1], n))], -1)
    mask = torch.cat([mask[..., n:], mask.new_ones((*mask.shape[:-1], n))], -1)
    return window, valid, mask


def _actions(out) -> torch.Tensor:
    return out[0] if isinstance(out, (tuple, list)) else out


class _WindowPolicyBase(TensorDictModuleBase):
    def __init__(self, policy: nn.Module, window_key, valid_key, mask_key, action_key, extra_out=()):
        super().__init__()
        self.policy = policy
        self.window_key = window_key
        self.valid_key = valid_key
        self.mask_key = mask_key
        self.action_key = action_key
        self.in_keys = [window_key, valid_key] + ([mask_key] if mask_key is not None else [])
        self.out_keys = [action_key, *extra_out]

    def _read(self, td: TensorDictBase):
        window = td.get(self.window_key)
        valid = td.get(self.valid_key).to(torch.bool)
        if self.mask_key is not None and self.mask_key in td.keys(True):
            mask = td.get(self.mask_key).to(torch.bool)
        else:
            mask = torch.zeros_like(valid)
        return window, valid, mask


class _StatefulMixin:
    """Per-env module state + reset detection (see the module docstring)."""

    def reset_state(self) -> None:
        """Forget all per-env state (pending chunks / recurrent states)."""
        self._state = None
        self._batch_shape = None

    def _resets(self, td: TensorDictBase, valid: torch.Tensor | None, n: int) -> torch.Tensor:
        is_init = td.get(self.is_init_key, None) if self.is_init_key is not None else None
        if is_init is not None:
            return is_init.reshape(n, -1).any(-1)
        if valid is None:
            raise KeyError(f"{type(self).__name__}: needs '{self.is_init_key}' (InitTracker) to detect resets")
        return valid.reshape(n, -1).sum(-1) <= 1


class ChunkedPolicy(_StatefulMixin, _WindowPolicyBase):
    """Explicit action chunking with chunk size ``K`` (see the module docstring).

    Per env: when it has no pending action (first call, reset detected, or its ``K``
    actions have all been executed) the policy runs on
    ``shift_and_mask(window, valid, mask, K - 1)`` and the outputs of the last ``K``
    positions become the pending chunk; then one pending action is executed per call.
    Only the envs that need a new chunk are passed to the policy, so chunks of different
    envs may be out of phase (after resets). An existing mask under ``mask_key`` (e.g. from
    :class:`~robodreamer.envs.transforms.SensorBlackout`) is shifted with the window and kept.

    Writes ``action_key`` ``(*B, A)`` and ``chunk_index_key`` ``(*B, 1)`` int64: the index
    ``0..K-1`` of the executed action within its chunk (0 = just replanned).
    """

    def __init__(
        self,
        policy: nn.Module,
        chunk_size: int = 1,
        window_key=keys.POLICY_WINDOW,
        valid_key=keys.POLICY_WINDOW_VALID,
        action_key=keys.ACTION,
        mask_key=None,
        is_init_key="is_init",
        chunk_index_key="chunk_index",
    ):
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
        super().__init__(policy, window_key, valid_key, mask_key, action_key, extra_out=(chunk_index_key,))
        self.chunk_size = chunk_size
        self.is_init_key = is_init_key
        self.chunk_index_key = chunk_index_key
        self.reset_state()

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        window, valid, mask = self._read(td)
        h, K = window.shape[-2], self.chunk_size
        if K > h:
            raise ValueError(f"chunk_size={K} exceeds the window length h={h}")
        lead = window.shape[:-2]
        n = lead.numel()
        flat_w, flat_v, flat_m = window.reshape(n, h, -1), valid.reshape(n, h), mask.reshape(n, h)
        need = self._resets(td, flat_v, n)
        if self._state is None or self._batch_shape != lead:
            need = torch.ones_like(need)
            self._batch_shape = lead
            self._state = None
        else:
            need = need | (self._state[1] >= K)
        if bool(need.any()):
            idx = need.nonzero(as_tuple=True)[0]
            w, v, m = shift_and_mask(flat_w[idx], flat_v[idx], flat_m[idx], K - 1)
            chunk = _actions(self.policy(w, v, m))[..., h - K :, :]
            if self._state is None:
                pending = chunk.new_zeros((n, K, chunk.shape[-1]))
                index = torch.zeros(n, dtype=torch.long, device=chunk.device)
            else:
                pending, index = self._state
            pending = pending.clone()
            pending[idx] = chunk
            index = index.clone()
            index[idx] = 0
            self._state = (pending, index)
        pending, index = self._state
        action = pending[torch.arange(n, device=pending.device), index]
        td.set(self.action_key, action.reshape(*lead, -1))
        td.set(self.chunk_index_key, index.reshape(*lead, 1).clone())
        self._state = (pending, index + 1)
        return td


class RefinedPolicy(_WindowPolicyBase):
    """Implicit refinement: mean of ``(a_{t-1}, a_t, a_{t+1})`` from ``[o_{t-h+2}..o_t, M]``.

    Stateless, any batch shape. With ``skip_invalid=True`` (default) a position whose slot
    is before the episode start (i.e. ``a_{t-1}`` at the first step of an episode) is left
    out of the mean; with ``False`` it is the plain mean of the three outputs. Needs
    ``h >= 3``. An existing mask under ``mask_key`` is shifted with the window and kept.
    """

    def __init__(
        self,
        policy: nn.Module,
        window_key=keys.POLICY_WINDOW,
        valid_key=keys.POLICY_WINDOW_VALID,
        action_key=keys.ACTION,
        mask_key=None,
        skip_invalid: bool = True,
    ):
        super().__init__(policy, window_key, valid_key, mask_key, action_key)
        self.skip_invalid = skip_invalid

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        window, valid, mask = self._read(td)
        h = window.shape[-2]
        if h < 3:
            raise ValueError(f"RefinedPolicy needs a window of at least 3 slots, got {h}")
        w, v, m = shift_and_mask(window, valid, mask, 1)
        last3 = _actions(self.policy(w, v, m))[..., h - 3 :, :]
        if self.skip_invalid:
            weight = v[..., h - 3 :].to(last3.dtype).unsqueeze(-1)
            action = (last3 * weight).sum(-2) / weight.sum(-2)
        else:
            action = last3.mean(-2)
        td.set(self.action_key, action)
        return td


class RecurrentMambaPolicy(_StatefulMixin, TensorDictModuleBase):
    """O(1)-per-step deployment of a Mamba TemporalPolicy with carried recurrent state.

    Per call and env: token = embed(current observation, current mask) -> one
    ``Mamba.step`` from the carried per-layer (conv, SSM) state -> action head. The state is
    zeroed for envs whose reset is detected.

    What it needs from ``policy`` (first match wins):

    - embedding: ``policy.embed(obs (..., D), mask (...,) bool) -> (..., d_model)``; else
      the attributes ``policy.normalizer`` (optional callable on ``(..., D)``),
      ``policy.token_proj`` (``D -> d_model``) and ``policy.mask_token`` (``(d_model,)``):
      ``tok = token_proj(normalizer(obs) * ~mask)``, replaced by ``mask_token`` where
      masked -- this must be what the windowed forward does per token;
    - backbone: ``policy.backbone`` if it has ``step``/``init_state`` (a
      :class:`robodreamer.modules.mamba.Mamba`), else ``policy.backbone.mamba``;
    - head: ``policy.head(features) -> action_mean`` (or a tuple whose first item is it);
      else ``policy.action_head(features)``, plus ``policy.reference_prior(obs, None, mask)``
      where the policy has it (a TemporalPolicy's ``reference_action``).

    ``scan`` is passed to ``backbone.step`` when not ``None`` (e.g. ``"torch"``).
    The observation is ``obs_key`` if given, else the last slot of ``window_key`` (and the
    current mask is the last slot of ``mask_key`` if given).

    When it equals the windowed policy: ``Mamba`` zeroes the tokens of invalid (leading)
    slots and their conv outputs, so the state stays exactly zero through them and a window
    whose valid slots are ``o_0..o_t`` gives the same last-position output as the recurrence
    started from a zero state at the reset. Hence equality (up to float rounding) holds at
    the steps ``t = 0..h-1`` of each episode (while the window has not yet dropped its oldest
    slot), provided the mask of every slot never changes while it is in the window: no
    masking, or persistent masks such as ``SensorBlackout``'s. It does *not* hold with
    :class:`~robodreamer.envs.transforms.ContinuousMasking` (a slot masked at step t is
    unmasked at t+1, which a recurrence cannot undo), nor after ``h`` steps (the recurrence
    has an unbounded memory, the window forgets), nor if the windowed policy adds anything
    position-dependent beyond the backbone.
    """

    def __init__(
        self,
        policy: nn.Module,
        obs_key=None,
        window_key=keys.POLICY_WINDOW,
        valid_key=keys.POLICY_WINDOW_VALID,
        action_key=keys.ACTION,
        mask_key=None,
        is_init_key="is_init",
        scan: str | None = None,
    ):
        super().__init__()
        self.policy = policy
        self.obs_key = obs_key
        self.window_key = window_key
        self.valid_key = valid_key
        self.mask_key = mask_key
        self.action_key = action_key
        self.is_init_key = is_init_key
        self.scan = scan
        if obs_key is not None:
            in_keys = [obs_key] + ([is_init_key] if is_init_key is not None else [])
        else:
            in_keys = [window_key, valid_key]
        self.in_keys = in_keys + ([mask_key] if mask_key is not None else [])
        self.out_keys = [action_key]
        self.backbone = self._find_backbone(policy)
        self.reset_state()

    @staticmethod
    def _find_backbone(policy):
        bb = getattr(policy, "backbone", None)
        for cand in (bb, getattr(bb, "mamba", None)):
            if cand is not None and hasattr(cand, "step") and hasattr(cand, "init_state"):
                return cand
        raise AttributeError("policy has neither .backbone nor .backbone.mamba with step()/init_state()")

    def embed(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        p = self.policy
        if hasattr(p, "embed"):
            return p.embed(obs, mask)
        x = p.normalizer(obs) if getattr(p, "normalizer", None) is not None else obs
        x = x * (~mask).unsqueeze(-1).to(x.dtype)
        tok = p.token_proj(x)
        return torch.where(mask.unsqueeze(-1), p.mask_token.to(tok.dtype).expand_as(tok), tok)

    def head(self, feat: torch.Tensor) -> torch.Tensor:
        p = self.policy
        if hasattr(p, "head"):
            return _actions(p.head(feat))
        return _actions(p.action_head(feat))

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        valid = None
        if self.obs_key is not None:
            obs = td.get(self.obs_key)
            lead = obs.shape[:-1]
        else:
            window = td.get(self.window_key)
            obs = window[..., -1, :]
            valid = td.get(self.valid_key).to(torch.bool)
            lead = window.shape[:-2]
        n = lead.numel()
        if self.mask_key is not None and self.mask_key in td.keys(True):
            m = td.get(self.mask_key).to(torch.bool)
            mask_now = m[..., -1] if self.obs_key is None else m.reshape(*lead, -1)[..., -1]
        else:
            mask_now = torch.zeros(lead, dtype=torch.bool, device=obs.device)
        reset = self._resets(td, valid, n)
        tok = self.embed(obs.reshape(n, -1), mask_now.reshape(n))
        if self._state is None or self._batch_shape != lead:
            self._state = self.backbone.init_state(n, device=tok.device, dtype=tok.dtype)
            self._batch_shape = lead
        elif bool(reset.any()):
            keep = (~reset).to(tok.dtype)
            self._state = type(self._state)(
                type(s)(*(x * keep.reshape(n, *([1] * (x.ndim - 1))) for x in s)) for s in self._state
            )
        kwargs = {} if self.scan is None else {"scan": self.scan}
        feat, self._state = self.backbone.step(tok, self._state, **kwargs)
        action = self.head(feat)
        if hasattr(self.policy, "reference_prior"):  # a TemporalPolicy with reference_action
            action = action + self.policy.reference_prior(obs.reshape(n, -1), None, mask_now.reshape(n))
        td.set(self.action_key, action.reshape(*lead, -1))
        return td
