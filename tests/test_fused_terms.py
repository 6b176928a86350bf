"""The fused post-physics kernel (robodreamer.envs.fused) computes what the PyTorch terms of
robodreamer.envs.mdp compute: every reward term, the reward, every termination flag, every
metric and both observation groups, on random states and inside the env."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from robodreamer import keys
from robodreamer.assets import G1ModelConfig, load_g1_model, soft_joint_limits
from robodreamer.assets import g1_constants as C
from robodreamer.envs import fused as F
from robodreamer.envs.mdp.rewards import RewardConfig
from robodreamer.envs.mdp.terminations import TerminationConfig

pytestmark = pytest.mark.skipif(not F.fused_available(), reason=f"fused env kernel unavailable: {F.fused_status()}")


@pytest.fixture(scope="module")
def model():
    return load_g1_model(G1ModelConfig(visuals=False))


@pytest.fixture(scope="module")
def terms(model):
    return F.FusedTerms(
        model, 0.02, np.array([0.03, 0.0, 0.1]), np.asarray(C.DEFAULT_JOINT_POS), soft_joint_limits(model)
    )


def _inputs(n, seed):
    g = torch.Generator().manual_seed(seed)
    robot, frames = F._random_states(n, g)
    action, last = torch.randn(n, 29, generator=g), torch.randn(n, 29, generator=g)
    contacts = torch.randint(0, 5, (n,), generator=g)
    bias = torch.randn(n, 29, generator=g) * 0.01
    return robot, frames, action, last, contacts, bias


@pytest.mark.parametrize("n", [1, 37])
@pytest.mark.parametrize(
    "term_cfg",
    [
        TerminationConfig(),
        TerminationConfig(anchor_xy_threshold=0.4),
        TerminationConfig(enabled=False),
        TerminationConfig(end_effector=False, anchor_height_threshold=0.6),
    ],
    ids=["default", "xy_drift", "disabled", "no_end_effector"],
)
def test_kernel_equals_torch_terms_on_random_states(terms, n, term_cfg):
    rew_cfg = RewardConfig(body_pos_sigma=0.5, action_rate_weight=-0.3, scale_by_dt=n == 1)
    robot, frames, action, last, contacts, bias = _inputs(n, seed=n)
    worst = F.compare_with_torch_terms(terms, rew_cfg, term_cfg, 0.02, robot, frames, action, last, contacts, bias)
    assert worst["fails"] == 0
    for name, err in worst.items():
        assert err < 2e-5, f"{name}: max |fused - torch| = {err:.2e}"


def test_random_states_exercise_every_termination_branch(terms):
    """The equivalence above is only as strong as its inputs: on these states each failure term
    fires for some worlds and not for others."""
    robot, frames, action, last, contacts, _ = _inputs(37, seed=37)
    _, _, fails, _ = terms.score(robot, frames, action, last, contacts, RewardConfig(), TerminationConfig())
    per_term = fails.float().mean(0)
    assert ((per_term > 0) & (per_term < 1)).all(), per_term


def test_perfect_track_scores_one_and_zero_errors(terms):
    """Robot = reference: every tracking reward term is exactly 1 and every metric 0."""
    robot, frames, action, _, _, _ = _inputs(5, seed=1)
    robot.joint_pos = torch.tensor(C.DEFAULT_JOINT_POS, dtype=torch.float32).expand(5, 29).clone()  # within limits
    for f in F.FRAME_FIELDS:
        setattr(frames, f, getattr(robot, f).clone())
    t, reward, fails, metrics = terms.score(
        robot, frames, action, action, torch.zeros(5, dtype=torch.long), RewardConfig(), TerminationConfig()
    )
    torch.testing.assert_close(t[:, :6], torch.ones(5, 6), atol=1e-6, rtol=0)
    assert torch.equal(t[:, 6:], torch.zeros(5, 3))  # no action change, within the limits, no contacts
    torch.testing.assert_close(reward, torch.full((5,), 0.02 * 5.0))  # dt x (1 + 1 + 1 + 1 + 0.5 + 0.5)
    assert not fails.any()
    assert torch.equal(metrics[:, [0, 1, 2, 3, 4, 5, 7]], torch.zeros(5, 7))
    assert metrics[:, 6].abs().max() < 1e-3  # the anchor's angle to itself: float32 rounding of |q - q|


def test_read_robot_equals_mujoco_kinematics(model, terms):
    """Body poses and origin velocities from the C loop equal the Python per-world loop and
    MuJoCo's mj_objectVelocity; the IMU velocimeter equals the torch expression."""
    import mujoco

    from robodreamer.envs.kinematics import BodyKinematics
    from robodreamer.utils.quat import quat_apply_inverse

    rng = np.random.default_rng(0)
    n = 6
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    qpos = np.concatenate([rng.normal(size=(n, 3)), quat, rng.normal(size=(n, 29)) * 0.4], axis=1)
    qvel = rng.normal(size=(n, 35))
    state = terms.read_robot(qpos, qvel)
    xpos, xquat, lin, ang = BodyKinematics(model).forward(qpos, qvel)
    for a, b in (
        (state.body_pos_w, xpos),
        (state.body_quat_w, xquat),
        (state.body_lin_vel_w, lin),
        (state.body_ang_vel_w, ang),
    ):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos[2], qvel[2]
    mujoco.mj_forward(model, d)
    v6 = np.zeros(6)
    mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, 5, v6, 0)
    np.testing.assert_allclose(state.body_ang_vel_w[2, 4].numpy(), v6[:3], atol=1e-5)
    np.testing.assert_allclose(state.body_lin_vel_w[2, 4].numpy(), v6[3:], atol=1e-5)
    torch.testing.assert_close(state.joint_pos, torch.from_numpy(qpos[:, 7:]).float())
    torch.testing.assert_close(state.root_ang_vel_b, torch.from_numpy(qvel[:, 3:6]).float())
    imu = torch.tensor([0.03, 0.0, 0.1])
    v_b = quat_apply_inverse(state.body_quat_w[:, 0], state.body_lin_vel_w[:, 0]) + torch.cross(
        state.root_ang_vel_b, imu.expand(n, 3), dim=-1
    )
    torch.testing.assert_close(state.root_lin_vel_b, v_b, atol=1e-6, rtol=1e-6)


def test_reference_rows_read_the_library_tables_as_get_frames_gathers_them(terms):
    """The env hands the kernel the motion library's tables and each world's (clip, frame); the
    results must equal, bit for bit, those against the frames get_frames gathers, including a
    frame past its clip's end (clamped to the last frame) and a negative one (the first)."""
    from robodreamer.motion import MotionLibrary

    lib = MotionLibrary(["arm_wave", "walk"])
    n = 7
    robot, _, action, last, contacts, bias = _inputs(n, seed=4)
    clip_ids = torch.tensor([0, 1, 1, 0, 1, 0, 1])
    frame_ids = torch.tensor([0, 3, 10_000, -2, 57, 120, 1])
    rows = F.ReferenceRows(lib.all_frames(), clip_ids, frame_ids, lib.starts, lib.lengths)
    gathered = lib.get_frames(clip_ids, frame_ids)
    for a, b in zip(
        terms.score(robot, rows, action, last, contacts, RewardConfig(), TerminationConfig()),
        terms.score(robot, gathered, action, last, contacts, RewardConfig(), TerminationConfig()),
    ):
        assert torch.equal(a, b)
    for a, b in zip(terms.observe(robot, rows, last, bias), terms.observe(robot, gathered, last, bias)):
        assert torch.equal(a, b)
    bad = F.ReferenceRows(lib.all_frames(), torch.tensor([0, 2, 0, 0, 0, 0, 0]), frame_ids, lib.starts, lib.lengths)
    with pytest.raises(RuntimeError, match=r"clip id 2 of world 1 is not in \[0, 2\)"):
        terms.observe(robot, bad, last, bias)
    with pytest.raises(RuntimeError, match="one value per world"):
        terms.score(
            robot, rows._replace(frame_ids=frame_ids[:3]), action, last, contacts, RewardConfig(), TerminationConfig()
        )


def test_bad_inputs_raise_a_clear_error(terms):
    robot, frames, action, last, contacts, bias = _inputs(3, seed=0)
    with pytest.raises(RuntimeError, match="action must be float32 on the CPU"):
        terms.score(robot, frames, action.double(), last, contacts, RewardConfig(), TerminationConfig())
    with pytest.raises(RuntimeError, match="encoder_bias must hold 29 floats per world"):
        terms.observe(robot, frames, last, bias[:2])
    with pytest.raises(RuntimeError, match=r"qpos \(N, 36\)"):
        terms.read_robot(np.zeros((2, 30)), np.zeros((2, 35)))
    with pytest.raises(ValueError, match="needs the G1 model"):
        import mujoco

        F.FusedTerms(
            mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"),
            0.02,
            np.zeros(3),
            np.zeros(29),
            np.zeros((29, 2)),
        )


def test_a_reward_config_with_other_terms_is_refused(terms):
    """The kernel's terms are fixed; a config that weighs other terms gets a clear error, not
    weights applied to the wrong terms."""

    class Extra(RewardConfig):
        def weights(self):
            return {"alive": 1.0, **super().weights()}

    robot, frames, action, last, contacts, _ = _inputs(2, seed=0)
    with pytest.raises(ValueError, match="fused_terms=False"):
        terms.score(robot, frames, action, last, contacts, Extra(), TerminationConfig())


def test_env_paths_agree_step_by_step():
    """Two envs, same seed and actions, one on the kernel and one on the PyTorch terms: every
    output key agrees at every step (random actions: falls, partial resets, pushes, DR, noise)."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    envs = [
        G1TrackingEnv(G1TrackingConfig(num_envs=6, seed=2, observation_noise=True, num_threads=1, fused_terms=f))
        for f in (True, False)
    ]
    assert envs[0].fused is not None and envs[1].fused is None
    tds = [e.reset() for e in envs]
    g = torch.Generator().manual_seed(0)
    dones = 0
    for _ in range(40):
        a = (torch.rand(6, 29, generator=g) * 2 - 1) * 3.0  # large: robots fall within the run
        outs = []
        for e, td in zip(envs, tds):
            td.set(keys.ACTION, a.clone())
            out, nxt = e.step_and_maybe_reset(td)
            outs.append(out["next"])
            tds[envs.index(e)] = nxt
        for key in outs[1].keys(include_nested=True, leaves_only=True):
            x, y = outs[0][key], outs[1][key]
            if x.dtype == torch.bool:
                assert torch.equal(x, y), key
            else:
                torch.testing.assert_close(x, y, atol=2e-5, rtol=1e-5, msg=lambda m, key=key: f"{key}: {m}")
        dones += int(outs[1][keys.DONE].sum())
    assert dones >= 3  # partial resets were exercised
    for e in envs:
        e.close()


def test_config_edits_take_effect_at_the_next_step():
    """A curriculum edits the termination config between iterations: the kernel sees it."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    env = G1TrackingEnv(G1TrackingConfig(num_envs=4, seed=0, num_threads=1))
    td = env.reset()
    td.set(keys.ACTION, torch.full((4, 29), 3.0))
    env.cfg.terminations.anchor_height_threshold = 1e-6  # any height gap ends the episode
    assert env.step(td)["next", keys.TERMINATED].all()
    env.reset()
    env.cfg.terminations.enabled = False
    assert not env.step(td)["next", keys.TERMINATED].any()
    env.cfg.rewards.action_rate_weight = 0.0
    env.cfg.rewards.joint_limit_weight = 0.0
    env.cfg.rewards.undesired_contacts_weight = 0.0
    for name in ("body_pos", "body_ori", "body_lin_vel", "body_ang_vel", "anchor_pos", "anchor_ori"):
        setattr(env.cfg.rewards, f"{name}_weight", 0.0)
    assert torch.equal(env.step(td)["next", keys.REWARD], torch.zeros(4, 1))
    env.close()


def test_kernel_can_be_switched_off():
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    env = G1TrackingEnv(G1TrackingConfig(num_envs=2, fused_terms=False))
    assert env.fused is None
    env.close()
    code = (
        "from robodreamer.envs import fused, G1TrackingEnv, G1TrackingConfig; "
        "assert not fused.fused_available(); print(fused.fused_status()); "
        "assert G1TrackingEnv(G1TrackingConfig(num_envs=2)).fused is None"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "ROBODREAMER_FUSED_ENV": "0"},
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert "disabled by ROBODREAMER_FUSED_ENV" in res.stdout
