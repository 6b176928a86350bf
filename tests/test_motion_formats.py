"""Readers of third-party motion formats (GMR pickle, full-qpos npz in its variants), the
restricted unpickler, layout / quaternion-order detection and their errors.

Every test writes its file itself in the format and compares the loaded clip with the
canonical clip it came from (joint values and FK body positions)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from robodreamer.assets import g1_constants as C
from robodreamer.motion import MotionFormatError, builtin_clip, clip_from_qpos, load_motion, save_motion
from robodreamer.motion.convert import resample_qpos
from robodreamer.motion.io import detect_quat_order, save_gmr_pickle
from robodreamer.motion.kinematics import forward_kinematics
from robodreamer.motion.rotations import quat_from_yaw, quat_mul, quat_rotate, wxyz_to_xyzw


@pytest.fixture(scope="module")
def walk():
    return builtin_clip("walk")


@pytest.fixture(scope="module")
def wave():
    return builtin_clip("arm_wave")


def _assert_same_clip(clip, ref, joint_tol: float, pos_tol: float) -> None:
    assert clip.num_frames == ref.num_frames
    assert np.abs(clip.joint_pos - ref.joint_pos).max() <= joint_tol
    assert np.abs(clip.body_pos_w - ref.body_pos_w).max() <= pos_tol
    # the body data is FK on our model, whatever the file held
    frames = np.array([0, clip.num_frames // 2, clip.num_frames - 1])
    kin = forward_kinematics(clip.qpos()[frames])
    np.testing.assert_allclose(clip.body_pos_w[frames], kin.body_pos_w, atol=1e-5)


def _yawed(clip, yaw: float):
    """(T, 36) wxyz qpos of ``clip`` turned by ``yaw`` about the world z axis, and its canonical clip."""
    q = clip.qpos()
    turn = np.tile(quat_from_yaw(np.array([yaw]))[0], (len(q), 1))
    q[:, :3] = quat_rotate(turn, q[:, :3])
    q[:, 3:7] = quat_mul(turn, q[:, 3:7])
    return q, clip_from_qpos(q, 50.0, f"{clip.name}_yawed")


# ------------------------------------------------------------------ GMR pickle


def test_gmr_pickle_matches_canonical_clip(tmp_path, walk):
    path = save_gmr_pickle(walk, tmp_path / "walk_gmr.pkl", fps=30.0)
    with open(path, "rb") as f:
        payload = pickle.load(f)
    assert payload["fps"] == 30.0 and payload["root_rot"].shape[1] == 4
    # GMR adds its own body set; it must be ignored (FK regenerates ours)
    payload["local_body_pos"] = np.full((len(payload["dof_pos"]), 14, 3), 7.0)
    payload["link_body_list"] = [f"link{i}" for i in range(14)]
    with open(path, "wb") as f:
        pickle.dump(payload, f, protocol=4)
    clip = load_motion(path)
    assert clip.fps == 50.0 and clip.name == "walk_gmr"
    # exactly the 30 fps trajectory converted by the shared core
    ref30 = clip_from_qpos(resample_qpos(walk.qpos(), 50.0, 30.0), 30.0, "ref")
    np.testing.assert_allclose(clip.joint_pos, ref30.joint_pos, atol=1e-6)
    np.testing.assert_allclose(clip.body_pos_w, ref30.body_pos_w, atol=1e-5)
    # and within the documented 50 -> 30 -> 50 tolerances of the canonical clip
    n = clip.num_frames
    assert n == walk.num_frames - 2
    assert np.abs(clip.joint_pos - walk.joint_pos[:n]).max() < 0.01  # rad
    assert np.abs(clip.body_pos_w - walk.body_pos_w[:n]).max() < 0.005  # m


def test_gmr_pickle_protocol_2_and_list_values(tmp_path, wave):
    q = wave.qpos()
    payload = {"fps": 50, "root_pos": q[:, :3].tolist(), "root_rot": wxyz_to_xyzw(q[:, 3:7]), "dof_pos": q[:, 7:]}
    path = tmp_path / "wave.pickle"
    path.write_bytes(pickle.dumps(payload, protocol=2))
    _assert_same_clip(load_motion(path), wave, joint_tol=1e-6, pos_tol=1e-5)


GMR_BAD = {
    "joint_count": (lambda d: d.update(dof_pos=d["dof_pos"][:, :28]), "28 joints instead of 29"),
    "nan": (lambda d: d["dof_pos"].__setitem__((9, 4), np.nan), "NaN"),
    "quat_norm": (lambda d: d["root_rot"].__setitem__(3, d["root_rot"][3] * 1.5), "unit norm"),
    "too_short": (lambda d: d.update({k: d[k][:3] for k in ("root_pos", "root_rot", "dof_pos")}), "frames"),
    "missing": (lambda d: d.pop("root_rot"), "missing keys ['root_rot']"),
    "no_fps": (lambda d: d.pop("fps"), "input_fps"),
    "names": (lambda d: d.update(joint_names=["waist"] + list(C.JOINT_NAMES[1:])), "unknown: ['waist']"),
    "not_a_dict": (lambda d: d.clear(), "dict"),
}


@pytest.mark.parametrize("case", sorted(GMR_BAD))
def test_gmr_pickle_bad_input_raises_one_clear_error(tmp_path, wave, case):
    q = wave.qpos()
    payload = {"fps": 50.0, "root_pos": q[:, :3], "root_rot": wxyz_to_xyzw(q[:, 3:7]), "dof_pos": q[:, 7:].copy()}
    mutate, needle = GMR_BAD[case]
    mutate(payload)
    path = tmp_path / f"{case}.pkl"
    path.write_bytes(pickle.dumps(payload if case != "not_a_dict" else [1, 2, 3]))
    with pytest.raises(MotionFormatError) as err:
        load_motion(path)
    msg = str(err.value)
    assert needle in msg and path.name in msg and "\n" not in msg, msg


class _MakesAFile:
    """Unpickling this calls open(path, "w"): it creates a file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_malicious_pickle_is_refused_without_running_code(tmp_path):
    # the payload works: plain pickle creates the file
    proof = tmp_path / "proof.txt"
    pickle.loads(pickle.dumps({"fps": 30.0, "x": _MakesAFile(proof)}))["x"].close()
    assert proof.is_file()
    # the motion loader refuses the global and creates nothing
    target = tmp_path / "pwned.txt"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"fps": 30.0, "root_pos": np.zeros((10, 3)), "x": _MakesAFile(target)}))
    with pytest.raises(MotionFormatError, match=r"refused to load pickle global 'io\.open'") as err:
        load_motion(path)
    assert "nothing was executed" in str(err.value) and path.name in str(err.value)
    assert not target.exists()
    # a global reached through the numpy reconstruction path is refused too
    path.write_bytes(b"cos\nsystem\n(S'touch " + str(target).encode() + b"'\ntR.")
    with pytest.raises(MotionFormatError, match="'os.system'"):
        load_motion(path)
    assert not target.exists()
    path.write_bytes(b"\x80\x04junk")
    with pytest.raises(MotionFormatError, match="not a readable pickle"):
        load_motion(path)


# ------------------------------------------------------------------ full-qpos npz


@pytest.mark.parametrize("key", ["qpos", "joint_pos", "dof_pos"])
@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_full_qpos_npz_detected_by_shape_and_content(tmp_path, walk, key, order):
    q, ref = _yawed(walk, 0.9)  # heading 0.9 rad: both orders detectable (see the next test for heading 0)
    if order == "xyzw":
        q[:, 3:7] = wxyz_to_xyzw(q[:, 3:7])
    T = len(q)
    path = tmp_path / f"walk_{key}_{order}.npz"
    # qvel (T, 35) and body arrays of another body set (23 bodies, wrong values) ride along
    np.savez(
        path,
        **{key: q},
        qvel=np.full((T, 35), 9.0),
        body_pos_w=np.zeros((T, 23, 3)),
        body_names=np.array([f"b{i}" for i in range(23)]),
        fps=np.array(50.0),
    )
    clip = load_motion(path)
    _assert_same_clip(clip, ref, joint_tol=1e-6, pos_tol=1e-5)
    np.testing.assert_allclose(clip.joint_pos, walk.joint_pos, atol=1e-6)
    # stating the order gives the same clip
    again = load_motion(path, quat_order=order)
    np.testing.assert_array_equal(again.body_pos_w, clip.body_pos_w)


def test_root_plus_dof_npz_and_layout_option(tmp_path, wave):
    q, ref = _yawed(wave, -2.0)
    path = tmp_path / "split.npz"
    np.savez(
        path,
        root_pos=q[:, :3],
        root_rot=wxyz_to_xyzw(q[:, 3:7]),
        dof_pos=q[:, 7:],
        fps=np.array([50.0]),
        local_body_pos=np.ones((len(q), 12, 3)),
    )
    _assert_same_clip(load_motion(path), ref, joint_tol=1e-6, pos_tol=1e-5)
    _assert_same_clip(load_motion(path, layout="root+dof", quat_order="xyzw"), ref, joint_tol=1e-6, pos_tol=1e-5)
    with pytest.raises(MotionFormatError, match="missing keys"):
        load_motion(tmp_path / "split.npz", layout="mjlab")  # stated mjlab: its keys are missing
    np.savez(tmp_path / "nosplit.npz", qpos=q, fps=np.array(50.0))
    with pytest.raises(MotionFormatError, match="layout 'root\\+dof' needs"):
        load_motion(tmp_path / "nosplit.npz", layout="root+dof")
    with pytest.raises(MotionFormatError, match="layout must be one of"):
        load_motion(path, layout="bvh")


def test_ambiguous_layouts_raise_the_named_error(tmp_path, wave, walk):
    a, b = wave.qpos(), walk.qpos()[: wave.num_frames]
    path = tmp_path / "two.npz"
    np.savez(path, qpos=a, joint_pos=b, fps=np.array(50.0))
    with pytest.raises(MotionFormatError) as err:
        load_motion(path)
    msg = str(err.value)
    for needle in ("ambiguous layout", "'joint_pos'", "'qpos'", f"({len(a)}, 36)", "--layout qpos:"):
        assert needle in msg, msg
    _assert_same_clip(load_motion(path, layout="qpos:qpos"), wave, joint_tol=1e-6, pos_tol=1e-5)
    np.testing.assert_allclose(
        load_motion(path, layout="qpos:joint_pos").joint_pos, walk.joint_pos[: len(a)], atol=1e-6
    )
    with pytest.raises(MotionFormatError, match="names key 'q'"):
        load_motion(path, layout="qpos:q")
    # the same trajectory stored twice is not ambiguous
    np.savez(tmp_path / "twice.npz", qpos=a, dof_pos=a, fps=np.array(50.0))
    _assert_same_clip(load_motion(tmp_path / "twice.npz"), wave, joint_tol=1e-6, pos_tol=1e-5)
    # a qpos and a split layout that disagree
    np.savez(tmp_path / "both.npz", qpos=a, root_pos=b[:, :3], root_rot=b[:, 3:7], dof_pos=b[:, 7:], fps=np.array(50.0))
    with pytest.raises(MotionFormatError, match="ambiguous layout.*--layout"):
        load_motion(tmp_path / "both.npz")


def test_undetectable_quaternion_order_names_the_option(tmp_path, wave):
    # heading 0 stored x, y, z, w = (0, 0, 0, 1) reads as heading 180 in w, x, y, z: both upright
    q = wave.qpos()
    q[:, 3:7] = wxyz_to_xyzw(q[:, 3:7])
    path = tmp_path / "heading0_xyzw.npz"
    np.savez(path, qpos=q, fps=np.array(50.0))
    with pytest.raises(MotionFormatError) as err:
        load_motion(path)
    msg = str(err.value)
    assert "cannot tell the order" in msg and "--quat-order wxyz or --quat-order xyzw" in msg, msg
    assert "\n" not in msg, msg  # one line
    _assert_same_clip(load_motion(path, quat_order="xyzw"), wave, joint_tol=1e-6, pos_tol=1e-5)
    as_wxyz = load_motion(path, quat_order="wxyz")  # the other reading: turned by 180 degrees
    np.testing.assert_allclose(np.abs(as_wxyz.body_quat_w[:, 0]), np.tile([0, 0, 0, 1.0], (len(q), 1)), atol=1e-6)
    # heading 0 stored w, x, y, z is detected (read as x, y, z, w it is upside down)
    assert detect_quat_order(wave.qpos()[:, 3:7], "x") == "wxyz"
    yaw = np.linspace(0, 6, 50)
    assert detect_quat_order(quat_from_yaw(yaw), "x") == "wxyz"
    assert detect_quat_order(wxyz_to_xyzw(quat_from_yaw(yaw)), "x") == "xyzw"


def _bent_over(clip, yaw: float, pitch: float = float(np.arccos(0.75))):
    """(T, 36) wxyz qpos of ``clip`` with its pelvis pitched forward by ``pitch`` (up-axis z = cos
    pitch, 0.75 by default: a bent-over box lift) and turned to heading ``yaw``."""
    q = clip.qpos()
    T = len(q)
    bend = np.tile([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0], (T, 1))
    turn = np.tile(quat_from_yaw(np.array([yaw]))[0], (T, 1))
    q[:, 3:7] = quat_mul(turn, quat_mul(bend, q[:, 3:7]))
    return q


def _whole_body_tracking_npz(path, q, order: str, pelvis_quat: bool) -> None:
    """A whole-body-tracking npz as such tools write it: the full qpos (T, 36) under
    ``joint_pos`` (root quaternion in ``order``), joint velocities (T, 35), 51 named bodies whose
    pelvis quaternion (w, x, y, z) is the true root's when ``pelvis_quat`` (else garbage),
    29 joint names and fps."""
    T = len(q)
    stored = q.copy()
    if order == "xyzw":
        stored[:, 3:7] = wxyz_to_xyzw(q[:, 3:7])
    rng = np.random.default_rng(0)
    body_quat = rng.normal(size=(T, 51, 4))
    body_quat /= np.linalg.norm(body_quat, axis=-1, keepdims=True)
    names = [f"link_{i}" for i in range(51)]
    names[3] = "pelvis" if pelvis_quat else "hips"
    body_quat[:, 3] = q[:, 3:7]
    np.savez(
        path,
        joint_pos=stored,
        joint_vel=np.full((T, 35), 0.3),
        body_pos_w=np.zeros((T, 51, 3)),
        body_quat_w=body_quat,
        body_lin_vel_w=np.zeros((T, 51, 3)),
        body_ang_vel_w=np.zeros((T, 51, 3)),
        body_names=np.array(names),
        joint_names=np.array(C.JOINT_NAMES),
        fps=np.array(50.0),
    )


@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_whole_body_tracking_npz_with_a_bent_over_pelvis_loads_in_auto_mode(tmp_path, wave, order):
    # heading 1.2 rad: the two readings differ in uprightness (0.75 against a lower one); decided
    # by the better reading even without a stored pelvis (the old rule wanted > 0.8)
    q = _bent_over(wave, yaw=1.2)
    ref = clip_from_qpos(q, 50.0, "bent")
    np.testing.assert_allclose(1 - 2 * (q[:, 4] ** 2 + q[:, 5] ** 2), 0.75, atol=1e-6)  # up-axis z of the truth
    path = tmp_path / f"bent_{order}.npz"
    _whole_body_tracking_npz(path, q, order, pelvis_quat=False)
    _assert_same_clip(load_motion(path), ref, joint_tol=1e-6, pos_tol=1e-5)
    # heading 0 stored x, y, z, w: both readings are equally upright (0.75), so only the stored
    # pelvis decides (stored w, x, y, z, the other reading is upside down: -0.75)
    q0 = _bent_over(wave, yaw=0.0)
    ref0 = clip_from_qpos(q0, 50.0, "bent0")
    _whole_body_tracking_npz(tmp_path / "with_pelvis.npz", q0, order, pelvis_quat=True)
    _assert_same_clip(load_motion(tmp_path / "with_pelvis.npz"), ref0, joint_tol=1e-6, pos_tol=1e-5)
    _whole_body_tracking_npz(tmp_path / "no_pelvis.npz", q0, order, pelvis_quat=False)
    if order == "wxyz":
        _assert_same_clip(load_motion(tmp_path / "no_pelvis.npz"), ref0, joint_tol=1e-6, pos_tol=1e-5)
        return
    with pytest.raises(MotionFormatError) as err:
        load_motion(tmp_path / "no_pelvis.npz")
    msg = str(err.value)
    assert "cannot tell the order of 'joint_pos' columns 3:7" in msg and "\n" not in msg, msg
    assert "--quat-order wxyz or --quat-order xyzw" in msg and "+0.75 read as w,x,y,z, +0.75 read as x,y,z,w" in msg, (
        msg
    )
    _assert_same_clip(load_motion(tmp_path / "no_pelvis.npz", quat_order=order), ref0, joint_tol=1e-6, pos_tol=1e-5)


def test_stated_mjlab_layout_on_a_full_qpos_joint_pos_names_the_qpos_option(tmp_path, wave):
    q = _bent_over(wave, yaw=1.2)
    _whole_body_tracking_npz(tmp_path / "wbt.npz", q, "wxyz", pelvis_quat=True)
    with pytest.raises(MotionFormatError, match=r"\(T, 36\) full qpos.*--layout qpos:joint_pos"):
        load_motion(tmp_path / "wbt.npz", layout="mjlab")


def test_full_qpos_npz_validation_errors(tmp_path, wave):
    q = wave.qpos()
    cases = {
        "nan": (lambda a: a.__setitem__((5, 10), np.nan), "NaN"),
        "short": (lambda a: None, "frames"),
        "norm": (lambda a: a.__setitem__((4, slice(3, 7)), a[4, 3:7] * 1.3), "unit norm"),
    }
    for case, (mutate, needle) in cases.items():
        arr = q[:3].copy() if case == "short" else q.copy()
        mutate(arr)
        path = tmp_path / f"{case}.npz"
        np.savez(path, dof_pos=arr, fps=np.array(50.0))
        with pytest.raises(MotionFormatError) as err:
            load_motion(path)
        assert needle in str(err.value) and path.name in str(err.value), str(err.value)
    np.savez(tmp_path / "joints28.npz", qpos=q[:, :35], fps=np.array(50.0))
    with pytest.raises(MotionFormatError, match="28 joints instead of 29"):
        load_motion(tmp_path / "joints28.npz")


def test_canonical_npz_with_foreign_body_data_is_regenerated(tmp_path, wave):
    path = save_motion(wave, tmp_path / "wave.npz")
    assert np.array_equal(load_motion(path).body_pos_w, wave.body_pos_w)  # ours: taken as stored
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["body_pos_w"] = arrays["body_pos_w"].copy()
    arrays["body_pos_w"][:, 12] += np.float32(0.05)  # another model's body 12
    np.savez(tmp_path / "foreign.npz", **arrays)
    with pytest.warns(UserWarning, match="disagrees with FK"):
        clip = load_motion(tmp_path / "foreign.npz")
    np.testing.assert_allclose(clip.body_pos_w, wave.body_pos_w, atol=1e-5)
