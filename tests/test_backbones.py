"""Backbones: parameter counts per role, causality, leading dims, analytic MACs."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from robodreamer.modules.backbones import BACKBONES, make_backbone, param_count

# The table in docs/mamba_performance.md §1 (backbone parameters, d_in = policy d_model).
EXPECTED_PARAMS = {
    ("student", "mamba"): 116_864,
    ("student", "gru"): 117_117,
    ("student", "lstm"): 117_056,
    ("student", "transformer"): 1_629_440,
    ("student", "mlp"): 3_656_800,
    ("teacher", "mamba"): 438_528,
    ("teacher", "gru"): 439_725,
    ("teacher", "lstm"): 437_536,
    ("teacher", "transformer"): 1_596_416,
    ("teacher", "mlp"): 5_950_560,
}
MATCH_TOL = 0.10  # GRU / LSTM vs same-role Mamba (they land within 0.5 %)
CAUSAL = ["mamba", "transformer", "gru", "lstm"]


@pytest.mark.parametrize("role", ["student", "teacher"])
def test_param_counts_table_and_matching(role):
    counts = {name: param_count(make_backbone(name, role=role)) for name in BACKBONES}
    for name, n in counts.items():
        assert n == EXPECTED_PARAMS[(role, name)], (role, name, n)
    for name in ("gru", "lstm"):
        assert abs(counts[name] / counts["mamba"] - 1) < MATCH_TOL
        assert abs(counts[name] / counts["mamba"] - 1) < 0.005
    # paper-fixed sizes: say how far off they are (documented), and that they are fixed
    tr = make_backbone("transformer", role=role)
    assert (tr.d_model, tr.n_heads, tr.d_ff, len(tr.layers)) == (256, 4, 1024, 2)
    mlp = make_backbone("mlp", role=role)
    assert [m.out_features for m in mlp.net if isinstance(m, torch.nn.Linear)][:4] == [512] * 4


def test_matching_follows_overrides():
    # a 3-layer Mamba gets a bigger matched GRU
    g2 = make_backbone("gru", role="student", mamba_kwargs={"n_layers": 3})
    m3 = make_backbone("mamba", role="student", n_layers=3)
    assert abs(param_count(g2) / param_count(m3) - 1) < 0.01
    assert make_backbone("gru", role="teacher", hidden_size=256).out_dim == 256


@pytest.mark.parametrize("name", CAUSAL)
def test_causality(name):
    torch.manual_seed(0)
    b = make_backbone(name, role="student", d_in=32).eval()
    x = torch.randn(2, 12, 32)
    v = torch.ones(2, 12, dtype=torch.bool)
    v[1, :3] = False
    with torch.no_grad():
        y = b(x * v[..., None], v)
        for j in (0, 4, 10):
            x2 = x.clone()
            x2[:, j + 1 :] += torch.randn_like(x2[:, j + 1 :])
            y2 = b(x2 * v[..., None], v)
            assert torch.allclose(y2[:, : j + 1], y[:, : j + 1], atol=1e-5), (name, j)
            assert not torch.allclose(y2[:, j + 1], y[:, j + 1], atol=1e-4)
    assert b.causal


def test_mlp_is_non_causal_but_per_position():
    torch.manual_seed(0)
    b = make_backbone("mlp", role="student", d_in=16, window=10)
    assert not b.causal and b.out_dim == 32
    x = torch.randn(3, 10, 16)
    y = b(x)
    assert y.shape == (3, 10, 32)
    assert not torch.allclose(y[:, 0], y[:, 1])  # distinct features per slot
    x2 = x.clone()
    x2[:, -1] += 1.0
    assert not torch.allclose(b(x2)[:, 0], y[:, 0])  # slot 0 sees the last slot
    with pytest.raises(ValueError):
        b(torch.randn(3, 9, 16))


@pytest.mark.parametrize("name", list(BACKBONES))
def test_leading_dims(name):
    torch.manual_seed(0)
    b = make_backbone(name, role="student", d_in=24, window=8).eval()
    x = torch.randn(2, 3, 8, 24)
    v = torch.ones(2, 3, 8, dtype=torch.bool)
    v[0, 1, :2] = False
    with torch.no_grad():
        y = b(x, v)
        assert y.shape == (2, 3, 8, b.out_dim)
        flat = b(x.reshape(6, 8, 24), v.reshape(6, 8))
        assert torch.allclose(y.reshape(6, 8, -1), flat, atol=1e-5)
        single = b(x[0, 1], v[0, 1])  # no batch dim at all
        assert torch.allclose(single, y[0, 1], atol=1e-5)


@pytest.mark.parametrize("name", ["mamba", "transformer"])
def test_invalid_slot_contents_do_not_reach_valid_outputs(name):
    torch.manual_seed(0)
    b = make_backbone(name, role="student", d_in=16).eval()
    x = torch.randn(2, 9, 16)
    v = torch.ones(2, 9, dtype=torch.bool)
    v[:, :4] = False
    x2 = x.clone()
    x2[:, :4] = 100 * torch.randn(2, 4, 16)
    with torch.no_grad():
        assert torch.allclose(b(x, v)[:, 4:], b(x2, v)[:, 4:], atol=1e-5)


@pytest.mark.parametrize("name", ["mlp", "gru", "transformer"])
def test_analytic_macs_match_counted(name):
    b = make_backbone(name, role="student", d_in=32, window=12)
    x = torch.randn(1, 12, 32)
    with FlopCounterMode(display=False) as fc:
        b(x)
    counted = fc.get_total_flops() / 2
    assert abs(counted / b.macs(12) - 1) < 0.02, (name, counted, b.macs(12))


def _lstm_by_hand(rnn: torch.nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """One-layer LSTM written out with the module's weights (gates i, f, g, o; zero state)."""
    H = rnn.hidden_size
    h = c = torch.zeros(x.shape[0], H)
    out = []
    for t in range(x.shape[1]):
        gates = x[:, t] @ rnn.weight_ih_l0.T + rnn.bias_ih_l0 + h @ rnn.weight_hh_l0.T + rnn.bias_hh_l0
        i, f, g, o = gates.split(H, dim=-1)
        c = f.sigmoid() * c + i.sigmoid() * g.tanh()
        h = o.sigmoid() * c.tanh()
        out.append(h)
    return torch.stack(out, 1)


def test_lstm_macs_match_an_unrolled_lstm():
    """The fused LSTM kernel is invisible to FlopCounterMode: count the same LSTM written out by
    hand (checked to give the module's output) instead."""
    torch.manual_seed(0)
    b = make_backbone("lstm", role="student", d_in=32, window=12)
    x = torch.randn(1, 12, 32)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        y = _lstm_by_hand(b.rnn, x)
    torch.testing.assert_close(y, b(x).detach(), atol=1e-5, rtol=1e-5)
    assert fc.get_total_flops() / 2 == b.macs(12)  # the matmuls, exactly: 4 gates x (d_in + H) x H per step


def test_mamba_macs_formula():
    b = make_backbone("mamba", role="teacher")
    m = b.mamba.layers[0].mixer
    per_tok = 256 * 512 + 256 * 4 + 256 * (16 + 32) + 16 * 256 + 3 * 256 * 16 + 256 * 256
    assert m.dt_rank == 16 and b.macs(35) == 2 * 35 * per_tok
