"""The bf16 update (robodreamer.modules.precision): bf16 matmuls in the body, fp32 at the heads.

What PPO compares must stay full precision: the action mean, Psi and the value come out fp32
and close to the fp32 forward, also for raw observations with large means (the folded
normalisation of the token projection would cancel them in bf16), and the gradients of the
teacher's and the student's losses stay close to the fp32 ones.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from robodreamer import keys
from robodreamer.modules import TemporalPolicy, make_critic, make_policy_module, make_ppo_actor
from robodreamer.modules.precision import full_precision_head, update_autocast
from robodreamer.objectives import DistillationLoss, TeacherLoss, compute_advantages
from robodreamer.training.config import PPOConfig, StudentConfig

OBS, PRIV, A, L, B, T = 40, 30, 29, 4, 16, 8


def trained_like_policy(**kw) -> TemporalPolicy:
    """A Mamba TemporalPolicy whose normaliser has seen raw observations of mean 50, std 2
    (positions and times far from zero, as the real walk's are)."""
    torch.manual_seed(0)
    policy = TemporalPolicy(OBS, action_dim=A, role="teacher", d_model=32, pred_obs_dim=OBS, window=L, **kw)
    policy.update_normalizer(50.0 + 2.0 * torch.randn(4096, OBS))
    with torch.no_grad():  # a head that reads its features (the init scales it by 0.01)
        policy.action_head.weight.normal_(0.0, 0.2)
    return policy


def raw_window(n: int) -> torch.Tensor:
    return 50.0 + 2.0 * torch.randn(n, L, OBS, generator=torch.Generator().manual_seed(1))


def test_update_autocast_float32_is_a_no_op_and_unknown_precisions_are_refused():
    with update_autocast("float32"):
        assert not torch.is_autocast_enabled("cpu")
    with update_autocast("bfloat16"):
        assert torch.is_autocast_enabled("cpu")
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype == torch.bfloat16
    with pytest.raises(ValueError, match="float32"):
        update_autocast("float16")
    with pytest.raises(ValueError, match="ppo.update_precision"):
        PPOConfig(update_precision="half")
    with pytest.raises(ValueError, match="StudentConfig.update_precision"):
        StudentConfig(update_precision="fp16")


def test_auto_precision_is_bf16_only_where_the_cpu_has_native_bf16(monkeypatch):
    from robodreamer.modules import precision

    monkeypatch.setattr(precision, "native_bf16_supported", lambda: True)
    assert precision.resolve_update_precision("auto") == "bfloat16"
    monkeypatch.setattr(precision, "native_bf16_supported", lambda: False)
    assert precision.resolve_update_precision("auto") == "float32"
    assert precision.resolve_update_precision("bfloat16") == "bfloat16"  # asked for: kept, native or not
    assert precision.resolve_update_precision("float32") == "float32"
    with pytest.raises(ValueError, match="auto"):
        precision.resolve_update_precision("bf16")
    assert PPOConfig(update_precision="auto").update_precision == "auto"


def test_full_precision_head_runs_fp32_inside_autocast():
    head = torch.nn.Linear(8, 3)
    x = torch.randn(5, 8)
    with update_autocast("bfloat16"):
        y = full_precision_head(head, x.to(torch.bfloat16))
        y_plain = head(x)
    assert y.dtype == torch.float32 and y_plain.dtype == torch.bfloat16
    assert torch.allclose(y, head(x.to(torch.bfloat16).float()), atol=0, rtol=0)


def test_bf16_policy_forward_is_fp32_at_the_heads_and_close_to_fp32():
    policy = trained_like_policy()
    window = raw_window(256)  # big batch: the fp32 path folds the normalisation into the projection
    valid = torch.ones(256, L, dtype=torch.bool)
    with torch.no_grad():
        act32, pred32 = policy(window, valid)
    with torch.enable_grad(), update_autocast("bfloat16"):
        act16, pred16 = policy(window, valid)
    assert act16.dtype == torch.float32 and pred16.dtype == torch.float32
    scale = act32.std().item()
    err = (act16 - act32).abs()
    assert err.max() > 0  # the body really ran in bf16
    # bf16 keeps ~3 significant digits: the features, and so the means, agree to ~1 %; folding the
    # raw mean of 50 into the bias under bf16 gave errors of the order of the actions themselves
    assert err.mean() < 0.02 * scale and err.max() < 0.1 * scale
    assert (pred16 - pred32).abs().mean() < 0.02 * pred32.std()


def test_bf16_critic_value_is_fp32_and_close():
    torch.manual_seed(0)
    critic = make_critic(privileged_dim=PRIV, policy_dim=OBS)
    priv, pol = torch.randn(512, PRIV), torch.randn(512, OBS)
    critic.module.update_normalizer(priv, pol)
    v32 = critic.module(priv, pol)
    with update_autocast("bfloat16"):
        v16 = critic.module(priv, pol)
    assert v16.dtype == torch.float32
    assert 0 < (v16 - v32).abs().max() < 0.02 * v32.abs().mean() + 1e-3


def _teacher_batch(actor) -> TensorDict:
    g = torch.Generator().manual_seed(2)
    td = TensorDict(
        {
            keys.TEACHER_WINDOW: 50.0 + 2.0 * torch.randn(B, T, L, OBS, generator=g),
            keys.TEACHER_WINDOW_VALID: torch.ones(B, T, L, dtype=torch.bool),
            keys.PRIVILEGED_OBS: torch.randn(B, T, PRIV, generator=g),
            keys.POLICY_OBS: torch.randn(B, T, OBS, generator=g),
            "next": {
                keys.TEACHER_OBS: 50.0 + 2.0 * torch.randn(B, T, OBS, generator=g),
                keys.PRIVILEGED_OBS: torch.randn(B, T, PRIV, generator=g),
                keys.POLICY_OBS: torch.randn(B, T, OBS, generator=g),
                keys.REWARD: torch.randn(B, T, 1, generator=g),
                keys.DONE: torch.zeros(B, T, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(B, T, 1, dtype=torch.bool),
            },
        },
        batch_size=[B, T],
        names=[None, "time"],
    )
    with torch.no_grad():
        actor(td)
    return td


def _grads(loss_module, batch, params):
    loss_module.zero_grad(set_to_none=True)
    out = loss_module(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    return out, torch.cat([p.grad.flatten() if p.grad is not None else torch.zeros(p.numel()) for p in params])


def test_bf16_teacher_loss_matches_fp32_ratios_and_gradients():
    policy = trained_like_policy()
    actor = make_ppo_actor(policy, in_keys=[keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID])
    torch.manual_seed(3)
    critic = make_critic(privileged_dim=PRIV, policy_dim=OBS)
    loss = TeacherLoss(actor, critic)
    loss.consistency.target_transform = lambda x: policy.obs_norm(x)
    batch = compute_advantages(loss, _teacher_batch(actor)).reshape(-1)
    params = [p for p in loss.parameters() if p.requires_grad]
    out32, g32 = _grads(loss, batch, params)
    loss.update_precision = "bfloat16"
    out16, g16 = _grads(loss, batch, params)
    # the stored log-probs came from the fp32 policy: the fp32 ratio is exactly 1, the bf16 one ~1
    assert out32["max_ratio"] == pytest.approx(1.0, abs=1e-5)
    assert abs(out16["max_ratio"] - 1.0) < 0.05 and abs(out16["mean_ratio"] - 1.0) < 0.01
    assert out16["clip_fraction"] == 0.0
    for name in ("loss_objective", "loss_critic", "loss_consistency"):
        assert out16[name].dtype == torch.float32
        assert out16[name].item() == pytest.approx(out32[name].item(), rel=0.02, abs=1e-4)
    assert all(p.grad.dtype == p.dtype for p in params if p.grad is not None)
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.99
    assert policy.backbone.mamba.layers[0].mixer.A_log.grad.abs().sum() > 0  # through the fp32 scan


def test_bf16_distillation_loss_matches_fp32():
    policy = trained_like_policy()
    module = make_policy_module(policy, in_keys=[keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID])
    g = torch.Generator().manual_seed(4)
    batch = TensorDict(
        {
            keys.POLICY_WINDOW: 50.0 + 2.0 * torch.randn(64, L, OBS, generator=g),
            keys.POLICY_WINDOW_VALID: torch.ones(64, L, dtype=torch.bool),
            keys.TEACHER_ACTION_WINDOW: torch.randn(64, L, A, generator=g),
            keys.TEACHER_ACTION_WINDOW_VALID: torch.ones(64, L, dtype=torch.bool),
        },
        batch_size=[64],
    )
    loss = DistillationLoss(module, lambda_cons=0.0)
    params = [p for p in policy.parameters() if p.requires_grad]
    out32, g32 = _grads(loss, batch, params)
    loss.update_precision = "bfloat16"
    out16, g16 = _grads(loss, batch, params)
    assert out16["loss_distill"].dtype == torch.float32
    assert out16["loss_distill"].item() == pytest.approx(out32["loss_distill"].item(), rel=0.01)
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.99
    with pytest.raises(ValueError, match="update_precision"):
        DistillationLoss(module, update_precision="float16")
