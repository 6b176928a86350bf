"""DAgger collection: TeacherRelabel, label window, beta schedule, under Collector / MultiSyncCollector.

The env is the real G1TrackingEnv (2 worlds, short episodes so that resets happen), with a
noisy masked policy window, a clean teacher window and the label window. Student and teacher
are small stand-ins with the TemporalPolicy contract (module-level, so spawn workers can
unpickle them).
"""

from __future__ import annotations

import copy

import pytest
import torch
from helpers import LastLocScale, TinyTemporal
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import TransformedEnv, check_env_specs
from torchrl.modules import IndependentNormal, ProbabilisticActor
from torchrl.weight_update import SharedMemWeightSyncScheme

from robodreamer import keys
from robodreamer.collectors import (
    TEACHER_ACTION_WINDOW,
    TEACHER_ACTION_WINDOW_VALID,
    BetaSchedule,
    TeacherLabelHistory,
    TeacherRelabel,
    make_dagger_policy,
    make_dagger_transforms,
)
from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
from robodreamer.envs.mdp.terminations import TerminationConfig
from robodreamer.objectives import DistillationLoss, minibatch_update, total_loss

H, A, D_POL, D_TEACH = 6, 29, 154, 440
STUDENT_IN = [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK]
TEACHER_IN = [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID]


def make_actor(obs_dim, in_keys):
    backbone = TensorDictModule(
        TinyTemporal(obs_dim, A, D_POL, action_scale=0.1),
        in_keys=in_keys,
        out_keys=[keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS],
    )
    head = TensorDictModule(LastLocScale(A, 0.1), in_keys=[keys.ACTION_SEQUENCE], out_keys=[keys.LOC, keys.SCALE])
    return ProbabilisticActor(
        TensorDictSequential(backbone, head),
        in_keys=[keys.LOC, keys.SCALE],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


def make_modules(seed=0, real=False):
    """(student actor, teacher): stand-ins, or the project's TemporalPolicy builders (small Mamba)."""
    torch.manual_seed(seed)
    if not real:
        return make_actor(D_POL, STUDENT_IN), make_actor(D_TEACH, TEACHER_IN)
    from robodreamer.modules import TemporalPolicy, make_policy_module, make_ppo_actor

    small = dict(d_model=16, window=H, backbone_kwargs={"d_state": 4})
    student = make_ppo_actor(TemporalPolicy(D_POL, A, backbone="mamba", role="student", **small), in_keys=STUDENT_IN)
    teacher = make_policy_module(
        TemporalPolicy(D_TEACH, A, backbone="mamba", role="teacher", **small), in_keys=TEACHER_IN
    )
    return student, teacher


def make_env(num_envs=2, seed=0):
    """Module-level factory (picklable for spawned collector workers)."""
    cfg = G1TrackingConfig(
        num_envs=num_envs,
        seed=seed,
        num_threads=1,
        observation_noise=True,
        terminations=TerminationConfig(episode_length_s=0.16),  # 8 control steps: resets inside every batch
    )
    return TransformedEnv(G1TrackingEnv(cfg, "arm_wave"), make_dagger_transforms(H, max_prob=0.5, max_len=3))


# --------------------------------------------------------------------------------------
# checks on a collected batch [..., T]
# --------------------------------------------------------------------------------------
def teacher_net(teacher) -> nn.Module:
    """The network inside the teacher actor: (window, valid) -> (action sequence, prediction)."""
    return next(m for m in teacher.modules() if type(m).__name__ in ("TinyTemporal", "TemporalPolicy"))


def teacher_mean(teacher, window, valid) -> torch.Tensor:
    """The teacher's mean action by hand: its network's last-slot action on ``window``."""
    with torch.no_grad():
        return teacher_net(teacher)(window, valid)[0][..., -1, :]


def check_swap_rate(swap, beta):
    """The share of executed teacher actions is beta within 4 binomial standard deviations."""
    n = swap.numel()
    rate = swap.float().mean().item()
    assert abs(rate - beta) <= 4 * (beta * (1 - beta) / n) ** 0.5 + 1e-9, (rate, beta, n)


def check_batch(batch, student, teacher, beta):
    T = batch.shape[-1]
    assert batch.names[-1] == "time"  # what compute_advantages / GAE need
    label = batch[keys.TEACHER_ACTION]
    # label = the frozen teacher's mean on the clean teacher window, by hand
    clean = teacher_mean(teacher, batch[keys.TEACHER_WINDOW], batch[keys.TEACHER_WINDOW_VALID])
    torch.testing.assert_close(label, clean, atol=1e-6, rtol=1e-6)
    # ... and not its mean on the student's view: the noisy policy window with masked slots zeroed
    pol, mask = batch[keys.POLICY_WINDOW], batch[keys.POLICY_WINDOW_MASK]
    assert mask.any() and not torch.allclose(pol, batch[keys.TEACHER_WINDOW][..., :D_POL], atol=1e-3)
    noisy = torch.cat((pol * ~mask.unsqueeze(-1), batch[keys.TEACHER_WINDOW][..., D_POL:]), -1)
    assert not torch.allclose(teacher_mean(teacher, noisy, batch[keys.POLICY_WINDOW_VALID]), label, atol=1e-3)
    # executed action = label exactly where beta_mask, the student's own sample elsewhere
    swap = batch[keys.BETA_MASK]
    assert swap.shape == (*batch.shape, 1) and swap.dtype == torch.bool
    act = batch[keys.ACTION]
    assert torch.equal(act[swap.expand_as(act)], label[swap.expand_as(label)])
    assert (act != label).any(-1)[~swap.squeeze(-1)].all()
    check_swap_rate(swap, beta)
    # the student's stored outputs match a recomputation with the current weights
    with torch.no_grad():
        rec = student(batch.select(*STUDENT_IN).clone())
    assert torch.allclose(rec[keys.LOC], batch[keys.LOC], atol=1e-6)
    assert not torch.equal(batch[keys.LOC], label)  # the teacher did not overwrite the student's loc
    # label window: slot j = label of policy-window slot j, validity = policy-window validity
    win, valid = batch[TEACHER_ACTION_WINDOW], batch[TEACHER_ACTION_WINDOW_VALID]
    assert torch.equal(valid, batch[keys.POLICY_WINDOW_VALID])
    assert torch.equal(win[..., -1, :], label)
    assert torch.equal(win, torch.where(valid.unsqueeze(-1), win, torch.zeros_like(win)))
    for t in range(T):
        for j in range(H):
            s = t - (H - 1 - j)
            if s < 0:
                continue
            ok = valid[..., t, j]
            assert torch.equal(win[..., t, j, :][ok], label[..., s, :][ok])
    assert batch["next", keys.DONE].any(), "no reset inside the batch"


def perturb_(module, scale=0.5, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


# --------------------------------------------------------------------------------------
# unit tests
# --------------------------------------------------------------------------------------
def fake_td(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.POLICY_WINDOW: torch.randn(n, H, D_POL, generator=g),
            keys.POLICY_WINDOW_VALID: torch.ones(n, H, dtype=torch.bool),
            keys.POLICY_WINDOW_MASK: torch.zeros(n, H, dtype=torch.bool),
            keys.TEACHER_WINDOW: torch.randn(n, H, D_TEACH, generator=g),
            keys.TEACHER_WINDOW_VALID: torch.ones(n, H, dtype=torch.bool),
        },
        batch_size=[n],
    )


def test_teacher_relabel_unit():
    student, teacher = make_modules()
    teacher.train()
    teacher.requires_grad_(True)
    policy = make_dagger_policy(student, teacher, beta=0.0, seed=0)
    relabel = policy[-1]
    assert isinstance(relabel, TeacherRelabel)
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    policy.train()
    assert not teacher.training and student.training
    td = policy(fake_td())
    with torch.no_grad():
        exp = teacher(fake_td().select(*TEACHER_IN))[keys.LOC]
    assert torch.allclose(td[keys.TEACHER_ACTION], exp)
    assert not td[keys.BETA_MASK].any() and not torch.equal(td[keys.ACTION], td[keys.TEACHER_ACTION])
    assert not torch.allclose(td[keys.LOC], exp)  # the student's loc survives the teacher pass
    assert TEACHER_ACTION_WINDOW not in td.keys()  # auto: no label window in the input, none written
    relabel.beta = 1.0
    td = policy(fake_td())
    assert td[keys.BETA_MASK].all() and torch.equal(td[keys.ACTION], td[keys.TEACHER_ACTION])
    # beta = 0.5: a reproducible per-env mix
    relabel.beta = 0.5
    a = TeacherRelabel(teacher, 0.5, seed=3)(student(fake_td()))
    b = TeacherRelabel(teacher, 0.5, seed=3)(student(fake_td()))
    assert torch.equal(a[keys.BETA_MASK], b[keys.BETA_MASK])
    m = a[keys.BETA_MASK].squeeze(-1)
    assert 0 < m.sum() < m.numel()
    # the swap rate is beta, and the swapped rows are spread over the batch
    for beta in (0.2, 0.5, 0.9):
        big = TeacherRelabel(teacher, beta, seed=4)(student(fake_td(4000)))
        check_swap_rate(big[keys.BETA_MASK], beta)
    first, second = big[keys.BETA_MASK][:2000], big[keys.BETA_MASK][2000:]
    check_swap_rate(first, 0.9)
    check_swap_rate(second, 0.9)
    with pytest.raises(ValueError):
        relabel.beta = 1.5
    with pytest.raises(KeyError, match="TeacherLabelHistory"):
        TeacherRelabel(teacher, label_window=True)(student(fake_td()))


def test_label_window_advance():
    student, teacher = make_modules()
    relabel = TeacherRelabel(teacher)
    td = student(fake_td(4))
    win = torch.arange(4 * H * A, dtype=torch.float32).reshape(4, H, A)
    valid = torch.zeros(4, H, dtype=torch.bool)
    valid[:, -2:] = True
    td.set(TEACHER_ACTION_WINDOW, win)
    td.set(TEACHER_ACTION_WINDOW_VALID, valid)
    out = relabel(td)
    assert torch.equal(out[TEACHER_ACTION_WINDOW][:, :-1], win[:, 1:])
    assert torch.equal(out[TEACHER_ACTION_WINDOW][:, -1], out[keys.TEACHER_ACTION])
    assert out[TEACHER_ACTION_WINDOW_VALID][:, -3:].all() and not out[TEACHER_ACTION_WINDOW_VALID][:, :-3].any()


def test_beta_schedule():
    lin = BetaSchedule(1.0, 10, "linear")
    assert [lin.value(i) for i in (0, 5, 10, 20)] == [1.0, 0.5, 0.0, 0.0]
    exp = BetaSchedule(0.8, 10, "exponential")
    vals = [exp(i) for i in range(12)]
    assert vals[0] == 0.8 and all(x > y for x, y in zip(vals[:10], vals[1:10])) and vals[10] == vals[11] == 0.0
    assert vals[9] == pytest.approx(0.8 * 0.01**0.9)
    assert BetaSchedule(0.5, 3, "step").value(2) == 0.5 and BetaSchedule(0.5, 3, "step").value(3) == 0.0
    assert BetaSchedule(0.3, 3, "constant").value(100) == 0.3
    assert BetaSchedule(1.0, 4, "linear", beta_final=0.2).value(2) == pytest.approx(0.6)
    with pytest.raises(ValueError):
        BetaSchedule(1.2)


def test_env_specs_and_label_history_resets():
    env = make_env()
    try:
        assert isinstance(env.transform[-1], TeacherLabelHistory)
        check_env_specs(env)
        td = env.reset()
        assert td[TEACHER_ACTION_WINDOW].shape == (2, H, A) and not td[TEACHER_ACTION_WINDOW_VALID].any()
        student, teacher = make_modules()
        policy = make_dagger_policy(student, teacher)
        with torch.no_grad():
            for _ in range(3):
                _, td = env.step_and_maybe_reset(policy(td))
        win, valid = td[TEACHER_ACTION_WINDOW].clone(), td[TEACHER_ACTION_WINDOW_VALID].clone()
        assert valid.sum(-1).tolist() == [3, 3]  # carried: the labels of the 3 steps taken
        # partial reset: env 0 gets a cleared window, env 1 keeps its own
        td.set("_reset", torch.tensor([[True], [False]]))
        out = env.reset(td)
        assert not out[TEACHER_ACTION_WINDOW_VALID][0].any() and not out[TEACHER_ACTION_WINDOW][0].any()
        assert torch.equal(out[TEACHER_ACTION_WINDOW][1], win[1]) and torch.equal(
            out[TEACHER_ACTION_WINDOW_VALID][1], valid[1]
        )
    finally:
        env.close()


# --------------------------------------------------------------------------------------
# collectors
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("real", [False, True], ids=["stand-in", "temporal-policy"])
def test_collector_dagger(real):
    student, teacher = make_modules(real=real)
    policy = make_dagger_policy(student, teacher, beta=0.5, seed=0)
    env = make_env()
    col = Collector(env, policy, frames_per_batch=2 * 20, total_frames=-1, auto_register_policy_transforms=False)
    try:
        it = iter(col)
        b1 = next(it)
        assert b1.batch_size == (2, 20)
        check_batch(b1, student, teacher, 0.5)
        old = b1.select(*STUDENT_IN).clone()
        perturb_(student)
        col.update_policy_weights_()
        b2 = next(it)
        check_batch(b2, student, teacher, 0.5)
        # the distillation loss runs on the collected batch and trains the student
        loss = DistillationLoss(student)
        out = loss(b2.reshape(-1))
        total_loss(out).backward()
        assert torch.isfinite(out["loss_distill"]) and out["loss_distill"] > 0 and torch.isfinite(out["consistency"])
        net = next(m for m in student.modules() if hasattr(m, "obs_head"))
        assert net.action_head.weight.grad.abs().sum() > 0 and net.obs_head.weight.grad.abs().sum() > 0
        opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
        stats = minibatch_update(loss, opt, b2, epochs=3, minibatches=2, generator=torch.Generator().manual_seed(0))
        assert {"loss_distill", "loss_consistency", "loss", "grad_norm"} <= set(stats)
        with torch.no_grad():
            assert total_loss(loss(b2.reshape(-1))) < total_loss(out)
        with torch.no_grad():
            assert not torch.allclose(student(old)[keys.LOC], b1[keys.LOC], atol=1e-4)  # weights did change
    finally:
        col.shutdown()


def test_dagger_collector_stores_the_windows_once():
    """DaggerCollector's batches are a plain Collector's (same seeds, same values) without the
    ("next", window) copies, which the root windows hold again; the "next" entries the loss and
    the training log read stay, and the loss on both batches is the same."""
    from robodreamer.collectors.storage import DaggerCollector

    batches = {}
    for cls in (Collector, DaggerCollector):
        student, teacher = make_modules(real=True)
        policy = make_dagger_policy(student, teacher, beta=0.5, seed=0)
        col = cls(make_env(), policy, frames_per_batch=2 * 20, total_frames=-1, auto_register_policy_transforms=False)
        try:
            it = iter(col)
            batches[cls] = [next(it) for _ in range(2)]
        finally:
            col.shutdown()
    windows = [
        keys.POLICY_WINDOW,
        keys.POLICY_WINDOW_VALID,
        keys.POLICY_WINDOW_MASK,
        keys.TEACHER_WINDOW,
        keys.TEACHER_WINDOW_VALID,
        TEACHER_ACTION_WINDOW,
        TEACHER_ACTION_WINDOW_VALID,
    ]
    loss = DistillationLoss(student)
    for full, compact in zip(batches[Collector], batches[DaggerCollector]):
        stored = set(compact.keys(True, True))
        assert set(full.keys(True, True)) - stored == {("next", k) for k in windows}
        for key in stored:
            assert torch.equal(compact[key], full[key]), key
        for key in ("next", keys.TEACHER_OBS), ("next", keys.DONE), ("next", keys.REWARD), ("next", keys.METRICS):
            assert key in stored
        # the dropped copies: ("next", w) at t is the root w at t + 1 wherever t did not end an
        # episode; the label window's is the root one of the same step (the relabel advanced it)
        going_on = ~full["next", keys.DONE][:, :-1, 0]
        assert going_on.any() and not going_on.all()
        for w in windows[:5]:
            assert torch.equal(full["next", w][:, :-1][going_on], full[w][:, 1:][going_on]), w
        for w in windows[5:]:
            assert torch.equal(full["next", w], full[w]), w
        with torch.no_grad():
            torch.testing.assert_close(loss(compact.reshape(-1)), loss(full.reshape(-1)), rtol=0, atol=0)


def test_make_collector_checks_the_collector_class():
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.training.config import preset

    cfg = preset("student", "smoke", wandb="disabled")
    with pytest.raises(TypeError, match="subclass of torchrl.collectors.Collector"):
        make_collector(cfg, None, None, collector_class=dict)


@pytest.mark.slow
def test_multisync_collector_dagger():
    student, teacher = make_modules()
    policy = make_dagger_policy(student, teacher, beta=0.5)
    frozen = copy.deepcopy(student)
    # atomic shared-memory sync: workers see new weights only after update_policy_weights_()
    col = MultiSyncCollector(
        [make_env, make_env],
        policy,
        frames_per_batch=2 * 2 * 12,
        total_frames=-1,
        create_env_kwargs=[{"seed": 0}, {"seed": 1}],
        auto_register_policy_transforms=False,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    try:
        it = iter(col)
        b1 = next(it)
        assert b1.batch_size == (2, 2, 12)
        check_batch(b1, student, teacher, 0.5)
        perturb_(student)
        policy[-1].beta = 1.0
        b2 = next(it)  # no sync yet: the old weights and the old beta
        check_batch(b2, frozen, teacher, 0.5)
        # new student weights and beta = 1 reach the workers with update_policy_weights_()
        col.update_policy_weights_()
        b3 = next(it)
        check_batch(b3, student, teacher, 1.0)
        assert b3[keys.BETA_MASK].all()
    finally:
        col.shutdown()


def test_replay_of_batches_keeps_the_last_batches_and_what_the_loss_reads():
    """DAgger's aggregation: the replay holds copies of the last ``size`` batches (only the
    loss's inputs, in ring order), and the loss on a replayed batch equals the loss on it."""
    from robodreamer.training.student import ReplayOfBatches

    student, teacher = make_modules(real=True)
    policy = make_dagger_policy(student, teacher, beta=0.5, seed=0)
    col = Collector(make_env(), policy, frames_per_batch=2 * 10, total_frames=-1, auto_register_policy_transforms=False)
    try:
        it = iter(col)
        batches = [next(it).clone() for _ in range(3)]
    finally:
        col.shutdown()
    loss = DistillationLoss(student)
    assert ReplayOfBatches(loss.in_keys, 1).add(batches[0]) is batches[0]  # size 1: the batch itself
    replay = ReplayOfBatches(loss.in_keys, size=2)
    assert replay.add(batches[0]).batch_size == (20,)
    assert replay.add(batches[1]).batch_size == (40,)
    data = replay.add(batches[2])
    assert data.batch_size == (40,)  # the oldest batch overwritten: slot 0 holds the third, slot 1 the second
    flat = [b.reshape(-1) for b in batches]
    assert set(data.keys(True, True)) == set(loss.in_keys)  # only what the loss reads
    for key in loss.in_keys:
        assert torch.equal(data[:20][key], flat[2][key]) and torch.equal(data[20:][key], flat[1][key])
    with torch.no_grad():
        a, b = loss(data[:20]), loss(flat[2])
    for k in ("loss_distill", "loss_consistency"):
        assert torch.equal(a[k], b[k]) and a[k] > 0
    before = data[:20].get(keys.POLICY_WINDOW).clone()
    batches[2].get(keys.POLICY_WINDOW).add_(1.0)  # the replay holds copies
    assert torch.equal(replay.buffer[:20].get(keys.POLICY_WINDOW), before)
    with pytest.raises(ValueError, match="size >= 1"):
        ReplayOfBatches(loss.in_keys, 0)
    with pytest.raises(ValueError, match="holds batches of 20 samples, got 10"):
        replay.add(batches[0][:, :5])


def test_the_dagger_env_applies_the_delay_it_draws(one_thread):
    """``action_delay_substeps`` in a student config reaches its DAgger env: each env draws a
    delay in the range, and its executed PD targets lag the commanded ones by exactly that many
    5-ms substeps."""
    from robodreamer.assets import g1_constants as C
    from robodreamer.training.config import preset
    from robodreamer.training.student import make_student_env

    cfg = preset("student", "smoke", clip="stand", num_envs=32, action_delay_substeps=(1, 3))
    env = make_student_env(cfg, teacher_history=cfg.history)
    env.reset()
    base = env.base_env
    delay = base.delay.clone()
    assert set(delay.tolist()) == {1, 2, 3}  # 32 draws cover the range, and nothing outside it
    prev = base.prev_target.clone()
    targets = torch.from_numpy(base._pd_targets(torch.ones(32, 29))).float()  # (N, decimation 4, 29)
    commanded = (
        torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32)
        + torch.tensor(C.ACTION_SCALE, dtype=torch.float32)
        - base.encoder_bias
    )
    for i in range(32):
        d = int(delay[i])
        torch.testing.assert_close(targets[i, :d], prev[i].expand(d, 29))
        torch.testing.assert_close(targets[i, d:], commanded[i].expand(4 - d, 29))
    env.close()
