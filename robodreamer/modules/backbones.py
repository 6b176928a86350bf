"""Sequence backbones with one interface, for the temporal policy and its baselines.

Every backbone maps already-projected tokens (..., L, d_in) and a validity mask (..., L)
to per-position features (..., L, out_dim). Any number of leading batch dims is accepted.
Invalid slots (before the episode start) arrive as zero tokens (the policy zeroes them).

| name        | causal | size rule (see :func:`make_backbone`)                                   |
|-------------|--------|-------------------------------------------------------------------------|
| mamba       | yes    | docs/method.md §3: 2 layers, d_model = d_in (256 teacher / 128 student)      |
| gru, lstm   | yes    | 1 layer, hidden size solved so params match the same-role Mamba (±1 %)  |
| transformer | yes    | fixed by the paper: 2 layers, d_model 256, 4 heads, FF 1024, learned pos |
| mlp         | no     | fixed by the paper: 4 x 512 (ELU) on the flattened window, then L x 32   |

The MLP is the paper's non-causal baseline: its last layer maps the 512-d code of the
whole window to ``L x out_dim`` (32) features, one per position, so the per-position heads
(action means, Psi) still give distinct outputs per window slot (needed for distillation
and chunked inference); position j may depend on later slots.

``macs(L)`` returns the analytic multiply-accumulates of one window forward (matmuls,
convs, attention products and the SSM recurrence; elementwise nonlinearities, norms and
softmax are not counted). FLOPs = 2 x MACs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from robodreamer.modules.mamba import Mamba

__all__ = [
    "Backbone",
    "MambaBackbone",
    "MLPBackbone",
    "TransformerBackbone",
    "GRUBackbone",
    "LSTMBackbone",
    "make_backbone",
    "BACKBONES",
    "ROLE_D_MODEL",
    "param_count",
]

#: token width per role (docs/method.md §3)
ROLE_D_MODEL = {"teacher": 256, "student": 128}


def param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class Backbone(nn.Module):
    """Interface: ``forward(tokens (..., L, d_in), valid (..., L) bool | None) -> (..., L, out_dim)``.

    Attributes: ``d_in``, ``out_dim``, ``causal`` (position j sees only positions <= j)."""

    name = "base"
    causal = True

    def __init__(self, d_in: int, out_dim: int):
        super().__init__()
        self.d_in = d_in
        self.out_dim = out_dim

    def forward(self, tokens: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        lead = tokens.shape[:-2]
        L, D = tokens.shape[-2:]
        x = tokens.reshape(-1, L, D)
        v = None if valid is None else valid.reshape(-1, L)
        y = self._forward(x, v)
        return y.reshape(*lead, L, y.shape[-1])

    def _forward(self, x: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:  # (N, L, d_in)
        raise NotImplementedError

    def macs(self, L: int) -> int:
        raise NotImplementedError


class MambaBackbone(Backbone):
    """:class:`~robodreamer.modules.mamba.Mamba` over the tokens; ``valid`` zeroes the conv
    output of invalid (leading) slots so the SSM state starts at the first valid slot."""

    name = "mamba"

    def __init__(
        self,
        d_in: int,
        n_layers: int = 2,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 1,
        scan: str = "fast",
        **mixer_kwargs,
    ):
        super().__init__(d_in, d_in)
        self.mamba = Mamba(d_in, n_layers=n_layers, d_state=d_state, d_conv=d_conv, expand=expand, **mixer_kwargs)
        self.scan = scan

    def forward(self, tokens, valid=None):  # Mamba handles leading dims itself
        return self.mamba(tokens, valid=valid, scan=self.scan)

    def init_state(self, batch_size, device=None, dtype=None):
        return self.mamba.init_state(batch_size, device, dtype)

    def step(self, token_t, state, scan: str | None = None):
        """One token (..., d_in) with the carried state -> (features (..., d_in), new state)."""
        return self.mamba.step(token_t, state, scan=self.scan if scan is None else scan)

    def macs(self, L: int) -> int:
        per_token = 0
        for layer in self.mamba.layers:
            m = layer.mixer
            di, N, R = m.d_inner, m.d_state, m.dt_rank
            per_token += m.d_model * 2 * di + di * m.d_conv + di * (R + 2 * N) + R * di + 3 * di * N + di * m.d_model
        return per_token * L


class MLPBackbone(Backbone):
    """Flattened window -> hidden layers (ELU) -> L x out_dim features (non-causal)."""

    name = "mlp"
    causal = False

    def __init__(self, d_in: int, window: int = 35, hidden: tuple[int, ...] = (512, 512, 512, 512), out_dim: int = 32):
        super().__init__(d_in, out_dim)
        self.window = window
        dims = [window * d_in, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ELU()]
        layers.append(nn.Linear(dims[-1], window * out_dim))
        self.net = nn.Sequential(*layers)
        self._dims = dims + [window * out_dim]

    def _forward(self, x, valid):
        N, L, D = x.shape
        if L != self.window:
            raise ValueError(f"MLP backbone was built for windows of {self.window}, got {L}")
        return self.net(x.reshape(N, L * D)).view(N, L, self.out_dim)

    def macs(self, L: int) -> int:
        return sum(a * b for a, b in zip(self._dims[:-1], self._dims[1:]))


class _CausalSelfAttentionLayer(nn.Module):
    """Pre-norm transformer layer: x + attn(LN(x)); x + FF(LN(x)) (GELU)."""

    def __init__(self, d: int, n_heads: int, d_ff: int):
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.ff1 = nn.Linear(d, d_ff)
        self.ff2 = nn.Linear(d_ff, d)

    def forward(self, x, attn_mask):
        N, L, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(N, L, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        if attn_mask is None:
            a = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        x = x + self.proj(a.transpose(1, 2).reshape(N, L, d))
        return x + self.ff2(F.gelu(self.ff1(self.ln2(x))))


class TransformerBackbone(Backbone):
    """Causal transformer (paper baseline): input projection (if d_in != d_model), learned
    positional embedding (slot 0 = oldest), pre-norm layers, final LayerNorm. Invalid slots
    are excluded as keys (each slot always attends to itself)."""

    name = "transformer"

    def __init__(
        self, d_in: int, d_model: int = 256, n_layers: int = 2, n_heads: int = 4, d_ff: int = 1024, max_len: int = 64
    ):
        super().__init__(d_in, d_model)
        self.d_model, self.n_heads, self.d_ff, self.max_len = d_model, n_heads, d_ff, max_len
        self.in_proj = nn.Linear(d_in, d_model) if d_in != d_model else nn.Identity()
        self.pos_emb = nn.Parameter(torch.randn(max_len, d_model) * 0.02)
        self.layers = nn.ModuleList([_CausalSelfAttentionLayer(d_model, n_heads, d_ff) for _ in range(n_layers)])
        self.norm = nn.LayerNorm(d_model)

    def _forward(self, x, valid):
        N, L, _ = x.shape
        if L > self.max_len:
            raise ValueError(f"window {L} longer than max_len {self.max_len}")
        h = self.in_proj(x) + self.pos_emb[:L]
        mask = None
        if valid is not None:
            causal = torch.ones(L, L, dtype=torch.bool, device=x.device).tril()
            eye = torch.eye(L, dtype=torch.bool, device=x.device)
            mask = (causal & (valid[:, None, :] | eye)).unsqueeze(1)  # (N, 1, L, L)
        for layer in self.layers:
            h = layer(h, mask)
        return self.norm(h)

    def macs(self, L: int) -> int:
        d = self.d_model
        proj = self.d_in * d * L if self.d_in != d else 0
        per_layer = L * (4 * d * d + 2 * d * self.d_ff) + 2 * L * L * d  # full L x L products
        return proj + len(self.layers) * per_layer


class _RNNBackbone(Backbone):
    rnn_cls: type = nn.GRU
    gates = 3

    def __init__(self, d_in: int, hidden_size: int, num_layers: int = 1):
        super().__init__(d_in, hidden_size)
        self.rnn = self.rnn_cls(d_in, hidden_size, num_layers=num_layers, batch_first=True)
        self.num_layers = num_layers

    def _forward(self, x, valid):
        y, _ = self.rnn(x)  # zero initial state
        return y

    def macs(self, L: int) -> int:
        H, total, d = self.out_dim, 0, self.d_in
        for _ in range(self.num_layers):
            total += self.gates * (d * H + H * H)
            d = H
        return total * L

    @classmethod
    def params_for(cls, d_in: int, H: int, num_layers: int = 1) -> int:
        total, d = 0, d_in
        for _ in range(num_layers):
            total += cls.gates * (d * H + H * H + 2 * H)
            d = H
        return total


class GRUBackbone(_RNNBackbone):
    """torch.nn.GRU over the window (zero initial state)."""

    name = "gru"
    rnn_cls = nn.GRU
    gates = 3


class LSTMBackbone(_RNNBackbone):
    """torch.nn.LSTM over the window (zero initial state)."""

    name = "lstm"
    rnn_cls = nn.LSTM
    gates = 4


BACKBONES = {
    "mamba": MambaBackbone,
    "mlp": MLPBackbone,
    "transformer": TransformerBackbone,
    "gru": GRUBackbone,
    "lstm": LSTMBackbone,
}


def _mamba_params(d_in: int, **kw) -> int:
    return param_count(MambaBackbone(d_in, **kw))


def _matched_hidden(cls, d_in: int, target: int, num_layers: int = 1) -> int:
    """Hidden size whose parameter count is closest to ``target``."""
    best, best_err = 1, float("inf")
    H = 1
    while True:
        p = cls.params_for(d_in, H, num_layers)
        err = abs(p - target)
        if err < best_err:
            best, best_err = H, err
        if p > target:
            return best
        H += 1


def make_backbone(name: str, role: str = "student", d_in: int | None = None, window: int = 35, **overrides) -> Backbone:
    """Build backbone ``name`` for ``role`` ("student" | "teacher").

    ``d_in`` is the token width the policy feeds (default: 128 student / 256 teacher).
    Mamba: 2 layers, d_model = d_in, d_state 16, d_conv 4, expand 1. GRU / LSTM: 1 layer
    with the hidden size whose parameter count is closest to the same-role Mamba with the
    same ``d_in`` (and Mamba overrides given as ``mamba_kwargs``). Transformer and MLP use the
    paper's fixed sizes. ``overrides`` go to the backbone constructor (e.g. hidden_size,
    n_layers)."""
    if role not in ROLE_D_MODEL:
        raise ValueError(f"role must be 'student' or 'teacher', got {role!r}")
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose from {sorted(BACKBONES)}")
    d_in = ROLE_D_MODEL[role] if d_in is None else d_in
    mamba_kwargs = overrides.pop("mamba_kwargs", {})
    if name == "mamba":
        return MambaBackbone(d_in, **{**mamba_kwargs, **overrides})
    if name == "mlp":
        return MLPBackbone(d_in, window=window, **overrides)
    if name == "transformer":
        overrides.setdefault("max_len", max(64, window))
        return TransformerBackbone(d_in, **overrides)
    cls = BACKBONES[name]
    num_layers = overrides.pop("num_layers", 1)
    if "hidden_size" not in overrides:
        overrides["hidden_size"] = _matched_hidden(cls, d_in, _mamba_params(d_in, **mamba_kwargs), num_layers)
    return cls(d_in, num_layers=num_layers, **overrides)
