"""Stand-ins shared by the tests (imported as ``helpers``: pytest puts ``tests/`` on sys.path)."""

from __future__ import annotations

import torch
from torch import nn


class LastLocScale(nn.Module):
    """Gaussian of the last window position: loc = action mean, scale = exp(learned log-std)."""

    def __init__(self, act_dim: int = 29, init_std: float = 0.5):
        super().__init__()
        self.log_std = nn.Parameter(torch.full((act_dim,), float(torch.tensor(init_std).log())))

    def forward(self, seq):
        loc = seq[..., -1, :]
        return loc, self.log_std.exp().expand_as(loc)
