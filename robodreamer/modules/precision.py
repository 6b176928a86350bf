"""Mixed precision of a training update: bf16 matmuls in the body, full precision at the heads.

A PPO or DAgger update on a 2-core CPU is matmul-bound (docs/training.md, "The update in
bf16"). Under ``torch.autocast(device, dtype=torch.bfloat16)`` the linear layers of the token
projection, the backbone and the critic's hidden layers run in bf16, which CPUs with
AVX512-BF16 or AMX execute several times faster than fp32. What PPO and the consistency loss
compare stays in full precision:

- the heads (action mean, Psi, value) run with autocast off on full-precision inputs
  (:func:`full_precision_head`), so the log-probabilities and values are fp32 numbers of
  bf16-computed features;
- the backbone's residual stream and its SSM scan stay fp32 (the Mamba kernel casts its inputs);
- collection, evaluation and the KL measurement run without autocast.

``update_autocast("float32")`` is a no-op context; ``update_autocast("bfloat16")`` the autocast.
A config's ``"auto"`` (:func:`resolve_update_precision`) is bf16 where the CPU runs bf16 matmuls
natively and fp32 elsewhere (emulated bf16 is slower than fp32).
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

__all__ = [
    "UPDATE_PRECISIONS",
    "PRECISION_CHOICES",
    "update_autocast",
    "check_update_precision",
    "loss_autocast",
    "full_precision_head",
    "native_bf16_supported",
    "resolve_update_precision",
]

#: the precisions a training update can run its matmuls in
UPDATE_PRECISIONS = ("float32", "bfloat16")
#: what a config may ask for: one of them, or "auto"
PRECISION_CHOICES = (*UPDATE_PRECISIONS, "auto")


def native_bf16_supported() -> bool:
    """True where this CPU runs bf16 matmuls natively (AVX512-BF16 or AMX; oneDNN's check).
    Elsewhere bf16 autocast is emulated and slower than fp32."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_update_precision(choice: str) -> str:
    """A config's choice -> the precision an update runs in: ``"auto"`` is ``"bfloat16"`` where
    :func:`native_bf16_supported`, else ``"float32"``; the others are returned as they are."""
    if choice == "auto":
        return "bfloat16" if native_bf16_supported() else "float32"
    if choice not in UPDATE_PRECISIONS:
        raise ValueError(f"update precision must be one of {PRECISION_CHOICES}, got {choice!r}")
    return choice


def update_autocast(precision: str, device_type: str = "cpu"):
    """The context a training update's loss forward runs in: ``"float32"`` a no-op,
    ``"bfloat16"`` ``torch.autocast(device_type, dtype=torch.bfloat16)``. Run the backward
    outside it (PyTorch's autocast practice)."""
    if precision == "float32":
        return contextlib.nullcontext()
    if precision == "bfloat16":
        return torch.autocast(device_type, dtype=torch.bfloat16)
    raise ValueError(f"update precision must be one of {UPDATE_PRECISIONS}, got {precision!r}")


def check_update_precision(precision: str) -> str:
    """``precision`` if a loss can run in it (one of :data:`UPDATE_PRECISIONS`), else a ValueError."""
    if precision not in UPDATE_PRECISIONS:
        raise ValueError(f"update_precision must be one of {UPDATE_PRECISIONS}, got {precision!r}")
    return precision


def loss_autocast(precision: str, tensordict):
    """:func:`update_autocast` on the device of a loss's input ``tensordict`` (CPU when it has none)."""
    return update_autocast(precision, tensordict.device.type if tensordict.device is not None else "cpu")


def full_precision_head(head: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``head(x)`` in the head's parameter dtype with autocast off (a plain call without autocast).

    x: (..., F) features, possibly bf16 under autocast; returns (..., out) in the head's dtype."""
    device_type = x.device.type
    if not torch.is_autocast_enabled(device_type):
        return head(x)
    weight = next(head.parameters())
    with torch.autocast(device_type, enabled=False):
        return head(x.to(weight.dtype))
