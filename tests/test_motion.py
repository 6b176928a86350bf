"""Tests of robodreamer.motion: formats, 50 Hz conversion + FK, library lookup, built-in
clips, stability filter, bad-input errors and the CLI handlers. Values, not just shapes."""

from __future__ import annotations

import argparse
import dataclasses

import mujoco
import numpy as np
import pytest
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.motion import (
    BUILTIN_CLIPS,
    DEFAULT_CLIP,
    MotionClip,
    MotionFormatError,
    MotionFrames,
    MotionLibrary,
    builtin_clip,
    clip_from_qpos,
    load_motion,
    motion_filter,
    save_csv,
    save_motion,
)
from robodreamer.motion.cli import add_commands
from robodreamer.motion.convert import quat_angular_velocity, resample_times
from robodreamer.motion.filter import _distance_to_hull, convex_hull, longest_false_run
from robodreamer.motion.kinematics import center_of_mass, fk_model, foot_points, forward_kinematics
from robodreamer.motion.rotations import (
    axis_angle_to_quat,
    quat_conj,
    quat_mul,
    quat_rotate_inverse,
    quat_to_axis_angle,
    wxyz_to_xyzw,
)

DT = 0.02


@pytest.fixture(scope="module")
def walk() -> MotionClip:
    return builtin_clip("walk")


@pytest.fixture(scope="module")
def wave() -> MotionClip:
    return builtin_clip("arm_wave")


def _qvel_of(clip: MotionClip, k: int) -> np.ndarray:
    """MuJoCo qvel of frame k (root angular velocity rotated into the body frame)."""
    q = clip.body_quat_w[k, 0].astype(np.float64)
    w_body = quat_rotate_inverse(q, clip.body_ang_vel_w[k, 0].astype(np.float64))
    return np.concatenate((clip.body_lin_vel_w[k, 0], w_body, clip.joint_vel[k])).astype(np.float64)


def _write_csv(path, rows: np.ndarray) -> None:
    np.savetxt(path, rows, delimiter=",", fmt="%.9g")


def _csv_rows(clip: MotionClip) -> np.ndarray:
    q = clip.qpos()
    q[:, 3:7] = wxyz_to_xyzw(q[:, 3:7])
    return q


# ------------------------------------------------------------------ formats / round trips


def test_npz_round_trip_is_exact(tmp_path, walk):
    path = save_motion(walk, tmp_path / "walk.npz")
    with np.load(path) as raw:
        assert set(raw.files) == {
            "fps", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w",
            "body_ang_vel_w", "joint_names", "body_names",
        }  # fmt: skip
        assert raw["fps"].shape == (1,) and raw["fps"][0] == 50.0
        assert tuple(raw["body_names"]) == C.BODY_NAMES
    back = load_motion(path)
    assert back.name == "walk" and back.fps == 50.0
    for key, arr in walk.arrays().items():
        got = getattr(back, key)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, arr, err_msg=key)
    assert back.joint_names == C.JOINT_NAMES and back.body_names == C.BODY_NAMES


@pytest.mark.parametrize("name", ["arm_wave", "walk"])
def test_csv_30fps_round_trip_matches_50hz_clip(tmp_path, name):
    """50 Hz -> 30 fps CSV -> 50 Hz: two lerp/slerp passes. Tolerances: joint angles
    0.01 rad, body positions 5 mm, body quaternion components 5e-3 (measured: 6.6 mrad,
    2.1 mm, 3.2e-3 on walk). The output grid stops before the last input time, so the
    reloaded clip is 2 frames shorter; frame k is compared with frame k."""
    clip = builtin_clip(name)
    path = save_csv(clip, tmp_path / f"{name}.csv", fps=30)
    rows = np.loadtxt(path, delimiter=",")
    assert rows.shape == (int(np.ceil(clip.duration * 30)), 36)
    # xyzw on disk
    np.testing.assert_allclose(rows[0, 3:7], wxyz_to_xyzw(clip.body_quat_w[0, 0]), atol=1e-7)
    back = load_motion(path)
    assert back.fps == 50.0
    n = back.num_frames
    assert clip.num_frames - 3 <= n <= clip.num_frames
    assert np.abs(back.joint_pos - clip.joint_pos[:n]).max() < 0.01
    assert np.abs(back.body_pos_w - clip.body_pos_w[:n]).max() < 0.005
    assert np.abs(back.body_quat_w - clip.body_quat_w[:n]).max() < 0.005


def test_csv_input_fps_override_changes_duration(tmp_path, wave):
    path = save_csv(wave, tmp_path / "w.csv", fps=30)
    rows = np.loadtxt(path, delimiter=",")
    c30 = load_motion(path)
    c60 = load_motion(path, input_fps=60)
    assert c30.duration == pytest.approx((len(rows) - 1) / 30, abs=0.021)
    assert c60.duration == pytest.approx((len(rows) - 1) / 60, abs=0.021)


def test_resampling_grid_follows_csv_to_npz():
    # N = 31 frames at 30 fps span 1 s; outputs t_k = k/50 < 1 -> 50 frames, last input not reproduced
    i0, i1, blend = resample_times(31, 30.0, 50.0)
    assert len(i0) == 50
    t = np.arange(50) / 50.0
    np.testing.assert_array_equal(i0, np.floor(t * 30 + 1e-9).astype(int))
    np.testing.assert_allclose(blend, t * 30 - i0, atol=1e-9)
    np.testing.assert_array_equal(i1, np.minimum(i0 + 1, 30))


def test_clip_from_qpos_resamples_linearly_and_slerps():
    n = 31
    t_in = np.arange(n) / 30.0
    qpos = np.zeros((n, 36))
    qpos[:, 0] = 0.3 * t_in  # constant root velocity
    qpos[:, 2] = 0.76
    yaw = 0.8 * t_in  # constant yaw rate 0.8 rad/s
    qpos[:, 3] = np.cos(yaw / 2)
    qpos[:, 6] = np.sin(yaw / 2)
    qpos[:, 7:] = C.DEFAULT_JOINT_POS + 0.5 * t_in[:, None]  # joints move at 0.5 rad/s
    clip = clip_from_qpos(qpos, 30.0, "ramp")
    t = np.arange(clip.num_frames) * DT
    assert clip.num_frames == 50
    np.testing.assert_allclose(clip.body_pos_w[:, 0, 0], 0.3 * t, atol=1e-6)
    np.testing.assert_allclose(clip.joint_pos, C.DEFAULT_JOINT_POS + 0.5 * t[:, None], atol=1e-6)
    np.testing.assert_allclose(clip.joint_vel, 0.5, atol=1e-5)
    np.testing.assert_allclose(clip.body_lin_vel_w[:, 0], np.tile([0.3, 0, 0], (50, 1)), atol=1e-5)
    np.testing.assert_allclose(clip.body_ang_vel_w[:, 0], np.tile([0, 0, 0.8], (50, 1)), atol=1e-5)
    # joints all move at 0.5 rad/s about parallel (y) axes in the legs: the knee link's
    # angular velocity is the root's plus hip pitch + knee rates about the leg's y axis
    knee = C.BODY_NAMES.index("left_knee_link")
    assert np.isfinite(clip.body_ang_vel_w).all()
    assert np.linalg.norm(clip.body_ang_vel_w[:, knee] - clip.body_ang_vel_w[:, 0], axis=1).min() > 0.5


def test_root_angular_velocity_matches_quaternion_derivative():
    """A rotation at constant world rate ω: q(t) = exp(tω) q0, so ω is recovered exactly,
    at the ends too (copied from the neighbours)."""
    rng = np.random.default_rng(3)
    omega = np.array([0.7, -1.1, 2.3])
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    t = np.arange(40) * DT
    quat = quat_mul(axis_angle_to_quat(t[:, None] * omega), q0)
    np.testing.assert_allclose(quat_angular_velocity(quat, DT), np.tile(omega, (40, 1)), atol=1e-9)
    # through the whole pipeline, with FK
    qpos = np.zeros((40, 36))
    qpos[:, 2] = 1.0
    qpos[:, 3:7] = quat
    qpos[:, 7:] = C.DEFAULT_JOINT_POS
    clip = clip_from_qpos(qpos, 50.0, "spin")
    np.testing.assert_allclose(clip.body_ang_vel_w[:, 0], np.tile(omega, (40, 1)), atol=1e-5)
    # fixed joints: every body spins with the root
    np.testing.assert_allclose(clip.body_ang_vel_w, np.broadcast_to(omega, (40, 30, 3)), atol=1e-5)


# ------------------------------------------------------------------ kinematics


def test_fk_body_data_equals_mujoco_on_random_frames(walk):
    model, _ = fk_model()
    data = mujoco.MjData(model)
    res = np.zeros(6)
    rng = np.random.default_rng(0)
    for k in rng.choice(walk.num_frames, size=8, replace=False):
        data.qpos[:] = walk.qpos()[k]
        data.qvel[:] = _qvel_of(walk, k)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(walk.body_pos_w[k], data.xpos[1:], atol=2e-6)
        np.testing.assert_allclose(walk.body_quat_w[k], data.xquat[1:], atol=2e-6)
        for b in range(1, 31):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, res, 0)
            np.testing.assert_allclose(walk.body_ang_vel_w[k, b - 1], res[:3], atol=1e-5)
            np.testing.assert_allclose(walk.body_lin_vel_w[k, b - 1], res[3:], atol=1e-5)
        np.testing.assert_allclose(walk.joint_pos[k], data.qpos[7:], atol=0)


def test_forward_kinematics_equals_mj_forward_float64():
    """Random states, including random root orientation and body-frame root ω."""
    model, _ = fk_model()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    qpos = np.zeros((6, 36))
    qpos[:, :3] = rng.normal(size=(6, 3))
    q = rng.normal(size=(6, 4))
    qpos[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    qpos[:, 7:] = C.DEFAULT_JOINT_POS + rng.normal(scale=0.3, size=(6, 29))
    qvel = rng.normal(size=(6, 35))
    kin = forward_kinematics(qpos, qvel)
    res = np.zeros(6)
    for k in range(6):
        data.qpos[:], data.qvel[:] = qpos[k], qvel[k]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(kin.body_pos_w[k], data.xpos[1:], atol=1e-12)
        np.testing.assert_allclose(kin.body_quat_w[k], data.xquat[1:], atol=1e-12)
        np.testing.assert_allclose(kin.com_w[k], data.subtree_com[1], atol=1e-12)
        for b in range(1, 31):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, res, 0)
            np.testing.assert_allclose(kin.body_lin_vel_w[k, b - 1], res[3:], atol=1e-10)
            np.testing.assert_allclose(kin.body_ang_vel_w[k, b - 1], res[:3], atol=1e-10)
    # the pelvis origin velocity is the free joint's linear velocity
    np.testing.assert_allclose(kin.body_lin_vel_w[:, 0], qvel[:, :3], atol=1e-12)
    # the body-pose CoM formula equals MuJoCo's subtree_com
    np.testing.assert_allclose(center_of_mass(kin.body_pos_w, kin.body_quat_w), kin.com_w, atol=1e-12)


def test_origin_velocity_equals_derivative_of_origin_position():
    """v_o from cvel is d/dt xpos (a tiny step along qvel), not the body-CoM velocity."""
    model, _ = fk_model()
    rng = np.random.default_rng(2)
    qpos = np.zeros(36)
    qpos[2], qpos[3] = 0.8, 1.0
    qpos[7:] = C.DEFAULT_JOINT_POS + rng.normal(scale=0.3, size=29)
    qvel = rng.normal(size=35)
    eps = 1e-7
    q2 = qpos.copy()
    mujoco.mj_integratePos(model, q2, qvel, eps)
    kin = forward_kinematics(np.stack((qpos, q2)), np.stack((qvel, qvel)))
    fd = (kin.body_pos_w[1] - kin.body_pos_w[0]) / eps
    np.testing.assert_allclose(kin.body_lin_vel_w[0], fd, atol=1e-5)


@pytest.mark.parametrize("name", ["arm_wave", "walk"])
def test_body_velocities_consistent_with_finite_differences(name):
    """Central differences of the stored body poses vs the stored velocities (interior
    frames). Both are O(dt²) approximations; measured max gaps are 3.4e-3 m/s and about
    the same in rad/s for walk (peak speeds 1.4 m/s), tolerance 1 cm/s / 0.02 rad/s."""
    clip = builtin_clip(name)
    pos = clip.body_pos_w.astype(np.float64)
    fd_lin = (pos[2:] - pos[:-2]) / (2 * DT)
    assert np.abs(fd_lin - clip.body_lin_vel_w[1:-1]).max() < 0.01
    q = clip.body_quat_w.astype(np.float64)
    fd_ang = quat_to_axis_angle(quat_mul(q[2:], quat_conj(q[:-2]))) / (2 * DT)
    assert np.abs(fd_ang - clip.body_ang_vel_w[1:-1]).max() < 0.02
    fd_joint = (clip.joint_pos[2:].astype(np.float64) - clip.joint_pos[:-2]) / (2 * DT)
    np.testing.assert_allclose(clip.joint_vel[1:-1], fd_joint, atol=1e-4)


# ------------------------------------------------------------------ other npz layouts


def test_qpos_npz_is_rebuilt_by_fk_and_resampled(tmp_path, wave):
    q50 = wave.qpos()
    q10 = q50[::5]  # every 5th frame: a 10 fps trajectory
    path = tmp_path / "other_tool.npz"
    np.savez(path, qpos=q10, qvel=np.full((len(q10), 35), 99.0), fps=np.array(10.0),
             body_pos_w=np.zeros((len(q10), 14, 3)))  # fmt: skip
    clip = load_motion(path)
    assert clip.fps == 50.0 and clip.num_frames == 5 * (len(q10) - 1)
    # 50 Hz frame 5k is 10 fps frame k; frame 5k + 2 lies 40 % of the way to frame k + 1
    np.testing.assert_allclose(clip.joint_pos[::5], q10[: len(q10) - 1, 7:], atol=1e-6)
    np.testing.assert_allclose(clip.joint_pos[2::5], 0.6 * q10[:-1, 7:] + 0.4 * q10[1:, 7:], atol=1e-6)
    np.testing.assert_allclose(clip.body_pos_w[::5, 0], q10[: len(q10) - 1, :3], atol=1e-6)
    # body poses are MuJoCo's FK of the resampled qpos (an independent path: mj_forward)
    model, _ = fk_model()
    data = mujoco.MjData(model)
    for k in (0, 7, 2 * clip.num_frames // 3, clip.num_frames - 1):
        data.qpos[:] = clip.qpos()[k]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(clip.body_pos_w[k], data.xpos[1:], atol=2e-6)
        np.testing.assert_allclose(clip.body_quat_w[k], data.xquat[1:], atol=2e-6)
    # joint velocities are central differences on the 50 Hz grid, not the stored 99s
    central = (clip.joint_pos[2:].astype(np.float64) - clip.joint_pos[:-2]) / (2 * DT)
    np.testing.assert_allclose(clip.joint_vel[1:-1], central, atol=1e-4)
    np.testing.assert_allclose(
        clip.body_lin_vel_w[1:-1, 0], (clip.body_pos_w[2:, 0] - clip.body_pos_w[:-2, 0]) / (2 * DT), atol=1e-4
    )
    # joint trajectory still close to the 50 Hz original (10 fps lerp of a 0.5 Hz wave)
    assert np.abs(clip.joint_pos - wave.joint_pos[: clip.num_frames]).max() < 0.05
    # regenerated body data is the FK of the joint data, never the stored zeros / qvel
    assert np.abs(clip.body_lin_vel_w).max() < 5.0


def test_qpos_npz_without_fps_needs_input_fps(tmp_path, wave):
    path = tmp_path / "nofps.npz"
    np.savez(path, qpos=wave.qpos())
    with pytest.raises(MotionFormatError, match="fps") as err:
        load_motion(path)
    assert "nofps.npz" in str(err.value)
    clip = load_motion(path, input_fps=50)
    np.testing.assert_array_equal(clip.joint_pos, wave.joint_pos)


def test_npz_with_other_body_set_is_regenerated(tmp_path, walk):
    """An IsaacLab-style file: bodies in another order, velocities in another frame."""
    perm = np.random.default_rng(0).permutation(30)
    names = np.asarray(C.BODY_NAMES)[perm]
    path = tmp_path / "isaac.npz"
    np.savez(
        path, fps=np.array([50.0]), joint_pos=walk.joint_pos, joint_vel=walk.joint_vel * 0,
        body_pos_w=walk.body_pos_w[:, perm], body_quat_w=walk.body_quat_w[:, perm],
        body_lin_vel_w=np.zeros_like(walk.body_lin_vel_w), body_ang_vel_w=np.zeros_like(walk.body_ang_vel_w),
        body_names=names,
    )  # fmt: skip
    with pytest.warns(UserWarning, match="regenerated by FK"):
        clip = load_motion(path)
    np.testing.assert_allclose(clip.body_pos_w, walk.body_pos_w, atol=1e-5)
    np.testing.assert_allclose(clip.body_lin_vel_w, walk.body_lin_vel_w, atol=1e-4)
    np.testing.assert_allclose(clip.joint_vel, walk.joint_vel, atol=1e-4)


def test_mjlab_npz_at_other_rate_is_resampled(tmp_path, wave):
    path = tmp_path / "w100.npz"
    arrays = {k: np.repeat(v, 2, axis=0)[:-1] for k, v in wave.arrays().items()}  # fake 100 Hz (held frames)
    np.savez(path, fps=np.array([100.0]), **arrays)
    clip = load_motion(path)
    assert clip.fps == 50.0
    assert clip.num_frames == wave.num_frames - 1
    np.testing.assert_allclose(clip.joint_pos, wave.joint_pos[: clip.num_frames], atol=1e-6)


# ------------------------------------------------------------------ library


def test_library_get_frames_equals_per_clip_indexing_and_clamps(tmp_path):
    clips = [builtin_clip(n) for n in ("stand", "squat", "walk")]
    lib = MotionLibrary(clips)
    assert lib.num_clips == 3 and lib.names == ("stand", "squat", "walk")
    assert lib.lengths.dtype == torch.long and lib.lengths.tolist() == [c.num_frames for c in clips]
    assert lib.fps == 50.0
    gen = torch.Generator().manual_seed(0)
    cid = torch.randint(0, 3, (257,), generator=gen)
    fid = torch.randint(-20, 700, (257,), generator=gen)  # below 0 and past the end on purpose
    frames = lib.get_frames(cid, fid)
    assert isinstance(frames, MotionFrames)
    for f in dataclasses.fields(MotionFrames):
        got = getattr(frames, f.name)
        assert got.dtype == torch.float32 and got.shape[0] == 257
        for i in range(257):
            c = clips[int(cid[i])]
            k = min(max(int(fid[i]), 0), c.num_frames - 1)
            np.testing.assert_array_equal(got[i].numpy(), getattr(c, f.name)[k])
    assert frames.body_pos_w.shape == (257, 30, 3) and frames.body_quat_w.shape == (257, 30, 4)
    assert frames.joint_pos.shape == (257, 29)
    torch.testing.assert_close(frames.root_pos_w, frames.body_pos_w[:, 0])
    # explicit clamping at both ends
    ends = lib.get_frames(torch.tensor([2, 2]), torch.tensor([-5, 10_000]))
    np.testing.assert_array_equal(ends.joint_pos[0].numpy(), clips[2].joint_pos[0])
    np.testing.assert_array_equal(ends.joint_pos[1].numpy(), clips[2].joint_pos[-1])


def test_library_sample_clips_follows_weights():
    lib = MotionLibrary(["stand", "arm_wave", "squat"], weights=[1.0, 3.0, 0.0])
    torch.testing.assert_close(lib.weights, torch.tensor([0.25, 0.75, 0.0]))
    gen = torch.Generator().manual_seed(123)
    ids = lib.sample_clips(40_000, gen)
    assert ids.dtype == torch.long and ids.shape == (40_000,)
    freq = torch.bincount(ids, minlength=3).double() / 40_000
    # binomial std of 0.25 at n = 40k is 0.0022; allow ~4.5 sigma
    assert abs(freq[0] - 0.25) < 0.01 and abs(freq[1] - 0.75) < 0.01 and freq[2] == 0
    # same seed, same draw
    again = lib.sample_clips(40_000, torch.Generator().manual_seed(123))
    assert torch.equal(ids, again)
    frames = lib.sample_frames(ids[:1000], gen)
    assert (frames >= 0).all() and (frames < lib.lengths[ids[:1000]]).all()


def test_library_from_folder_and_bad_inputs(tmp_path, wave):
    save_motion(wave, tmp_path / "b_wave.npz")
    save_csv(builtin_clip("stand"), tmp_path / "a_stand.csv")
    (tmp_path / "notes.txt").write_text("ignored")
    lib = MotionLibrary(tmp_path)
    assert lib.names == ("a_stand", "b_wave")
    torch.testing.assert_close(lib.weights, torch.tensor([0.5, 0.5]))
    lib2 = MotionLibrary([tmp_path / "b_wave.npz"])
    assert lib2.num_clips == 1
    with pytest.raises(ValueError, match="weights"):
        MotionLibrary([wave], weights=[1.0, 2.0])
    with pytest.raises(ValueError, match="weights"):
        MotionLibrary([wave], weights=[-1.0])
    slow = dataclasses.replace(wave, fps=30.0)
    with pytest.raises(MotionFormatError, match="50"):
        MotionLibrary([slow])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MotionFormatError, match="no motion files"):
        MotionLibrary(empty)


# ------------------------------------------------------------------ built-in clips


@pytest.mark.parametrize("name", BUILTIN_CLIPS)
def test_builtin_clip_is_grounded_valid_and_stable(name):
    clip = builtin_clip(name)
    assert clip is builtin_clip(name)  # cached
    assert not clip.joint_pos.flags.writeable
    assert clip.fps == 50.0 and 6.0 <= clip.duration <= 12.0
    clip.validate()
    for arr in clip.arrays().values():
        assert np.isfinite(arr).all()
    np.testing.assert_allclose(np.linalg.norm(clip.body_quat_w, axis=-1), 1.0, atol=1e-5)
    _, bottom = foot_points(clip.body_pos_w, clip.body_quat_w)
    lowest = bottom.min(axis=1)
    assert np.abs(lowest).max() < 0.005  # lowest foot point on the floor in every frame
    # within soft joint limits
    model, _ = fk_model()
    rng = model.jnt_range[1:]
    mid, half = rng.mean(axis=1), 0.5 * (rng[:, 1] - rng[:, 0])
    assert (np.abs(clip.joint_pos - mid) <= 0.9 * half + 1e-6).all()
    # starts and ends at rest in the default pose
    for k in (0, -1):
        np.testing.assert_allclose(clip.joint_pos[k], C.DEFAULT_JOINT_POS, atol=1e-6)
        assert np.abs(clip.joint_vel[k]).max() < 1e-3
    report = motion_filter(clip)
    assert report.keep, report.reason
    if name in ("stand", "squat", "arm_wave"):
        assert report.stable.all()
        assert report.support_distance.max() == 0.0  # CoM over the two-foot support polygon


def test_walk_moves_forward_straight(walk):
    root_v = walk.body_lin_vel_w[:, 0]
    mid = slice(walk.num_frames // 3, 2 * walk.num_frames // 3)
    assert 0.3 <= root_v[mid, 0].mean() <= 0.5
    assert walk.body_pos_w[-1, 0, 0] - walk.body_pos_w[0, 0, 0] > 2.5
    assert abs(walk.body_pos_w[-1, 0, 1] - walk.body_pos_w[0, 0, 1]) < 0.01
    np.testing.assert_allclose(walk.body_quat_w[:, 0], np.tile([1, 0, 0, 0], (walk.num_frames, 1)), atol=1e-6)


@pytest.mark.parametrize("name", ["walk", "step_in_place", "turn_in_place"])
def test_feet_on_the_floor_do_not_slide(name):
    """A foot whose lowest point is within 1 mm of the floor in two consecutive frames
    moves < 2 cm/s horizontally, and < 5 mm in total over the clip (measured on walk:
    1.3 cm/s and 2.4 mm, all of it at lift-off/touch-down); swing feet clear 4 cm."""
    clip = builtin_clip(name)
    points, bottom = foot_points(clip.body_pos_w, clip.body_quat_w)
    for sl in (slice(0, 6), slice(6, 12)):  # left foot, right foot capsule end points
        xy = points[:, sl, :2].mean(axis=1)
        down = bottom[:, sl].min(axis=1) < 1e-3
        both = down[1:] & down[:-1]
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert both.sum() > 100
        assert step[both].max() / DT < 0.02
        assert step[both].sum() < 0.005
        assert bottom[:, sl].min(axis=1).max() > 0.04


def _heading(quat_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(quat_wxyz, -1, 0)
    return np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def test_turn_in_place_turns_80_degrees_with_the_feet_along():
    clip = builtin_clip("turn_in_place")
    pelvis = _heading(clip.body_quat_w[:, 0])
    assert pelvis[-1] - pelvis[0] == pytest.approx(1.4, abs=1e-3)  # 7 turning swings of 0.2 rad
    assert (np.diff(pelvis) >= -1e-9).all()  # it only ever turns left
    for foot in ("left_ankle_roll_link", "right_ankle_roll_link"):
        heading = _heading(clip.body_quat_w[:, C.BODY_NAMES.index(foot)])
        assert heading[-1] - heading[0] == pytest.approx(1.4, abs=1e-3)  # both feet end facing the new way


def test_single_leg_stands_two_seconds_on_each_foot_over_its_support():
    clip = builtin_clip("single_leg")
    _, bottom = foot_points(clip.body_pos_w, clip.body_quat_w)
    report = motion_filter(clip)
    for sl in (slice(0, 6), slice(6, 12)):  # left, right foot capsule end points
        up = bottom[:, sl].min(axis=1) > 0.02
        runs = np.diff(np.concatenate(([0], up.astype(int), [0])))
        starts, ends = np.flatnonzero(runs == 1), np.flatnonzero(runs == -1)
        assert len(starts) == 1 and (ends - starts).max() * DT >= 2.0  # one lift of >= 2 s
        assert bottom[:, sl].min(axis=1).max() > 0.08
        # while on one foot the CoM projection stays within 3 cm of that foot's support polygon
        assert report.support_distance[starts[0] : ends[0]].max() < 0.03


def test_crouch_goes_deeper_than_squat():
    crouch, squat = builtin_clip("crouch"), builtin_clip("squat")
    assert crouch.body_pos_w[:, 0, 2].min() < squat.body_pos_w[:, 0, 2].min() - 0.1
    knee = C.JOINT_NAMES.index("left_knee_joint")
    held = np.abs(crouch.joint_pos[:, knee] - crouch.joint_pos[:, knee].max()) < 1e-3
    assert held.sum() * DT >= 1.0  # held at the bottom


def test_default_clip_is_builtin():
    assert DEFAULT_CLIP in BUILTIN_CLIPS
    with pytest.raises(KeyError, match="unknown built-in"):
        builtin_clip("moonwalk")


# ------------------------------------------------------------------ motion filter


def test_filter_rejects_airborne_and_accelerating_clips(wave):
    qpos = wave.qpos()
    # lifted off the floor in the middle for 150 frames -> no support
    lifted = qpos.copy()
    lifted[150:300, 2] += 0.2
    r = motion_filter(clip_from_qpos(lifted, 50.0, "hop"))
    assert not r.keep and r.longest_unstable_run >= 100 and "unstable run" in r.reason
    assert np.isinf(r.support_distance[200])
    # airborne at the start
    up = qpos.copy()
    up[:20, 2] += 0.2
    r = motion_filter(clip_from_qpos(up, 50.0, "start_in_air"))
    assert not r.keep and r.reason == "first frame unstable"
    # a short unstable run is tolerated
    blip = qpos.copy()
    blip[200:230, 2] += 0.2
    r = motion_filter(clip_from_qpos(blip, 50.0, "blip"))
    assert r.keep and 25 <= r.longest_unstable_run < 100
    # horizontal shaking at 2 Hz, ±5 cm: |a| up to 7.9 m/s² -> ZMP far from the CoM
    t = np.arange(len(qpos)) * DT
    shake = qpos.copy()
    shake[:, 0] += 0.05 * np.sin(2 * np.pi * 2.0 * t) * (t > 1.0)
    r = motion_filter(clip_from_qpos(shake, 50.0, "shake"))
    assert r.zmp_offset.max() > 0.3 and r.stable_fraction < 0.5


def test_filter_zmp_matches_point_mass_formula():
    """Root (and hence CoM) accelerating at a constant 2 m/s² in x: ZMP offset = z a / g."""
    n = 100
    t = np.arange(n) * DT
    qpos = np.zeros((n, 36))
    qpos[:, 0] = 0.5 * 2.0 * t**2
    qpos[:, 2] = 0.7565
    qpos[:, 3] = 1.0
    qpos[:, 7:] = C.DEFAULT_JOINT_POS
    r = motion_filter(clip_from_qpos(qpos, 50.0, "accel"))
    z = r.com_w[10:-10, 2]
    np.testing.assert_allclose(r.zmp_offset[10:-10], z * 2.0 / 9.81, rtol=2e-3)
    assert not r.stable[10:-10].any()  # 0.67 m * 2 / 9.81 = 0.137 m > eps_stab = 0.1 m
    assert not r.keep and r.reason == "first frame unstable"
    assert motion_filter(clip_from_qpos(qpos, 50.0, "accel"), eps_stab=0.2).stable[10:-10].all()


def test_hull_helpers():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], dtype=float)
    hull = convex_hull(square)
    assert len(hull) == 4
    assert _distance_to_hull(np.array([0.5, 0.5]), square) == 0.0
    assert _distance_to_hull(np.array([2.0, 0.5]), square) == pytest.approx(1.0)
    assert _distance_to_hull(np.array([2.0, 2.0]), square) == pytest.approx(np.sqrt(2))
    seg = np.array([[0, 0], [1, 0]], dtype=float)
    assert _distance_to_hull(np.array([0.5, 0.3]), seg) == pytest.approx(0.3)
    assert _distance_to_hull(np.array([0.0, 0.0]), np.zeros((0, 2))) == np.inf
    assert longest_false_run(np.array([1, 0, 0, 1, 0, 0, 0, 1], bool)) == 3


# ------------------------------------------------------------------ bad input


def _good_npz_arrays(clip: MotionClip) -> dict[str, np.ndarray]:
    return {"fps": np.array([50.0]), **{k: np.array(v) for k, v in clip.arrays().items()}}


BAD_NPZ_CASES = {
    "wrong_joint_count": (lambda a: a.update(joint_pos=a["joint_pos"][:, :28]), "29"),
    "nan": (lambda a: a["body_pos_w"].__setitem__((7, 3, 1), np.nan), "NaN"),
    "inf": (lambda a: a["joint_vel"].__setitem__((2, 0), np.inf), "NaN/inf"),
    "non_unit_quat": (lambda a: a["body_quat_w"].__setitem__((4, 2), a["body_quat_w"][4, 2] * 1.2), "unit norm"),
    "missing_keys": (lambda a: (a.pop("body_lin_vel_w"), a.pop("joint_vel")), "missing keys"),
    "wrong_quat_shape": (lambda a: a.update(body_quat_w=a["body_quat_w"][..., :3]), "shape"),
    "frame_count_mismatch": (lambda a: a.update(joint_vel=a["joint_vel"][:-1]), "shape"),
    "too_short": (lambda a: [a.update({k: v[:3]}) for k, v in list(a.items()) if k != "fps"], "frames"),
    "bad_joint_names": (
        lambda a: a.update(joint_names=np.array(("left_hip_pitch", *C.JOINT_NAMES[1:]))),
        "left_hip_pitch",
    ),
    "swapped_joint_names": (
        lambda a: a.update(joint_names=np.array((C.JOINT_NAMES[1], C.JOINT_NAMES[0], *C.JOINT_NAMES[2:]))),
        "different order",
    ),
    "bad_fps": (lambda a: a.update(fps=np.array([-5.0])), "fps"),
}


@pytest.mark.parametrize("case", sorted(BAD_NPZ_CASES))
def test_bad_npz_raises_one_clear_error(tmp_path, wave, case):
    arrays = _good_npz_arrays(wave)
    mutate, needle = BAD_NPZ_CASES[case]
    mutate(arrays)
    path = tmp_path / f"{case}.npz"
    np.savez(path, **arrays)
    with pytest.raises(MotionFormatError) as err:
        load_motion(path)
    msg = str(err.value)
    assert needle in msg, msg
    assert path.name in msg, msg
    if case == "missing_keys":
        assert "body_lin_vel_w" in msg and "joint_vel" in msg
    if case == "bad_joint_names":
        assert "left_hip_pitch_joint" in msg  # the missing one is named too


def test_tiny_quaternion_deviation_is_renormalised(tmp_path, wave):
    arrays = _good_npz_arrays(wave)
    arrays["body_quat_w"][5] *= 1.0 + 3e-4
    np.savez(tmp_path / "tiny.npz", **arrays)
    clip = load_motion(tmp_path / "tiny.npz")
    np.testing.assert_allclose(np.linalg.norm(clip.body_quat_w[5], axis=-1), 1.0, atol=1e-6)
    rows = _csv_rows(wave)
    rows[:, 3:7] *= 1.0 + 5e-4
    _write_csv(tmp_path / "tiny.csv", rows)
    clip = load_motion(tmp_path / "tiny.csv", input_fps=50)
    np.testing.assert_allclose(np.linalg.norm(clip.body_quat_w, axis=-1), 1.0, atol=1e-6)


def _csv_case(tmp_path, wave, case):
    rows = _csv_rows(wave)
    path = tmp_path / f"{case}.csv"
    if case == "wrong_columns":
        _write_csv(path, rows[:, :35])
    elif case == "nan":
        rows[10, 12] = np.nan
        _write_csv(path, rows)
    elif case == "non_unit_quat":
        rows[3, 3:7] *= 2.0
        _write_csv(path, rows)
    elif case == "too_short":
        _write_csv(path, rows[:4])
    elif case == "header":
        path.write_text("x,y,z\n" + "\n".join(",".join("0" for _ in range(36)) for _ in range(10)))
    elif case == "empty":
        path.write_text("")
    return path


CSV_NEEDLES = {
    "wrong_columns": "36 columns",
    "nan": "NaN",
    "non_unit_quat": "unit norm",
    "too_short": "frames",
    "header": "numeric",
    "empty": "empty",
}


@pytest.mark.parametrize("case", sorted(CSV_NEEDLES))
def test_bad_csv_raises_one_clear_error(tmp_path, wave, case):
    path = _csv_case(tmp_path, wave, case)
    with pytest.raises(MotionFormatError) as err:
        load_motion(path)
    msg = str(err.value)
    assert CSV_NEEDLES[case] in msg, msg
    assert path.name in msg, msg


def test_bad_paths_and_clips_raise(tmp_path, wave):
    with pytest.raises(MotionFormatError, match="unknown motion file extension '.bvh'"):
        load_motion(tmp_path / "dance.bvh")
    with pytest.raises(MotionFormatError, match="no such motion file"):
        load_motion(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(MotionFormatError, match="not a readable npz"):
        load_motion(tmp_path / "junk.npz")
    np.savez(tmp_path / "nothing.npz", foo=np.zeros(3))
    with pytest.raises(MotionFormatError, match=r"missing keys \['joint_pos'"):
        load_motion(tmp_path / "nothing.npz")
    with pytest.raises(MotionFormatError, match="float32"):
        dataclasses.replace(wave, joint_pos=wave.joint_pos.astype(np.float64)).validate()
    with pytest.raises(MotionFormatError, match=r"shape \(501, 30, 3\)"):
        dataclasses.replace(wave, body_quat_w=np.array(wave.body_quat_w[..., :3])).validate()
    with pytest.raises(MotionFormatError, match="qpos must have shape"):
        clip_from_qpos(np.zeros((10, 35)), 50.0, "short_row")
    assert issubclass(MotionFormatError, ValueError)


# ------------------------------------------------------------------ CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robodreamer")
    add_commands(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_convert_and_inspect(tmp_path, capsys, wave):
    csv = save_csv(wave, tmp_path / "wave.csv")
    out = tmp_path / "out" / "wave50.npz"
    args = _parser().parse_args(["convert-motion", str(csv), str(out), "--name", "w"])
    assert args.func(args) == 0
    assert "wrote" in capsys.readouterr().out and out.is_file()
    clip = load_motion(out)
    assert clip.fps == 50.0 and clip.num_frames == wave.num_frames - 2
    args = _parser().parse_args(["inspect-motion", "squat"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    for needle in (
        "fps: 50",
        "frames: 501",
        "left_knee_joint",
        "root travel xy",
        "root height",
        "motion filter",
        "keep",
    ):
        assert needle in text
    args = _parser().parse_args(["inspect-motion", str(out)])
    assert args.func(args) == 0
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n")
    args = _parser().parse_args(["convert-motion", str(bad), str(tmp_path / "x.npz")])
    assert args.func(args) == 2
    assert "36 columns" in capsys.readouterr().err


def test_reference_penetration_measures_what_a_clip_asks_of_the_collision_set():
    """The built-in stand touches nothing; the same clip with the left arm swung into the hip
    (shoulder roll toward the body, elbow straight) interpenetrates the hip, and a clip lowered
    3 cm into the floor penetrates the floor by about that much."""
    from robodreamer.motion import builtin_clip, clip_from_qpos
    from robodreamer.motion.contacts import reference_penetration

    stand = builtin_clip("stand")
    clean = reference_penetration(stand)
    assert clean.self_depth.max() == 0.0 and clean.floor_depth.max() == 0.0 and clean.worst_pair == ""
    q = stand.qpos()
    names = list(C.JOINT_NAMES)
    q[:, 7 + names.index("left_shoulder_roll_joint")] = -0.6  # toward the body (+ is outward on the left)
    q[:, 7 + names.index("left_elbow_joint")] = 0.0
    hug = reference_penetration(clip_from_qpos(q, 50.0, "hug"))
    assert hug.self_depth.min() > 0.01, hug.self_depth.max()
    assert "left" in hug.worst_pair and "self up to" in hug.summary()
    low = stand.qpos()
    low[:, 2] -= 0.03
    sunk = reference_penetration(clip_from_qpos(low, 50.0, "sunk"))
    assert 0.02 < sunk.floor_depth.min() and sunk.floor_depth.max() < 0.05, (
        sunk.floor_depth.min(),
        sunk.floor_depth.max(),
    )
