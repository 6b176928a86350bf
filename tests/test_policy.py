"""TemporalPolicy, RunningNorm, TorchRL wrappers (deterministic module, PPO actor), critic."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from robodreamer import keys as K
from robodreamer.modules import (
    RunningNorm,
    TemporalPolicy,
    make_acting_module,
    make_critic,
    make_policy_module,
    make_ppo_actor,
    make_ppo_collection_actor,
)

L, OBS = 12, 154


def _policy(backbone="mamba", seed=0, **kw):
    torch.manual_seed(seed)
    p = TemporalPolicy(OBS, backbone=backbone, role="student", window=L, **kw)
    p.obs_norm.update(torch.randn(500, OBS) * 2 + 0.5)
    with torch.no_grad():  # non-trivial heads (the action head starts tiny)
        p.action_head.weight.normal_(0, 0.1)
    return p


def _batch(*lead, seed=1, masked=3, invalid=2):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(*lead, L, OBS, generator=g)
    valid = torch.ones(*lead, L, dtype=torch.bool)
    mask = torch.zeros(*lead, L, dtype=torch.bool)
    if invalid:
        valid.view(-1, L)[0, :invalid] = False
    if masked:
        mask[..., -masked:] = True
    return w, valid, mask


def _reference_forward(p, window, valid, mask):
    """Unfused reference: normalise, zero hidden slots, project, [M], reference scan, heads."""
    x = p.obs_norm(window)
    keep = valid & ~mask
    x = torch.where(keep[..., None], x, torch.zeros(()))
    tok = p.token_proj(x)
    tok = torch.where(mask[..., None], p.mask_token, tok)
    tok = torch.where(valid[..., None], tok, torch.zeros(()))
    bb = p.backbone
    feats = bb.mamba(tok, valid=valid, scan="reference") if hasattr(bb, "mamba") else bb(tok, valid)
    return p.action_head(feats), p.obs_head(feats)


@pytest.mark.parametrize("backbone", ["mamba", "gru", "transformer", "mlp", "lstm"])
def test_forward_contract_and_leading_dims(backbone):
    p = _policy(backbone)
    for lead in [(5,), (2, 3), (2, 2, 3)]:
        w, v, m = _batch(*lead)
        a, o = p(w, v, m)
        assert a.shape == (*lead, L, 29) and o.shape == (*lead, L, 154)
        af, of = p(w.reshape(-1, L, OBS), v.reshape(-1, L), m.reshape(-1, L))
        assert torch.allclose(a.reshape(-1, L, 29), af, atol=1e-5)
        assert torch.allclose(o.reshape(-1, L, 154), of, atol=1e-5)


def test_matches_unfused_reference_train_and_inference():
    p = _policy()
    w, v, m = _batch(4)
    ra, ro = _reference_forward(p, w, v, m)
    a, o = p(w, v, m)  # autograd path (native Function, folded normalisation)
    assert torch.allclose(a, ra, atol=1e-5) and torch.allclose(o, ro, atol=1e-4)
    with torch.inference_mode():  # cached fold + one-call native stack
        a2, o2 = p(w, v, m)
    assert torch.allclose(a2, ra, atol=1e-5) and torch.allclose(o2, ro, atol=1e-4)


@pytest.mark.parametrize("grad", [True, False])
def test_masked_values_cannot_leak(grad):
    p = _policy()
    w, v, m = _batch(3)
    a, o = p(w, v, m)
    w2 = w.clone()
    w2[m] = float("nan")
    w2[~v] = float("inf")
    with torch.set_grad_enabled(grad):
        a2, o2 = p(w2, v, m)
    assert torch.equal(a.detach(), a2.detach()) or torch.allclose(a, a2, atol=1e-6)
    assert torch.allclose(o, o2, atol=1e-6)
    if grad:
        (a2.square().sum() + o2.square().sum()).backward()
        for n, prm in p.named_parameters():
            assert prm.grad is None or torch.isfinite(prm.grad).all(), n


def test_mask_token_and_invalid_tokens():
    p = _policy()
    w, v, m = _batch(2)
    tok = p.tokens(w, v, m)
    assert torch.equal(tok[m & v], p.mask_token.detach().expand(int((m & v).sum()), -1))
    assert torch.all(tok[~v] == 0)
    keep = v & ~m
    x = p.obs_norm(w)
    assert torch.allclose(tok[keep], p.token_proj(x[keep]), atol=1e-5)
    # the [M] embedding learns
    a, _ = p(w, v, m)
    a.sum().backward()
    assert p.mask_token.grad is not None and p.mask_token.grad.abs().sum() > 0


def test_mask_scope_proprio_keeps_command_visible():
    p = _policy(mask_scope="proprio", command_dims=64)
    w, v, m = _batch(2, invalid=0)
    a, _ = p(w, v, m)
    w_cmd, w_pro = w.clone(), w.clone()
    w_cmd[..., -1, :64] += 1.0  # change the (visible) command of a masked slot
    w_pro[..., -1, 64:] += 1.0  # change its (hidden) proprioception
    assert not torch.allclose(p(w_cmd, v, m)[0][..., -1, :], a[..., -1, :], atol=1e-6)
    assert torch.allclose(p(w_pro, v, m)[0], a, atol=1e-6)


def test_policy_causality_and_last_slot():
    p = _policy()
    w, v, m = _batch(2, masked=0, invalid=0)
    a, o = p(w, v, m)
    w2 = w.clone()
    w2[:, 7:] += 1.0
    a2, o2 = p(w2, v, m)
    assert torch.allclose(a2[:, :7], a[:, :7], atol=1e-6) and not torch.allclose(a2[:, 7], a[:, 7])


def test_recurrent_step_matches_windows():
    p = _policy().eval()
    T = 8
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(2, T, OBS, generator=g)
    masked = torch.zeros(2, T, dtype=torch.bool)
    masked[:, 5] = True
    with torch.inference_mode():
        st = p.init_state(2)
        steps = []
        for t in range(T):
            a, o, st = p.step(obs[:, t], st, masked[:, t])
            steps.append(a)
        # the window ending at t with earlier slots invalid (episode start) gives the same action
        for t in (0, 4, 5, 7):
            win = torch.zeros(2, L, OBS)
            win[:, L - t - 1 :] = obs[:, : t + 1]
            valid = torch.zeros(2, L, dtype=torch.bool)
            valid[:, L - t - 1 :] = True
            mask = torch.zeros(2, L, dtype=torch.bool)
            mask[:, L - t - 1 :] = masked[:, : t + 1]
            aw, _ = p(win, valid, mask)
            assert torch.allclose(aw[:, -1], steps[t], atol=1e-5), t
        a_seq, _, st_w = p.encode_with_state(obs, torch.ones(2, T, dtype=torch.bool), masked)
        assert torch.allclose(a_seq[:, -1], steps[-1], atol=1e-5)
        assert torch.allclose(st_w[1].ssm_state, st[1].ssm_state, atol=1e-5)
    with pytest.raises(NotImplementedError):
        _policy("gru").init_state(1)


def test_reference_action_is_a_residual_on_the_reference_and_matches_in_every_path():
    """``reference_action``: each slot's action mean = the head's output + (q_ref - q_default) /
    action_scale of that slot's raw command joint positions (first 29 values), exact zeros on
    hidden slots; ``act``, the recurrent step and ``encode_with_state`` agree with the window."""
    from robodreamer.assets import g1_constants as C

    plain = _policy()
    ref = _policy(reference_action=True)
    ref.load_state_dict(plain.state_dict())  # the same weights: only the prior differs
    w, valid, mask = _batch(3)
    prior = (w[..., :29] - torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32)) / torch.tensor(
        C.ACTION_SCALE, dtype=torch.float32
    )
    keep = (valid & ~mask).unsqueeze(-1)
    with torch.no_grad():
        a_plain, o_plain = plain(w, valid, mask)
        a_ref, o_ref = ref(w, valid, mask)
        torch.testing.assert_close(a_ref, a_plain + torch.where(keep, prior, torch.zeros(())), rtol=0, atol=1e-5)
        torch.testing.assert_close(o_ref, o_plain, rtol=0, atol=0)  # Psi does not see the prior
        assert mask[..., -1].all()  # a hidden last slot: no prior
        torch.testing.assert_close(ref.act(w, valid, mask), a_plain[..., -1, :], rtol=0, atol=1e-5)
        torch.testing.assert_close(ref.act(w, valid, None), ref(w, valid, None)[0][..., -1, :], rtol=0, atol=1e-5)
        # with the head at zero the action is exactly the reference's own (PD replay)
        ref.action_head.weight.zero_()
        ref.action_head.bias.zero_()
        torch.testing.assert_close(ref(w, valid, None)[0][valid], prior[valid], rtol=0, atol=1e-5)
    ref = _policy(reference_action=True).eval()
    T = 6
    obs = torch.randn(2, T, OBS, generator=torch.Generator().manual_seed(4))
    masked = torch.zeros(2, T, dtype=torch.bool)
    masked[:, 3] = True
    with torch.inference_mode():
        st, steps = ref.init_state(2), []
        for t in range(T):
            a, _, st = ref.step(obs[:, t], st, masked[:, t])
            steps.append(a)
        a_seq, _, _ = ref.encode_with_state(obs, torch.ones(2, T, dtype=torch.bool), masked)
        for t in range(T):
            torch.testing.assert_close(a_seq[:, t], steps[t], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="reference_action needs action_dim = 29"):
        TemporalPolicy(OBS, action_dim=12, reference_action=True)


def test_running_norm():
    n = RunningNorm(3)
    x1, x2 = torch.randn(100, 3) * 2 + 1, torch.randn(4, 50, 3) - 2
    n.update(x1)
    n.update(x2)
    allx = torch.cat([x1, x2.reshape(-1, 3)]).double()
    assert torch.allclose(n.mean.double(), allx.mean(0), atol=1e-6)
    assert torch.allclose(n.var.double(), allx.var(0, unbiased=False), atol=1e-5)
    assert n.count.item() == 300
    y = n(x2)
    assert torch.allclose(y, (x2 - n.mean) / torch.sqrt(n.var + n.eps))
    before = n.state_dict()
    assert set(before) == {"mean", "var", "count", "frozen"}
    n(torch.randn(10, 3) * 50)  # forward never updates
    n.eval()
    n.update(torch.randn(10, 3) * 50)  # eval: no-op
    n.train()
    n.freeze()
    n.update(torch.randn(10, 3) * 50)  # frozen: no-op
    for k, t in n.state_dict().items():
        assert torch.equal(t, before[k]) or k == "frozen"
    n2 = RunningNorm(3)
    n2.load_state_dict(n.state_dict())
    assert bool(n2.frozen) and torch.equal(n2.mean, n.mean)
    masked = RunningNorm(2)
    masked.update(torch.tensor([[1.0, 2.0], [100.0, 100.0]]), mask=torch.tensor([True, False]))
    assert torch.equal(masked.mean, torch.tensor([1.0, 2.0]))


def test_policy_normalizer_in_state_dict_and_applied_first():
    p = _policy()
    sd = p.state_dict()
    assert {"obs_norm.mean", "obs_norm.var", "obs_norm.count", "mask_token", "log_std"} <= set(sd)
    assert torch.allclose(p.log_std, torch.full((29,), math.log(0.5)))
    w, v, m = _batch(2, masked=0, invalid=0)
    a, _ = p(w, v, m)
    q = _policy(seed=0)
    q.load_state_dict(sd)
    # shifting the raw window by the normaliser mean changes nothing if the normaliser moves too
    with torch.no_grad():
        q.obs_norm.mean += 3.0
    assert torch.allclose(q(w + 3.0, v, m)[0], a, atol=1e-4)


def test_deterministic_module_keys():
    p = _policy()
    mod = make_policy_module(p)
    w, v, m = _batch(2, 3)
    td = TensorDict({K.POLICY_WINDOW: w, K.POLICY_WINDOW_VALID: v, K.POLICY_WINDOW_MASK: m}, batch_size=[2, 3])
    td = mod(td)
    assert td[K.ACTION].shape == (2, 3, 29) and td[K.ACTION_SEQUENCE].shape == (2, 3, L, 29)
    assert td[K.PRED_NEXT_OBS].shape == (2, 3, L, 154)
    assert torch.equal(td[K.ACTION], td[K.ACTION_SEQUENCE][..., -1, :])
    # teacher-style: two in_keys, no masking
    t = TemporalPolicy(440, backbone="mamba", role="teacher", window=L)
    tmod = make_policy_module(t, in_keys=[K.TEACHER_WINDOW, K.TEACHER_WINDOW_VALID])
    ttd = TensorDict(
        {K.TEACHER_WINDOW: torch.randn(4, L, 440), K.TEACHER_WINDOW_VALID: torch.ones(4, L, dtype=bool)}, batch_size=[4]
    )
    out = tmod(ttd)
    assert out[K.ACTION].shape == (4, 29)
    with torch.no_grad():  # the unmasked teacher: its last-slot action mean on the clean window
        seq, pred = t(ttd[K.TEACHER_WINDOW], ttd[K.TEACHER_WINDOW_VALID])
    torch.testing.assert_close(out[K.ACTION], seq[..., -1, :])
    torch.testing.assert_close(out[K.PRED_NEXT_OBS], pred)


@pytest.mark.parametrize("backbone", ["mamba", "mlp", "transformer", "gru"])
def test_acting_module_writes_only_the_last_slot_action(backbone):
    """make_acting_module (collection): the same action as make_policy_module's last slot,
    masked slots and invalid slots included, and no other output key."""
    p = _policy(backbone)
    w, v, m = _batch(2, 3)
    td = TensorDict({K.POLICY_WINDOW: w, K.POLICY_WINDOW_VALID: v, K.POLICY_WINDOW_MASK: m}, batch_size=[2, 3])
    with torch.no_grad():
        full = make_policy_module(p)(td.clone())
        acted = make_acting_module(p)(td.clone())
    assert set(acted.keys()) - set(td.keys()) == {K.ACTION}
    assert acted[K.ACTION].shape == (2, 3, 29)
    torch.testing.assert_close(acted[K.ACTION], full[K.ACTION], rtol=1e-5, atol=1e-6)
    assert acted[K.ACTION].abs().max() > 1e-3  # non-trivial actions are compared
    # the masked trailing slots matter: unmasking them changes the action
    with torch.no_grad():
        unmasked = make_acting_module(p)(td.clone().set(K.POLICY_WINDOW_MASK, torch.zeros_like(m)))
    assert not torch.allclose(unmasked[K.ACTION], acted[K.ACTION])


def test_ppo_actor_log_prob_shape_and_recompute():
    p = _policy()
    actor = make_ppo_actor(p)
    w, v, m = _batch(6)
    td = TensorDict({K.POLICY_WINDOW: w, K.POLICY_WINDOW_VALID: v, K.POLICY_WINDOW_MASK: m}, batch_size=[6])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(td)
    for k in (K.LOC, K.SCALE, K.ACTION, K.ACTION_LOG_PROB, K.ACTION_SEQUENCE, K.PRED_NEXT_OBS):
        assert k in td.keys(), k
    lp = td[K.ACTION_LOG_PROB]
    assert lp.shape == (6,)
    assert not torch.allclose(td[K.ACTION], td[K.LOC])  # sampled
    assert torch.allclose(td[K.SCALE], torch.full((6, 29), 0.5))
    # recomputed with gradients (the loss path) on the same data == stored
    dist = actor.get_dist(td.exclude(K.LOC, K.SCALE))
    lp2 = dist.log_prob(td[K.ACTION])
    assert lp2.shape == (6,) and lp2.requires_grad
    assert torch.allclose(lp2, lp, atol=1e-4)
    manual = torch.distributions.Normal(td[K.LOC], td[K.SCALE]).log_prob(td[K.ACTION]).sum(-1)
    assert torch.allclose(lp, manual, atol=1e-4)
    # [B, T] batches
    w, v, m = _batch(2, 3)
    td2 = TensorDict({K.POLICY_WINDOW: w, K.POLICY_WINDOW_VALID: v, K.POLICY_WINDOW_MASK: m}, batch_size=[2, 3])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td2 = actor(td2)
    assert td2[K.ACTION_LOG_PROB].shape == (2, 3)
    assert torch.allclose(td2[K.ACTION], td2[K.LOC])


def test_ppo_collection_actor_draws_the_full_actors_actions_from_the_last_slot():
    """make_ppo_collection_actor: the full PPO actor's loc, scale, sampled action and log-prob
    from the same generator state, without the per-slot outputs; it shares the policy's weights
    with the loss's actor and the loss's log-prob of the stored action matches."""
    p = _policy()
    full, lean = make_ppo_actor(p), make_ppo_collection_actor(p)
    w, v, m = _batch(2, 5)
    td = TensorDict({K.POLICY_WINDOW: w, K.POLICY_WINDOW_VALID: v, K.POLICY_WINDOW_MASK: m}, batch_size=[2, 5])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(7)
        a = full(td.clone())
        torch.manual_seed(7)
        b = lean(td.clone())
    assert set(b.keys()) - set(td.keys()) == {K.LOC, K.SCALE, K.ACTION, K.ACTION_LOG_PROB}
    for k in (K.LOC, K.SCALE, K.ACTION, K.ACTION_LOG_PROB):
        assert b[k].shape == a[k].shape, k
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(b[K.ACTION], b[K.LOC])  # sampled, not the mean
    # the loss's actor recomputes the stored action's log-prob from the stored inputs
    lp = full.get_dist(b.exclude(K.LOC, K.SCALE)).log_prob(b[K.ACTION])
    torch.testing.assert_close(lp, b[K.ACTION_LOG_PROB], rtol=1e-5, atol=1e-4)
    # one set of weights: a change to the policy moves both actors
    with torch.no_grad():
        p.log_std.add_(0.3)
        assert torch.allclose(lean(td.clone())[K.SCALE], full(td.clone())[K.SCALE])
        assert torch.allclose(lean(td.clone())[K.SCALE], torch.full((2, 5, 29), 0.5 * math.exp(0.3)))


def test_critic():
    torch.manual_seed(0)
    c = make_critic()
    net = c.module
    assert c.in_keys == [K.PRIVILEGED_OBS, K.POLICY_OBS] and c.out_keys == [K.STATE_VALUE]
    assert sum(isinstance(m, torch.nn.ELU) for m in net.modules()) == 3
    assert [m.out_features for m in net.net if isinstance(m, torch.nn.Linear)] == [512, 256, 128, 1]
    priv, pol = torch.randn(2, 3, 286) * 3 + 1, torch.randn(2, 3, 154)
    net.update_normalizer(priv, pol)
    td = c(TensorDict({K.PRIVILEGED_OBS: priv, K.POLICY_OBS: pol}, batch_size=[2, 3]))
    v = td[K.STATE_VALUE]
    assert v.shape == (2, 3, 1)
    assert torch.allclose(v, net.net(net.obs_norm(torch.cat([priv, pol], -1))))
    assert torch.allclose(net.obs_norm.mean, torch.cat([priv, pol], -1).reshape(-1, 440).mean(0), atol=1e-5)
    c1 = make_critic(policy_dim=0)
    assert c1.in_keys == [K.PRIVILEGED_OBS]
    assert c1(TensorDict({K.PRIVILEGED_OBS: torch.randn(5, 286)}, batch_size=[5]))[K.STATE_VALUE].shape == (5, 1)


def test_benchmark_quick_smoke(tmp_path):
    from robodreamer.benchmarks.policy_bench import policy_macs, run
    from robodreamer.modules.backbones import param_count

    path = tmp_path / "b.json"
    recs = run(
        str(path), quick=True, backbones=("mamba", "gru"), roles=("student",), include_fallback=False, verbose=False
    )
    assert path.exists()
    names = {r["name"] for r in recs}
    assert {"mamba_student", "mamba_student_step", "gru_student", "gru256_ref"} <= names
    for r in recs:
        if r["kind"] in ("model", "step"):
            for k in ("name", "params", "flops", "latency_b1_ms", "throughput_b256", "fwd_bwd_s"):
                assert k in r
            assert r["latency_b1_ms"] > 0 and r["throughput_b256"] > 0 and r["flops"] > 0
    by_name = {r["name"]: r for r in recs}
    # the known sizes: the backbone table of docs/mamba_performance.md and 2 x the analytic MACs
    assert (
        by_name["mamba_student"]["backbone_params"] == 116_864 and by_name["gru_student"]["backbone_params"] == 117_117
    )
    for bb in ("mamba", "gru"):
        pol = TemporalPolicy(154, 29, backbone=bb, role="student", window=35)
        assert by_name[f"{bb}_student"]["params"] == param_count(pol)
        assert by_name[f"{bb}_student"]["flops"] == 2 * policy_macs(pol)
    # the recurrent step is the same model on one token: same parameters, 1/35 of the window's FLOPs
    step, full = by_name["mamba_student_step"], by_name["mamba_student"]
    assert step["params"] == full["params"] and step["flops"] * 35 == full["flops"]
    targets = [r for r in recs if r["kind"] == "target"]
    assert targets and all(isinstance(r["passed"], bool) and r["value"] > 0 for r in targets)


def test_training_update_benchmark_uses_the_cpu_preset_sizes():
    from robodreamer.benchmarks.policy_bench import measure_training_updates
    from robodreamer.modules.backbones import param_count
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_teacher_policy

    tc = preset("teacher", "cpu")
    cfg = {"threads": 1, "min_time": 0.0, "repeats": 1}
    recs = measure_training_updates(cfg, torch.Generator().manual_seed(0), verbose=False)
    assert [r["window"] for r in recs] == [tc.history, 1, 35]
    batch = tc.num_envs * tc.steps_per_env // tc.ppo.minibatches
    assert all(
        r["minibatch"] == batch and r["updates_per_iteration"] == tc.ppo.epochs * tc.ppo.minibatches for r in recs
    )
    assert recs[0]["params"] == param_count(make_teacher_policy(tc))
    for r in recs:
        assert r["update_s_per_iteration"] == pytest.approx(r["minibatch_s"] * r["updates_per_iteration"])
        assert r["ratio_to_mlp"] == pytest.approx(r["minibatch_s"] / recs[1]["minibatch_s"])
    assert recs[1]["ratio_to_mlp"] == 1.0
