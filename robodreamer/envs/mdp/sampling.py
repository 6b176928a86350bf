"""Start-frame sampling for reference state initialisation (tracking_spec §4.4-4.5).

:class:`AdaptiveStartSampler` keeps, for every clip, failure statistics per ~1 s bin and
draws start frames where the policy fails most often (BeyondMimic's adaptive sampling),
mixed with a uniform floor. Modes: ``"adaptive"`` (training), ``"uniform"``, ``"start"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class SamplingConfig:
    mode: str = "adaptive"  # "adaptive" | "uniform" | "start"
    bin_seconds: float = 1.0  # B = floor(T / (bin_seconds * fps)) + 1 bins per clip
    kernel_size: int = 1
    kernel_lambda: float = 0.8
    uniform_ratio: float = 0.1
    alpha: float = 0.001  # EMA rate of the failure counts, per control step

    def __post_init__(self) -> None:
        if self.mode not in ("adaptive", "uniform", "start"):
            raise ValueError(f"SamplingConfig.mode must be 'adaptive', 'uniform' or 'start', got {self.mode!r}")
        if self.kernel_size < 1:
            raise ValueError("SamplingConfig.kernel_size must be >= 1")


class AdaptiveStartSampler:
    """Per-clip failure-weighted start-frame sampler.

    Args:
        lengths: (C,) number of frames of each clip.
        fps: frame rate (Hz) — bins are ``cfg.bin_seconds`` long.
    """

    def __init__(self, cfg: SamplingConfig, lengths: torch.Tensor, fps: float = 50.0):
        self.cfg = cfg
        self.lengths = lengths.long().cpu()
        frames_per_bin = max(1, int(round(cfg.bin_seconds * fps)))
        self.num_bins = (self.lengths // frames_per_bin + 1).tolist()
        self.max_bins = max(self.num_bins)
        C = len(self.num_bins)
        self.bin_valid = torch.zeros(C, self.max_bins, dtype=torch.bool)
        for c, b in enumerate(self.num_bins):
            self.bin_valid[c, :b] = True
        self.failures = torch.zeros(C, self.max_bins)  # EMA of failure counts F_b
        self._current = torch.zeros(C, self.max_bins)  # failures since the last update

    def bin_of(self, clip_ids: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        B = torch.tensor(self.num_bins)[clip_ids]
        T = self.lengths[clip_ids]
        return torch.minimum((frames.cpu() * B) // T, B - 1).clamp_min(0)

    def record_failures(self, clip_ids: torch.Tensor, frames: torch.Tensor) -> None:
        """Register terminations (not time-outs) of envs at their current frames."""
        if clip_ids.numel() == 0:
            return
        clip_ids = clip_ids.cpu()
        bins = self.bin_of(clip_ids, frames)
        self._current.index_put_((clip_ids, bins), torch.ones(len(bins)), accumulate=True)

    def update(self) -> None:
        """Once per control step: F ← α·current + (1 − α)·F; current ← 0."""
        a = self.cfg.alpha
        self.failures.mul_(1 - a).add_(a * self._current)
        self._current.zero_()

    def probabilities(self, clip: int) -> torch.Tensor:
        """Bin probabilities (B_c,) of clip ``clip``."""
        B = self.num_bins[clip]
        w = self.failures[clip, :B] + self.cfg.uniform_ratio / B
        K = self.cfg.kernel_size
        if K > 1:
            kernel = torch.tensor([self.cfg.kernel_lambda**i for i in range(K)])
            kernel = kernel / kernel.sum()
            padded = torch.cat((w, w[-1:].expand(K - 1)))
            w = torch.nn.functional.conv1d(padded[None, None], kernel.flip(0)[None, None])[0, 0]
        return w / w.sum()

    def sample(self, clip_ids: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Start frames (N,) for envs assigned to ``clip_ids`` (N,)."""
        clip_ids = clip_ids.cpu()
        n = clip_ids.numel()
        T = self.lengths[clip_ids]
        if self.cfg.mode == "start" or n == 0:
            return torch.zeros(n, dtype=torch.long)
        u = torch.rand(n, generator=generator)
        if self.cfg.mode == "uniform":
            return (u * (T - 1).float()).floor().long()
        frames = torch.empty(n, dtype=torch.long)
        for c in clip_ids.unique().tolist():
            sel = (clip_ids == c).nonzero().squeeze(-1)
            p = self.probabilities(c)
            b = torch.multinomial(p, len(sel), replacement=True, generator=generator)
            B = self.num_bins[c]
            frames[sel] = ((b.float() + u[sel]) / B * (self.lengths[c] - 1)).floor().long()
        return frames

    def stats(self) -> dict[str, float]:
        """Normalised entropy H / ln B and top-1 probability, averaged over clips."""
        ent, top = [], []
        for c, B in enumerate(self.num_bins):
            p = self.probabilities(c)
            ent.append(float(-(p * p.clamp_min(1e-12).log()).sum()) / math.log(B) if B > 1 else 1.0)
            top.append(float(p.max()))
        return {"sampling_entropy": sum(ent) / len(ent), "sampling_top1_prob": sum(top) / len(top)}
