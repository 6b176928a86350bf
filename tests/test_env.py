"""G1TrackingEnv: values, not just shapes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torchrl.envs import check_env_specs

from robodreamer import keys
from robodreamer.assets import g1_constants as C
from robodreamer.envs import (
    ENV_METRICS,
    REWARD_TERM_NAMES,
    G1TrackingConfig,
    G1TrackingEnv,
    metric_columns,
    policy_noise_scale,
    reward_term_columns,
)
from robodreamer.envs.mdp import observations as O
from robodreamer.envs.mdp import rewards as R
from robodreamer.envs.mdp.metrics import tracking_metrics
from robodreamer.envs.mdp.terminations import compute_terminations
from robodreamer.utils.quat import matrix_to_6d, quat_from_euler_xyz, quat_mul, quat_to_matrix

TRACKING_TERMS = ("body_pos", "body_ori", "body_lin_vel", "body_ang_vel", "anchor_pos", "anchor_ori")


def make_env(n=4, clip="squat", **kw) -> G1TrackingEnv:
    return G1TrackingEnv(G1TrackingConfig(num_envs=n, **kw), clip)


@pytest.fixture(scope="module")
def env():
    e = make_env(4)
    yield e
    e.close()


def test_check_env_specs(env):
    check_env_specs(env)


def test_output_keys_and_shapes(env):
    td = env.reset()
    assert td[keys.POLICY_OBS].shape == (4, 154)
    assert td[keys.PRIVILEGED_OBS].shape == (4, 286)
    assert td[keys.TEACHER_OBS].shape == (4, 440)
    td = env.rand_step(td)
    assert td["next", keys.METRICS].shape == (4, len(ENV_METRICS))
    assert td["next", keys.REWARD_TERMS].shape == (4, len(REWARD_TERM_NAMES))
    metrics = metric_columns(td["next"])
    assert tuple(metrics) == ENV_METRICS
    for name in ("mpkpe", "mpjpe", "vel", "yaw_vel", "diverged"):
        assert metrics[name].shape == (4, 1)
        assert torch.equal(metrics[name], td["next", keys.METRICS][:, ENV_METRICS.index(name), None])
    assert td["next", keys.REWARD].shape == (4, 1)
    # teacher_obs = clean policy obs ++ privileged obs (no noise configured here)
    nxt = td["next"]
    torch.testing.assert_close(nxt[keys.TEACHER_OBS], torch.cat((nxt[keys.POLICY_OBS], nxt[keys.PRIVILEGED_OBS]), -1))


def test_metric_and_reward_columns_name_the_tables_and_reject_other_inputs():
    from tensordict import TensorDict

    table = torch.arange(2 * len(ENV_METRICS), dtype=torch.float32).reshape(2, len(ENV_METRICS))
    td = TensorDict({keys.METRICS: table, keys.REWARD_TERMS: torch.zeros(2, len(REWARD_TERM_NAMES))}, batch_size=[2])
    cols = metric_columns(td)
    assert cols["mpkpe"].tolist() == [[0.0], [float(len(ENV_METRICS))]]
    assert cols["fail_anchor_ori"].tolist() == table[:, ENV_METRICS.index("fail_anchor_ori"), None].tolist()
    cols["vel"].fill_(-1.0)  # views, not copies
    assert (table[:, ENV_METRICS.index("vel")] == -1).all()
    assert tuple(reward_term_columns(td)) == REWARD_TERM_NAMES
    with pytest.raises(KeyError, match="batch\\['next'\\]"):
        metric_columns(TensorDict({}, batch_size=[2]))
    with pytest.raises(ValueError, match="12 columns"):
        metric_columns(TensorDict({keys.METRICS: torch.zeros(2, 3)}, batch_size=[2]))


def test_perfect_tracking_gives_unit_rewards_and_zero_errors(env):
    env.reset()
    env.set_robot_to_reference()
    robot, ref = env.robot_state(), env.reference_state()
    terms = R.compute_rewards(
        env.cfg.rewards,
        robot,
        ref,
        torch.zeros(4, 29),
        torch.zeros(4, 29),
        env.soft_limits,
        torch.zeros(4, dtype=torch.long),
    )
    for name in TRACKING_TERMS:
        torch.testing.assert_close(terms[name], torch.ones(4), atol=1e-5, rtol=0)
    assert torch.all(terms["action_rate"] == 0) and torch.all(terms["joint_limit"] == 0)
    metrics = tracking_metrics(robot, ref)
    for name, value in metrics.items():
        assert torch.all(value.abs() < 1e-4), (name, value)
    # the anchor orientation observation is the identity's 6D
    torch.testing.assert_close(
        O.motion_anchor_ori_b(robot, ref), torch.tensor([[1.0, 0, 0, 1, 0, 0]]).expand(4, 6), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(O.motion_anchor_pos_b(robot, ref), torch.zeros(4, 3), atol=1e-5, rtol=0)
    assert not any(t.any() for t in compute_terminations(env.cfg.terminations, robot, ref).values())


def _tracked_state(env):
    """The robot put exactly on the reference, and that reference (frozen: later edits of the
    robot do not re-anchor it)."""
    env.reset()
    env.set_robot_to_reference()
    return env.robot_state(), env.reference_state()


def _rotated(quat, angle):
    """``quat`` turned by ``angle`` rad about the world z axis (error angle = ``angle``)."""
    r = torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]).expand_as(quat)
    return quat_mul(r, quat)


def test_each_tracking_reward_is_exp_minus_one_at_an_error_of_sigma(env):
    """An error of exactly σ in one quantity gives exp(−1) in its term and leaves the others at 1."""
    cfg = env.cfg.rewards
    robot, ref = _tracked_state(env)
    x = torch.tensor([1.0, 0.0, 0.0])
    edits = {  # term -> the robot state with that term's error set to sigma
        "body_pos": {"body_pos_w": robot.body_pos_w + cfg.body_pos_sigma * x},
        "body_ori": {"body_quat_w": _rotated(robot.body_quat_w, cfg.body_ori_sigma)},
        "body_lin_vel": {"body_lin_vel_w": robot.body_lin_vel_w + cfg.body_lin_vel_sigma * x},
        "body_ang_vel": {"body_ang_vel_w": robot.body_ang_vel_w + cfg.body_ang_vel_sigma * x},
    }
    for term, edit in edits.items():
        terms = R.compute_rewards(
            cfg,
            dataclasses.replace(robot, **edit),
            ref,
            torch.zeros(4, 29),
            torch.zeros(4, 29),
            env.soft_limits,
            torch.zeros(4, dtype=torch.long),
        )
        torch.testing.assert_close(terms[term], torch.full((4,), math.exp(-1)), atol=1e-5, rtol=0)
        for other in ("body_lin_vel", "body_ang_vel") if term in ("body_pos", "body_ori") else ("body_pos", "body_ori"):
            torch.testing.assert_close(terms[other], torch.ones(4), atol=1e-5, rtol=0)
    # the anchor terms see only the torso: move / turn it alone by sigma
    pos, quat = robot.body_pos_w.clone(), robot.body_quat_w.clone()
    pos[:, C.ANCHOR_BODY_ID] += cfg.anchor_pos_sigma * x
    quat[:, C.ANCHOR_BODY_ID] = _rotated(quat[:, C.ANCHOR_BODY_ID], cfg.anchor_ori_sigma)
    moved = dataclasses.replace(robot, body_pos_w=pos, body_quat_w=quat)
    torch.testing.assert_close(
        R.anchor_pos(moved, ref, cfg.anchor_pos_sigma), torch.full((4,), math.exp(-1)), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        R.anchor_ori(moved, ref, cfg.anchor_ori_sigma), torch.full((4,), math.exp(-1)), atol=1e-5, rtol=0
    )
    # twice sigma in position gives exp(-4): the error is squared
    far = dataclasses.replace(robot, body_pos_w=robot.body_pos_w + 2 * cfg.body_pos_sigma * x)
    torch.testing.assert_close(
        R.body_pos(far, ref, cfg.body_pos_sigma), torch.full((4,), math.exp(-4)), atol=1e-5, rtol=0
    )


def test_penalty_terms_at_known_errors():
    a = torch.zeros(2, 29)
    a[0, :2] = torch.tensor([1.0, 2.0])  # ||a - a_prev||^2 = 1 + 4
    a[1, 5] = -0.5
    torch.testing.assert_close(R.action_rate(a, torch.zeros(2, 29)), torch.tensor([5.0, 0.25]))
    torch.testing.assert_close(R.action_rate(a, a), torch.zeros(2))
    limits = torch.stack((torch.full((29,), -1.0), torch.full((29,), 1.0)), -1)
    q = torch.zeros(3, 29)
    q[0, 3] = 1.1  # 0.1 rad past the upper soft limit
    q[1, 0], q[1, 7] = -1.2, 1.3  # 0.2 below + 0.3 above
    q[2] = 0.99  # inside: no penalty
    torch.testing.assert_close(R.joint_limit(q, limits), torch.tensor([0.1, 0.5, 0.0]))
    torch.testing.assert_close(R.undesired_contacts(torch.tensor([0, 3])), torch.tensor([0.0, 3.0]))


def test_tracking_metrics_are_in_metres_and_radians(env):
    """A 5 cm body offset reads 0.05 (m, not 50 mm); a 0.1 rad joint offset reads 0.1 (rad)."""
    robot, ref = _tracked_state(env)
    off = dataclasses.replace(
        robot,
        body_pos_w=robot.body_pos_w + torch.tensor([0.03, 0.0, 0.04]),
        joint_pos=robot.joint_pos + 0.1,
        body_lin_vel_w=robot.body_lin_vel_w + torch.tensor([0.3, 0.4, 7.0]),
    )
    m = tracking_metrics(off, ref)
    for name, expected in (("mpkpe", 0.05), ("r_mpkpe", 0.05), ("anchor_pos", 0.05), ("mpjpe", 0.1), ("vel", 0.5)):
        torch.testing.assert_close(m[name], torch.full((4,), expected), atol=1e-5, rtol=0, msg=name)
    torch.testing.assert_close(
        tracking_metrics(dataclasses.replace(robot, body_quat_w=_rotated(robot.body_quat_w, 0.25)), ref)["anchor_ori"],
        torch.full((4,), 0.25),
        atol=1e-5,
        rtol=0,
    )


def test_forced_self_contact_is_counted_and_penalised(env):
    """Legs crossed in the air (left hip rolled inward by 0.5 rad): thighs and shins touch each other."""
    td = env.reset()
    env.set_robot_to_reference()
    env.physics.qpos[:, 2] += 0.5  # feet off the floor: only self-contact can fire
    env.physics.qpos[0, 7 + C.JOINT_NAMES.index("left_hip_roll_joint")] = -0.5
    env.physics.qpos[0, 7 + C.JOINT_NAMES.index("right_hip_roll_joint")] = 0.5
    env.mark_state_edited()
    nxt = env.step(td.set("action", torch.zeros(4, 29)))["next"]
    count = reward_term_columns(nxt)["undesired_contacts"].squeeze(-1)
    assert count[0] >= 2 and torch.all(count[1:] == 0), count
    terms = {k: v.squeeze(-1) for k, v in reward_term_columns(nxt).items()}
    no_contact = dict(terms, undesired_contacts=torch.zeros(4))
    penalty = R.total_reward(env.cfg.rewards, terms, env.cfg.step_dt) - R.total_reward(
        env.cfg.rewards, no_contact, env.cfg.step_dt
    )
    torch.testing.assert_close(penalty, env.cfg.rewards.undesired_contacts_weight * env.cfg.step_dt * count)


def test_total_reward_is_weighted_sum_times_dt():
    cfg = R.RewardConfig()
    terms = {name: torch.full((3,), float(i + 1)) for i, name in enumerate(cfg.weights())}
    expected = sum(w * (i + 1) for i, w in enumerate(cfg.weights().values())) * 0.02
    torch.testing.assert_close(R.total_reward(cfg, terms, 0.02), torch.full((3,), expected))
    terms["body_pos"] = torch.tensor([math.nan, 1.0, 1.0])  # non-finite terms count as zero
    out = R.total_reward(cfg, terms, 0.02)
    assert torch.isfinite(out).all() and out[0] == pytest.approx(expected - cfg.body_pos_weight * 0.02)


def test_env_reward_matches_reported_terms(env):
    td = env.rand_step(env.reset())
    nxt = td["next"]
    terms = {k: v.squeeze(-1) for k, v in reward_term_columns(nxt).items()}
    assert tuple(terms) == tuple(env.cfg.rewards.weights())
    torch.testing.assert_close(nxt[keys.REWARD].squeeze(-1), R.total_reward(env.cfg.rewards, terms, env.cfg.step_dt))


def test_6d_layout_is_first_two_columns_row_major():
    q = quat_from_euler_xyz(torch.tensor([0.3]), torch.tensor([-0.2]), torch.tensor([1.1]))
    Rm = quat_to_matrix(q)[0]
    expected = torch.stack([Rm[0, 0], Rm[0, 1], Rm[1, 0], Rm[1, 1], Rm[2, 0], Rm[2, 1]])
    torch.testing.assert_close(matrix_to_6d(Rm[None])[0], expected)
    # and quat_to_matrix agrees with MuJoCo
    import mujoco

    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q[0].double().numpy())
    np.testing.assert_allclose(Rm.numpy(), mat.reshape(3, 3), atol=1e-6)


def test_anchor_xy_termination_fires_on_horizontal_drift_only_when_set(env):
    env.reset()
    env.set_robot_to_reference()
    robot = env.robot_state()
    # shift the whole robot 0.4 m along x and 0.4 m along y (0.566 m horizontally), heights kept
    robot.body_pos_w = robot.body_pos_w + torch.tensor([0.4, 0.4, 0.0])
    ref = env._reference(robot)
    # the task's height-only check does not see it
    assert not compute_terminations(env.cfg.terminations, robot, ref)["anchor_pos"].any()
    # a 0.5 m drift threshold does, a 0.6 m one does not
    tight = dataclasses.replace(env.cfg.terminations, anchor_xy_threshold=0.5)
    loose = dataclasses.replace(env.cfg.terminations, anchor_xy_threshold=0.6)
    assert compute_terminations(tight, robot, ref)["anchor_pos"].all()
    assert not compute_terminations(loose, robot, ref)["anchor_pos"].any()
    with pytest.raises(ValueError, match="anchor_xy_threshold must be > 0"):
        dataclasses.replace(env.cfg.terminations, anchor_xy_threshold=0.0)


def test_forced_fall_triggers_anchor_terminations(env):
    env.reset()
    env.set_robot_to_reference()
    robot, ref = env.robot_state(), env.reference_state()
    # drop the whole robot by 0.4 m: anchor height and end-effector heights fail, orientation does not
    robot.body_pos_w = robot.body_pos_w - torch.tensor([0.0, 0.0, 0.4])
    ref = env._reference(robot)
    fails = compute_terminations(env.cfg.terminations, robot, ref)
    assert fails["anchor_pos"].all() and fails["ee_body_pos"].all() and not fails["anchor_ori"].any()
    # the easy-start curriculum switches the end-effector term off; the anchor terms stay
    loose = dataclasses.replace(env.cfg.terminations, end_effector=False)
    fails = compute_terminations(loose, robot, ref)
    assert fails["anchor_pos"].all() and not fails["ee_body_pos"].any() and not fails["anchor_ori"].any()
    # lie the robot down in the simulator (pitched 90 deg, pelvis at 0.15 m): every env fails
    td = env.reset()
    env.physics.qpos[:, 2] = 0.15
    env.physics.qpos[:, 3:7] = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]
    env.mark_state_edited()
    td = env.step(td.set("action", torch.zeros(4, 29)))
    assert td["next", keys.TERMINATED].all()
    assert not td["next", keys.TRUNCATED].any()
    # the fall is attributed to the terms that fired: the pelvis is 0.6 m low and the torso lies flat
    m = metric_columns(td["next"])
    assert (m["fail_anchor_pos"] == 1).all() and (m["fail_anchor_ori"] == 1).all()
    # a step on which nothing ends reports no failure term
    td = env.reset()
    env.set_robot_to_reference()
    td = env.step(td.set("action", torch.zeros(4, 29)))
    assert not td["next", keys.DONE].any()
    assert all((m == 0).all() for k, m in metric_columns(td["next"]).items() if k.startswith("fail_"))


def test_partial_reset_leaves_other_envs_untouched():
    env = make_env(4)
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set("action", torch.zeros(4, 29)))["next"]
    qpos_before = env.physics.qpos.copy()
    frames_before = env.frames.clone()
    steps_before = env.episode_steps.clone()
    reset_mask = torch.tensor([[True], [False], [False], [False]])
    out = env.reset(td.clone().set("_reset", reset_mask))
    qpos_after = env.physics.qpos.copy()
    np.testing.assert_array_equal(qpos_after[1:], qpos_before[1:])
    assert torch.equal(env.frames[1:], frames_before[1:]) and torch.equal(env.episode_steps[1:], steps_before[1:])
    assert env.episode_steps[0] == 0
    torch.testing.assert_close(out[keys.POLICY_OBS][1:], td[keys.POLICY_OBS][1:])
    assert not torch.equal(out[keys.POLICY_OBS][0], td[keys.POLICY_OBS][0])
    env.close()


def test_divergence_resets_only_that_env_and_is_counted():
    env = make_env(3)
    td = env.reset()
    env.physics.qvel[1] = np.nan
    td = env.step(td.set("action", torch.zeros(3, 29)))
    nxt = td["next"]
    assert metric_columns(nxt)["diverged"].squeeze(-1).tolist() == [0.0, 1.0, 0.0]
    assert nxt[keys.TRUNCATED].squeeze(-1).tolist() == [False, True, False]
    assert nxt[keys.REWARD][1].item() == 0.0
    assert torch.isfinite(nxt[keys.POLICY_OBS]).all() and torch.isfinite(nxt[keys.PRIVILEGED_OBS]).all()
    assert env.num_diverged == 1
    assert np.isfinite(env.physics.qvel[1]).all()
    # a NaN action is treated the same way instead of poisoning the simulator
    td = env.step(nxt.clone().set("action", torch.full((3, 29), math.nan)))
    assert metric_columns(td["next"])["diverged"].squeeze(-1).tolist() == [1.0, 1.0, 1.0]
    assert env.num_diverged == 4
    env.close()


def test_step_keeps_its_own_copy_of_the_action_and_zeroes_bad_rows():
    """The step works on the action's values, not on the caller's tensor: the kept last action is
    neither the caller's tensor nor changed when the caller reuses it; a row with a NaN / inf
    becomes zeros (and a divergence) while the other rows are kept exactly."""
    env = make_env(3)
    td = env.reset()
    action = torch.full((3, 29), 0.25)
    action[1, 4] = math.inf
    td = env.step(td.set("action", action))
    assert metric_columns(td["next"])["diverged"].squeeze(-1).tolist() == [0.0, 1.0, 0.0]
    expected = torch.full((3, 29), 0.25)
    expected[1] = 0.0
    assert torch.equal(env.last_action, expected)
    action.fill_(-3.0)  # the caller reuses its buffer
    assert torch.equal(env.last_action, expected)
    # the PD target commanded from it (row 1 was re-initialised: its target is the reset pose)
    commanded = env.default_joint_pos + env.action_scale * expected - env.encoder_bias
    assert torch.equal(env.prev_target[[0, 2]], commanded[[0, 2]])
    env.close()


def test_physics_rejects_targets_of_the_wrong_shape():
    """The physics call skips mujoco.rollout's own checks, so its inputs are checked first."""
    env = make_env(2)
    env.reset()
    with pytest.raises(ValueError, match=r"targets must be \(2, 4, 29\) or \(2, 29\), got \(2, 4, 28\)"):
        env.physics.step(np.zeros((2, 4, 28)), 4)
    with pytest.raises(ValueError, match=r"got \(3, 29\)"):
        env.physics.step(np.zeros((3, 29)), 4)
    before = env.physics.state.copy()
    env.physics.step(np.zeros((2, 29), dtype=np.float32), 4)  # held targets, any float dtype
    assert (env.physics.state[:, 0] > before[:, 0]).all()
    env.close()


def test_same_seed_same_rollout():
    outs = []
    for _ in range(2):
        env = make_env(3, seed=7)
        env.set_seed(7)
        g = torch.Generator().manual_seed(0)
        td = env.reset()
        obs = []
        for _ in range(10):
            td = env.step(td.set("action", torch.rand(3, 29, generator=g) - 0.5))
            obs.append(td["next", keys.PRIVILEGED_OBS])
            td = td["next"]
        outs.append(torch.stack(obs))
        env.close()
    assert torch.equal(outs[0], outs[1])


def test_observation_noise_only_on_the_noisy_terms():
    env = make_env(2, observation_noise=True)
    td = env.reset()
    noisy, clean = td[keys.POLICY_OBS], td[keys.TEACHER_OBS][:, :154]
    diff = (noisy - clean).abs()
    scale = policy_noise_scale()
    assert torch.all(diff <= scale + 1e-6)
    assert torch.all(diff[:, scale == 0] == 0)  # command and last action are never noisy
    assert torch.all(diff[:, scale > 0].amax(0) > 0)
    env.close()


def test_action_to_pd_target_and_delay():
    env = make_env(2)
    env.reset()
    env.delay[:] = torch.tensor([0, 2])
    prev = env.prev_target.clone()
    a = torch.ones(2, 29)
    targets = torch.from_numpy(env._pd_targets(a)).float()
    expected = (
        torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32)
        + torch.tensor(C.ACTION_SCALE, dtype=torch.float32)
        - env.encoder_bias
    )
    torch.testing.assert_close(targets[0], expected[0].expand(4, 29))
    torch.testing.assert_close(targets[1, :2], prev[1].expand(2, 29))  # delayed 2 substeps = 10 ms
    torch.testing.assert_close(targets[1, 2:], expected[1].expand(2, 29))
    env.close()


def test_delay_longer_than_a_control_step():
    """30 ms = 6 substeps at decimation 4: substeps 0-1 use the target of two steps ago,
    2-3 the previous one; the real G1's 18-30 ms must be representable."""
    from robodreamer.envs.mdp.events import ActionDelayConfig

    cfg = G1TrackingConfig(num_envs=1, seed=0)
    cfg.events.action_delay = ActionDelayConfig(6, 6)
    env = G1TrackingEnv(cfg, "stand")
    env.reset()
    assert int(env.delay[0]) == 6 and env.target_history.shape[1] == 2
    reset_pose = env.prev_target.clone()
    base = torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32) - env.encoder_bias
    scale = torch.tensor(C.ACTION_SCALE, dtype=torch.float32)
    rows = [torch.from_numpy(env._pd_targets(torch.full((1, 29), float(k)))).float()[0] for k in (1, 2, 3)]
    torch.testing.assert_close(rows[0], reset_pose.expand(4, 29))  # nothing commanded 20-30 ms ago yet
    torch.testing.assert_close(rows[1][:2], reset_pose.expand(2, 29))
    torch.testing.assert_close(rows[1][2:], (base + 1 * scale).expand(2, 29))  # step 1's command, 30 ms late
    torch.testing.assert_close(rows[2][:2], (base + 1 * scale).expand(2, 29))
    torch.testing.assert_close(rows[2][2:], (base + 2 * scale).expand(2, 29))
    env.close()


def test_bad_config_raises_clear_errors():
    with pytest.raises(ValueError, match="num_envs"):
        G1TrackingConfig(num_envs=0)
    with pytest.raises(ValueError, match="decimation"):
        G1TrackingConfig(decimation=0)
    from robodreamer.envs.mdp.events import ActionDelayConfig

    with pytest.raises(ValueError, match="min_substeps"):
        ActionDelayConfig(min_substeps=3, max_substeps=1)


def test_adaptive_sampler_moves_starts_towards_failures():
    from robodreamer.envs.mdp.sampling import AdaptiveStartSampler, SamplingConfig

    lengths = torch.tensor([500])
    s = AdaptiveStartSampler(SamplingConfig(mode="adaptive", alpha=1.0), lengths, fps=50.0)
    assert s.num_bins == [11]
    torch.testing.assert_close(s.probabilities(0), torch.full((11,), 1 / 11))
    s.record_failures(torch.zeros(20, dtype=torch.long), torch.full((20,), 260))  # all in bin 5
    s.update()
    p = s.probabilities(0)
    assert p.argmax() == 5 and p[5] > 0.9
    frames = s.sample(torch.zeros(2000, dtype=torch.long), torch.Generator().manual_seed(0))
    in_bin = ((frames * 11) // 500 == 5).float().mean()
    assert in_bin > 0.85 and frames.min() >= 0 and frames.max() <= 499
    assert torch.all(
        AdaptiveStartSampler(SamplingConfig(mode="start"), lengths).sample(
            torch.zeros(5, dtype=torch.long), torch.Generator()
        )
        == 0
    )


def test_domain_randomisation_gives_each_world_its_parameters():
    env = make_env(3)
    models = env.physics._models
    foot = env.physics._foot_geoms
    frictions = [m.geom_friction[foot[0], 0] for m in models]
    assert len(set(frictions)) == 3 and all(0.3 <= f <= 1.2 for f in frictions)
    torso = env.model.body("torso_link").id
    offsets = np.stack([m.body_ipos[torso] - env.model.body_ipos[torso] for m in models])
    assert (
        np.all(np.abs(offsets[:, 0]) <= 0.025) and np.all(np.abs(offsets[:, 1:]) <= 0.05) and np.abs(offsets).sum() > 0
    )
    assert torch.all(env.encoder_bias.abs() <= 0.01) and env.encoder_bias.abs().sum() > 0
    env.close()
    nominal = make_env(2)
    nominal.cfg.events.domain_randomization.enabled = False
    nominal._sample_world_params()
    assert nominal.physics._models[0] is nominal.model and torch.all(nominal.encoder_bias == 0)
    nominal.close()


def test_reset_noise_draws_equal_one_draw_per_component():
    """The RSI and push samplers draw all components in one call; the values must be exactly
    those of one U(-a, a) draw per component, in order (the env's reference rollout relies on it)."""
    from robodreamer.envs.mdp import events as ev

    cfg = ev.ResetNoiseConfig()
    for n in (1, 5, 20, 64):  # 20: vectorised ops with a scalar tail
        g = torch.Generator().manual_seed(11)
        dp, dq = ev.sample_root_pose_noise(cfg, n, g)
        dv, dw = ev.sample_root_velocity(cfg.lin_vel_xy, cfg.lin_vel_z, cfg.ang_vel_xy, cfg.ang_vel_z, n, g)
        after = torch.rand(3, generator=g)
        g = torch.Generator().manual_seed(11)
        one = [
            ev._uniform((-a, a), (n,), g)
            for a in (
                cfg.pos_xy,
                cfg.pos_xy,
                cfg.pos_z,
                cfg.roll_pitch,
                cfg.roll_pitch,
                cfg.yaw,
                cfg.lin_vel_xy,
                cfg.lin_vel_xy,
                cfg.lin_vel_z,
                cfg.ang_vel_xy,
                cfg.ang_vel_xy,
                cfg.ang_vel_z,
            )
        ]
        assert torch.equal(dp, torch.stack(one[:3], -1))
        assert torch.equal(dq, quat_from_euler_xyz(*one[3:6]))
        assert torch.equal(dv, torch.stack(one[6:9], -1)) and torch.equal(dw, torch.stack(one[9:], -1))
        assert torch.equal(after, torch.rand(3, generator=g))  # the generator advanced by exactly 12 n draws
        assert (
            dp[:, :2].abs().max() <= cfg.pos_xy
            and dp[:, 2].abs().max() <= cfg.pos_z
            and dw[:, 2].abs().max() <= cfg.ang_vel_z
        )


def test_push_changes_root_velocity_on_schedule():
    env = make_env(2)
    env.reset()
    env.push_timer[:] = torch.tensor([1, 1000])
    before = env.physics.qvel[:, :3].copy()
    env._apply_pushes()
    kick = env.physics.qvel[:, :3] - before
    assert np.all(np.abs(kick[0, :2]) <= 0.5) and np.abs(kick[0]).sum() > 0 and np.abs(kick[0, 2]) <= 0.2
    assert np.all(kick[1] == 0)
    assert 50 <= env.push_timer[0] <= 150  # next push in U(1, 3) s = 50..150 control steps
    env.close()


def test_random_first_time_out_spreads_the_first_episode_and_keeps_the_rest():
    """Without terminations every env times out after max_episode_steps; with
    random_first_time_out the first time-outs fall on random steps in [1, max], and every
    later episode lasts exactly max_episode_steps again."""

    def time_outs(random_first: bool) -> list[list[int]]:
        cfg = G1TrackingConfig(num_envs=8, seed=3)
        cfg.terminations.enabled = False
        cfg.terminations.episode_length_s = 0.2  # 10 control steps
        cfg.terminations.random_first_time_out = random_first
        e = G1TrackingEnv(cfg, "stand")
        assert e.cfg.max_episode_steps == 10
        ends = [[] for _ in range(8)]
        td = e.reset()
        for t in range(1, 31):
            stepped, td = e.step_and_maybe_reset(
                td.set(keys.ACTION, torch.zeros(8, C.NUM_JOINTS))
            )  # resets the done envs
            for i in stepped["next", keys.TRUNCATED].reshape(8).nonzero().flatten().tolist():
                ends[i].append(t)
        e.close()
        return ends

    fixed = time_outs(False)
    assert fixed == [[10, 20, 30]] * 8
    spread = time_outs(True)
    firsts = [ends[0] for ends in spread]
    assert all(1 <= f <= 10 for f in firsts) and len(set(firsts)) > 1
    for ends in spread:  # after the first, every episode is the full 10 steps
        assert all(b - a == 10 for a, b in zip(ends, ends[1:])) and len(ends) >= 2


def test_reference_preview_is_the_future_reference_torso_in_the_robot_torso_frame():
    from robodreamer.utils.quat import quat_apply_inverse

    plain, preview = make_env(2, clip="walk"), make_env(2, clip="walk", reference_preview=(1, 5))
    try:
        assert preview.cfg.teacher_obs_dim == 446 and preview.observation_spec[keys.TEACHER_OBS].shape == (2, 446)
        td_plain, td = plain.reset(), preview.reset()
        # the preview is appended: the task's 440 values are unchanged
        assert torch.equal(td[keys.TEACHER_OBS][:, :440], td_plain[keys.TEACHER_OBS])
        last = int(preview.motion.lengths[0]) - 1
        preview.frames[:] = torch.tensor([300, last - 2])  # env 1 steps to last - 1: offset 5 is past the clip's end
        preview.set_robot_to_reference()
        td = preview.step(td.set(keys.ACTION, torch.zeros(2, C.NUM_JOINTS)))["next"]
        robot, frames = preview.robot_state(), preview.frames.clone()
        assert frames.tolist() == [301, last - 1]
        expected = []
        for k in (1, 5):
            ref = preview.motion.get_frames(preview.clip_ids, torch.clamp(frames + k, max=last))
            expected.append(
                quat_apply_inverse(robot.anchor_quat_w, ref.body_pos_w[:, C.ANCHOR_BODY_ID] - robot.anchor_pos_w)
            )
        torch.testing.assert_close(td[keys.TEACHER_OBS][:, 440:], torch.cat(expected, -1), atol=1e-5, rtol=0)
        # env 1: both offsets read the clip's last frame
        torch.testing.assert_close(td[keys.TEACHER_OBS][1, 440:443], td[keys.TEACHER_OBS][1, 443:446])
        assert not torch.allclose(td[keys.TEACHER_OBS][0, 440:443], td[keys.TEACHER_OBS][0, 443:446], atol=1e-3)
    finally:
        plain.close()
        preview.close()
    for bad, match in (((0,), "in \\[1, 250\\]"), ((3, 3), "repeated"), ((1.5,), "in \\[1, 250\\]"), (5, "tuple")):
        with pytest.raises(ValueError, match=match):
            G1TrackingConfig(reference_preview=bad)
