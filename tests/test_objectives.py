"""Objectives: consistency, PPO teacher loss + update loop + adaptive rate, distillation.

Stand-in modules follow the TemporalPolicy contract
``policy(window (..., L, D), valid (..., L), mask (..., L)) -> (actions (..., L, A), pred (..., L, P))``
with small sizes so that everything runs in a few seconds on the CPU.
"""

from __future__ import annotations

import pytest
import torch
from helpers import LastLocScale, TinyTemporal
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from robodreamer import keys
from robodreamer.objectives import (
    TEACHER_ACTION_WINDOW,
    TEACHER_ACTION_WINDOW_VALID,
    ConsistencyLoss,
    DistillationLoss,
    KLAdaptiveLR,
    TeacherLoss,
    compute_advantages,
    consistency_loss,
    consistency_targets,
    gaussian_kl,
    minibatch_update,
    policy_kl,
    ppo_update,
    total_loss,
)

D_TOK, P, A, D_PRIV, L = 12, 5, 3, 7, 4  # teacher token, prediction, action, privileged, window


# --------------------------------------------------------------------------------------
# stand-in modules
# --------------------------------------------------------------------------------------
def tiny_temporal() -> TinyTemporal:
    """The causal stand-in at this file's sizes (teacher tokens in, A actions and P predictions out)."""
    return TinyTemporal(D_TOK, A, P)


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
    policy = tiny_temporal()
    module = TensorDictModule(
        policy, [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID], [keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS]
    )
    actor, _ = make_actor(tiny_temporal())
    td = make_batch(actor).reshape(-1)
    loss = ConsistencyLoss(module, coeff=2.0)
    out = loss(td)
    assert set(out.keys()) == {"loss_consistency", "consistency"}
    pred = module(td.clone(False))[keys.PRED_NEXT_OBS]
    expected = consistency_loss(
        pred,
        td[keys.TEACHER_WINDOW],
        td[keys.TEACHER_WINDOW_VALID],
        td["next", keys.TEACHER_OBS],
        ~td["next", keys.DONE],
    )
    assert torch.allclose(out["consistency"], expected) and torch.allclose(out["loss_consistency"], 2 * expected)
    out["loss_consistency"].backward()
    assert policy.obs_head.weight.grad.abs().sum() > 0
    # without the "next" entries: the last position must be switched off explicitly
    with pytest.raises(KeyError):
        loss(td.exclude("next"))
    assert torch.isfinite(ConsistencyLoss(module, use_last_position=False)(td.exclude("next"))["consistency"])
    # without a module the stored prediction is used
    assert torch.allclose(
        ConsistencyLoss()(td)["consistency"],
        consistency_loss(
            td[keys.PRED_NEXT_OBS],
            td[keys.TEACHER_WINDOW],
            td[keys.TEACHER_WINDOW_VALID],
            td["next", keys.TEACHER_OBS],
            ~td["next", keys.DONE],
        ),
    )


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
    policy = tiny_temporal()
    actor, backbone = make_actor(policy)
    critic = make_critic()
    return TeacherLoss(actor, critic, **kw), actor, critic, policy, backbone


def test_teacher_loss_terms_and_shapes():
    loss, actor, critic, policy, _ = make_teacher_loss(entropy_coeff=0.005)
    batch = make_batch(actor)
    assert batch[keys.ACTION_LOG_PROB].shape == (8, 6)
    raw = compute_advantages(loss, batch.clone(), normalize=False)["advantage"]
    compute_advantages(loss, batch)
    adv = batch["advantage"]
    assert abs(adv.mean().item()) < 1e-5 and abs(adv.std().item() - 1) < 1e-4
    # normalisation is the affine map of the raw GAE (checked by hand in test_gae_time_out_...)
    torch.testing.assert_close(adv, (raw - raw.mean()) / raw.std(), atol=1e-5, rtol=1e-5)
    assert raw.std() > 0.1 and not torch.allclose(adv, raw, atol=1e-2)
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
    exp = consistency_loss(
        pred,
        flat[keys.TEACHER_WINDOW],
        flat[keys.TEACHER_WINDOW_VALID],
        flat["next", keys.TEACHER_OBS],
        ~flat["next", keys.DONE],
    )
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
    # lambda = 0: no term; lambda_cons set later is the consistency module's coefficient
    assert TeacherLoss(actor, critic, lambda_cons=0.0)(flat)["loss_consistency"].item() == 0.0
    loss.lambda_cons = 3.0
    assert loss.consistency.coeff == 3.0
    torch.testing.assert_close(loss(flat)["loss_consistency"], 3.0 * out["consistency"], atol=1e-6, rtol=1e-5)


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
    for k in (
        "loss_objective",
        "loss_critic",
        "loss_entropy",
        "loss_consistency",
        "loss",
        "grad_norm",
        "kl",
        "lr",
        "lr_next",
    ):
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
            "next": {
                keys.TEACHER_OBS: torch.randn(B, D_TOK, generator=g),
                keys.DONE: torch.zeros(B, 1, dtype=torch.bool),
            },
        },
        batch_size=[B],
    )


def replay_student():
    return TensorDictModule(
        Replay(),
        [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK],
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
    td2[TEACHER_ACTION_WINDOW] = torch.where(
        td[TEACHER_ACTION_WINDOW_VALID].unsqueeze(-1), td[TEACHER_ACTION_WINDOW], 1e3
    )
    assert DistillationLoss(student, lambda_cons=0.0)(td2)["loss_distill"].item() == 0.0
    # ... but a valid (even masked) slot is supervised: exact value
    td3 = td.clone()
    td3[TEACHER_ACTION_WINDOW][:, -1] += 2.0  # the masked, always valid last slot: error 4 per dim
    n_valid = td[TEACHER_ACTION_WINDOW_VALID].sum().item()
    got = DistillationLoss(student, lambda_cons=0.0)(td3)["loss_distill"].item()
    assert got == pytest.approx(4.0 * td.batch_size[0] / n_valid)
    td3[keys.TEACHER_ACTION] += 2.0
    assert DistillationLoss(student, positions="last", lambda_cons=0.0)(td3)["loss_distill"].item() == pytest.approx(
        4.0
    )


def test_distillation_consistency_and_gradients():
    torch.manual_seed(0)
    policy = tiny_temporal()
    student = TensorDictModule(
        policy,
        [keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK],
        [keys.ACTION_SEQUENCE, keys.PRED_NEXT_OBS],
    )
    td = distill_batch()
    loss = DistillationLoss(student, lambda_cons=0.5)
    out = loss(td)
    assert out["loss_distill"].item() > 0
    pred = student(td.clone(False))[keys.PRED_NEXT_OBS]
    exp = consistency_loss(
        pred,
        td[keys.TEACHER_WINDOW],
        td[keys.TEACHER_WINDOW_VALID],
        td["next", keys.TEACHER_OBS],
        ~td["next", keys.DONE],
    )
    assert torch.allclose(out["consistency"], exp) and torch.allclose(out["loss_consistency"], 0.5 * exp)
    # lambda_cons is the consistency module's coefficient: setting it rescales the term
    assert loss.lambda_cons == 0.5 == loss.consistency.coeff
    loss.lambda_cons = 2
    assert loss.consistency.coeff == 2.0 and isinstance(loss.lambda_cons, float)
    with torch.no_grad():
        torch.testing.assert_close(loss(td.clone())["loss_consistency"], 2.0 * exp)
    loss.lambda_cons = 0.5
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
    policy = TemporalPolicy(
        obs_dim=D_TOK, action_dim=A, backbone=backbone, role="teacher", d_model=16, pred_obs_dim=P, window=L, **extra
    )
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
    exp = consistency_loss(
        pred,
        0.5 * flat[keys.TEACHER_WINDOW],
        flat[keys.TEACHER_WINDOW_VALID],
        0.5 * flat["next", keys.TEACHER_OBS],
        ~flat["next", keys.DONE],
    )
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


# --------------------------------------------------------------------------------------
# exact values by hand: GAE time-out vs termination, clipped surrogate, KL-adaptive rate
# --------------------------------------------------------------------------------------
def first_feature_critic():
    """Critic whose value is the first privileged feature: V(s) = s[0] (weights set by hand)."""
    net = nn.Linear(D_PRIV, 1)
    with torch.no_grad():
        net.weight.zero_()
        net.weight[0, 0] = 1.0
        net.bias.zero_()
    return ValueOperator(net, in_keys=[keys.PRIVILEGED_OBS])


def three_step_batch(last_terminated: bool):
    """[1, 3] batch, V(s_t) = 1, 2, 3, V(s'_t) = 2, 3, 5, rewards 0.5, -1, 2; the last step ends
    the episode, by a time-out (truncated) or by a termination."""
    obs = torch.zeros(1, 3, D_PRIV)
    obs[0, :, 0] = torch.tensor([1.0, 2.0, 3.0])
    nxt = torch.zeros(1, 3, D_PRIV)
    nxt[0, :, 0] = torch.tensor([2.0, 3.0, 5.0])
    done = torch.tensor([False, False, True]).reshape(1, 3, 1)
    ended_by = done if last_terminated else torch.zeros_like(done)
    return TensorDict(
        {
            keys.PRIVILEGED_OBS: obs,
            "next": {
                keys.PRIVILEGED_OBS: nxt,
                keys.REWARD: torch.tensor([0.5, -1.0, 2.0]).reshape(1, 3, 1),
                keys.DONE: done.clone(),
                keys.TERMINATED: ended_by.clone(),
                keys.TRUNCATED: done & ~ended_by,
            },
        },
        batch_size=[1, 3],
        names=[None, "time"],
    )


def test_gae_time_out_bootstraps_and_termination_does_not():
    actor, _ = make_actor(tiny_temporal())
    gamma, lmbda = 0.9, 0.8
    loss = TeacherLoss(actor, first_feature_critic(), gamma=gamma, lmbda=lmbda, advantage_normalization="none")
    timeout = compute_advantages(loss, three_step_batch(last_terminated=False), normalize=False)
    term = compute_advantages(loss, three_step_batch(last_terminated=True), normalize=False)
    assert torch.allclose(timeout[keys.STATE_VALUE].flatten(), torch.tensor([1.0, 2.0, 3.0]))
    # deltas: d0 = 0.5 + 0.9 * 2 - 1 = 1.3, d1 = -1 + 0.9 * 3 - 2 = -0.3,
    #   time-out:    d2 = 2 + 0.9 * 5 - 3 = 3.5 (bootstrapped with V(s'_2) = 5)
    #   termination: d2 = 2 - 3 = -1
    # A2 = d2, A1 = d1 + 0.72 * A2, A0 = d0 + 0.72 * A1 (gamma * lambda = 0.72)
    adv_timeout = torch.tensor([1.3 + 0.72 * (-0.3 + 0.72 * 3.5), -0.3 + 0.72 * 3.5, 3.5])  # 2.8984, 2.22, 3.5
    adv_term = torch.tensor([1.3 + 0.72 * (-0.3 - 0.72), -0.3 - 0.72, -1.0])  # 0.5656, -1.02, -1
    assert torch.allclose(timeout["advantage"].flatten(), torch.tensor([2.8984, 2.22, 3.5]), atol=1e-5)
    assert torch.allclose(timeout["advantage"].flatten(), adv_timeout, atol=1e-5)
    assert torch.allclose(term["advantage"].flatten(), torch.tensor([0.5656, -1.02, -1.0]), atol=1e-5)
    assert torch.allclose(term["advantage"].flatten(), adv_term, atol=1e-5)
    # value target = advantage + V(s_t) (V = 1, 2, 3)
    assert torch.allclose(timeout["value_target"].flatten(), torch.tensor([3.8984, 4.22, 6.5]), atol=1e-5)
    assert torch.allclose(term["value_target"].flatten(), torch.tensor([1.5656, 0.98, 2.0]), atol=1e-5)
    # the two differ by the bootstrapped term gamma * V(s'_2) = 4.5, discounted by (gamma lambda)^k
    diff = (timeout["advantage"] - term["advantage"]).flatten()
    assert torch.allclose(diff, 4.5 * torch.tensor([0.72**2, 0.72, 1.0]), atol=1e-5)
    assert torch.allclose((timeout["value_target"] - term["value_target"]).flatten(), diff, atol=1e-6)


def test_clipped_surrogate_by_hand():
    # actor: N(loc = last slot of the input sequence, scale = 1), one action dim
    head = TensorDictModule(LastLocScale(1, 1.0), in_keys=[keys.ACTION_SEQUENCE], out_keys=[keys.LOC, keys.SCALE])
    actor = ProbabilisticActor(
        head, in_keys=[keys.LOC, keys.SCALE], distribution_class=IndependentNormal, return_log_prob=True
    )
    loss = TeacherLoss(
        actor, make_critic(), lambda_cons=0.0, entropy_coeff=0.0, clip_epsilon=0.2, advantage_normalization="none"
    )
    c = 0.5 * torch.log(torch.tensor(2 * torch.pi)).item()
    # sample 0: a = 1, loc = 0 -> log p = -0.5 - c; sample 1: a = 0, loc = 0 -> log p = -c
    # stored log-probs make the ratios r = 1.5 and 1.1
    new_lp = torch.tensor([-0.5 - c, -c])
    old_lp = new_lp - torch.log(torch.tensor([1.5, 1.1]))
    batch = TensorDict(
        {
            keys.ACTION_SEQUENCE: torch.zeros(2, 2, 1),
            keys.ACTION: torch.tensor([[1.0], [0.0]]),
            keys.ACTION_LOG_PROB: old_lp,
            keys.LOC: torch.zeros(2, 1),
            keys.SCALE: torch.ones(2, 1),
            keys.PRIVILEGED_OBS: torch.zeros(2, D_PRIV),
            "advantage": torch.tensor([[1.0], [-0.5]]),
            "value_target": torch.zeros(2, 1),
            keys.STATE_VALUE: torch.zeros(2, 1),
        },
        batch_size=[2],
    )
    out = loss(batch)
    # sample 0: min(1.5 * 1, clip(1.5, 0.8, 1.2) * 1) = 1.2 (clipped)
    # sample 1: min(1.1 * -0.5, 1.1 * -0.5) = -0.55 (inside the clip range)
    assert out["loss_objective"].item() == pytest.approx(-(1.2 - 0.55) / 2, abs=1e-5)  # -0.325
    assert "loss_entropy" not in out.keys() and out["loss_consistency"].item() == 0.0
    # a looser clip leaves sample 0 unclipped: -(1.5 - 0.55) / 2
    loose = TeacherLoss(
        actor, make_critic(), lambda_cons=0.0, entropy_coeff=0.0, clip_epsilon=0.6, advantage_normalization="none"
    )
    assert loose(batch)["loss_objective"].item() == pytest.approx(-(1.5 - 0.55) / 2, abs=1e-5)
    # stored loc / scale equal the current ones: exact KL 0
    assert out["kl_exact"].item() == pytest.approx(0.0, abs=1e-7)


def test_kl_adaptive_lr_exact_sequence_and_bounds():
    opt = torch.optim.Adam([nn.Parameter(torch.zeros(1))], lr=1e-3)
    sched = KLAdaptiveLR(opt, desired_kl=0.01, factor=1.5)
    got = [sched.step(kl) for kl in (0.03, 0.015, 0.004, float("nan"), 0.0)]
    expected = [1e-3 / 1.5, 1e-3 / 1.5, 1e-3, 1e-3, 1e-3]  # /1.5, dead band, *1.5, nan, exactly 0
    assert got == [pytest.approx(e, rel=1e-12) for e in expected]
    assert opt.param_groups[0]["lr"] == got[-1]
    assert sched.step(torch.tensor(0.021)) == pytest.approx(1e-3 / 1.5, rel=1e-12)  # 0-d tensor, just above 2x
    # clamping at both bounds
    sched = KLAdaptiveLR(opt, lr=6e-4, min_lr=5e-4, max_lr=2e-3)
    assert sched.step(1.0) == 5e-4  # 6e-4 / 1.5 = 4e-4 -> floor
    assert sched.step(1.0) == 5e-4
    assert sched.step(1e-3) == pytest.approx(7.5e-4)
    assert sched.step(1e-3) == pytest.approx(1.125e-3)
    assert sched.step(1e-3) == pytest.approx(1.6875e-3)
    assert sched.step(1e-3) == 2e-3  # 2.53e-3 -> ceiling
    assert opt.param_groups[0]["lr"] == 2e-3
    # the initial rate is clamped too
    assert KLAdaptiveLR(opt, lr=1.0, max_lr=2e-3).lr == 2e-3
    assert KLAdaptiveLR(opt, lr=1e-9, min_lr=1e-6).lr == 1e-6


def test_kl_adaptive_lr_groups():
    actor_p, critic_p = nn.Parameter(torch.zeros(1)), nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([{"params": [actor_p], "lr": 1e-3}, {"params": [critic_p], "lr": 5e-4}])
    sched = KLAdaptiveLR(opt, groups=[0])
    assert sched.groups == [0] and sched.lr == 1e-3
    sched.step(0.05)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 / 1.5) and opt.param_groups[1]["lr"] == 5e-4
    sched.step(0.001)
    sched.step(0.001)
    assert opt.param_groups[0]["lr"] == pytest.approx(1.5e-3) and opt.param_groups[1]["lr"] == 5e-4
    sched.load_state_dict({"lr": 2e-4})
    assert opt.param_groups[0]["lr"] == 2e-4 and opt.param_groups[1]["lr"] == 5e-4
    # the start rate is read from the first adapted group
    only_critic = KLAdaptiveLR(opt, groups=[1])
    assert only_critic.lr == 5e-4 and opt.param_groups[0]["lr"] == 2e-4
    # default: every group
    KLAdaptiveLR(opt, lr=3e-4)
    assert [g["lr"] for g in opt.param_groups] == [3e-4, 3e-4]
    for bad in ([2], [], [-1], [0, 5]):
        with pytest.raises(ValueError, match="groups"):
            KLAdaptiveLR(opt, groups=bad)


class RecordingKLAdaptiveLR(KLAdaptiveLR):
    """KLAdaptiveLR that records each KL it is stepped with and the rate after the step."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.calls = []

    def step(self, kl):
        lr = super().step(kl)
        self.calls.append((float(kl), lr))
        return lr


def test_ppo_update_adapts_the_rate_per_minibatch():
    # stored loc = the current policy's loc: the first minibatch's exact KL is 0 -> rate unchanged
    loss, actor, *_ = make_teacher_loss(lambda_cons=0.0)
    batch = compute_advantages(loss, make_batch(actor, B=4, T=4))
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    sched = RecordingKLAdaptiveLR(opt)
    stats = ppo_update(
        loss,
        opt,
        batch,
        epochs=1,
        minibatches=2,
        lr_schedule=sched,
        kl_adapt="minibatch",
        generator=torch.Generator().manual_seed(0),
    )
    assert len(sched.calls) == 2  # one adaptation per minibatch step, none after the iteration
    assert sched.calls[0] == (0.0, 1e-3)
    assert stats["lr"] == 1e-3 and stats["lr_next"] == sched.lr == opt.param_groups[0]["lr"]

    # stored loc shifted by 3 in every one of the A = 3 dims (scale 0.5 both ways):
    # KL = 3 * 3^2 / (2 * 0.5^2) = 54 > 2 * 0.01 on every minibatch -> lr / 1.5 per minibatch
    loss, actor, *_ = make_teacher_loss(lambda_cons=0.0)
    batch = compute_advantages(loss, make_batch(actor, B=4, T=4))
    batch[keys.LOC] = batch[keys.LOC] + 3.0
    assert loss(batch.reshape(-1))["kl_exact"].item() == pytest.approx(54.0, rel=1e-5)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    sched = RecordingKLAdaptiveLR(opt)
    stats = ppo_update(
        loss,
        opt,
        batch,
        epochs=1,
        minibatches=2,
        lr_schedule=sched,
        kl_adapt="minibatch",
        generator=torch.Generator().manual_seed(0),
    )
    assert sched.calls[0][0] == pytest.approx(54.0, rel=1e-5)
    assert len(sched.calls) == 2 and all(kl > 0.02 for kl, _ in sched.calls)
    assert [lr for _, lr in sched.calls] == [pytest.approx(1e-3 / 1.5), pytest.approx(1e-3 / 1.5**2)]
    assert stats["lr"] == 1e-3 and stats["lr_next"] == pytest.approx(1e-3 / 1.5**2)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 / 1.5**2)
    assert stats["kl"] > 0.02  # the whole-batch KL after the update is still reported

    # the same batch with the per-iteration rule: one step only
    loss, actor, *_ = make_teacher_loss(lambda_cons=0.0)
    batch = compute_advantages(loss, make_batch(actor, B=4, T=4))
    batch[keys.LOC] = batch[keys.LOC] + 3.0
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    sched = RecordingKLAdaptiveLR(opt)
    stats = ppo_update(
        loss,
        opt,
        batch,
        epochs=1,
        minibatches=2,
        lr_schedule=sched,
        kl_adapt="iteration",
        generator=torch.Generator().manual_seed(0),
    )
    assert len(sched.calls) == 1 and stats["lr_next"] == pytest.approx(1e-3 / 1.5)

    with pytest.raises(ValueError, match="kl_adapt"):
        ppo_update(loss, opt, batch, epochs=1, minibatches=2, lr_schedule=sched, kl_adapt="bogus")


def test_minibatch_update_samples_per_epoch_draws_that_many_distinct_samples():
    """Each epoch takes ``samples_per_epoch`` distinct samples of its permutation, split into
    the minibatches: the optimiser steps and their sizes are those of one batch of that size."""
    seen = []

    class Recorder(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.ones(()))

        def forward(self, td):
            seen.append(td["i"].tolist())
            return TensorDict({"loss_x": (self.w * td["x"]).pow(2).mean()}, [])

    data = TensorDict({"i": torch.arange(40), "x": torch.randn(40)}, [40])
    module = Recorder()
    opt = torch.optim.SGD(module.parameters(), lr=1e-3)
    stats = minibatch_update(
        module, opt, data, epochs=3, minibatches=2, samples_per_epoch=10, generator=torch.Generator().manual_seed(0)
    )
    assert [len(s) for s in seen] == [5] * 6  # 3 epochs x 2 minibatches of 10 / 2
    for epoch in range(3):
        drawn = seen[2 * epoch] + seen[2 * epoch + 1]
        assert len(set(drawn)) == 10 and set(drawn) <= set(range(40))  # without replacement within an epoch
    assert len({i for s in seen for i in s}) > 10  # the epochs draw different subsets of all 40
    assert set(stats) >= {"loss_x", "loss", "grad_norm"}
    seen.clear()
    minibatch_update(module, opt, data, epochs=1, minibatches=4)  # default: every sample once
    assert sorted(i for s in seen for i in s) == list(range(40))
    with pytest.raises(ValueError, match="samples_per_epoch=3 cannot be split into 4 minibatches"):
        minibatch_update(module, opt, data, epochs=1, minibatches=4, samples_per_epoch=3)
