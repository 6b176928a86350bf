"""The state-estimation student: the 6-d state estimate appended to its token, in training,
evaluation, the consistency target, export and the deploy runner's token."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from robodreamer import keys
from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
from robodreamer.envs.mdp import observations as obs_terms
from robodreamer.envs.transforms import StateEstimate
from robodreamer.training.student import student_token_of_teacher_token

HALF_WIDTHS = torch.tensor([0.25] * 3 + [0.5] * 3)


def _env(noise: bool, seed: int = 0, n: int = 2):
    base = G1TrackingEnv(G1TrackingConfig(num_envs=n, seed=seed), "walk")
    return base, TransformedEnv(base, StateEstimate(noise=noise, seed=seed))


def _expected_estimate(base) -> torch.Tensor:
    """The two terms computed from the env's robot and reference state by the observation terms."""
    robot, ref = base.robot_state(), base.reference_state()
    return torch.cat([obs_terms.motion_anchor_pos_b(robot, ref), obs_terms.base_lin_vel(robot)], dim=-1)


def test_the_terms_sit_where_the_privileged_layout_says():
    assert sum(d for _, d in obs_terms.PRIVILEGED_OBS_TERMS) == obs_terms.PRIVILEGED_OBS_DIM
    assert obs_terms.privileged_columns("motion_anchor_pos_b") == slice(58, 61)
    assert obs_terms.privileged_columns("base_lin_vel") == slice(193, 196)
    with pytest.raises(KeyError, match="no privileged observation term 'gps'"):
        obs_terms.privileged_columns("gps")
    with pytest.raises(ValueError, match="expected a privileged observation of 286 values, got 154"):
        obs_terms.state_estimate_of_privileged(torch.zeros(2, 154))


def test_clean_state_estimate_equals_the_terms_at_reset_and_every_step(one_thread):
    base, env = _env(noise=False)
    td = env.reset()
    assert env.observation_spec[keys.POLICY_OBS].shape == (2, 160)
    for _ in range(6):
        pol = td.get(keys.POLICY_OBS)
        assert pol.shape == (2, 160)
        torch.testing.assert_close(pol[:, 154:], _expected_estimate(base), atol=1e-5, rtol=1e-5)
        # the 154 values before it are the env's own policy observation
        torch.testing.assert_close(pol[:, :154], td.get(keys.TEACHER_OBS)[:, :154])
        td = env.step(td.set(keys.ACTION, torch.zeros(2, 29))).get("next")
    # the robot moved from its start, so the estimate is not a constant
    assert td.get(keys.POLICY_OBS)[:, 157:].abs().max() > 1e-3


def test_noisy_state_estimate_stays_inside_the_ranges_and_uses_them(one_thread):
    base, env = _env(noise=True, n=64)
    td = env.reset()
    errors = []
    for _ in range(4):
        errors.append(td.get(keys.POLICY_OBS)[:, 154:] - _expected_estimate(base))
        td = env.step(td.set(keys.ACTION, torch.zeros(64, 29))).get("next")
    err = torch.cat(errors)
    assert (err.abs() <= HALF_WIDTHS + 1e-5).all()
    # uniform over the whole range: the largest draws reach 90 % of each half-width
    assert (err.abs().amax(0) > 0.9 * HALF_WIDTHS).all()
    # and two seeds draw different noise on the same states
    base2, env2 = _env(noise=True, seed=1, n=64)
    a, b = env.reset().get(keys.POLICY_OBS)[:, 154:], env2.reset().get(keys.POLICY_OBS)[:, 154:]
    assert not torch.allclose(a, b)


def test_student_token_of_teacher_token_picks_the_clean_columns():
    teacher_token = torch.arange(2 * 3 * 440, dtype=torch.float32).reshape(2, 3, 440)
    plain = student_token_of_teacher_token(teacher_token, state_estimate=False)
    torch.testing.assert_close(plain, teacher_token[..., :154])
    se = student_token_of_teacher_token(teacher_token, state_estimate=True)
    assert se.shape == (2, 3, 160)
    torch.testing.assert_close(se[..., :154], teacher_token[..., :154])
    torch.testing.assert_close(se[..., 154:157], teacher_token[..., 154 + 58 : 154 + 61])
    torch.testing.assert_close(se[..., 157:], teacher_token[..., 154 + 193 : 154 + 196])


def test_a_state_estimation_student_trains_evaluates_and_exports(tmp_path, one_thread):
    """The smoke stages with ``state_estimate=True``: a 160-d student whose observation head
    predicts 160 values; evaluation appends the estimate by itself; export lists its terms."""
    from robodreamer.deploy.export import export_policy, read_metadata
    from robodreamer.evaluation.protocols import EvalConfig, evaluate, reads_state_estimate
    from robodreamer.training.config import preset
    from robodreamer.training.policies import load_policy
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    train_teacher(preset("teacher", "smoke", clip="stand"), tmp_path / "t")
    distill_student(
        preset("student", "smoke", clip="stand", state_estimate=True), tmp_path / "t/teacher.pt", tmp_path / "s"
    )
    student, cfg, kind = load_policy(tmp_path / "s/student.pt")
    assert (kind, cfg.state_estimate, student.obs_dim, student.pred_obs_dim) == ("student", True, 160, 160)
    assert reads_state_estimate("student", student) and not reads_state_estimate("teacher", student)
    stats = evaluate("student", student, "mask", EvalConfig(clip="stand", num_envs=2, episode_s=0.2))
    report = stats.to_report()
    assert report["num_episodes"] == 2 and np.isfinite(report["mpkpe_mm"])
    export_policy(tmp_path / "s/student.pt", tmp_path / "student.onnx", format="onnx")
    meta = read_metadata(tmp_path / "student.onnx")
    terms = [t["name"] for t in meta["observation"]["terms"]]
    assert terms[-2:] == ["motion_anchor_pos_b", "base_lin_vel"] and meta["obs_dim"] == 160


def test_the_deploy_token_of_a_state_estimation_student():
    from robodreamer.deploy.interfaces import RobotState

    pol, est = np.arange(154, dtype=np.float32), np.full(6, -1.0, dtype=np.float32)
    state = RobotState(timestamp=0.0, step=0, policy_obs=pol, state_estimate=est)
    np.testing.assert_array_equal(state.token("student"), pol)
    np.testing.assert_array_equal(state.token("student", 154), pol)
    np.testing.assert_array_equal(state.token("student", 160), np.concatenate([pol, est]))
    with pytest.raises(
        RuntimeError, match="reads a 160-d token; this robot interface gives the 154-d policy observation$"
    ):
        RobotState(timestamp=0.0, step=0, policy_obs=pol).token("student", 160)
    assert RobotState(timestamp=0.0, step=0, fresh=False).token("student", 160) is None


def test_a_switch_set_from_the_command_line_is_a_bool():
    from robodreamer.training.config import apply_overrides, preset

    cfg = apply_overrides(preset("student", "cpu"), ["state_estimate=true", "masking=Off"])
    assert cfg.state_estimate is True and cfg.masking is False
    with pytest.raises(ValueError, match="state_estimate is a switch: give True or False, got 'maybe'"):
        apply_overrides(preset("student", "cpu"), ["state_estimate=maybe"])
    with pytest.raises(ValueError, match="lr is a number, got 'fast'"):
        apply_overrides(preset("student", "cpu"), ["lr=fast"])


@pytest.mark.parametrize("noise", [False, True])
def test_the_simulated_robot_reads_the_state_estimate_from_its_privileged_observation(noise, one_thread):
    from robodreamer.deploy.interfaces import MujocoRobot

    robot = MujocoRobot(clip="walk", seed=3, observation_noise=noise)
    try:
        from robodreamer.assets import g1_constants as C

        states = [robot.reset()]
        robot.write_targets(np.asarray(C.DEFAULT_JOINT_POS))
        states.append(robot.read_state())
        for state in states:
            clean = obs_terms.state_estimate_of_privileged(torch.from_numpy(state.teacher_obs[154:]))
            err = torch.from_numpy(state.state_estimate) - clean
            assert state.state_estimate.shape == (6,) and state.token("student", 160).shape == (160,)
            if noise:
                assert (err.abs() <= HALF_WIDTHS + 1e-5).all() and err.abs().max() > 0
            else:
                torch.testing.assert_close(err, torch.zeros(6))
    finally:
        robot.close()
