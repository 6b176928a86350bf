"""Property tests of robodreamer.envs.transforms on a checkable toy env.

The toy env's observation is (env index, episode counter, steps since reset), so the
content of every window slot, its validity and the masks can be predicted exactly.
"""

from __future__ import annotations

import functools

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvBase,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    check_env_specs,
)

from robodreamer import keys
from robodreamer.envs.transforms import (
    G1_POLICY_NOISE_TERMS,
    ContinuousMasking,
    HistoryWindow,
    ObservationNoise,
    SensorBlackout,
    g1_policy_noise_ranges,
)

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------------------
# toy env
# --------------------------------------------------------------------------------------
class CounterEnv(EnvBase):
    """Batched env whose observation encodes (env index, episode count, step since reset).

    ``done_schedule`` (T, *B) bool says which envs finish at the k-th call of ``_step``
    (cycled). ``_reset`` returns the true current observation for envs that are not reset,
    as real envs do.
    """

    def __init__(self, batch_size=(3,), done_schedule=None, index_offset=0):
        super().__init__(batch_size=torch.Size(batch_size))
        b = self.batch_size
        self.observation_spec = Composite(observation=Unbounded(shape=(*b, 3)), shape=b)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*b, 1))
        self.reward_spec = Unbounded(shape=(*b, 1))
        flag = functools.partial(Categorical, 2, shape=(*b, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=b)
        self.index = (torch.arange(b.numel()) + index_offset).reshape(b).float()
        self.episode = torch.zeros(b)
        self.steps = torch.zeros(b)
        self.schedule = None if done_schedule is None else torch.as_tensor(done_schedule, dtype=torch.bool)
        self.k = 0

    def _obs(self):
        return torch.stack([self.index, self.episode, self.steps], -1)

    def _reset(self, tensordict):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            reset = torch.ones(self.batch_size, dtype=torch.bool)
        reset = reset.reshape(self.batch_size)
        self.episode = torch.where(reset, self.episode + 1, self.episode)
        self.steps = torch.where(reset, torch.zeros_like(self.steps), self.steps)
        z = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            observation=self._obs(), done=z, terminated=z.clone(), truncated=z.clone(), batch_size=self.batch_size
        )

    def _step(self, tensordict):
        self.steps = self.steps + 1
        if self.schedule is None or len(self.schedule) == 0:
            done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        else:
            done = self.schedule[self.k % len(self.schedule)].reshape(*self.batch_size, 1).clone()
        self.k += 1
        return TensorDict(
            observation=self._obs(),
            reward=torch.zeros(*self.batch_size, 1),
            done=done,
            terminated=done.clone(),
            truncated=torch.zeros_like(done),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        pass


def make_stack(h=4, max_prob=0.5, max_len=2, seed=0, enabled=True, blackout=None, mask_key="hist_mask"):
    ts = [
        HistoryWindow("observation", "hist", window=h),
        ContinuousMasking("hist", mask_key, max_prob=max_prob, max_len=max_len, seed=seed, enabled=enabled),
    ]
    if blackout is not None:
        ts.append(SensorBlackout("hist", mask_key, **blackout))
    return Compose(*ts)


def make_env(batch=(3,), schedule=None, index_offset=0, transforms=True, **kw):
    """Module-level factory (picklable for ParallelEnv workers)."""
    env = CounterEnv(batch, schedule, index_offset)
    if transforms:
        return TransformedEnv(env, make_stack(**kw))
    return env


def schedules(batch, length, p):
    g = torch.Generator().manual_seed(length * 1000 + int(p * 100) + sum(batch))
    return torch.rand((length, *batch), generator=g) < p


# --------------------------------------------------------------------------------------
# reference checks
# --------------------------------------------------------------------------------------
def check_window(obs, win, valid):
    """Exact window content for the counter observation, any leading dims."""
    h = win.shape[-2]
    s = obs[..., 2].long()
    back = torch.arange(h - 1, -1, -1)  # slot j holds the observation from h-1-j steps ago
    exp_valid = back <= s.unsqueeze(-1)
    assert torch.equal(valid, exp_valid), "validity != steps since reset (capped at h)"
    exp = torch.stack(
        [
            obs[..., 0:1].expand(*s.shape, h),
            obs[..., 1:2].expand(*s.shape, h),
            (s.unsqueeze(-1) - back).float(),
        ],
        -1,
    ) * exp_valid.unsqueeze(-1)
    assert torch.equal(win, exp), "window content differs from the reference"
    assert torch.equal(win[..., -1, :], obs), "last slot is not the current observation"


def check_rollout_windows(r, win_key="hist", valid_key="hist_valid"):
    for root in ((), ("next",)):
        check_window(r[(*root, "observation")], r[(*root, win_key)], r[(*root, valid_key)])
    # explicit: one step shifts every slot by exactly one ...
    done = r["next", "done"].squeeze(-1)
    nxt, root = r["next", win_key], r[win_key]
    assert torch.equal(nxt[..., :-1, :], root[..., 1:, :])
    # ... and envs not done at t carry their whole window into t+1 (a reset elsewhere did not touch it)
    keep = ~done[..., :-1]
    assert torch.equal(root[..., 1:, :, :][keep], nxt[..., :-1, :, :][keep])


def check_trailing(mask, max_len):
    h = mask.shape[-1]
    m = mask.sum(-1)
    assert (m <= max_len).all(), "mask longer than max_len"
    assert torch.equal(mask, torch.arange(h) >= (h - m).unsqueeze(-1)), "mask is not a trailing block"


def check_rho(r, rho_key, max_prob):
    rho = r[rho_key].squeeze(-1)
    assert torch.equal(r["next", rho_key].squeeze(-1), rho)
    assert (rho >= 0).all() and (rho <= max_prob).all()
    done = r["next", "done"].squeeze(-1)[..., :-1]
    same = rho[..., 1:] == rho[..., :-1]
    assert same[~done].all(), "rho changed within an episode"
    if max_prob > 1e-3:  # (a tiny float32 rho may repeat)
        assert (~same[done]).all(), "rho not redrawn at reset"


# --------------------------------------------------------------------------------------
# HistoryWindow / ContinuousMasking on (B,) and (2, 2) batches
# --------------------------------------------------------------------------------------
@FAST
@given(
    batch=st.sampled_from([(1,), (3,), (2, 2)]),
    h=st.integers(1, 6),
    steps=st.integers(1, 14),
    p_done=st.sampled_from([0.0, 0.2, 0.5]),
    max_prob=st.floats(0.0, 1.0),
    data=st.data(),
)
def test_window_and_mask_properties(batch, h, steps, p_done, max_prob, data):
    max_len = data.draw(st.integers(1, h))
    env = make_env(batch, schedules(batch, steps, p_done), h=h, max_prob=max_prob, max_len=max_len, seed=3)
    r = env.rollout(steps, break_when_any_done=False)
    assert r.batch_size == torch.Size([*batch, steps])
    check_rollout_windows(r)
    for root in ((), ("next",)):
        check_trailing(r[(*root, "hist_mask")], max_len)
    check_rho(r, "hist_mask_rho", max_prob)
    if max_prob == 0:
        assert not r["next", "hist_mask"].any()


@FEW
@given(
    w=st.integers(1, 2),
    b=st.integers(1, 2),
    placement=st.sampled_from(["inside", "outside", "both"]),
    steps=st.integers(2, 10),
    p_done=st.sampled_from([0.2, 0.5]),
)
def test_serial_env_worker_batches(w, b, placement, steps, p_done):
    """(W, B) batches: transforms in the workers, on the SerialEnv, or both."""
    sched = schedules((w, b), steps, p_done)
    inside = placement != "outside"
    kwargs = [
        dict(batch=(b,), schedule=sched[:, i], index_offset=i * b, transforms=inside, seed=10 + i, max_len=2)
        for i in range(w)
    ]
    penv = SerialEnv(w, make_env, create_env_kwargs=kwargs)
    if placement == "inside":
        env = penv
    elif placement == "outside":
        env = TransformedEnv(penv, make_stack(max_len=2))
    else:
        env = TransformedEnv(penv, HistoryWindow("observation", "hist_outer", window=5))
    try:
        r = env.rollout(steps, break_when_any_done=False)
        assert r.batch_size == torch.Size([w, b, steps])
        check_rollout_windows(r)
        check_trailing(r["next", "hist_mask"], 2)
        check_rho(r, "hist_mask_rho", 0.5)
        if placement == "both":
            check_rollout_windows(r, "hist_outer", "hist_outer_valid")
    finally:
        env.close()


def test_partial_steps_freeze_finished_envs():
    """rollout(break_when_all_done=True) stops stepping finished envs; their windows freeze too."""
    sched = torch.zeros(10, 3, dtype=torch.bool)
    sched[2, 0] = sched[4, 1] = sched[6, 2] = True
    env = make_env((3,), sched, h=4, max_prob=1.0, max_len=2, seed=0, blackout=dict(prob=0.3, length=2, seed=1))
    r = env.rollout(10, break_when_any_done=False, break_when_all_done=True)
    assert r.batch_size == torch.Size([3, 7])
    for root in ((), ("next",)):
        check_window(r[(*root, "observation")], r[(*root, "hist")], r[(*root, "hist_valid")])
    assert torch.equal(r["hist"][0, 3], r["hist"][0, 6])
    check_blackout(r, "hist_mask", "hist_mask_dropped")


def test_pickled_transform_continues_stream():
    import pickle

    env = make_env((4,), None, h=5, max_prob=1.0, max_len=3, seed=2)
    env.rollout(3)
    clone = pickle.loads(pickle.dumps(env.transform[1]))
    a = env.transform[1]._rand((6,), "cpu")
    b = clone._rand((6,), "cpu")
    assert torch.equal(a, b)


def test_masking_statistics():
    batch, steps = (256,), 40
    env = make_env(batch, None, h=8, max_prob=0.5, max_len=5, seed=0)
    r = env.rollout(steps, break_when_any_done=False)
    mask = r["next", "hist_mask"]
    check_trailing(mask, 5)
    active = mask.any(-1).float()
    rho = r["hist_mask_rho"].squeeze(-1)
    # activation probability == the env's rho; rho ~ U(0, 0.5)
    assert abs(active.mean() - rho.mean()) < 0.02
    assert abs(rho[:, 0].mean() - 0.25) < 0.03
    slope = ((active - active.mean()) * (rho - rho.mean())).mean() / rho.var()
    assert abs(slope - 1.0) < 0.15
    lengths = mask.sum(-1)[mask.any(-1)]
    freq = torch.bincount(lengths, minlength=6)[1:].float() / lengths.numel()
    assert (freq - 0.2).abs().max() < 0.04


KS_CRIT_001 = 1.949  # sqrt(-ln(0.001 / 2) / 2): asymptotic Kolmogorov-Smirnov critical value, alpha = 0.001
CHI2_CRIT_001 = {1: 10.83, 2: 13.82, 3: 16.27, 4: 18.47, 5: 20.52}  # chi-square quantile 0.999 by degrees of freedom


def ks_uniform(x: torch.Tensor, c: float) -> float:
    """One-sample Kolmogorov-Smirnov statistic of ``x`` against U(0, c)."""
    u = (x.double().flatten() / c).sort().values
    n = u.numel()
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return max((i / n - u).max().item(), (u - (i - 1) / n).max().item())


def chi2_uniform(values: torch.Tensor, lo: int, hi: int) -> float:
    """Pearson chi-square statistic of integer ``values`` against U{lo..hi}."""
    assert values.min() >= lo and values.max() <= hi, (values.min(), values.max())
    counts = torch.bincount(values.flatten() - lo, minlength=hi - lo + 1).double()
    expected = values.numel() / (hi - lo + 1)
    return ((counts - expected).square() / expected).sum().item()


def test_ks_and_chi2_helpers_reject_wrong_distributions():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2000, generator=g) * 0.5
    assert ks_uniform(x, 0.5) < KS_CRIT_001 / 2000**0.5
    assert ks_uniform(0.1 + 0.6 * x, 0.5) > KS_CRIT_001 / 2000**0.5  # U(0.1, 0.4) has the right mean, not the law
    k = torch.randint(1, 6, (2000,), generator=g)
    assert chi2_uniform(k, 1, 5) < CHI2_CRIT_001[4]
    assert chi2_uniform(torch.where(k == 5, torch.full_like(k, 3), k), 1, 5) > CHI2_CRIT_001[4]


@pytest.mark.parametrize("max_prob, max_len", [(0.5, 5), (0.9, 2)])
def test_masking_rate_and_length_distributions(max_prob, max_len):
    """rho ~ U(0, c) per episode (KS test) and the masked block length m ~ U{1..m_max} (chi-square)."""
    n = 2000
    env = make_env((n,), None, h=6, max_prob=max_prob, max_len=max_len, seed=3)
    r = env.rollout(6, break_when_any_done=False)
    rho = r["hist_mask_rho"][:, 0].squeeze(-1)  # one draw per env (no resets in this rollout)
    assert ks_uniform(rho, max_prob) < KS_CRIT_001 / n**0.5, ks_uniform(rho, max_prob)
    mask = r["next", "hist_mask"]
    check_trailing(mask, max_len)
    lengths = mask.sum(-1)[mask.any(-1)]
    assert lengths.numel() > 1000 and chi2_uniform(lengths, 1, max_len) < CHI2_CRIT_001[max_len - 1]


@pytest.mark.parametrize("length", [(1, 4), (2, 3)])
def test_blackout_length_is_uniform(length):
    lo, hi = length
    env = make_env((1000,), None, h=4, max_prob=0.0, max_len=1, blackout=dict(prob=0.2, length=length, seed=5))
    r = env.rollout(12, break_when_any_done=False)
    prev_left = r["hist_mask_blackout_left"].squeeze(-1)
    start = r["next", "hist_mask_dropped"][..., -1] & (prev_left == 0)
    lengths = r["next", "hist_mask_blackout_left"].squeeze(-1)[start] + 1
    assert lengths.numel() > 500 and chi2_uniform(lengths, lo, hi) < CHI2_CRIT_001[hi - lo]


def test_seed_determinism_and_switch():
    sched = schedules((4,), 20, 0.2)

    def run(**kw):
        return make_env((4,), sched, h=5, max_prob=1.0, max_len=3, **kw).rollout(20, break_when_any_done=False)

    a, b, c = run(seed=7), run(seed=7), run(seed=8)
    assert torch.equal(a["next", "hist_mask"], b["next", "hist_mask"])
    assert torch.equal(a["hist_mask_rho"], b["hist_mask_rho"])
    assert not torch.equal(a["hist_mask_rho"], c["hist_mask_rho"])
    # seed=None follows torch's global generator
    torch.manual_seed(5)
    d = run(seed=None)
    torch.manual_seed(5)
    e = run(seed=None)
    assert torch.equal(d["next", "hist_mask"], e["next", "hist_mask"])
    # disabled: no masks; the stream is not shifted by toggling
    off = run(seed=7, enabled=False)
    assert not off["hist_mask"].any() and not off["next", "hist_mask"].any()
    assert torch.equal(off["hist_mask_rho"], a["hist_mask_rho"])
    env = make_env((4,), sched, h=5, max_prob=1.0, max_len=3, seed=7)
    env.transform[1].enabled = False
    assert not env.rollout(5, break_when_any_done=False)["next", "hist_mask"].any()
    # explicit reseed restarts the stream
    env.transform[1].enabled = True
    env.transform[1].set_seed(7)
    env.base_env.schedule = None
    env2 = make_env((4,), None, h=5, max_prob=1.0, max_len=3, seed=7)
    assert torch.equal(env.rollout(6)["next", "hist_mask"], env2.rollout(6)["next", "hist_mask"])


def test_valid_key_and_validation():
    env = TransformedEnv(
        CounterEnv((8,)),
        Compose(
            HistoryWindow("observation", "hist", window=4),
            ContinuousMasking("hist", "m", max_prob=1.0, max_len=4, seed=0, valid_key="hist_valid"),
        ),
    )
    r = env.rollout(6)
    assert not (r["m"] & ~r["hist_valid"]).any()
    with pytest.raises(ValueError):
        ContinuousMasking(max_prob=1.5)
    with pytest.raises(ValueError):
        ContinuousMasking(max_len=0)
    with pytest.raises(ValueError):
        HistoryWindow(window=0)
    too_long = TransformedEnv(
        CounterEnv((2,)),
        Compose(HistoryWindow("observation", "hist", window=3), ContinuousMasking("hist", "m", max_len=4)),
    )
    with pytest.raises(ValueError):
        _ = too_long.observation_spec
    assert HistoryWindow().in_keys == [keys.POLICY_OBS]
    assert HistoryWindow().out_keys == [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID]
    assert ContinuousMasking().mask_key == keys.POLICY_WINDOW_MASK


# --------------------------------------------------------------------------------------
# Collector
# --------------------------------------------------------------------------------------
class RecordingMasking(ContinuousMasking):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.log = []

    def _step(self, tensordict, next_tensordict):
        next_tensordict = super()._step(tensordict, next_tensordict)
        self.log.append(next_tensordict.get(self.mask_key).clone())
        return next_tensordict


def test_collector_batch_matches_transform():
    from torchrl.collectors import Collector

    steps, batch = 12, (3,)
    rec = RecordingMasking("hist", "hist_mask", max_prob=1.0, max_len=3, seed=0)
    env = TransformedEnv(
        CounterEnv(batch, schedules(batch, 30, 0.2)), Compose(HistoryWindow("observation", "hist", window=5), rec)
    )
    col = Collector(
        env, None, frames_per_batch=steps * 3, total_frames=steps * 6, auto_register_policy_transforms=False
    )
    try:
        batches = [b.clone() for b in col]
    finally:
        col.shutdown()
    assert len(rec.log) == 2 * steps
    for i, data in enumerate(batches):
        assert data.batch_size == torch.Size([3, steps])
        check_rollout_windows(data)
        check_trailing(data["hist_mask"], 3)
        logged = torch.stack(rec.log[i * steps : (i + 1) * steps], 1)
        assert torch.equal(data["next", "hist_mask"], logged)
        keep = ~data["next", "done"].squeeze(-1)[:, :-1]
        assert torch.equal(data["hist_mask"][:, 1:][keep], data["next", "hist_mask"][:, :-1][keep])
        check_rho(data, "hist_mask_rho", 1.0)


# --------------------------------------------------------------------------------------
# ObservationNoise
# --------------------------------------------------------------------------------------
def test_g1_noise_ranges():
    hw = g1_policy_noise_ranges()
    assert hw.shape == (154,) and sum(d for _, d, _ in G1_POLICY_NOISE_TERMS) == 154
    assert (hw[:58] == 0).all() and (hw[58:64] == 0.05).all() and (hw[64:67] == 0.2).all()
    assert (hw[67:96] == 0.01).all() and (hw[96:125] == 0.5).all() and (hw[125:] == 0).all()
    from robodreamer.envs.g1_tracking import policy_noise_scale  # the env's own table agrees

    assert torch.equal(policy_noise_scale().float(), hw)


@FAST
@given(hw=st.floats(0.0, 2.0), steps=st.integers(1, 8), seed=st.integers(0, 2**31))
def test_observation_noise(hw, steps, seed):
    noise = ObservationNoise("observation", [((0, 1), 0.0), (2, hw)], out_key="noisy", seed=seed)
    env = TransformedEnv(
        CounterEnv((4,), schedules((4,), 8, 0.3)), Compose(noise, HistoryWindow("noisy", "hist", window=3))
    )
    r = env.rollout(steps, break_when_any_done=False)
    for root in ((), ("next",)):
        clean, noisy = r[(*root, "observation")], r[(*root, "noisy")]
        assert torch.equal(noisy[..., :2], clean[..., :2])
        assert ((noisy[..., 2] - clean[..., 2]).abs() <= hw + 1e-6).all()
        assert torch.equal(r[(*root, "hist")][..., -1, :], noisy)
    env2 = TransformedEnv(
        CounterEnv((4,), schedules((4,), 8, 0.3)),
        Compose(ObservationNoise("observation", [((0, 1), 0.0), (2, hw)], out_key="noisy", seed=seed)),
    )
    assert torch.equal(env2.rollout(steps, break_when_any_done=False)["noisy"], r["noisy"])


def test_observation_noise_dense_switch_and_validation():
    hw = torch.tensor([0.0, 0.5, 1.0])
    env = TransformedEnv(CounterEnv((64,)), ObservationNoise("observation", hw, seed=0))
    check_env_specs(env)
    r = env.rollout(10)
    d = r["next", "observation"]
    assert torch.equal(d[..., 0], torch.arange(64.0).unsqueeze(-1).expand(64, 10))
    spread = (d[..., 2] - torch.arange(1, 11.0)).abs()
    assert spread.max() <= 1.0 and spread.max() > 0.9 and spread.mean() > 0.4
    env.transform.enabled = False
    r = env.rollout(3)
    assert torch.equal(r["next", "observation"][..., 2], torch.arange(1, 4.0).expand(64, 3))
    with pytest.raises(ValueError):
        ObservationNoise("observation", [((0, 2), 0.1), (1, 0.1)]).half_widths(3)
    with pytest.raises(ValueError):
        ObservationNoise("observation", [((0, 2), -0.1)])
    with pytest.raises(ValueError):
        _ = TransformedEnv(CounterEnv((2,)), ObservationNoise("observation", g1_policy_noise_ranges())).observation_spec


# --------------------------------------------------------------------------------------
# SensorBlackout
# --------------------------------------------------------------------------------------
def dropped_steps(r, dropped_key):
    """{(env flat index, episode): set of dropped steps} from the last slot of the record."""
    out = {}
    for root in ((), ("next",)):
        obs = r[(*root, "observation")].reshape(-1, 3)
        last = r[(*root, dropped_key)][..., -1].reshape(-1)
        for o, d in zip(obs.tolist(), last.tolist()):
            key = (o[0], o[1])
            out.setdefault(key, {})[int(o[2])] = d
    return out


def check_blackout(r, mask_key, dropped_key):
    """Every window's dropped record equals the set of dropped steps of its own episode."""
    table = dropped_steps(r, dropped_key)
    for root in ((), ("next",)):
        obs = r[(*root, "observation")]
        rec, valid, mask = r[(*root, dropped_key)], r[(*root, "hist_valid")], r[(*root, mask_key)]
        h = rec.shape[-1]
        for o, rr, vv in zip(obs.reshape(-1, 3).tolist(), rec.reshape(-1, h).tolist(), valid.reshape(-1, h).tolist()):
            steps = table[(o[0], o[1])]
            for j in range(h):
                s = int(o[2]) - (h - 1 - j)
                assert rr[j] == (vv[j] and steps.get(s, False)), (o, j, rr)
        assert not (rec & ~mask).any(), "a dropped slot is not masked"
    return table


@FAST
@given(
    prob=st.sampled_from([0.0, 0.1, 0.4, 1.0]),
    length=st.sampled_from([1, 3, (1, 3), (2, 4)]),
    h=st.integers(2, 6),
    steps=st.integers(1, 16),
    with_masking=st.booleans(),
    batch=st.sampled_from([(3,), (2, 2)]),
)
def test_blackout_properties(prob, length, h, steps, with_masking, batch):
    blackout = dict(prob=prob, length=length, seed=1)
    mp = 1.0 if with_masking else 0.0
    env = make_env(batch, schedules(batch, 16, 0.15), h=h, max_prob=mp, max_len=1, blackout=blackout)
    r = env.rollout(steps, break_when_any_done=False)
    check_rollout_windows(r)
    check_blackout(r, "hist_mask", "hist_mask_dropped")
    lo, hi = (length, length) if isinstance(length, int) else length
    left = r["next", "hist_mask_blackout_left"].squeeze(-1)
    prev_left = r["hist_mask_blackout_left"].squeeze(-1)
    start = r["next", "hist_mask_dropped"][..., -1] & (prev_left == 0)
    assert ((left[start] + 1 >= lo) & (left[start] + 1 <= hi)).all()
    rest = r["next", "hist_mask"] & ~r["next", "hist_mask_dropped"]
    check_trailing(rest, 1)
    if prob == 0:
        assert not r["next", "hist_mask_dropped"].any()
    if prob == 1.0:
        assert r["next", "hist_mask_dropped"][..., -1].all()


def test_blackout_schedule_and_switch():
    sb = dict(schedule=[(2, 3), 9], length=2, seed=0)
    env = make_env((2,), None, h=6, max_prob=0.0, max_len=1, blackout=sb)
    r = env.rollout(18, break_when_any_done=False)
    table = check_blackout(r, "hist_mask", "hist_mask_dropped")
    for steps in table.values():
        assert sorted(s for s, d in steps.items() if d) == [2, 3, 4, 9, 10]
    # a dropped step stays masked while it moves through the window
    m = r["hist_mask"][0]
    assert m[4].tolist() == [False, False, False, True, True, True]
    assert m[7].tolist() == [True, True, True, False, False, False]
    assert m[8].tolist() == [True, True, False, False, False, False]
    assert m[9].tolist() == [True, False, False, False, False, True]
    assert m[13].tolist() == [False, True, True, False, False, False]
    assert not m[16:].any()  # both blackouts have left the window
    env.transform[2].enabled = False
    assert not env.rollout(14)["next", "hist_mask"].any()
    env = make_env((2,), None, h=6, max_prob=0.0, max_len=1, blackout=dict(schedule=[0], length=1))
    r = env.rollout(3)
    assert r["hist_mask"][:, 0, -1].all() and r["hist_mask"][:, 1, -2].all()
    assert not r["hist_mask"][:, 1, -1].any() and not r["hist_mask"][:, 1, :-2].any()
    with pytest.raises(ValueError):
        SensorBlackout(prob=2.0)
    with pytest.raises(ValueError):
        SensorBlackout(length=(3, 2))


# --------------------------------------------------------------------------------------
# real env: DMControl humanoid
# --------------------------------------------------------------------------------------
def test_dm_control_humanoid_specs():
    from torchrl.envs.libs.dm_control import DMControlEnv

    base = DMControlEnv("humanoid", "walk")
    obs_keys = list(base.observation_spec.keys())
    env = TransformedEnv(
        base,
        Compose(
            CatTensors(in_keys=obs_keys, out_key="observation"),
            DoubleToFloat(),
            ObservationNoise("observation", [((0, 21), 0.01)], out_key="obs_noisy", seed=0),
            HistoryWindow("obs_noisy", "hist", window=8),
            ContinuousMasking("hist", "hist_mask", max_prob=0.5, max_len=5, seed=0),
            SensorBlackout("hist", "hist_mask", prob=0.2, length=(1, 3), seed=0),
        ),
    )
    check_env_specs(env)
    r = env.rollout(10)
    assert r["hist"].shape == (10, 8, 67) and r["hist"].dtype == torch.float32
    assert torch.equal(r["next", "hist"][..., -1, :], r["next", "obs_noisy"])
    assert torch.equal(r["next", "hist"][1:, :-1], r["next", "hist"][:-1, 1:])
    assert r["hist_valid"].sum(-1).tolist() == [min(t + 1, 8) for t in range(10)]
    env.close()


# --------------------------------------------------------------------------------------
# ParallelEnv (one test: worker start-up is slow)
# --------------------------------------------------------------------------------------
def test_parallel_env_inside_and_outside():
    w, b, steps = 2, 2, 12
    sched = schedules((w, b), steps, 0.25)
    kwargs = [
        dict(batch=(b,), schedule=sched[:, i], index_offset=i * b, seed=None, h=4, max_prob=1.0, max_len=3)
        for i in range(w)
    ]
    penv = ParallelEnv(w, make_env, create_env_kwargs=kwargs, mp_start_method="spawn")
    env = TransformedEnv(penv, HistoryWindow("observation", "hist_outer", window=6))
    try:
        check_env_specs(env)
        env.set_seed(0)
        r = env.rollout(steps, break_when_any_done=False)
        assert r.batch_size == torch.Size([w, b, steps])
        assert r["next", "done"].any() and not r["next", "done"].all()
        check_rollout_windows(r)  # windows made inside the workers
        check_rollout_windows(r, "hist_outer", "hist_outer_valid")  # window made on the (W, B) batch
        check_trailing(r["next", "hist_mask"], 3)
        check_rho(r, "hist_mask_rho", 1.0)
        # seed=None inside workers: distinct per worker, reproducible under env.set_seed
        assert not torch.equal(r["hist_mask_rho"][0, :, 0], r["hist_mask_rho"][1, :, 0])
        env.set_seed(0)
        r2 = env.rollout(steps, break_when_any_done=False)
        assert torch.equal(r2["hist_mask_rho"][..., 0, :], r["hist_mask_rho"][..., 0, :])
        assert torch.equal(r2["hist_mask"][..., 0, :], r["hist_mask"][..., 0, :])
    finally:
        env.close()
