"""Mamba: fast scans vs the reference, gradients, recurrence, shapes, naming, init."""

import math
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from robodreamer.modules import mamba as M

NATIVE = M.native_available()
FAST_SCANS = ["torch"] + (["native"] if NATIVE else [])


def _perturbed(model, scale=0.05, seed=0):
    """Move parameters off their init (D = 1, A_log = log n ... are special values)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model


def _model(d=40, layers=2, dtype=torch.float32, seed=0, **kw):
    torch.manual_seed(seed)
    return _perturbed(M.Mamba(d, n_layers=layers, **kw).to(dtype), seed=seed)


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


def test_native_kernel_builds_here():
    # this machine has a compiler and ninja: the fast path must be the native kernel
    assert NATIVE, M.native_status()
    assert M._get_native() is torch.ops.robodreamer_ssm
    # ... and no-grad inference of the stack goes through it (one native call), not the fallback
    m = _model(16, layers=1, d_state=4)
    with torch.no_grad():
        assert m._use_stack("fast", torch.zeros(1, 3, 16))
        x = torch.randn(2, 7, 16)
        assert _rel(m(x), m(x, scan="reference")) < 1e-5


def test_kernel_source_is_a_packaged_file():
    """The C++ lives in its own file (compiler errors point at its lines) that the wheel ships."""
    import fnmatch
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib", reason="tomllib needs Python >= 3.11")
    src = Path(M._NATIVE_SOURCE)
    assert src.is_file() and src.suffix == ".cpp" and "TORCH_LIBRARY(robodreamer_ssm, m)" in src.read_text()
    pkg_dir = Path(M.__file__).parent
    root = pkg_dir.parent.parent
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    rel = src.relative_to(pkg_dir).as_posix()
    assert any(fnmatch.fnmatch(rel, pattern) for pattern in data["robodreamer.modules"]), (rel, data)
    assert "_NATIVE_SRC" not in vars(M)  # no second copy inside the Python module


@pytest.mark.parametrize("scan", FAST_SCANS)
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_fast_forward_matches_reference(scan, dtype, tol):
    m = _model(dtype=dtype)
    x = torch.randn(3, 13, 40, dtype=dtype)
    ref = m(x, scan="reference")
    assert _rel(m(x, scan=scan), ref) < tol
    with torch.no_grad():  # inference path (native: the fused one-call stack)
        assert _rel(m(x, scan=scan), ref) < tol
    with torch.inference_mode():
        assert _rel(m(x, scan="fast"), ref) < tol


@pytest.mark.parametrize("scan", FAST_SCANS)
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-11)])
def test_fast_gradients_match_reference(scan, dtype, tol):
    m = _model(dtype=dtype)
    x = torch.randn(2, 11, 40, dtype=dtype)
    w = torch.randn(2, 11, 40, dtype=dtype)

    def grads(s):
        m.zero_grad()
        xx = x.clone().requires_grad_(True)
        (m(xx, scan=s) * w).sum().backward()
        return [xx.grad] + [p.grad.clone() for p in m.parameters()]

    ref = grads("reference")
    got = grads(scan)
    names = ["input"] + [n for n, _ in m.named_parameters()]
    for n, a, b in zip(names, got, ref):
        assert _rel(a, b) < tol, n


@pytest.mark.skipif(not NATIVE, reason="native kernel not built")
@pytest.mark.parametrize("d,d_state,L", [(19, 5, 7), (131, 3, 4), (16, 16, 1)])
def test_native_odd_sizes_and_chunk_boundary(d, d_state, L):
    # channel tails (d_inner not a multiple of 16) and d_inner > 128 (two channel chunks)
    m = _model(d=d, layers=1, dtype=torch.float64, d_state=d_state)
    x = torch.randn(2, L, d, dtype=torch.float64, requires_grad=True)
    ref = m(x, scan="reference")
    (gr,) = torch.autograd.grad(ref.square().sum(), x)
    out = m(x, scan="native")
    (gn,) = torch.autograd.grad(out.square().sum(), x)
    assert _rel(out, ref) < 1e-12 and _rel(gn, gr) < 1e-11


@pytest.mark.parametrize("scan", ["fast", "reference"])
def test_step_by_step_equals_full_sequence(scan):
    m = _model(dtype=torch.float64)
    x = torch.randn(3, 9, 40, dtype=torch.float64)
    full = m(x, scan="reference")
    state = m.init_state(3, dtype=torch.float64)
    ys = []
    for t in range(9):
        y, state = m.step(x[:, t], state, scan=scan)
        ys.append(y)
    assert _rel(torch.stack(ys, 1), full) < 1e-12
    # the final state equals forward(..., return_state=True)
    _, st = m(x, scan=scan, return_state=True)
    for a, b in zip(state, st):
        assert torch.allclose(a.conv_state, b.conv_state, atol=1e-12)
        assert torch.allclose(a.ssm_state, b.ssm_state, atol=1e-12)


def test_warm_start_from_window_state():
    m = _model()
    x = torch.randn(2, 12, 40)
    full = m(x, scan="reference")
    with torch.inference_mode():
        head, st = m(x[:, :7], return_state=True)
        tail = []
        for t in range(7, 12):
            y, st = m.step(x[:, t], st)
            tail.append(y)
        cont, _ = m(x[:, 7:], state=m(x[:, :7], return_state=True)[1], return_state=True)
    assert _rel(head, full[:, :7]) < 1e-5
    assert _rel(torch.stack(tail, 1), full[:, 7:]) < 1e-5
    assert _rel(cont, full[:, 7:]) < 1e-5


def test_state_shapes_and_values_with_leading_dims():
    m = _model(32, layers=3, d_state=8, d_conv=4)
    st = m.init_state((2, 5))
    assert len(st) == 3
    assert st[0].conv_state.shape == (2, 5, 32, 3) and st[0].ssm_state.shape == (2, 5, 32, 8)
    assert all(not s.conv_state.any() and not s.ssm_state.any() for s in st)  # zero state
    x = torch.randn(2, 5, 32)
    with torch.no_grad():
        y, st2 = m.step(x, st)
        # one step from the zero state = a length-1 sequence through the reference scan
        torch.testing.assert_close(y, m(x.unsqueeze(-2), scan="reference")[..., 0, :], atol=1e-5, rtol=1e-5)
        # leading dims (2, 5) are the flat batch of 10, state included
        y_flat, st_flat = m.step(x.reshape(10, 32), m.init_state(10))
    torch.testing.assert_close(y, y_flat.reshape(2, 5, 32))
    for a, b in zip(st2, st_flat):
        assert a.ssm_state.shape == (2, 5, 32, 8) and a.ssm_state.abs().sum() > 0
        torch.testing.assert_close(a.ssm_state, b.ssm_state.reshape(2, 5, 32, 8))
        torch.testing.assert_close(a.conv_state, b.conv_state.reshape(2, 5, 32, 3))


@pytest.mark.parametrize("scan", ["fast", "reference"])
def test_leading_dims(scan):
    m = _model()
    x = torch.randn(2, 3, 10, 40)
    v = torch.ones(2, 3, 10, dtype=torch.bool)
    v[1, 2, :4] = False
    y = m(x, valid=v, scan=scan)
    assert y.shape == (2, 3, 10, 40)
    flat = m(x.reshape(6, 10, 40), valid=v.reshape(6, 10), scan=scan)
    assert torch.allclose(y.reshape(6, 10, 40), flat, atol=1e-6)
    one = m(x[1, 2:3], valid=v[1, 2:3], scan="reference")
    assert torch.allclose(y[1, 2:3], one, atol=1e-5)


@pytest.mark.parametrize("scan", ["fast", "torch", "reference"])
def test_leading_invalid_slots_equal_shorter_window(scan):
    # k invalid leading slots: outputs at valid slots equal running the valid suffix alone,
    # whatever the invalid tokens contain
    m = _model()
    x = torch.randn(2, 12, 40)
    v = torch.ones(2, 12, dtype=torch.bool)
    v[:, :5] = False
    y = m(x, valid=v, scan=scan)
    suffix = m(x[:, 5:], scan="reference")
    assert _rel(y[:, 5:], suffix) < 1e-5
    assert torch.all(y[:, :5] == 0)
    x2 = x.clone()
    x2[:, :5] = 1e3 * torch.randn(2, 5, 40)
    assert torch.allclose(m(x2, valid=v, scan=scan), y, atol=1e-6)


def test_state_dict_keys_follow_mamba_ssm():
    m = M.Mamba(64, n_layers=2, d_state=16, d_conv=4, expand=1)
    per_layer = [
        "norm.weight",
        "mixer.A_log",
        "mixer.D",
        "mixer.in_proj.weight",
        "mixer.conv1d.weight",
        "mixer.conv1d.bias",
        "mixer.x_proj.weight",
        "mixer.dt_proj.weight",
        "mixer.dt_proj.bias",
        "mixer.out_proj.weight",
    ]
    expected = {f"layers.{i}.{k}" for i in range(2) for k in per_layer} | {"norm_f.weight"}
    sd = m.state_dict()
    assert set(sd) == expected
    di, R, N = 64, math.ceil(64 / 16), 16
    shapes = {
        "mixer.in_proj.weight": (2 * di, 64),
        "mixer.conv1d.weight": (di, 1, 4),
        "mixer.conv1d.bias": (di,),
        "mixer.x_proj.weight": (R + 2 * N, di),
        "mixer.dt_proj.weight": (di, R),
        "mixer.dt_proj.bias": (di,),
        "mixer.A_log": (di, N),
        "mixer.D": (di,),
        "mixer.out_proj.weight": (64, di),
        "norm.weight": (64,),
    }
    for k, s in shapes.items():
        assert tuple(sd[f"layers.1.{k}"].shape) == s, k
    assert m.layers[0].mixer.in_proj.bias is None and m.layers[0].mixer.x_proj.bias is None
    assert m.layers[0].mixer.out_proj.bias is None
    # round trip into a fresh model gives the same function
    m2 = M.Mamba(64, n_layers=2)
    m2.load_state_dict(sd)
    x = torch.randn(1, 5, 64)
    with torch.inference_mode():
        assert torch.equal(m(x), m2(x))


def test_dt_init_range():
    torch.manual_seed(0)
    mix = M.MambaMixer(256, dt_min=1e-3, dt_max=0.1, dt_init_floor=1e-4)
    dt = F.softplus(mix.dt_proj.bias.detach().double())
    assert dt.min() >= 1e-3 * (1 - 1e-4) and dt.max() <= 0.1 * (1 + 1e-4)
    # log-uniform: median near the geometric mean sqrt(1e-3 * 0.1) = 1e-2
    assert 0.5e-2 < dt.median() < 2e-2
    # log-uniform spread: a quarter of the samples within each quarter of the log range
    q = torch.log10(dt)
    assert abs(((q > -3) & (q < -2.5)).float().mean().item() - 0.25) < 0.1
    bound = mix.dt_rank**-0.5
    w = mix.dt_proj.weight.detach()
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    # floor: dt_min below the floor is clamped up to it
    mix2 = M.MambaMixer(256, dt_min=1e-6, dt_max=1e-5, dt_init_floor=1e-4)
    assert torch.allclose(
        F.softplus(mix2.dt_proj.bias.detach().double()), torch.full((256,), 1e-4, dtype=torch.float64), rtol=1e-4
    )


def test_A_log_and_D_init():
    mix = M.MambaMixer(48, d_state=16)
    assert torch.allclose(torch.exp(mix.A_log.detach()), torch.arange(1, 17.0).repeat(48, 1))
    assert torch.equal(mix.D.detach(), torch.ones(48))
    assert mix.dt_rank == 3 and mix.d_inner == 48
    assert getattr(mix.A_log, "_no_weight_decay", False) and getattr(mix.D, "_no_weight_decay", False)


def test_rmsnorm_matches_formula():
    n = M.RMSNorm(8)
    with torch.no_grad():
        n.weight.copy_(torch.linspace(0.5, 2, 8))
    x = torch.randn(3, 4, 8, dtype=torch.float64, requires_grad=True)
    n = n.double()
    ref = x / torch.sqrt(x.pow(2).mean(-1, keepdim=True) + 1e-5) * n.weight
    for fused in (True, False):
        y = n(x, fused=fused)
        assert torch.allclose(y, ref, atol=1e-12)
        g1 = torch.autograd.grad(y.sum(), (x, n.weight))
        g2 = torch.autograd.grad(ref.sum(), (x, n.weight), retain_graph=True)
        assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(g1, g2))


def test_inference_path_sees_weight_updates():
    # nothing derived from the weights is cached between calls: in-place updates, also
    # through .data (which does not bump the version counter), are used at once
    m = _model()
    x = torch.randn(2, 6, 40)
    with torch.inference_mode():
        y0 = m(x)
    with torch.no_grad():
        m.layers[1].mixer.A_log.add_(0.3)
    m.layers[0].mixer.dt_proj.bias.data.add_(0.5)
    m.layers[0].mixer.in_proj.weight.data.mul_(1.1)
    with torch.inference_mode():
        y1 = m(x)
    assert not torch.allclose(y0, y1)
    assert _rel(y1, m(x, scan="reference")) < 1e-5


def test_clean_fallback_without_native():
    code = (
        "import torch; from robodreamer.modules import mamba as M; "
        "m = M.Mamba(16, 2); x = torch.randn(2, 5, 16, requires_grad=True); y = m(x); y.sum().backward(); "
        "assert not M.native_available(); print(M.native_status())"
    )
    env = {**os.environ, "ROBODREAMER_NATIVE_SSM": "0"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "disabled" in r.stdout
