"""Torch intra-op thread counts for the small-tensor hot paths (docs/experiment_log.md, "2026-12-21, commit b857e99").

The env's post-physics step is ~900 torch ops on tensors of a few thousand elements. With
two intra-op threads, each matmul opens an OpenMP team whose workers then spin-wait; those
spinning workers take the cores that ``mujoco.rollout``'s physics threads need next. On this
2-core machine the full env ran 1.13x faster with one torch thread on a quiet machine (median
of 5 paired rounds in one process) and 2.9-3.1x faster with another training process beside it.
"""

from __future__ import annotations

import contextlib
import functools

import torch


@contextlib.contextmanager
def torch_threads(num_threads: int | None):
    """Run the block with ``num_threads`` torch intra-op threads, then restore the previous
    count (``None``: leave the count as it is). Switching costs ~0.3 us."""
    if num_threads is not None and num_threads < 1:
        raise ValueError(f"torch intra-op threads must be >= 1 (or None: unchanged), got {num_threads}")
    previous = torch.get_num_threads()
    if num_threads is None or num_threads == previous:
        yield
        return
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def with_cfg_torch_threads(method):
    """Decorate an env method to run under ``torch_threads(self.cfg.torch_threads)``."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with torch_threads(self.cfg.torch_threads):
            return method(self, *args, **kwargs)

    return wrapper
