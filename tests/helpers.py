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


class TinyTemporal(nn.Module):
    """Causal stand-in for TemporalPolicy: [M] substitution + GRU + action / observation heads.

    ``action_scale`` multiplies the action head's output (small actions keep a real env
    upright); ``calls`` counts forward passes."""

    def __init__(self, obs_dim: int, act_dim: int, pred_dim: int, hidden: int = 16, action_scale: float = 1.0):
        super().__init__()
        self.inp = nn.Linear(obs_dim, hidden)
        self.mask_token = nn.Parameter(torch.zeros(hidden))
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.action_head = nn.Linear(hidden, act_dim)
        self.obs_head = nn.Linear(hidden, pred_dim)
        self.action_scale = action_scale
        self.calls = 0

    def forward(self, window, valid, mask=None):
        self.calls += 1
        lead, (n, d) = window.shape[:-2], window.shape[-2:]
        x = window.reshape(-1, n, d)
        tok = self.inp(x)
        if mask is not None:
            m = mask.reshape(-1, n, 1)
            tok = torch.where(m, self.mask_token.expand_as(tok), self.inp(x * ~m))
        h, _ = self.gru(tok * valid.reshape(-1, n, 1).to(tok.dtype))
        return self.action_scale * self.action_head(h).reshape(*lead, n, -1), self.obs_head(h).reshape(*lead, n, -1)
