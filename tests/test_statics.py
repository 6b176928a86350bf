"""Static equilibrium of the standing G1 and the gravity-compensating action."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from robodreamer.assets import G1ModelConfig, load_g1_model
from robodreamer.assets import g1_constants as C
from robodreamer.assets.statics import STANDING_PELVIS_HEIGHT, standing_statics


@pytest.fixture(scope="module")
def model():
    return load_g1_model(G1ModelConfig(visuals=False))


def test_feet_carry_the_weight_and_the_equations_hold(model):
    st = standing_statics(model)
    weight = float(np.sum(model.body_mass)) * -model.opt.gravity[2]
    assert st.foot_wrenches[:, 2].sum() == pytest.approx(weight, rel=1e-9)
    assert st.foot_wrenches[0, 2] == pytest.approx(st.foot_wrenches[1, 2], rel=0.02)  # a symmetric split
    # J^T w + [0; tau] = gravity, every row, to round-off
    data = mujoco.MjData(model)
    data.qpos[2], data.qpos[3], data.qpos[7:] = STANDING_PELVIS_HEIGHT, 1.0, C.DEFAULT_JOINT_POS
    mujoco.mj_forward(model, data)
    rows = []
    for name in ("left_ankle_roll_link", "right_ankle_roll_link"):
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacBody(model, data, jp, jr, model.body(name).id)
        rows += [jp, jr]
    lhs = np.vstack(rows).T @ st.foot_wrenches.reshape(12) + np.concatenate([np.zeros(6), st.torque])
    np.testing.assert_allclose(lhs, data.qfrc_bias, atol=1e-9)
    # the knees and ankles work against the weight; the action is the PD offset tau / kp in action units
    np.testing.assert_allclose(st.action, st.torque / C.KP / C.ACTION_SCALE, atol=1e-12)
    assert np.abs(st.torque).max() > 5.0
    with pytest.raises(ValueError, match="29 finite"):
        standing_statics(model, np.zeros(28))


def _torso_heights(model, action, steps=100):
    data = mujoco.MjData(model)
    data.qpos[2], data.qpos[3], data.qpos[7:] = STANDING_PELVIS_HEIGHT + 0.005, 1.0, C.DEFAULT_JOINT_POS
    mujoco.mj_forward(model, data)
    torso = model.body("torso_link").id
    out = []
    for _ in range(steps):  # 50 Hz control, 4 substeps
        data.ctrl[:] = C.DEFAULT_JOINT_POS + C.ACTION_SCALE * action
        mujoco.mj_step(model, data, nstep=4)
        out.append(data.xpos[torso][2])
    return np.array(out)


def test_gravity_compensation_holds_the_stance_that_zero_action_loses(model):
    start = _torso_heights(model, np.zeros(29), steps=1)[0]
    held = _torso_heights(model, standing_statics(model).action)  # 2 s
    assert np.abs(held - start).max() < 0.02
    fallen = _torso_heights(model, np.zeros(29))
    assert fallen[-1] < 0.5  # the soft actuators let the zero-action robot collapse within 2 s


def test_teacher_init_action_sets_the_action_mean():
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_teacher_policy
    from robodreamer.training.teacher import init_action_mean

    cfg = preset("teacher", "smoke", d_model=16)
    policy = make_teacher_policy(cfg)
    assert torch.equal(policy.action_head.bias, torch.zeros(29))
    init_action_mean(policy, "gravity")
    expected = torch.as_tensor(standing_statics().action, dtype=torch.float32)
    torch.testing.assert_close(policy.action_head.bias.detach(), expected)
    window = torch.randn(3, cfg.history, 440)
    seq, _ = policy(window, torch.ones(3, cfg.history, dtype=torch.bool))
    assert (seq[:, -1] - expected).abs().max() < 0.1  # the head's weights start small
    with pytest.raises(ValueError, match="init_action"):
        preset("teacher", "cpu", init_action="random")
