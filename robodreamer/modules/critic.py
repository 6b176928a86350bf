"""Value network: MLP [512, 256, 128] (ELU) on the privileged (+ current policy) observation."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from robodreamer import keys as K
from robodreamer.modules.normalization import RunningNorm
from robodreamer.modules.precision import full_precision_head

__all__ = ["Critic", "make_critic"]


class Critic(nn.Module):
    """forward(privileged (..., P)[, policy_obs (..., Q)]) -> value (..., 1).

    Inputs are concatenated, normalised by the critic's own :class:`RunningNorm` and fed to
    the MLP; any leading dims work (Linear layers act on the last dim)."""

    def __init__(
        self,
        privileged_dim: int = 286,
        policy_dim: int = 154,
        hidden: Sequence[int] = (512, 256, 128),
        norm_clip: float | None = None,
    ):
        super().__init__()
        self.privileged_dim, self.policy_dim = privileged_dim, policy_dim
        in_dim = privileged_dim + (policy_dim or 0)
        self.obs_norm = RunningNorm(in_dim, clip=norm_clip)
        dims = [in_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ELU()]
        layers.append(nn.Linear(dims[-1], 1))
        self.net = nn.Sequential(*layers)

    def _cat(self, privileged, policy_obs=None):
        return privileged if policy_obs is None else torch.cat([privileged, policy_obs], dim=-1)

    def forward(self, privileged: torch.Tensor, policy_obs: torch.Tensor | None = None) -> torch.Tensor:
        """-> value (..., 1); under a bf16 autocast the hidden layers compute in bf16 and the
        output layer in full precision."""
        *hidden, out = self.net
        h = self.obs_norm(self._cat(privileged, policy_obs))
        for layer in hidden:
            h = layer(h)
        return full_precision_head(out, h)

    @torch.no_grad()
    def update_normalizer(self, privileged: torch.Tensor, policy_obs: torch.Tensor | None = None) -> None:
        self.obs_norm.update(self._cat(privileged, policy_obs))


def make_critic(
    privileged_dim: int = 286,
    policy_dim: int = 154,
    hidden: Sequence[int] = (512, 256, 128),
    privileged_key=K.PRIVILEGED_OBS,
    policy_key=K.POLICY_OBS,
    out_key=K.STATE_VALUE,
    norm_clip: float | None = None,
) -> TensorDictModule:
    """TensorDictModule reading PRIVILEGED_OBS (and POLICY_OBS unless policy_dim is 0/None),
    writing STATE_VALUE (..., 1). The network is ``module.module`` (a :class:`Critic`)."""
    critic = Critic(privileged_dim, policy_dim, hidden, norm_clip)
    in_keys = [privileged_key] + ([policy_key] if policy_dim else [])
    return TensorDictModule(critic, in_keys=in_keys, out_keys=[out_key])
