"""Tests of robodreamer.modules.inference on causal stand-in TemporalPolicies."""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from test_transforms import CounterEnv, schedules
from torch import nn
from torchrl.envs import Compose, InitTracker, TransformedEnv

from robodreamer.envs.transforms import HistoryWindow, SensorBlackout
from robodreamer.modules.inference import ChunkedPolicy, RecurrentMambaPolicy, RefinedPolicy, shift_and_mask
from robodreamer.modules.mamba import Mamba

FEW = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class CausalStandIn(nn.Module):
    """Windowed TemporalPolicy contract, causal: output j = head(cumsum of tokens <= j)."""

    def __init__(self, obs_dim=3, act_dim=2, pred_dim=3, d=8):
        super().__init__()
        torch.manual_seed(0)
        self.token_proj = nn.Linear(obs_dim, d)
        self.mask_token = nn.Parameter(torch.randn(d))
        self.action_head = nn.Linear(d, act_dim)
        self.obs_head = nn.Linear(d, pred_dim)
        self.calls = 0
        self.rows = 0

    def forward(self, window, valid, mask):
        self.calls += 1
        self.rows += window.shape[:-2].numel()
        x = window * (valid & ~mask).unsqueeze(-1)
        tok = torch.where(mask.unsqueeze(-1), self.mask_token.expand(*mask.shape, -1), self.token_proj(x))
        feat = (tok * valid.unsqueeze(-1)).cumsum(-2)
        return self.action_head(feat), self.obs_head(feat)


def make_env(batch=(3,), h=6, p_done=0.2, steps=40, blackout=None, init=False):
    ts = [HistoryWindow("observation", "hist", window=h)]
    if blackout is not None:
        ts.append(SensorBlackout("hist", "hist_mask", **blackout))
    if init:
        ts.append(InitTracker())
    return TransformedEnv(CounterEnv(batch, schedules(batch, steps, p_done)), Compose(*ts))


def test_shift_and_mask():
    w = torch.arange(12.0).reshape(1, 4, 3)
    v = torch.tensor([[False, True, True, True]])
    m = torch.tensor([[False, False, True, False]])
    w2, v2, m2 = shift_and_mask(w, v, m, 2)
    assert torch.equal(w2[0, :2], w[0, 2:]) and not w2[0, 2:].any()
    assert v2.tolist() == [[True, True, True, True]] and m2.tolist() == [[True, False, True, True]]
    assert shift_and_mask(w, v, m, 0)[0] is w
    with pytest.raises(ValueError):
        shift_and_mask(w, v, m, 4)


def test_chunk_size_one_is_plain_inference():
    env = make_env((3,), h=5)
    pol = CausalStandIn()
    r = env.rollout(20, ChunkedPolicy(pol, 1, "hist", "hist_valid"), break_when_any_done=False)
    plain = pol(r["hist"], r["hist_valid"], torch.zeros_like(r["hist_valid"]))[0][..., -1, :]
    torch.testing.assert_close(r["action"], plain, rtol=0, atol=1e-6)
    assert (r["chunk_index"] == 0).all()


@FEW
@given(k=st.integers(1, 5), p_done=st.sampled_from([0.0, 0.15, 0.4]), batch=st.sampled_from([(1,), (3,), (2, 2)]))
def test_chunked_policy_executes_open_loop(k, p_done, batch):
    h, steps = 5, 18
    env = make_env(batch, h=h, p_done=p_done, steps=steps)
    pol = CausalStandIn()
    chunked = ChunkedPolicy(pol, k, "hist", "hist_valid")
    r = env.rollout(steps, chunked, break_when_any_done=False)
    rows_run = pol.rows
    flat = r.reshape(-1, steps)
    first = flat["observation"][..., 2] == 0  # episode starts
    for e in range(flat.shape[0]):
        j = 0
        for t in range(steps):
            j = 0 if (t == 0 or first[e, t] or j == k - 1) else j + 1
            assert flat["chunk_index"][e, t, 0] == j
            t0 = t - j  # replan step: only the window seen then is used
            w, v, m = shift_and_mask(
                flat["hist"][e, t0], flat["hist_valid"][e, t0], torch.zeros(h, dtype=torch.bool), k - 1
            )
            expected = pol(w, v, m)[0][h - k + j]
            torch.testing.assert_close(flat["action"][e, t], expected, rtol=0, atol=1e-5)
    # the policy ran exactly once per chunk and env
    assert rows_run == int((r["chunk_index"] == 0).sum())


def test_chunked_policy_resets_and_masks():
    h, k = 6, 3
    env = make_env((2,), h=h, p_done=0.0, blackout=dict(schedule=[(1, 2)]), init=True)
    pol = CausalStandIn()
    chunked = ChunkedPolicy(pol, k, "hist", "hist_valid", mask_key="hist_mask")
    r = env.rollout(7, chunked, break_when_any_done=False)
    assert r["chunk_index"][0, :, 0].tolist() == [0, 1, 2, 0, 1, 2, 0]
    w, v, m = shift_and_mask(r["hist"][0, 3], r["hist_valid"][0, 3], r["hist_mask"][0, 3], k - 1)
    assert m.tolist() == [False, True, True, False, True, True]  # dropped steps 1, 2 + 2 future slots
    torch.testing.assert_close(r["action"][0, 3], pol(w, v, m)[0][h - k], rtol=0, atol=1e-6)
    # a new rollout resets every env (is_init) -> chunks restart at 0
    r2 = env.rollout(2, chunked, break_when_any_done=False)
    assert (r2["chunk_index"][:, 0] == 0).all()
    with pytest.raises(ValueError):
        env.rollout(2, ChunkedPolicy(pol, h + 1, "hist", "hist_valid"))
    with pytest.raises(ValueError):
        ChunkedPolicy(pol, 0)


def test_refined_policy_matches_manual():
    h = 5
    pol = CausalStandIn()
    g = torch.Generator().manual_seed(0)
    window = torch.randn(4, h, 3, generator=g)
    valid = torch.tensor([[True] * 5, [False, False, False, True, True], [False] * 4 + [True], [True] * 5])
    window = window * valid.unsqueeze(-1)
    mask = torch.zeros(4, h, dtype=torch.bool)
    mask[3, -1] = True
    td = TensorDict(hist=window, hist_valid=valid, hist_mask=mask, batch_size=[4])
    for skip in (True, False):
        out = RefinedPolicy(pol, "hist", "hist_valid", mask_key="hist_mask", skip_invalid=skip)(td.clone())["action"]
        w2 = torch.cat([window[:, 1:], torch.zeros(4, 1, 3)], 1)
        v2 = torch.cat([valid[:, 1:], torch.ones(4, 1, dtype=torch.bool)], 1)
        m2 = torch.cat([mask[:, 1:], torch.ones(4, 1, dtype=torch.bool)], 1)
        a = pol(w2, v2, m2)[0]
        for i in range(4):
            rows = [a[i, h - 3], a[i, h - 2], a[i, h - 1]]  # a_{t-1}, a_t, a_{t+1}
            if skip:
                rows = [x for x, ok in zip(rows, [v2[i, h - 3], v2[i, h - 2], True]) if ok]
            torch.testing.assert_close(out[i], torch.stack(rows).mean(0), rtol=0, atol=1e-6)
    # as a policy in env.rollout, batch (2, 2)
    env = make_env((2, 2), h=h)
    r = env.rollout(6, RefinedPolicy(pol, "hist", "hist_valid"), break_when_any_done=False)
    assert r["action"].shape == (2, 2, 6, 2)
    # every executed action is the mean of a_{t-1}, a_t, a_{t+1} over the valid ones of the shifted window
    w, v = r["hist"].reshape(-1, h, 3), r["hist_valid"].reshape(-1, h)
    w2 = torch.cat([w[:, 1:], torch.zeros(len(w), 1, 3)], 1)
    v2 = torch.cat([v[:, 1:], torch.ones(len(w), 1, dtype=torch.bool)], 1)
    m2 = torch.zeros_like(v2)
    m2[:, -1] = True
    with torch.no_grad():
        a = pol(w2, v2, m2)[0][:, -3:]
    keep = v2[:, -3:].unsqueeze(-1).float()
    expected = (a * keep).sum(1) / keep.sum(1)
    torch.testing.assert_close(r["action"].reshape(-1, 2), expected, rtol=0, atol=1e-6)
    assert (v2[:, -3:].sum(-1) < 3).any() and (v2[:, -3:].sum(-1) == 3).any()  # both cases occur
    with pytest.raises(ValueError):
        RefinedPolicy(pol, "hist", "hist_valid")(
            TensorDict(hist=window[:, :2], hist_valid=valid[:, :2], batch_size=[4])
        )


class MambaStandIn(nn.Module):
    """A TemporalPolicy with the attributes RecurrentMambaPolicy expects and a Mamba backbone."""

    def __init__(self, obs_dim=3, act_dim=2, d=16):
        super().__init__()
        torch.manual_seed(1)
        self.normalizer = lambda x: (x - 1.0) / 4.0
        self.token_proj = nn.Linear(obs_dim, d)
        self.mask_token = nn.Parameter(torch.randn(d))
        self.backbone = Mamba(d, n_layers=2, d_state=4, d_conv=4, expand=1)
        self.action_head = nn.Linear(d, act_dim)

    def forward(self, window, valid, mask):
        x = self.normalizer(window) * (~mask).unsqueeze(-1)
        tok = torch.where(mask.unsqueeze(-1), self.mask_token.expand(*mask.shape, -1), self.token_proj(x))
        feat = self.backbone(tok, valid=valid, scan="torch")
        return self.action_head(feat), feat


@pytest.mark.parametrize("mode", ["window", "obs_key", "blackout"])
def test_recurrent_mamba_equals_window_for_first_h_steps(mode):
    h, steps = 6, 16
    blackout = dict(schedule=[(2, 2)]) if mode == "blackout" else None
    env = make_env((3,), h=h, p_done=0.1, steps=steps, blackout=blackout, init=(mode == "obs_key"))
    pol = MambaStandIn()
    mask_key = "hist_mask" if mode == "blackout" else None
    if mode == "obs_key":
        rec = RecurrentMambaPolicy(pol, obs_key="observation", scan="torch")
    else:
        rec = RecurrentMambaPolicy(pol, window_key="hist", valid_key="hist_valid", mask_key=mask_key, scan="torch")
    r = env.rollout(steps, rec, break_when_any_done=False)
    mask = r["hist_mask"] if mode == "blackout" else torch.zeros_like(r["hist_valid"])
    with torch.no_grad():
        windowed = pol(r["hist"], r["hist_valid"], mask)[0][..., -1, :]
    s = r["observation"][..., 2]
    early = s <= h - 1
    assert early.sum() > 10 and (~early).sum() > 5
    torch.testing.assert_close(r["action"][early], windowed[early], rtol=1e-4, atol=1e-5)
    # after h steps the window forgets, the recurrence does not
    assert not torch.allclose(r["action"][~early], windowed[~early], atol=1e-4)
    if mode == "blackout":
        assert r["hist_mask"].any()


def test_recurrent_mamba_attribute_errors():
    with pytest.raises(AttributeError):
        RecurrentMambaPolicy(CausalStandIn())
