"""Objectives: consistency, PPO teacher loss + update loop + adaptive rate, distillation.

Stand-in modules follow the TemporalPolicy contract
``policy(window (..., L, D), valid (..., L), mask (..., L)) -> (actions (..., L, A), pred (..., L, P))``
with small sizes so that everything runs in a few seconds on the CPU.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from helpers import LastLocScale

from robodreamer import keys
from robodreamer.objectives import (
    ConsistencyLoss,
    DistillationLoss,
    KLAdaptiveLR,
    TEACHER_ACTION_WINDOW,
    TEACHER_ACTION_WINDOW_VALID,
    TeacherLoss,
    compute_advantages,
    consistency_loss,
    consistency_targets,
    gaussian_kl,
    policy_kl,
    ppo_update,
    total_loss,
)

D_TOK, P, A, D_PRIV, L = 12, 5, 3, 7, 4  # teacher token, prediction, action, privileged, window


# --------------------------------------------------------------------------------------
# stand-in modules
# --------------------------------------------------------------------------------------
class TinyTemporal(nn.Module):
    """Causal stand-in for TemporalPolicy: [M] substitution + GRU + two heads."""

    def __init__(self, obs_dim=D_TOK, act_dim=A, pred_dim=P, hidden=16):
        super().__init__()
        self.inp = nn.Linear(obs_dim, hidden)
        self.mask_token = nn.Parameter(torch.zeros(hidden))
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.action_head = nn.Linear(hidden, act_dim)
        self.obs_head = nn.Linear(hidden, pred_dim)
        self.calls = 0

    def forward(self, window, valid, mask=None):
        self.calls += 1
        lead, (n, d) = window.shape[:-2], window.shape[-2:]
        x = window.reshape(-1, n, d)
        v = valid.reshape(-1, n, 1).to(x.dtype)
        tok = self.inp(x)
        if mask is not None:
            m = mask.reshape(-1, n, 1)
            tok = torch.where(m, self.mask_token.expand_as(tok), self.inp(x * ~m))
        h, _ = self.gru(tok * v)
        return self.action_head(h).reshape(*lead, n, -1), self.obs_head(h).reshape(*lead, n, -1)


def make_actor(policy, in_keys=(keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID)):
    backbone = TensorDictModule(policy, in_keys=list(in_keys), out_keys=[keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS])
    head = TensorDictModule(LastLocScale(A, 0.5), in_keys=[keys.ACTION_SEQUENCE], out_keys=[keys.LOC, keys.SCALE])
    return ProbabilisticActor(
        TensorDictSequential(backbone, head),
        in_keys=[keys.LOC, keys.SCALE],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    ), backbone


def make_critic():
    net = nn.Sequential(nn.Linear(D_PRIV, 32), nn.Tanh(), nn.Linear(32, 1))
    return ValueOperator(net, in_keys=[keys.PRIVILEGED_OBS])


def trailing_valid(steps_since_reset: torch.Tensor, h: int) -> torch.Tensor:
    back = torch.arange(h - 1, -1, -1)
    return back <= steps_since_reset.unsqueeze(-1)


def make_batch(actor, B=8, T=6, seed=0):
    """Synthetic [B, T] PPO batch with windows, validity, dones and the actor's stored outputs."""
    g = torch.Generator().manual_seed(seed)
    since = torch.randint(0, L + 2, (B, T), generator=g)
    td = TensorDict(
        {
            keys.TEACHER_WINDOW: torch.randn(B, T, L, D_TOK, generator=g),
            keys.TEACHER_WINDOW_VALID: trailing_valid(since, L),
            keys.PRIVILEGED_OBS: torch.randn(B, T, D_PRIV, generator=g),
            "next": {
                keys.TEACHER_OBS: torch.randn(B, T, D_TOK, generator=g),
                keys.PRIVILEGED_OBS: torch.randn(B, T, D_PRIV, generator=g),
                keys.REWARD: torch.randn(B, T, 1, generator=g),
                keys.DONE: torch.rand(B, T, 1, generator=g) < 0.2,
            },
        },
        batch_size=[B, T],
        names=[None, "time"],
    )
    td["next", keys.TERMINATED] = td["next", keys.DONE].clone()
    with torch.no_grad():
        actor(td)
    return td


# --------------------------------------------------------------------------------------
# consistency
# --------------------------------------------------------------------------------------
def test_consistency_exact_value():
    win = torch.tensor([[[9.0, 9.0], [1.0, 2.0], [3.0, 5.0]]])  # (1, 3, 2), slot 0 before the episode
    valid = torch.tensor([[False, True, True]])
    pred = torch.tensor([[[7.0, 7.0], [2.0, 2.0], [0.0, 1.0]]])
    nxt = torch.tensor([[1.0, 3.0]])
    # position 0: slot 0 invalid -> ignored; position 1 -> slot 2 (3, 5); position 2 -> next (1, 3)
    e1 = ((2 - 3) ** 2 + (2 - 5) ** 2) / 2  # 5
    e2 = ((0 - 1) ** 2 + (1 - 3) ** 2) / 2  # 2.5
    got = consistency_loss(pred, win, valid, nxt, torch.tensor([[True]]))
    assert torch.isclose(got, torch.tensor((e1 + e2) / 2))
    got_sum = consistency_loss(pred, win, valid, nxt, torch.tensor([True]), feature_reduction="sum")
    assert torch.isclose(got_sum, torch.tensor((2 * e1 + 2 * e2) / 2))
    # done: the last position is dropped
    assert torch.isclose(consistency_loss(pred, win, valid, nxt, torch.tensor([[False]])), torch.tensor(e1))
    assert torch.isclose(consistency_loss(pred, win, valid, None), torch.tensor(e1))


def test_consistency_ignores_cross_episode_targets():
    g = torch.Generator().manual_seed(1)
    B, h, D = 5, 6, 4
    since = torch.tensor([0, 1, 2, 4, 9])
    valid = trailing_valid(since, h)
    win = torch.randn(B, h, D, generator=g)
    pred = torch.randn(B, h, D, generator=g)
    nxt = torch.randn(B, D, generator=g)
    not_done = torch.tensor([True, False, True, False, True]).unsqueeze(-1)
    base = consistency_loss(pred, win, valid, nxt, not_done)
    # the first valid slot of each episode is the target of the position before the
    # reset only: changing it (or anything before the episode start) changes nothing
    win2 = win.clone()
    for b in range(B):
        first = h - 1 - min(int(since[b]), h - 1)
        win2[b, : first + 1] += 100.0 if first > 0 else 0.0  # slots <= first valid slot, when the episode starts inside
    assert torch.equal(consistency_loss(pred, win2, valid, nxt, not_done), base)
    # the next observation of done steps belongs to another episode
    nxt2 = torch.where(not_done, nxt, nxt + 100.0)
    assert torch.equal(consistency_loss(pred, win, valid, nxt2, not_done), base)
    # sanity: a target inside the episode does count
    nxt3 = torch.where(not_done, nxt + 1.0, nxt)
    assert not torch.equal(consistency_loss(pred, win, valid, nxt3, not_done), base)
    # predictions at ignored positions do not matter either
    _, weight = consistency_targets(win, valid, nxt, not_done)
    pred2 = torch.where(weight.unsqueeze(-1), pred, torch.full_like(pred, float("nan")))
    assert torch.equal(consistency_loss(pred2, win, valid, nxt, not_done), base)


def test_consistency_zero_when_perfect_and_alignment():
    g = torch.Generator().manual_seed(2)
    B, h, D = 4, 7, 9
    valid = trailing_valid(torch.tensor([0, 2, 5, 20]), h)
    win = torch.randn(B, h, D, generator=g)
    nxt = torch.randn(B, D, generator=g)
    targets, weight = consistency_targets(win, valid, nxt, length=5, dim=3)
    assert targets.shape == (B, 5, 3) and weight.shape == (B, 5)
    # trailing 5 slots, first 3 features; the last position's target is next_obs
    assert torch.equal(targets[:, :-1], win[:, -4:, :3]) and torch.equal(targets[:, -1], nxt[:, :3])
    assert torch.equal(weight[:, :-1], valid[:, -5:-1] & valid[:, -4:]) and weight[:, -1].all()
    pred = targets.clone().requires_grad_(True)
    loss = consistency_loss(pred, win, valid, nxt)
    assert loss.item() == 0.0
    # nothing known: zero, still differentiable
    none = consistency_loss(pred, win, torch.zeros_like(valid), None)
    none.backward()
    assert none.item() == 0.0 and torch.equal(pred.grad, torch.zeros_like(pred))


def test_consistency_loss_module():
    policy = TinyTemporal()
    module = TensorDictModule(policy, [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID], [keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS])
    actor, _ = make_actor(TinyTemporal())
    td = make_batch(actor).reshape(-1)
    loss = ConsistencyLoss(module, coeff=2.0)
    out = loss(td)
    assert set(out.keys()) == {"loss_consistency", "consistency"}
    pred = module(td.clone(False))[keys.PRED_NEXT_OBS]
    expected = consistency_loss(
        pred, td[keys.TEACHER_WINDOW], td[keys.TEACHER_WINDOW_VALID], td["next", keys.TEACHER_OBS], ~td["next", keys.DONE]
    )
    assert torch.allclose(out["consistency"], expected) and torch.allclose(out["loss_consistency"], 2 * expected)
    out["loss_consistency"].backward()
    assert policy.obs_head.weight.grad.abs().sum() > 0
    # without the "next" entries: the last position must be switched off explicitly
    with pytest.raises(KeyError):
        loss(td.exclude("next"))
    assert torch.isfinite(ConsistencyLoss(module, use_last_position=False)(td.exclude("next"))["consistency"])
    # without a module the stored prediction is used
    assert torch.allclose(ConsistencyLoss()(td)["consistency"], consistency_loss(
        td[keys.PRED_NEXT_OBS], td[keys.TEACHER_WINDOW], td[keys.TEACHER_WINDOW_VALID],
        td["next", keys.TEACHER_OBS], ~td["next", keys.DONE]))


# --------------------------------------------------------------------------------------
# KL and adaptive learning rate
# --------------------------------------------------------------------------------------
def test_gaussian_kl_matches_torch():
    g = torch.Generator().manual_seed(3)
    m0, m1 = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
    s0, s1 = torch.rand(6, 4, generator=g) + 0.1, torch.rand(6, 4, generator=g) + 0.1
    ref = torch.distributions.kl_divergence(
        torch.distributions.Independent(torch.distributions.Normal(m0, s0), 1),
        torch.distributions.Independent(torch.distributions.Normal(m1, s1), 1),
    )
    got = gaussian_kl(m0, s0, m1, s1)
    assert got.shape == (6,) and torch.allclose(got, ref, atol=1e-6)
    assert torch.allclose(gaussian_kl(m0, s0, m0, s0), torch.zeros(6), atol=1e-7)


def test_kl_adaptive_lr_rule():
    p = nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([{"params": [p]}, {"params": [nn.Parameter(torch.zeros(1))], "lr": 5.0}], lr=1e-3)
    sched = KLAdaptiveLR(opt)
    assert all(g["lr"] == 1e-3 for g in opt.param_groups)
    assert sched.step(0.03) == pytest.approx(1e-3 / 1.5)  # > 2 * 0.01
    assert sched.step(0.02) == pytest.approx(1e-3 / 1.5)  # not strictly above
    assert sched.step(0.004) == pytest.approx(1e-3)  # < 0.005
    assert sched.step(0.0) == pytest.approx(1e-3)  # rsl_rl: only for 0 < kl
    assert sched.step(float("nan")) == pytest.approx(1e-3)
    assert sched.step(0.01) == pytest.approx(1e-3)
    for _ in range(40):
        sched.step(1.0)
    assert sched.lr == 1e-5
    for _ in range(40):
        sched.step(1e-6)
    assert sched.lr == 1e-2 and all(g["lr"] == 1e-2 for g in opt.param_groups)
    sched.load_state_dict({"lr": 3e-4})
    assert opt.param_groups[1]["lr"] == 3e-4


# --------------------------------------------------------------------------------------
# PPO
# --------------------------------------------------------------------------------------
def make_teacher_loss(**kw):
    torch.manual_seed(0)
    policy = TinyTemporal()
    actor, backbone = make_actor(policy)
    critic = make_critic()
    return TeacherLoss(actor, critic, **kw), actor, critic, policy, backbone


def test_teacher_loss_terms_and_shapes():
    loss, actor, critic, policy, _ = make_teacher_loss(entropy_coeff=0.005)
    batch = make_batch(actor)
    assert batch[keys.ACTION_LOG_PROB].shape == (8, 6)
    compute_advantages(loss, batch)
    adv = batch["advantage"]
    assert abs(adv.mean().item()) < 1e-5 and abs(adv.std().item() - 1) < 1e-4
    assert batch[keys.STATE_VALUE].shape == (8, 6, 1)
    flat = batch.reshape(-1)
    log_prob, _, _ = loss._get_cur_log_prob(flat)
    assert log_prob.shape == (48,)
    out = loss(flat)
    for k in ("loss_objective", "loss_critic", "loss_entropy", "loss_consistency", "consistency", "entropy"):
        assert k in out.keys() and out[k].shape == ()
    assert torch.allclose(out["loss_entropy"], -0.005 * out["entropy"])
    # collected and recomputed log-probs agree (ratio 1 before any update)
    assert torch.allclose(log_prob, flat[keys.ACTION_LOG_PROB], atol=1e-5)
    assert out["mean_ratio"].item() == pytest.approx(1.0, abs=1e-5)
    # the consistency term is L_cons on this forward's prediction
    pred = make_actor(policy)[1](flat.clone(False))[keys.PRED_NEXT_OBS]
    exp = consistency_loss(pred, flat[keys.TEACHER_WINDOW], flat[keys.TEACHER_WINDOW_VALID],
                           flat["next", keys.TEACHER_OBS], ~flat["next", keys.DONE])
    assert torch.allclose(out["loss_consistency"], exp, atol=1e-6)
    total = total_loss(out)
    assert torch.allclose(total, sum(out[k] for k in out.keys() if k.startswith("loss_")))


def test_consistency_gradient_and_single_backbone_pass():
    loss, actor, critic, policy, backbone = make_teacher_loss()
    batch = compute_advantages(loss, make_batch(actor))
    flat = batch.reshape(-1)
    policy.calls = 0
    out = loss(flat)
    assert policy.calls == 1  # the prediction came from PPO's own actor pass
    out["loss_consistency"].backward(retain_graph=True)
    assert policy.obs_head.weight.grad.abs().sum() > 0 and policy.gru.weight_hh_l0.grad.abs().sum() > 0
    assert policy.action_head.weight.grad is None  # consistency does not touch the action head
    ids = {id(p) for p in loss.parameters()}
    assert id(policy.obs_head.weight) in ids and id(policy.mask_token) in ids
    # the PPO terms do not reach the prediction head
    loss.zero_grad(set_to_none=True)
    (out["loss_objective"] + out["loss_entropy"]).backward()
    assert policy.obs_head.weight.grad is None or policy.obs_head.weight.grad.abs().sum() == 0
    # the explicit recomputation path gives the same value
    other = TeacherLoss(actor, critic, consistency_module=backbone, share_actor_forward=False)
    policy.calls = 0
    out2 = other(flat)
    assert policy.calls == 2 and torch.allclose(out2["loss_consistency"], out["loss_consistency"].detach(), atol=1e-6)
    # lambda = 0: no term
    assert TeacherLoss(actor, critic, lambda_cons=0.0)(flat)["loss_consistency"].item() == 0.0


def test_compute_advantages_before_flattening():
    loss, actor, *_ = make_teacher_loss(advantage_normalization="none")
    batch = make_batch(actor)
    compute_advantages(loss, batch)
    # one env at a time gives the same: the recursion runs along time, per env
    for b in range(2):
        row = batch[b].exclude("advantage", "value_target").clone()
        row.names = ["time"]
        compute_advantages(loss, row)
        assert torch.allclose(row["advantage"], batch["advantage"][b], atol=1e-6)
    with pytest.raises(ValueError, match="unflattened"):
        compute_advantages(loss, batch.reshape(-1))
    with pytest.raises(KeyError, match="compute_advantages"):
        ppo_update(loss, torch.optim.Adam(loss.parameters()), make_batch(actor))


def test_ppo_update_decreases_total_loss():
    loss, actor, *_ = make_teacher_loss()
    batch = compute_advantages(loss, make_batch(actor, B=16, T=8))
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    sched = KLAdaptiveLR(opt, desired_kl=0.01)

    def full_loss():
        with torch.no_grad():
            return total_loss(loss(batch.reshape(-1))).item()

    before = full_loss()
    assert policy_kl(loss, batch) == pytest.approx(0.0, abs=1e-10)
    g = torch.Generator().manual_seed(0)
    stats = ppo_update(loss, opt, batch, epochs=5, minibatches=4, max_grad_norm=1.0, lr_schedule=sched, generator=g)
    after = full_loss()
    assert after < before
    for k in ("loss_objective", "loss_critic", "loss_entropy", "loss_consistency", "loss", "grad_norm", "kl", "lr", "lr_next"):
        assert k in stats
    assert stats["kl"] > 0 and stats["lr"] == 3e-3
    assert stats["kl"] == pytest.approx(policy_kl(loss, batch), rel=1e-5)
    assert stats["lr_next"] == sched.lr == opt.param_groups[0]["lr"]
    expected = 3e-3 / 1.5 if stats["kl"] > 0.02 else (3e-3 * 1.5 if stats["kl"] < 0.005 else 3e-3)
    assert stats["lr_next"] == pytest.approx(expected)


# --------------------------------------------------------------------------------------
# distillation
# --------------------------------------------------------------------------------------
class Replay(nn.Module):
    """Student whose per-position actions are a fixed function of its window (for exact checks)."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(()))

    def forward(self, window, valid, mask):
        actions = self.w * window[..., :A]
        return actions, window[..., :P] * 0.0


def distill_batch(B=5, h=L, seed=4):
    g = torch.Generator().manual_seed(seed)
    since = torch.tensor([0, 1, 3, 6, 2])[:B]
    win = torch.randn(B, h, D_TOK, generator=g)
    valid = trailing_valid(since, h)
    return TensorDict(
        {
            keys.POLICY_WINDOW: win,
            keys.POLICY_WINDOW_VALID: valid,
            keys.POLICY_WINDOW_MASK: torch.zeros(B, h, dtype=torch.bool).index_fill_(1, torch.tensor([h - 1]), True),
            TEACHER_ACTION_WINDOW: win[..., :A].clone(),
            TEACHER_ACTION_WINDOW_VALID: valid.clone(),
            keys.TEACHER_ACTION: win[:, -1, :A].clone(),
            keys.TEACHER_WINDOW: torch.randn(B, h, D_TOK, generator=g),
            keys.TEACHER_WINDOW_VALID: valid.clone(),
            "next": {keys.TEACHER_OBS: torch.randn(B, D_TOK, generator=g), keys.DONE: torch.zeros(B, 1, dtype=torch.bool)},
        },
        batch_size=[B],
    )


def replay_student():
    return TensorDictModule(
        Replay(), [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK],
        [keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS],
    )


def test_distillation_zero_when_student_equals_teacher():
    td = distill_batch()
    student = replay_student()
    out = DistillationLoss(student, lambda_cons=0.0)(td)
    assert out["loss_distill"].item() == 0.0 and out["loss_consistency"].item() == 0.0
    assert DistillationLoss(student, positions="last", lambda_cons=0.0)(td)["loss_distill"].item() == 0.0
    # labels at invalid slots (before the episode start) are ignored
    td2 = td.clone()
    td2[TEACHER_ACTION_WINDOW] = torch.where(td[TEACHER_ACTION_WINDOW_VALID].unsqueeze(-1), td[TEACHER_ACTION_WINDOW], 1e3)
    assert DistillationLoss(student, lambda_cons=0.0)(td2)["loss_distill"].item() == 0.0
    # ... but a valid (even masked) slot is supervised: exact value
    td3 = td.clone()
    td3[TEACHER_ACTION_WINDOW][:, -1] += 2.0  # the masked, always valid last slot: error 4 per dim
    n_valid = td[TEACHER_ACTION_WINDOW_VALID].sum().item()
    got = DistillationLoss(student, lambda_cons=0.0)(td3)["loss_distill"].item()
    assert got == pytest.approx(4.0 * td.batch_size[0] / n_valid)
    td3[keys.TEACHER_ACTION] += 2.0
    assert DistillationLoss(student, positions="last", lambda_cons=0.0)(td3)["loss_distill"].item() == pytest.approx(4.0)


def test_distillation_consistency_and_gradients():
    torch.manual_seed(0)
    policy = TinyTemporal()
    student = TensorDictModule(
        policy, [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK],
        [keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS],
    )
    td = distill_batch()
    loss = DistillationLoss(student, lambda_cons=0.5)
    out = loss(td)
    assert out["loss_distill"].item() > 0
    pred = student(td.clone(False))[keys.PRED_NEXT_OBS]
    exp = consistency_loss(pred, td[keys.TEACHER_WINDOW], td[keys.TEACHER_WINDOW_VALID], td["next", keys.TEACHER_OBS],
                           ~td["next", keys.DONE])
    assert torch.allclose(out["consistency"], exp) and torch.allclose(out["loss_consistency"], 0.5 * exp)
    total_loss(out).backward()
    assert policy.action_head.weight.grad.abs().sum() > 0 and policy.obs_head.weight.grad.abs().sum() > 0
    assert policy.mask_token.grad.abs().sum() > 0  # the masked last slot is supervised
    with pytest.raises(KeyError, match="positions='last'"):
        loss(td.exclude(TEACHER_ACTION_WINDOW))


# --------------------------------------------------------------------------------------
# with the project's TemporalPolicy / critic builders
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", ["mamba", "gru"])
def test_teacher_loss_with_temporal_policy(backbone):
    from robodreamer.modules import TemporalPolicy, make_critic, make_ppo_actor

    torch.manual_seed(0)
    extra = {"backbone_kwargs": {"d_state": 4}} if backbone == "mamba" else {}
    policy = TemporalPolicy(obs_dim=D_TOK, action_dim=A, backbone=backbone, role="teacher", d_model=16,
                            pred_obs_dim=P, window=L, **extra)
    actor = make_ppo_actor(policy, in_keys=[keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID])
    critic = make_critic(privileged_dim=D_PRIV, policy_dim=0, hidden=(32,))
    loss = TeacherLoss(actor, critic, consistency=ConsistencyLoss(target_transform=lambda x: 0.5 * x))
    batch = compute_advantages(loss, make_batch(actor, B=16, T=8))
    flat = batch.reshape(-1)
    calls = []
    hook = policy.backbone.register_forward_hook(lambda *a: calls.append(1))
    out = loss(flat)
    hook.remove()
    assert len(calls) == 1
    assert loss._get_cur_log_prob(flat)[0].shape == (128,)
    assert torch.allclose(loss._get_cur_log_prob(flat)[0], flat[keys.ACTION_LOG_PROB], atol=1e-5)
    with torch.no_grad():
        pred = policy(flat[keys.TEACHER_WINDOW], flat[keys.TEACHER_WINDOW_VALID])[1]
    exp = consistency_loss(pred, 0.5 * flat[keys.TEACHER_WINDOW], flat[keys.TEACHER_WINDOW_VALID],
                           0.5 * flat["next", keys.TEACHER_OBS], ~flat["next", keys.DONE])
    assert torch.allclose(out["consistency"], exp, atol=1e-6)
    out["loss_consistency"].backward()
    assert policy.obs_head.weight.grad.abs().sum() > 0 and policy.token_proj.weight.grad.abs().sum() > 0
    loss.zero_grad(set_to_none=True)

    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    with torch.no_grad():
        before = total_loss(loss(flat)).item()
    stats = ppo_update(loss, opt, batch, lr_schedule=KLAdaptiveLR(opt), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        after = total_loss(loss(flat)).item()
    assert after < before and stats["kl"] > 0
