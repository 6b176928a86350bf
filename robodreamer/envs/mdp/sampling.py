"""Clip and start-frame sampling for reference state initialisation (docs/task_spec.md §4.4-4.5).

:class:`AdaptiveStartSampler` keeps, for every clip, failure statistics per ~1 s bin and
draws start frames where the policy fails most often (BeyondMimic's adaptive sampling),
mixed with a uniform floor. Modes: ``"adaptive"`` (training), ``"uniform"``, ``"start"``.

Across clips (BeyondMimic samples one clip; here a library of many), the adaptive mode
also weights the clips: with w_c the library's weights, F_c the EMA of clip c's failures
(the sum of its bins' F_b) and S_c the EMA of episode starts on clip c (same rate α),
the failure rate is r_c = F_c / S_c (failures per started episode, 0 before any start) and

    p_c = u · w_c + (1 − u) · w_c r_c / Σ_k w_k r_k          (u = ``clip_uniform_ratio``)

(p = w while no clip has failed). Harder clips are drawn more, and every clip keeps at
least the share u of its weight. Rates, not counts: a clip drawn more often fails more
often without being harder. Harder segments within a clip are drawn more by its bins.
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
    clip_adaptive: bool = True  # adaptive mode: weight clips by their failure rate too
    clip_uniform_ratio: float = 0.3  # u: share of the clip draws that follow the library weights alone
    # "adaptive" / "uniform": this share of the starts is the clip's first frame instead (evaluation
    # and deployment start there; a real clip often opens with a gait initiation from standing,
    # which starts inside the clip rarely rehearse). 0: no extra draw (the random stream as before)
    first_frame_prob: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.first_frame_prob <= 1.0:
            raise ValueError(f"SamplingConfig.first_frame_prob must be in [0, 1], got {self.first_frame_prob}")
        if self.mode not in ("adaptive", "uniform", "start"):
            raise ValueError(f"SamplingConfig.mode must be 'adaptive', 'uniform' or 'start', got {self.mode!r}")
        if self.kernel_size < 1:
            raise ValueError("SamplingConfig.kernel_size must be >= 1")
        if not 0.0 <= self.clip_uniform_ratio <= 1.0:
            raise ValueError(f"SamplingConfig.clip_uniform_ratio must be in [0, 1], got {self.clip_uniform_ratio}")


#: per-clip sampling metrics are logged for libraries of at most this many clips
MAX_LOGGED_CLIPS = 64


class AdaptiveStartSampler:
    """Failure-weighted clip and start-frame sampler.

    Args:
        lengths: (C,) number of frames of each clip.
        fps: frame rate (Hz) — bins are ``cfg.bin_seconds`` long.
        clip_weights: (C,) the library's sampling weights (None: uniform); normalised.
        names: (C,) clip names for the per-clip metrics (None: ``clip0``, ``clip1``, ...).
    """

    def __init__(
        self,
        cfg: SamplingConfig,
        lengths: torch.Tensor,
        fps: float = 50.0,
        clip_weights: torch.Tensor | None = None,
        names: tuple[str, ...] | None = None,
    ):
        self.cfg = cfg
        self.lengths = lengths.long().cpu()
        num_clips = len(self.lengths)
        if clip_weights is None:
            clip_weights = torch.full((num_clips,), 1.0 / num_clips)
        self.clip_weights = torch.as_tensor(clip_weights, dtype=torch.float32).cpu().reshape(-1)
        if self.clip_weights.numel() != num_clips:
            raise ValueError(f"AdaptiveStartSampler: {self.clip_weights.numel()} clip weights for {num_clips} clips")
        if abs(float(self.clip_weights.sum()) - 1.0) > 1e-6:  # a library's weights are normalised already
            self.clip_weights = self.clip_weights / self.clip_weights.sum()
        self.names = tuple(names) if names is not None else tuple(f"clip{c}" for c in range(num_clips))
        self.starts = torch.zeros(num_clips)  # EMA of episode starts S_c
        self._current_starts = torch.zeros(num_clips)
        frames_per_bin = max(1, int(round(cfg.bin_seconds * fps)))
        self.num_bins = (self.lengths // frames_per_bin + 1).tolist()
        self.max_bins = max(self.num_bins)
        C = len(self.num_bins)
        self.bin_valid = torch.zeros(C, self.max_bins, dtype=torch.bool)
        for c, b in enumerate(self.num_bins):
            self.bin_valid[c, :b] = True
        self.failures = torch.zeros(C, self.max_bins)  # EMA of failure counts F_b
        self._current = torch.zeros(C, self.max_bins)  # failures since the last update
        self._num_bins_tensor = torch.tensor(self.num_bins)
        self._kernels: dict[tuple[int, float], torch.Tensor] = {}  # (K, lambda) -> the smoothing kernel, flipped

    def _kernel(self) -> torch.Tensor:
        """(1, 1, K) the normalised kernel lambda^i, i < K, flipped for conv1d (built once per (K, lambda))."""
        key = (self.cfg.kernel_size, self.cfg.kernel_lambda)
        if key not in self._kernels:
            kernel = torch.tensor([key[1] ** i for i in range(key[0])])
            self._kernels[key] = (kernel / kernel.sum()).flip(0)[None, None]
        return self._kernels[key]

    def bin_of(self, clip_ids: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        B = self._num_bins_tensor[clip_ids]
        T = self.lengths[clip_ids]
        return torch.minimum((frames.cpu() * B) // T, B - 1).clamp_min(0)

    def record_failures(self, clip_ids: torch.Tensor, frames: torch.Tensor) -> None:
        """Register terminations (not time-outs) of envs at their current frames."""
        if clip_ids.numel() == 0:
            return
        clip_ids = clip_ids.cpu()
        bins = self.bin_of(clip_ids, frames)
        self._current.index_put_((clip_ids, bins), torch.ones(len(bins)), accumulate=True)

    @classmethod
    def for_library(cls, cfg: SamplingConfig, motion, fps: float = 50.0) -> AdaptiveStartSampler:
        """The sampler of a ``MotionLibrary`` (its lengths, weights and names)."""
        return cls(
            cfg,
            motion.lengths,
            fps=fps,
            clip_weights=getattr(motion, "weights", None),
            names=getattr(motion, "names", None),
        )

    def update(self) -> None:
        """Once per control step: F ← α·current + (1 − α)·F and S likewise; current ← 0."""
        a = self.cfg.alpha
        self.failures.mul_(1 - a).add_(a * self._current)
        self._current.zero_()
        self.starts.mul_(1 - a).add_(a * self._current_starts)
        self._current_starts.zero_()

    def clip_failure_rates(self) -> torch.Tensor:
        """(C,) r_c = F_c / S_c, failures per started episode (recent EMA window; 0 before any start)."""
        fails = self.failures.sum(1)
        return torch.where(self.starts > 0, fails / self.starts.clamp_min(1e-12), torch.zeros_like(fails))

    def clip_probabilities(self) -> torch.Tensor:
        """(C,) probabilities of the clip draws (the library weights outside the adaptive mode)."""
        w = self.clip_weights
        if self.cfg.mode != "adaptive" or not self.cfg.clip_adaptive or len(w) == 1:
            return w
        hard = w * self.clip_failure_rates()
        if hard.sum() <= 0:
            return w
        u = self.cfg.clip_uniform_ratio
        p = u * w + (1 - u) * hard / hard.sum()
        return p / p.sum()

    def sample_clips(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw n clip indices with replacement by :meth:`clip_probabilities`; counts them as starts.

        Returns:
            (n,) LongTensor (CPU).
        """
        p = self.clip_probabilities()
        gen_device = generator.device if generator is not None else p.device
        ids = torch.multinomial(p.to(gen_device), int(n), replacement=True, generator=generator).cpu()
        self._current_starts.index_add_(0, ids, torch.ones(len(ids)))
        return ids

    def probabilities(self, clip: int) -> torch.Tensor:
        """Bin probabilities (B_c,) of clip ``clip``."""
        B = self.num_bins[clip]
        w = self.failures[clip, :B] + self.cfg.uniform_ratio / B
        K = self.cfg.kernel_size
        if K > 1:
            padded = torch.cat((w, w[-1:].expand(K - 1)))
            w = torch.nn.functional.conv1d(padded[None, None], self._kernel())[0, 0]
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
            frames = (u * (T - 1).float()).floor().long()
        elif len(self.num_bins) == 1:  # one clip: every row, in order (the loop below, without its indexing)
            frames = self._frames_in_bins(0, u, generator)
        else:
            frames = torch.empty(n, dtype=torch.long)
            for c in clip_ids.unique().tolist():
                sel = (clip_ids == c).nonzero().squeeze(-1)
                frames[sel] = self._frames_in_bins(c, u[sel], generator)
        if self.cfg.first_frame_prob > 0.0:
            frames[torch.rand(n, generator=generator) < self.cfg.first_frame_prob] = 0
        return frames

    def _frames_in_bins(self, clip: int, u: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Start frames of ``len(u)`` envs on clip ``clip``: a bin drawn by :meth:`probabilities`,
        then the position ``u`` (uniform in [0, 1)) inside it."""
        b = torch.multinomial(self.probabilities(clip), len(u), replacement=True, generator=generator)
        return ((b.float() + u) / self.num_bins[clip] * (self.lengths[clip] - 1)).floor().long()

    def stats(self) -> dict[str, float]:
        """Normalised entropy H / ln B and top-1 probability of the bins, averaged over clips.

        With several clips also: ``clip_entropy`` (H / ln C of the clip draws),
        ``clip_top1_prob``, and for at most ``MAX_LOGGED_CLIPS`` clips
        ``clip_mass/<name>`` (p_c) and ``clip_fail_rate/<name>`` (r_c).
        """
        ent, top = [], []
        for c, B in enumerate(self.num_bins):
            p = self.probabilities(c)
            ent.append(float(-(p * p.clamp_min(1e-12).log()).sum()) / math.log(B) if B > 1 else 1.0)
            top.append(float(p.max()))
        out = {"sampling_entropy": sum(ent) / len(ent), "sampling_top1_prob": sum(top) / len(top)}
        C = len(self.num_bins)
        if C > 1:
            pc = self.clip_probabilities()
            out["clip_entropy"] = float(-(pc * pc.clamp_min(1e-12).log()).sum()) / math.log(C)
            out["clip_top1_prob"] = float(pc.max())
            if C <= MAX_LOGGED_CLIPS:
                rates = self.clip_failure_rates()
                for name, m, r in zip(self.names, pc.tolist(), rates.tolist()):
                    out[f"clip_mass/{name}"] = m
                    out[f"clip_fail_rate/{name}"] = r
        return out
