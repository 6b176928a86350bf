"""Empirical observation normalisation with running statistics saved in the state dict."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNorm"]


class RunningNorm(nn.Module):
    """y = (x - mean) / sqrt(var + eps), optionally clipped to [-clip, clip].

    Buffers (all in the state dict): ``mean`` (dim,), ``var`` (dim,), ``count`` (scalar,
    int64, so ``module.float()`` cannot truncate it) and ``frozen`` (bool). Statistics change only through
    :meth:`update`, which is a
    no-op in eval mode or once :meth:`freeze` was called; ``forward`` never updates them, so
    a batch normalised at collection time and again inside the loss gives the same values
    (PPO's recomputed log-probs match the stored ones). Accepts any leading dims.
    The update is the exact parallel (Chan et al.) combination of batch moments, computed in
    float64, so the running values equal the moments of all rows seen so far.
    """

    def __init__(self, dim: int, eps: float = 1e-8, clip: float | None = None):
        super().__init__()
        self.dim = dim
        self.eps = eps
        self.clip = clip
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.int64))
        self.register_buffer("frozen", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Fold rows of ``x`` (..., dim) into the statistics (rows where ``mask`` (...) is True)."""
        if not self.training or bool(self.frozen):
            return
        x = x.reshape(-1, self.dim)
        if mask is not None:
            x = x[mask.reshape(-1)]
        n = x.shape[0]
        if n == 0:
            return
        xd = x.double()
        b_mean = xd.mean(0)
        b_var = xd.var(0, unbiased=False)
        c = float(self.count)
        tot = c + n
        delta = b_mean - self.mean.double()
        new_mean = self.mean.double() + delta * (n / tot)
        m2 = self.var.double() * c + b_var * n + delta.square() * (c * n / tot)
        self.mean.copy_(new_mean.to(self.mean.dtype))
        self.var.copy_((m2 / tot).to(self.var.dtype))
        self.count.fill_(int(tot))

    def freeze(self) -> RunningNorm:
        self.frozen.fill_(True)
        return self

    def unfreeze(self) -> RunningNorm:
        self.frozen.fill_(False)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean) * torch.rsqrt(self.var + self.eps)
        if self.clip is not None:
            y = y.clamp(-self.clip, self.clip)
        return y

    def extra_repr(self) -> str:
        return f"dim={self.dim}, eps={self.eps}, clip={self.clip}"
