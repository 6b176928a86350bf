"""Hand-built reference policies for the G1 tracking env (no learning).

- :class:`PDReplayPolicy`: chooses the raw action whose PD target equals the reference
  joint angles the policy observation carries, a = (q̂ − q_default) / scale. This is
  "replaying the motion through the PD controllers": the baseline a trained tracker must beat.
- :class:`ZeroPolicy`: a = 0, i.e. hold the default (knees-bent) pose.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from robodreamer import keys
from robodreamer.assets import g1_constants as C


class PDReplayPolicy(TensorDictModuleBase):
    """Action = PD target on the reference joints, read from the policy observation's command.

    Args:
        obs_key: the 154-d policy observation (its first 29 dims are the reference joint angles).
    """

    def __init__(self, obs_key: str = keys.POLICY_OBS, action_key: str = keys.ACTION):
        super().__init__()
        self.in_keys = [obs_key]
        self.out_keys = [action_key]
        self.register_buffer("default", torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(C.ACTION_SCALE, dtype=torch.float32))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        q_ref = td.get(self.in_keys[0])[..., : C.NUM_JOINTS]
        td.set(self.out_keys[0], (q_ref - self.default) / self.scale)
        return td


class ZeroPolicy(TensorDictModuleBase):
    """Action 0: PD targets at the default pose."""

    def __init__(self, obs_key: str = keys.POLICY_OBS, action_key: str = keys.ACTION):
        super().__init__()
        self.in_keys = [obs_key]
        self.out_keys = [action_key]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(self.in_keys[0])
        td.set(self.out_keys[0], torch.zeros(obs.shape[:-1] + (C.NUM_JOINTS,), dtype=obs.dtype))
        return td


class WindowedPDReplay(torch.nn.Module):
    """PD replay with the windowed TemporalPolicy contract and no notion of [M].

    ``forward(window (..., L, 154), valid (..., L), mask (..., L) | None) -> (..., L, 29)``:
    the action at slot ``j`` is the PD replay action of slot ``j``'s command,
    ``(q̂_j − q_default) / scale``; a masked slot gives 0 (the default pose), as a policy
    that never saw [M] has nothing to fall back on. Unmasked, its last-slot action equals
    :class:`PDReplayPolicy`'s; it is the reference "unmasked policy" of the evaluation tests
    and works with the chunked / refined inference wrappers.
    """

    def __init__(self):
        super().__init__()
        self.register_buffer("default", torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(C.ACTION_SCALE, dtype=torch.float32))

    def forward(
        self, window: torch.Tensor, valid: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        action = (window[..., : C.NUM_JOINTS] - self.default) / self.scale
        if mask is not None:
            action = action * (~mask.bool()).unsqueeze(-1).to(action.dtype)
        return action
