"""Pure-PyTorch selective state-space model (Mamba-1), with a fused CPU kernel.

Parameter names follow ``mamba_ssm.modules.mamba_simple.Mamba`` (``in_proj``, ``conv1d``,
``x_proj``, ``dt_proj``, ``A_log``, ``D``, ``out_proj``) and the stack follows
``mamba_ssm.models.mixer_seq_simple.MixerModel`` (``layers.{i}.norm``, ``layers.{i}.mixer``,
``norm_f``), so state dicts are interchangeable with mamba_ssm / mambapy for the same sizes.

Tensor layout everywhere: (batch, length, channels). Leading batch dims of any number are
flattened and restored by :class:`Mamba`.

Scan implementations (``scan=`` argument):

* ``"fast"`` (default): the best available one. On CPU (float32 / float64) the native
  kernel: a small C++ extension (``csrc/selective_scan.cpp``) compiled on first use with
  ``torch.utils.cpp_extension.load`` (~10 s once, then cached; a float64 self-test
  against the reference runs at load, and any failure falls back to ``"torch"`` with one
  warning). Forward and backward kernels for the causal conv + SiLU, for the selective scan
  with dt_proj, softplus, D skip and SiLU(z) gate fused in (never materialising (B, L, D, N)
  tensors; the backward recomputes the scan per (row, 128-channel chunk) in L2), and for
  RMSNorm; without autograd the whole stack runs in one native call. On CUDA with
  ``mamba_ssm`` importable: its ``selective_scan_fn`` (untested here). Otherwise ``"torch"``.
* ``"native"``: force the C++ kernel (raises if it could not be built).
* ``"torch"``: pure-PyTorch sequential scan (per step, (B, D, N) work), the fallback.
* ``"reference"``: a line-by-line port of mamba_ssm's ``selective_scan_ref`` (materialises
  exp(Δ·A) and Δ·B·u as (B, L, D, N)); for tests.

Set ``ROBODREAMER_NATIVE_SSM=0`` to disable the native kernel; :func:`native_status` says
whether it loaded and why not. See ``docs/mamba_performance.md`` for measurements.

Validity: ``valid`` (B, L) bool marks real window slots. Invalid slots are assumed to be
*leading* (before the episode start). The conv output u is zeroed there, so the SSM state
stays exactly zero through them and the output at the valid positions equals the output of
running the valid suffix alone (the recurrent step from a zero state is then equivalent).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from robodreamer.utils.native import LazyOps, build_extension

__all__ = [
    "RMSNorm",
    "MambaMixer",
    "MambaBlock",
    "Mamba",
    "MambaLayerState",
    "native_status",
    "native_available",
    "selective_scan_reference",
    "causal_conv1d_reference",
]

# ----------------------------------------------------------------------------------------
# Native CPU kernels: C++ in csrc/selective_scan.cpp (layout and vectorisation notes at its
# top), compiled lazily by robodreamer.utils.native.build_extension (torch.utils.cpp_extension.load),
# so compiler errors point at lines of that file. It ships as package data (pyproject.toml).
# ----------------------------------------------------------------------------------------

_NATIVE_VERSION = 18
_NATIVE_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc", "selective_scan.cpp")


def _build_native():
    build_extension(
        "robodreamer_ssm",
        _NATIVE_VERSION,
        [_NATIVE_SOURCE],
        cflags=["-O3", "-fopenmp", "-fno-trapping-math", "-fno-math-errno"],
        ldflags=["-fopenmp"],
    )
    ops = torch.ops.robodreamer_ssm
    with torch.inference_mode(False), torch.enable_grad():
        _self_test(ops)
    return ops


def _self_test(ops) -> None:
    """Tiny float64 forward + backward checks against the references at load time (odd sizes,
    so the channel-tail path and initial states are exercised, and a chunk boundary at 128
    channels); a miscompiled kernel is never used."""
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    Bs, L, N, R, K = 2, 5, 3, 2, 4
    for D in (19, 131):
        u, low, z, Bm, Cm = r(Bs, L, D), r(Bs, L, R), r(Bs, L, D), r(Bs, L, N), r(Bs, L, N)
        A_log, Dv, bias, Wdt, h0 = r(D, N) * 0.3, r(D), r(D), r(D, R), r(Bs, D, N)
        out, hl = ops.scan_fwd(u, low, Wdt, bias, A_log, Bm, Cm, Dv, z, h0, True)
        ref, hr = selective_scan_reference(
            u, low @ Wdt.t(), -torch.exp(A_log), Bm, Cm, Dv, z, bias, h0=h0, return_last_state=True
        )
        if not (torch.allclose(out, ref, atol=1e-10) and torch.allclose(hl, hr, atol=1e-10)):
            raise RuntimeError("native selective scan failed its self-test")
        leaves = [t.clone().requires_grad_(True) for t in (u, low, z, Bm, Cm, A_log, Dv, bias, Wdt)]
        lu, ll, lz, lB, lC, lA, lD, lb, lW = leaves
        gout = r(Bs, L, D)
        ref = selective_scan_reference(lu, ll @ lW.t(), -torch.exp(lA), lB, lC, lD, lz, lb, h0=h0)
        ref_g = torch.autograd.grad(ref, leaves, gout)
        gz, glow, gB, gC = torch.empty_like(z), torch.empty_like(low), torch.empty_like(Bm), torch.empty_like(Cm)
        gu, gA, gW, gb, gD = ops.scan_bwd(u, low, Wdt, bias, A_log, Bm, Cm, Dv, z, h0, gout, gz, glow, gB, gC)
        for a_, b_ in zip((gu, glow, gz, gB, gC, gA, gD, gb, gW), ref_g):
            if not torch.allclose(a_, b_, atol=1e-9):
                raise RuntimeError("native selective scan backward failed its self-test")
    D = 19
    x, w, cb, st = r(Bs, L, D), r(D, 1, K), r(D), r(Bs, D, K - 1)
    co, cs = ops.conv_fwd(x, w.view(D, K), cb, None, st, True)
    cr, csr = causal_conv1d_reference(x, w, cb, state=st, return_state=True)
    if not (torch.allclose(co, cr, atol=1e-10) and torch.allclose(cs, csr, atol=1e-10)):
        raise RuntimeError("native causal conv failed its self-test")
    y, rs = ops.rms_fwd(x, cb, 1e-5, True)
    if not torch.allclose(y, F.rms_norm(x, (D,), cb, 1e-5), atol=1e-10):
        raise RuntimeError("native RMSNorm failed its self-test")
    xf = r(1, 3, 16).float()
    of, _ = ops.scan_fwd(
        xf,
        xf[..., :2],
        Wdt[:16, :2].float(),
        bias[:16].float(),
        A_log[:16].float(),
        Bm[:1, :3].float(),
        Cm[:1, :3].float(),
        Dv[:16].float(),
        xf,
        None,
        False,
    )
    rf = selective_scan_reference(
        xf.double(),
        xf.double()[..., :2] @ Wdt[:16, :2].t(),
        -torch.exp(A_log[:16]),
        Bm[:1, :3],
        Cm[:1, :3],
        Dv[:16],
        xf.double(),
        bias[:16],
    )
    if not torch.allclose(of.double(), rf, atol=1e-5, rtol=1e-5):
        raise RuntimeError("native selective scan (float32) failed its self-test")


#: the native op namespace, built on first use (``ROBODREAMER_NATIVE_SSM=0``: never)
_NATIVE = LazyOps(
    _build_native,
    "ROBODREAMER_NATIVE_SSM",
    "native selective-scan kernel unavailable; using the pure-PyTorch scan (slower)",
)


def _get_native():
    """The native op namespace, building it on first use; None if unavailable."""
    return _NATIVE.get()


def native_available() -> bool:
    """True if the C++ CPU kernel is built (builds it on first call, ~10-30 s once)."""
    return _get_native() is not None


def native_status() -> str:
    """'ok' or the reason the native kernel is not used."""
    return _NATIVE.status()


_mamba_ssm_scan = None
_mamba_ssm_tried = False


def _get_mamba_ssm_scan():
    global _mamba_ssm_scan, _mamba_ssm_tried
    if not _mamba_ssm_tried:
        _mamba_ssm_tried = True
        try:  # optional CUDA fast path; importing mamba_ssm needs its compiled extension
            from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # type: ignore

            _mamba_ssm_scan = selective_scan_fn
        except Exception:
            _mamba_ssm_scan = None
    return _mamba_ssm_scan


# ----------------------------------------------------------------------------------------
# Reference and pure-PyTorch implementations
# ----------------------------------------------------------------------------------------


def selective_scan_reference(
    u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=True, h0=None, return_last_state=False
):
    """Sequential selective scan, semantics of mamba_ssm's ``selective_scan_ref`` but in the
    (B, L, D) layout: u, delta, z (B, L, D); A (D, N); B, C (B, L, N); D, delta_bias (D,);
    h0 (B, D, N). Materialises exp(Δ·A) and Δ·B·u as (B, L, D, N)."""
    if delta_bias is not None:
        delta = delta + delta_bias
    if delta_softplus:
        delta = F.softplus(delta)
    dA = torch.exp(torch.einsum("bld,dn->bldn", delta, A))
    dBu = torch.einsum("bld,bln,bld->bldn", delta, B, u)
    h = u.new_zeros(u.shape[0], u.shape[2], A.shape[1]) if h0 is None else h0
    ys = []
    for t in range(u.shape[1]):
        h = dA[:, t] * h + dBu[:, t]
        ys.append(torch.einsum("bdn,bn->bd", h, C[:, t]))
    y = torch.stack(ys, dim=1)
    if D is not None:
        y = y + u * D
    if z is not None:
        y = y * F.silu(z)
    return (y, h) if return_last_state else y


def _scan_torch(u, delta, A, B, C, D, z, delta_bias=None, h0=None, return_last_state=False):
    """Pure-PyTorch fallback: sequential loop with per-step (B, D, N) work only."""
    dt = F.softplus(delta if delta_bias is None else delta + delta_bias)
    du = dt * u
    h = u.new_zeros(u.shape[0], u.shape[2], A.shape[1]) if h0 is None else h0
    ys = []
    for t in range(u.shape[1]):
        dA = torch.exp(dt[:, t, :, None] * A)
        h = torch.addcmul(dA * h, du[:, t, :, None], B[:, t, None, :])
        ys.append(torch.matmul(h, C[:, t, :, None]).squeeze(-1))
    y = torch.stack(ys, dim=1)
    y = torch.addcmul(y, u, D) * F.silu(z)
    return (y, h) if return_last_state else y


def causal_conv1d_reference(x, weight, bias, state=None, return_state=False):
    """Depthwise causal conv + SiLU on (B, L, D) with torch's conv1d. weight (D, 1, K);
    state (B, D, K-1) holds the K-1 inputs before x (zeros if None)."""
    Bsz, L, D = x.shape
    K = weight.shape[-1]
    xt = x.transpose(1, 2)
    if state is None:
        xp = F.pad(xt, (K - 1, 0))
    else:
        xp = torch.cat([state.to(x.dtype), xt], dim=-1)
    out = F.silu(F.conv1d(xp, weight, bias, groups=D)).transpose(1, 2)
    if return_state:
        return out, xp[..., xp.shape[-1] - (K - 1) :].contiguous()
    return out


# ----------------------------------------------------------------------------------------
# Fused autograd function for the native path: (xz) -> y, i.e. everything between in_proj
# and out_proj (conv + SiLU, x_proj, dt_proj, softplus, scan, D skip, SiLU(z) gate).
# It saves xz (not u / delta / B / C: recomputed) and writes the input gradient into one
# (B, L, 2*d_inner) buffer, as mamba_ssm's mamba_inner_fn does.
# ----------------------------------------------------------------------------------------


def _inner_forward(
    ops,
    xz,
    conv_w,
    conv_b,
    x_proj_w,
    dt_proj_w,
    dt_proj_b,
    A_log,
    Dv,
    dt_rank,
    d_state,
    mask=None,
    conv_state=None,
    ssm_state=None,
    return_state=False,
):
    d_inner = xz.shape[-1] // 2
    K = conv_w.shape[-1]
    u, new_conv = ops.conv_fwd(xz[..., :d_inner], conv_w.view(d_inner, K), conv_b, mask, conv_state, return_state)
    x_dbl = torch.matmul(u, x_proj_w.t())  # (B, L, R + 2N): dt_low, B, C (dt_proj is fused in the scan)
    y, hlast = ops.scan_fwd(
        u,
        x_dbl[..., :dt_rank],
        dt_proj_w,
        dt_proj_b,
        A_log,
        x_dbl[..., dt_rank : dt_rank + d_state],
        x_dbl[..., dt_rank + d_state :],
        Dv,
        xz[..., d_inner:],
        ssm_state,
        return_state,
    )
    return y, u, x_dbl, new_conv, hlast


class _MambaInnerFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx,
        xz,
        conv_w,
        conv_b,
        x_proj_w,
        dt_proj_w,
        dt_proj_b,
        A_log,
        Dv,
        mask,
        conv_state,
        ssm_state,
        dt_rank,
        d_state,
    ):
        y, u, x_dbl, _, _ = _inner_forward(
            _NATIVE.ops,
            xz,
            conv_w,
            conv_b,
            x_proj_w,
            dt_proj_w,
            dt_proj_b,
            A_log,
            Dv,
            dt_rank,
            d_state,
            mask,
            conv_state,
            ssm_state,
        )
        ctx.save_for_backward(
            xz, conv_w, conv_b, x_proj_w, dt_proj_w, dt_proj_b, A_log, Dv, mask, conv_state, ssm_state, u, x_dbl
        )
        ctx.dims = (dt_rank, d_state)
        return y

    @staticmethod
    def backward(ctx, gy):
        ops = _NATIVE.ops
        (xz, conv_w, conv_b, x_proj_w, dt_proj_w, dt_proj_b, A_log, Dv, mask, conv_state, ssm_state, u, x_dbl) = (
            ctx.saved_tensors
        )
        R, N = ctx.dims
        d_inner = xz.shape[-1] // 2
        K = conv_w.shape[-1]
        gxz = torch.empty_like(xz)
        gx_dbl = torch.empty_like(x_dbl)
        gu, gA_log, gdt_w, gdt_b, gD = ops.scan_bwd(
            u,
            x_dbl[..., :R],
            dt_proj_w,
            dt_proj_b,
            A_log,
            x_dbl[..., R : R + N],
            x_dbl[..., R + N :],
            Dv,
            xz[..., d_inner:],
            ssm_state,
            gy,
            gxz[..., d_inner:],
            gx_dbl[..., :R],
            gx_dbl[..., R : R + N],
            gx_dbl[..., R + N :],
        )
        gx_dbl2 = gx_dbl.view(-1, gx_dbl.shape[-1])
        gxp_w = gx_dbl2.t().mm(u.view(-1, d_inner))
        gu = torch.addmm(gu.view(-1, d_inner), gx_dbl2, x_proj_w).view_as(u)
        gconv_w, gconv_b = ops.conv_bwd(
            xz[..., :d_inner], conv_w.view(d_inner, K), conv_b, mask, conv_state, gu, gxz[..., :d_inner]
        )
        return (gxz, gconv_w.view_as(conv_w), gconv_b, gxp_w, gdt_w, gdt_b, gA_log, gD, None, None, None, None, None)


class _RMSNormFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, eps):
        y, rstd = _NATIVE.ops.rms_fwd(x, weight, eps, True)
        ctx.save_for_backward(x, weight, rstd)
        return y

    @staticmethod
    def backward(ctx, gy):
        x, weight, rstd = ctx.saved_tensors
        gx, gw = _NATIVE.ops.rms_bwd(x, weight, rstd, gy)
        return gx, gw, None


# ----------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------


class RMSNorm(nn.Module):
    """y = x / sqrt(mean(x^2) + eps) * weight (mamba_ssm's RMSNorm; weight named ``weight``).

    ``fused=True`` uses the native kernel (one pass forward, one backward) when available."""

    def __init__(self, d: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(d))

    def forward(self, x, fused: bool = True):
        if fused and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and _get_native():
            if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
                return _RMSNormFn.apply(x, self.weight, self.eps)
            return _NATIVE.ops.rms_fwd(x, self.weight, self.eps, False)[0]
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


class MambaLayerState(NamedTuple):
    """Recurrent state of one layer: the last d_conv-1 conv inputs and the SSM state."""

    conv_state: torch.Tensor  # (B, d_inner, d_conv - 1)
    ssm_state: torch.Tensor  # (B, d_inner, d_state)


_SCANS = ("fast", "native", "torch", "reference")


class MambaMixer(nn.Module):
    """Selective SSM mixer, parameter names and initialisation as ``mamba_ssm.Mamba``."""

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 1,
        dt_rank: int | str = "auto",
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        dt_scale: float = 1.0,
    ):
        super().__init__()
        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.expand = expand
        self.d_inner = int(expand * d_model)
        self.dt_rank = math.ceil(d_model / 16) if dt_rank == "auto" else int(dt_rank)
        di = self.d_inner
        self.in_proj = nn.Linear(d_model, 2 * di, bias=False)
        self.conv1d = nn.Conv1d(di, di, kernel_size=d_conv, groups=di, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(di, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, di, bias=True)
        # dt init (mamba_ssm "random"): weight U(+-dt_rank^-0.5 * dt_scale), bias = softplus^-1(dt)
        std = self.dt_rank**-0.5 * dt_scale
        nn.init.uniform_(self.dt_proj.weight, -std, std)
        dt = torch.exp(torch.rand(di) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.dt_proj.bias._no_reinit = True
        # S4D-real A: A[d, n] = -(n + 1)
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(di, 1)
        self.A_log = nn.Parameter(torch.log(A))
        self.A_log._no_weight_decay = True
        self.D = nn.Parameter(torch.ones(di))
        self.D._no_weight_decay = True
        self.out_proj = nn.Linear(di, d_model, bias=False)

    def _resolve(self, scan: str, x: torch.Tensor) -> str:
        if scan not in _SCANS:
            raise ValueError(f"scan must be one of {_SCANS}, got {scan!r}")
        if scan == "fast":
            if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and _get_native() is not None:
                return "native"
            if x.device.type == "cuda" and _get_mamba_ssm_scan() is not None:
                return "cuda"
            return "torch"
        if scan == "native" and _get_native() is None:
            raise RuntimeError(f"native scan unavailable: {native_status()}")
        return scan

    def forward(
        self, hidden, scan: str = "fast", mask=None, state: MambaLayerState | None = None, return_state: bool = False
    ):
        """hidden (B, L, d_model) -> (B, L, d_model) [, new MambaLayerState].

        mask: (B, L) float, 1 for valid slots (u is multiplied by it); state: start from this
        recurrent state instead of zeros (no gradient flows into it)."""
        mode = self._resolve(scan, hidden)
        xz = self.in_proj(hidden)
        if mode == "native":
            # under a bf16 autocast (robodreamer.modules.precision) in_proj computed in bf16; the
            # kernel and its x_proj matmul run in the parameters' dtype with autocast off
            xz = xz.to(self.A_log.dtype)
        conv_state = ssm_state = None
        if state is not None:
            conv_state = state.conv_state.to(xz.dtype)
            ssm_state = state.ssm_state.to(xz.dtype)
        new_state = None
        if mode == "native":
            with torch.autocast(xz.device.type, enabled=False):
                y, new_state = self._native(xz, mask, conv_state, ssm_state, return_state)
        else:
            x, z = xz.chunk(2, dim=-1)
            if return_state:
                u, nc = causal_conv1d_reference(x, self.conv1d.weight, self.conv1d.bias, conv_state, True)
            else:
                u = causal_conv1d_reference(x, self.conv1d.weight, self.conv1d.bias, conv_state)
            if mask is not None:
                u = u * mask.unsqueeze(-1)
            x_dbl = self.x_proj(u)
            dt, Bm, Cm = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
            A = -torch.exp(self.A_log.to(torch.promote_types(self.A_log.dtype, torch.float32))).to(u.dtype)
            if mode == "cuda":
                y, hl = self._cuda_scan(u, dt, A, Bm, Cm, z, ssm_state)
            else:
                delta = F.linear(dt, self.dt_proj.weight)
                fn = selective_scan_reference if mode == "reference" else _scan_torch
                y, hl = fn(
                    u, delta, A, Bm, Cm, self.D, z, delta_bias=self.dt_proj.bias, h0=ssm_state, return_last_state=True
                )
            if return_state:
                new_state = MambaLayerState(nc, hl)
        out = self.out_proj(y)
        return (out, new_state) if return_state else out

    def _native(self, xz, mask, conv_state, ssm_state, return_state):
        """The fused kernel path: xz (B, L, 2 d_inner) -> (y (B, L, d_inner), new state or None)."""
        new_state = None
        args = (
            xz,
            self.conv1d.weight,
            self.conv1d.bias,
            self.x_proj.weight,
            self.dt_proj.weight,
            self.dt_proj.bias,
            self.A_log,
            self.D,
        )
        if torch.is_grad_enabled() and (xz.requires_grad or self.A_log.requires_grad):
            if return_state:
                with torch.no_grad():
                    *_, nc, hl = _inner_forward(
                        _NATIVE.ops, *args, self.dt_rank, self.d_state, mask, conv_state, ssm_state, True
                    )
                new_state = MambaLayerState(nc, hl)
            y = _MambaInnerFn.apply(*args, mask, conv_state, ssm_state, self.dt_rank, self.d_state)
        else:
            y, _, _, nc, hl = _inner_forward(
                _NATIVE.ops, *args, self.dt_rank, self.d_state, mask, conv_state, ssm_state, return_state
            )
            if return_state:
                new_state = MambaLayerState(nc, hl)
        return y, new_state

    def _cuda_scan(self, u, dt, A, Bm, Cm, z, ssm_state):  # pragma: no cover - needs a GPU + mamba_ssm
        fn = _get_mamba_ssm_scan()
        if ssm_state is not None:  # the kernel has no initial-state input
            delta = F.linear(dt, self.dt_proj.weight)
            return _scan_torch(u, delta, A, Bm, Cm, self.D, z, self.dt_proj.bias, ssm_state, True)
        delta = F.linear(dt, self.dt_proj.weight)
        y, hl = fn(
            u.transpose(1, 2),
            delta.transpose(1, 2),
            A.float(),
            Bm.transpose(1, 2),
            Cm.transpose(1, 2),
            self.D.float(),
            z.transpose(1, 2),
            self.dt_proj.bias.float(),
            delta_softplus=True,
            return_last_state=True,
        )
        return y.transpose(1, 2), hl

    def init_state(self, batch_size: int, device=None, dtype=None) -> MambaLayerState:
        device = device if device is not None else self.A_log.device
        dtype = dtype if dtype is not None else self.A_log.dtype
        return MambaLayerState(
            torch.zeros(batch_size, self.d_inner, self.d_conv - 1, device=device, dtype=dtype),
            torch.zeros(batch_size, self.d_inner, self.d_state, device=device, dtype=dtype),
        )


class MambaBlock(nn.Module):
    """Pre-norm residual block: x + mixer(RMSNorm(x))."""

    def __init__(self, d_model: int, **mixer_kwargs):
        super().__init__()
        self.norm = RMSNorm(d_model)
        self.mixer = MambaMixer(d_model, **mixer_kwargs)

    def forward(self, x, scan="fast", mask=None, state=None, return_state=False):
        out = self.mixer(
            self.norm(x, fused=scan in ("fast", "native")), scan=scan, mask=mask, state=state, return_state=return_state
        )
        if return_state:
            return x + out[0], out[1]
        return x + out


class Mamba(nn.Module):
    """Stack of ``n_layers`` pre-norm Mamba blocks plus a final RMSNorm ``norm_f``.

    forward(x (..., L, d_model), valid=None (..., L) bool) -> (..., L, d_model).
    State-dict keys: ``layers.{i}.norm.weight``, ``layers.{i}.mixer.{in_proj,conv1d,x_proj,
    dt_proj,out_proj}.*``, ``layers.{i}.mixer.{A_log,D}``, ``norm_f.weight``.
    """

    def __init__(
        self, d_model: int, n_layers: int = 2, d_state: int = 16, d_conv: int = 4, expand: int = 1, **mixer_kwargs
    ):
        super().__init__()
        self.d_model = d_model
        self.n_layers = n_layers
        self.layers = nn.ModuleList(
            [
                MambaBlock(d_model, d_state=d_state, d_conv=d_conv, expand=expand, **mixer_kwargs)
                for _ in range(n_layers)
            ]
        )
        self.norm_f = RMSNorm(d_model)
        # mamba_ssm MixerModel init: out_proj rescaled by 1/sqrt(n_layers) (prenorm residual)
        with torch.no_grad():
            for layer in self.layers:
                nn.init.kaiming_uniform_(layer.mixer.out_proj.weight, a=math.sqrt(5))
                layer.mixer.out_proj.weight /= math.sqrt(n_layers)

    def forward(
        self,
        x,
        valid=None,
        scan: str = "fast",
        state: Sequence[MambaLayerState] | None = None,
        return_state: bool = False,
    ):
        """x (..., L, d_model); valid (..., L) bool or None; state: per-layer initial states
        (batch shaped like the leading dims) to continue from; return_state: also return the
        per-layer states after the last position (to warm-start :meth:`step`)."""
        lead = x.shape[:-2]
        L, Dm = x.shape[-2:]
        h = x.reshape(-1, L, Dm)
        mask = None
        if valid is not None:
            mask = valid.reshape(-1, L).to(h.dtype)
            h = h * mask.unsqueeze(-1)
        if self._use_stack(scan, h):
            return self._forward_stack(h, mask, state, return_state, lead)
        flat_state = None
        if state is not None:
            flat_state = [
                MambaLayerState(
                    s.conv_state.reshape(-1, *s.conv_state.shape[-2:]), s.ssm_state.reshape(-1, *s.ssm_state.shape[-2:])
                )
                for s in state
            ]
        new_states = []
        for i, layer in enumerate(self.layers):
            st = flat_state[i] if flat_state is not None else None
            if return_state:
                h, ns = layer(h, scan=scan, mask=mask, state=st, return_state=True)
                new_states.append(
                    MambaLayerState(
                        ns.conv_state.reshape(*lead, *ns.conv_state.shape[-2:]),
                        ns.ssm_state.reshape(*lead, *ns.ssm_state.shape[-2:]),
                    )
                )
            else:
                h = layer(h, scan=scan, mask=mask, state=st)
        h = self.norm_f(h, fused=scan in ("fast", "native")).reshape(*lead, L, Dm)
        return (h, tuple(new_states)) if return_state else h

    # -- inference fast path: the whole stack in one native call (no autograd) -------------
    def _use_stack(self, scan, h) -> bool:
        if scan not in ("fast", "native") or h.device.type != "cpu" or h.dtype not in (torch.float32, torch.float64):
            return False
        if torch.is_grad_enabled() and (h.requires_grad or self.norm_f.weight.requires_grad):
            return False
        return _get_native() is not None

    def _stack_params(self):
        # the parameters themselves, looked up afresh on every call (direct dict access: the
        # nn.Module __getattr__ path costs ~1 us per lookup at batch 1)
        out = []
        for layer in self._modules["layers"]._modules.values():
            mods = layer._modules
            mx = mods["mixer"]._modules
            mp = mods["mixer"]._parameters
            conv = mx["conv1d"]._parameters
            dtp = mx["dt_proj"]._parameters
            out += [
                mods["norm"]._parameters["weight"],
                mx["in_proj"]._parameters["weight"],
                conv["weight"],
                conv["bias"],
                mx["x_proj"]._parameters["weight"],
                dtp["weight"],
                dtp["bias"],
                mp["A_log"],
                mp["D"],
                mx["out_proj"]._parameters["weight"],
            ]
        return out

    def _forward_stack(self, h, mask, state, return_state, lead):
        params = self._stack_params()
        if h.dtype != params[0].dtype:
            raise TypeError(f"input dtype {h.dtype} != parameter dtype {params[0].dtype}")
        cs, ss = [], []
        if state is not None:
            for st in state:
                cs.append(st.conv_state.reshape(-1, *st.conv_state.shape[-2:]).to(h.dtype))
                ss.append(st.ssm_state.reshape(-1, *st.ssm_state.shape[-2:]).to(h.dtype))
        out, ncs, nss = _NATIVE.ops.stack_fwd(
            h, params, self.norm_f.weight, self.norm_f.eps, mask, cs, ss, return_state
        )
        out = out.view(*lead, *out.shape[-2:])
        if not return_state:
            return out
        states = tuple(
            MambaLayerState(c.view(*lead, *c.shape[-2:]), s_.view(*lead, *s_.shape[-2:])) for c, s_ in zip(ncs, nss)
        )
        return out, states

    def init_state(self, batch_size, device=None, dtype=None) -> tuple[MambaLayerState, ...]:
        """Zero state for every layer; batch_size an int or a tuple of leading dims."""
        lead = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
        n = math.prod(lead)
        out = []
        for layer in self.layers:
            s = layer.mixer.init_state(n, device, dtype)
            out.append(
                MambaLayerState(
                    s.conv_state.reshape(*lead, *s.conv_state.shape[-2:]),
                    s.ssm_state.reshape(*lead, *s.ssm_state.shape[-2:]),
                )
            )
        return tuple(out)

    def step(self, x_t, state, scan: str = "fast"):
        """One recurrent step: x_t (..., d_model), state from :meth:`init_state` / a previous
        step / ``forward(..., return_state=True)`` -> (y_t (..., d_model), new_state)."""
        y, ns = self.forward(x_t.unsqueeze(-2), scan=scan, state=state, return_state=True)
        return y.squeeze(-2), ns
