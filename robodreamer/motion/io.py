"""Motion files: read mjlab npz, qpos npz and LAFAN1 CSV; write npz and CSV.

Formats (docs/task_spec.md §2):

- **mjlab / BeyondMimic npz**: keys ``fps`` (1,), ``joint_pos`` (T, 29), ``joint_vel``
  (T, 29), ``body_pos_w`` (T, 30, 3), ``body_quat_w`` (T, 30, 4) wxyz,
  ``body_lin_vel_w`` (T, 30, 3), ``body_ang_vel_w`` (T, 30, 3); optional
  ``joint_names`` (29,) / ``body_names`` (30,) string arrays. A 50 Hz file with our 30
  bodies is taken as stored (bit-exact). A file at another rate, or with a different body
  set/order (``body_names`` not ours, or not 30 bodies), is rebuilt from its joint
  trajectories and pelvis pose by :func:`clip_from_qpos` (resample + differences + FK).
- **qpos npz** (other tools): ``qpos`` (T, 36) = root pos, root quat **wxyz**, 29 joints;
  optional ``fps`` (else ``input_fps`` is required), ``joint_names``; ``qvel`` and any
  body data are ignored and regenerated.
- **LAFAN1-retargeted CSV**: no header, 36 comma-separated columns: root pos (3), root
  quat **x, y, z, w** (4), 29 joints; 30 fps unless ``input_fps`` says otherwise.
- **GMR pickle** (``.pkl``/``.pickle``): a dict with ``fps``, ``root_pos`` (T, 3),
  ``root_rot`` (T, 4) **x, y, z, w**, ``dof_pos`` (T, 29); ``local_body_pos`` /
  ``link_body_list`` (another body set) are ignored. Read by a restricted unpickler
  (:mod:`robodreamer.motion.safe_pickle`) that never runs code from the file.
- **Full-qpos npz** (other tools): detected by shape and content, not by one key name: a
  (T, 36) array under any key (``qpos``, ``joint_pos``, ``dof_pos``, ...) whose columns 3:7
  are unit quaternions, or ``root_pos`` (T, 3) + ``root_rot``/``root_quat`` (T, 4) +
  ``dof_pos``/``joint_pos`` (T, 29). A whole-body-tracking npz with the mjlab keys whose
  ``joint_pos`` is (T, 7 + 29) is such a file. (T, 35) velocities and body arrays of any
  body set are ignored, except to decide the root quaternion order: unless ``quat_order``
  states it, the reading that agrees with the file's stored pelvis quaternion wins, else
  the more upright one (:func:`detect_quat_order`); only a real tie raises, naming both
  options. An ambiguous layout raises an error naming the keys and shapes found and the
  ``layout`` option (CLI ``--layout``) that resolves it.

Third-party body data is never trusted: every non-canonical path regenerates all 30
bodies by FK on our model, and a canonical 50 Hz mjlab npz is spot-checked against FK
(8 frames) and regenerated when it disagrees.

Every problem raises one :class:`MotionFormatError` naming the file and the problem.
"""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.motion.clip import (
    CANONICAL_FPS,
    CLIP_ARRAYS,
    QUAT_NORM_TOL,
    MotionClip,
    MotionFormatError,
    describe_name_mismatch,
)
from robodreamer.motion.convert import NQ, clip_from_qpos, resample_qpos
from robodreamer.motion.kinematics import forward_kinematics
from robodreamer.motion.rotations import wxyz_to_xyzw, xyzw_to_wxyz
from robodreamer.motion.safe_pickle import safe_load_pickle

#: Frame rate assumed for LAFAN1 CSV files when ``input_fps`` is not given.
CSV_DEFAULT_FPS = 30.0
PICKLE_EXTENSIONS = (".pkl", ".pickle")
MOTION_EXTENSIONS = (".npz", ".csv", *PICKLE_EXTENSIONS)
#: npz layouts: detected ("auto") or stated; "qpos:KEY" names the (T, 36) array to use.
LAYOUTS = ("auto", "mjlab", "qpos", "root+dof")
QUAT_ORDERS = ("auto", "wxyz", "xyzw")
_MJLAB_KEYS = tuple(CLIP_ARRAYS)
#: key names of the split root + joints layout (GMR's names, and common variants)
_ROOT_POS_KEYS = ("root_pos", "root_trans", "root_translation", "trans")
_ROOT_ROT_KEYS = ("root_rot", "root_quat", "root_orientation")
_DOF_KEYS = ("dof_pos", "joint_pos", "dof")
#: largest body-position disagreement (m) between a canonical npz and FK on our model
FK_CHECK_TOL = 1e-3
_LAYOUT_HINT = "layout='qpos:KEY' or layout='root+dof' (CLI: --layout qpos:KEY | root+dof | mjlab)"


def load_motion(
    path: str | Path,
    input_fps: float | None = None,
    name: str | None = None,
    layout: str = "auto",
    quat_order: str = "auto",
) -> MotionClip:
    """Read a motion file into a canonical 50 Hz :class:`MotionClip`.

    Args:
        path: ``.npz`` (mjlab layout or a full-qpos layout), ``.csv`` (LAFAN1 layout) or
            ``.pkl``/``.pickle`` (GMR layout).
        input_fps: frame rate of the file's frames (Hz). Overrides the file's ``fps``
            entry; CSV default 30. Non-50 Hz data is resampled to 50 Hz.
        name: clip name; defaults to the file stem.
        layout: npz only: ``"auto"`` (detect), ``"mjlab"``, ``"qpos"``, ``"qpos:KEY"``
            (the (T, 36) array stored under KEY) or ``"root+dof"``.
        quat_order: order of the stored root quaternion, ``"wxyz"`` or ``"xyzw"``;
            ``"auto"``: the format's own (CSV and GMR: xyzw; mjlab: wxyz), detected from
            the content for full-qpos npz files.

    Raises:
        MotionFormatError: unknown extension, unreadable file, refused pickle content,
            missing keys, ambiguous layout, wrong shapes, wrong joint count or names,
            NaN/inf, non-unit quaternions, too few frames.
    """
    path = Path(path)
    name = name or path.stem
    if input_fps is not None and not (np.isfinite(input_fps) and input_fps > 0):
        raise MotionFormatError(f"{path}: input_fps must be a positive number, got {input_fps!r}")
    if quat_order not in QUAT_ORDERS:
        raise MotionFormatError(f"{path}: quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")
    if layout.partition(":")[0] not in LAYOUTS or (":" in layout and not layout.startswith("qpos:")):
        raise MotionFormatError(f"{path}: layout must be one of {LAYOUTS} or 'qpos:KEY', got {layout!r}")
    suffix = path.suffix.lower()
    if suffix not in MOTION_EXTENSIONS:
        raise MotionFormatError(
            f"{path}: unknown motion file extension '{path.suffix}' (expected one of {', '.join(MOTION_EXTENSIONS)})"
        )
    if not path.is_file():
        raise MotionFormatError(f"{path}: no such motion file")
    if suffix == ".csv":
        return _load_csv(path, name, input_fps, quat_order)
    if suffix in PICKLE_EXTENSIONS:
        return _load_pickle(path, name, input_fps, quat_order)
    return _load_npz(path, name, input_fps, layout, quat_order)


# --------------------------------------------------------------------------- CSV


def _load_csv(path: Path, name: str, input_fps: float | None, quat_order: str = "auto") -> MotionClip:
    try:
        with warnings.catch_warnings():  # an empty file only warns; reported below instead
            warnings.simplefilter("ignore", UserWarning)
            rows = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise MotionFormatError(
            f"{path}: not a numeric CSV (the LAFAN1 layout has no header; 36 numbers per row): {exc}"
        ) from None
    if rows.size == 0:
        raise MotionFormatError(f"{path}: the CSV file is empty")
    if rows.shape[1] != NQ:
        raise MotionFormatError(
            f"{path}: expected {NQ} columns (root pos 3, root quat x y z w 4, {C.NUM_JOINTS} joints), "
            f"got {rows.shape[1]} ({rows.shape[1] - 7} joint columns instead of {C.NUM_JOINTS})"
        )
    qpos = rows.copy()
    if quat_order != "wxyz":  # the LAFAN1 layout stores x, y, z, w
        qpos[:, 3:7] = xyzw_to_wxyz(rows[:, 3:7])
    fps = CSV_DEFAULT_FPS if input_fps is None else float(input_fps)
    return clip_from_qpos(qpos, fps, name, source=str(path))


def save_csv(clip: MotionClip, path: str | Path, fps: float = CSV_DEFAULT_FPS) -> Path:
    """Write ``clip`` in the LAFAN1 CSV layout (quaternion x, y, z, w), resampled to ``fps``.

    The output grid is t_k = k / fps, t_k < clip.duration (the same lerp/slerp as loading).
    Values are written with 9 significant digits. Returns the path written.
    """
    path = Path(path)
    qpos = resample_qpos(clip.qpos(), float(clip.fps), float(fps))
    qpos[:, 3:7] = wxyz_to_xyzw(qpos[:, 3:7])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, qpos, delimiter=",", fmt="%.9g")
    return path


# --------------------------------------------------------------------------- npz


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not zipfile.is_zipfile(path):
        raise MotionFormatError(f"{path}: not a readable npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except ValueError as exc:  # object arrays need pickle, which we never enable
        raise MotionFormatError(f"{path}: unreadable npz entry (object arrays are not supported): {exc}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise MotionFormatError(f"{path}: not a readable npz file: {exc}") from None


def _fps_of(data: dict[str, np.ndarray], path: Path, input_fps: float | None, default: float | None) -> float:
    file_fps = None
    if "fps" in data:
        arr = np.asarray(data["fps"]).reshape(-1)
        if arr.size != 1 or not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr[0]) or arr[0] <= 0:
            raise MotionFormatError(f"{path}: 'fps' must be one positive number, got {data['fps']!r}")
        file_fps = float(arr[0])
    if input_fps is not None:
        if file_fps is not None and abs(file_fps - input_fps) > 1e-6:
            warnings.warn(f"{path}: file says fps={file_fps:g}, using input_fps={input_fps:g}", stacklevel=3)
        return float(input_fps)
    if file_fps is not None:
        return file_fps
    if default is None:
        raise MotionFormatError(f"{path}: no 'fps' entry; pass input_fps (e.g. --input-fps 30)")
    return default


def _check_joint_names(data: dict[str, np.ndarray], path: Path) -> None:
    if "joint_names" in data:
        names = tuple(str(n) for n in np.asarray(data["joint_names"]).reshape(-1))
        if names != C.JOINT_NAMES:
            raise MotionFormatError(f"{path}: {describe_name_mismatch(names, C.JOINT_NAMES, 'joint')}")


def _array(data: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    arr = np.asarray(data[key])
    if not np.issubdtype(arr.dtype, np.number):
        raise MotionFormatError(f"{path}: '{key}' must be numeric, got dtype {arr.dtype}")
    return arr


def _load_npz(
    path: Path, name: str, input_fps: float | None, layout: str = "auto", quat_order: str = "auto"
) -> MotionClip:
    data = _read_npz(path)
    _check_joint_names(data, path)
    kind, key = _npz_layout(data, path, layout)
    if kind == "qpos":
        qpos = _array(data, key, path)
        if qpos.ndim == 2 and qpos.shape[1] == NQ:
            qpos = qpos.astype(np.float64)
            qpos[:, 3:7] = _root_quat_wxyz(
                qpos[:, 3:7], quat_order, path, f"'{key}' columns 3:7", reference=_stored_pelvis_quat(data, len(qpos))
            )
        fps = _fps_of(data, path, input_fps, default=None)
        return clip_from_qpos(qpos, fps, name, source=str(path))
    if kind == "root+dof":
        pos_key, rot_key, dof_key = _split_keys(data)
        qpos = _qpos_from_parts(data, (pos_key, rot_key, dof_key), path, quat_order, default_order=None)
        fps = _fps_of(data, path, input_fps, default=None)
        return clip_from_qpos(qpos, fps, name, source=str(path))
    if quat_order == "xyzw":
        raise MotionFormatError(f"{path}: an mjlab npz stores w, x, y, z quaternions; quat_order='xyzw' does not apply")
    return _load_mjlab(data, path, name, input_fps)


def _load_mjlab(data: dict[str, np.ndarray], path: Path, name: str, input_fps: float | None) -> MotionClip:
    missing = [k for k in _MJLAB_KEYS if k not in data]
    if missing:
        raise MotionFormatError(
            f"{path}: missing keys {missing} (an mjlab motion npz needs {list(_MJLAB_KEYS)} and 'fps'; "
            f"alternatively store 'qpos' (T, {NQ}) and 'fps'); found keys {sorted(data)}"
        )
    arrays = {k: _array(data, k, path) for k in _MJLAB_KEYS}
    fps = _fps_of(data, path, input_fps, default=CANONICAL_FPS)

    jp = arrays["joint_pos"]
    if jp.ndim != 2 or jp.shape[1] != C.NUM_JOINTS:
        hint = ""
        if jp.ndim == 2 and jp.shape[1] == NQ:
            hint = (
                f"; a (T, {NQ}) full qpos (root pos, root quat, joints) loads with layout='qpos:joint_pos' "
                "(CLI: --layout qpos:joint_pos)"
            )
        raise MotionFormatError(
            f"{path}: joint_pos has shape {tuple(jp.shape)}, expected (T, {C.NUM_JOINTS}) "
            f"({jp.shape[-1] if jp.ndim else 0} joints instead of {C.NUM_JOINTS}){hint}"
        )
    for key in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
        width = 4 if key == "body_quat_w" else 3
        arr = arrays[key]
        if arr.ndim != 3 or arr.shape[2] != width or arr.shape[0] != jp.shape[0]:
            raise MotionFormatError(
                f"{path}: {key} has shape {tuple(arr.shape)}, expected (T={jp.shape[0]}, num_bodies, {width})"
            )
    if arrays["joint_vel"].shape != jp.shape:
        raise MotionFormatError(
            f"{path}: joint_vel has shape {tuple(arrays['joint_vel'].shape)}, expected {tuple(jp.shape)}"
        )
    num_bodies = arrays["body_pos_w"].shape[1]
    if any(arrays[k].shape[1] != num_bodies for k in ("body_quat_w", "body_lin_vel_w", "body_ang_vel_w")):
        raise MotionFormatError(f"{path}: the body arrays disagree on the number of bodies")

    body_names = None
    if "body_names" in data:
        body_names = tuple(str(n) for n in np.asarray(data["body_names"]).reshape(-1))
        if len(body_names) != num_bodies:
            raise MotionFormatError(
                f"{path}: body_names lists {len(body_names)} bodies but the body arrays hold {num_bodies}"
            )

    canonical_bodies = num_bodies == C.NUM_BODIES and (body_names is None or body_names == C.BODY_NAMES)
    if canonical_bodies and abs(fps - CANONICAL_FPS) < 1e-9:
        quat = arrays["body_quat_w"].astype(np.float32)
        quat = _unit_quats(quat, path, "body_quat_w")
        clip = MotionClip(
            name=name,
            fps=CANONICAL_FPS,
            joint_pos=jp.astype(np.float32),
            joint_vel=arrays["joint_vel"].astype(np.float32),
            body_pos_w=arrays["body_pos_w"].astype(np.float32),
            body_quat_w=quat,
            body_lin_vel_w=arrays["body_lin_vel_w"].astype(np.float32),
            body_ang_vel_w=arrays["body_ang_vel_w"].astype(np.float32),
        )
        clip.validate(str(path))
        mismatch = _fk_mismatch(clip)
        if mismatch is None:
            return clip
        warnings.warn(
            f"{path}: stored body data disagrees with FK on the G1 model ({mismatch}); body data regenerated by FK "
            "from joint_pos and the pelvis pose",
            stacklevel=3,
        )

    # Different rate or body set: keep joints + pelvis pose, regenerate the rest by FK.
    if body_names is not None:
        if "pelvis" not in body_names:
            raise MotionFormatError(
                f"{path}: body_names {list(body_names)} differ from the G1 bodies and contain no 'pelvis', "
                "so the root pose cannot be recovered"
            )
        root = body_names.index("pelvis")
    else:
        root = 0  # mjlab convention: body 0 is the root
    if not canonical_bodies:
        warnings.warn(
            f"{path}: body set differs from the G1's 30 bodies ({num_bodies} bodies"
            f"{', names differ' if body_names is not None else ''}); body data regenerated by FK "
            f"from joint_pos and the pose of body {root}",
            stacklevel=2,
        )
    qpos = np.concatenate((arrays["body_pos_w"][:, root], arrays["body_quat_w"][:, root], jp), axis=1).astype(
        np.float64
    )
    return clip_from_qpos(qpos, fps, name, source=str(path))


def _stored_pelvis_quat(data: dict[str, np.ndarray], num_frames: int) -> np.ndarray | None:
    """(T, 4) w, x, y, z: the pelvis quaternion of the file's own body data (``body_quat_w``, the
    body named 'pelvis' in ``body_names``, else body 0 of the G1's 30 bodies), or None."""
    quat = data.get("body_quat_w")
    if quat is None or not np.issubdtype(np.asarray(quat).dtype, np.number):
        return None
    quat = np.asarray(quat)
    if quat.ndim != 3 or quat.shape[0] != num_frames or quat.shape[2] != 4:
        return None
    if "body_names" in data:
        names = [str(n) for n in np.asarray(data["body_names"]).reshape(-1)]
        if len(names) != quat.shape[1] or "pelvis" not in names:
            return None
        return quat[:, names.index("pelvis")]
    return quat[:, 0] if quat.shape[1] == C.NUM_BODIES else None


def _fk_mismatch(clip: MotionClip, num_checks: int = 8) -> str | None:
    """None when the stored body positions equal FK of (root, joints) on ``num_checks`` frames
    spread over the clip (within FK_CHECK_TOL); else a description of the largest difference."""
    frames = np.unique(np.linspace(0, clip.num_frames - 1, num_checks).round().astype(np.int64))
    kin = forward_kinematics(clip.qpos()[frames])
    err = np.linalg.norm(kin.body_pos_w - clip.body_pos_w[frames].astype(np.float64), axis=-1)
    if err.max() <= FK_CHECK_TOL:
        return None
    f, b = (int(i) for i in np.unravel_index(np.argmax(err), err.shape))
    return f"body {C.BODY_NAMES[b]} off by {err.max():.4f} m at frame {int(frames[f])}"


def _is_qpos_like(arr) -> bool:
    """A numeric (T, 36) array whose columns 3:7 are (mostly) unit quaternions."""
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.shape[1] != NQ or arr.shape[0] == 0 or not np.issubdtype(arr.dtype, np.number):
        return False
    q = arr[:, 3:7].astype(np.float64)
    q = q[np.isfinite(q).all(axis=1)]
    if len(q) == 0:
        return True  # all NaN: check_qpos reports it
    return float(np.mean(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-2)) >= 0.9


def _split_keys(data: dict) -> tuple[str, str, str] | None:
    """(root position key, root rotation key, joint key) of a split root + joints layout, or None."""
    found = []
    for names in (_ROOT_POS_KEYS, _ROOT_ROT_KEYS, _DOF_KEYS):
        hit = [k for k in names if k in data and np.asarray(data[k]).ndim == 2]
        if not hit:
            return None
        found.append(hit[0])
    return tuple(found)


def _shapes(data: dict) -> str:
    return ", ".join(f"{k} {tuple(np.shape(v))}" for k, v in sorted(data.items()))


def _npz_layout(data: dict[str, np.ndarray], path: Path, layout: str) -> tuple[str, str | None]:
    """("mjlab" | "qpos" | "root+dof", qpos key) of an npz; see the module docstring."""
    kind, _, key = layout.partition(":")
    if kind == "mjlab":
        return "mjlab", None
    if kind == "qpos" and key:
        if key not in data:
            raise MotionFormatError(
                f"{path}: layout names key '{key}', which is not in the file; found {_shapes(data)}"
            )
        return "qpos", key
    if kind == "root+dof":
        if _split_keys(data) is None:
            raise MotionFormatError(
                f"{path}: layout 'root+dof' needs one of {list(_ROOT_POS_KEYS)}, one of {list(_ROOT_ROT_KEYS)} and "
                f"one of {list(_DOF_KEYS)}; found {_shapes(data)}"
            )
        return "root+dof", None
    # the mjlab keys with a (T, 7 + 29) joint_pos: a whole-body-tracking file that stores the full qpos there
    if kind == "auto" and all(k in data for k in _MJLAB_KEYS) and not _is_qpos_like(data["joint_pos"]):
        return "mjlab", None
    cands = [k for k in sorted(data) if _is_qpos_like(data[k])]
    if len(cands) > 1 and all(np.array_equal(np.asarray(data[k]), np.asarray(data[cands[0]])) for k in cands[1:]):
        cands = cands[:1]  # the same trajectory stored twice
    if len(cands) > 1:
        raise MotionFormatError(
            f"{path}: ambiguous layout: {len(cands)} different (T, {NQ}) qpos-like arrays {cands} (found {_shapes(data)}); "
            f"choose one with layout='qpos:{cands[0]}' (CLI: --layout qpos:{cands[0]})"
        )
    split = _split_keys(data) if kind == "auto" else None
    if cands and split is not None:
        q = np.asarray(data[cands[0]], dtype=np.float64)
        parts = [np.asarray(data[k]) for k in split]
        same = (
            all(p.shape[0] == q.shape[0] for p in parts)
            and parts[0].shape[1:] == (3,)
            and parts[2].shape[1:] == (C.NUM_JOINTS,)
            and np.allclose(q[:, :3], parts[0], atol=1e-6)
            and np.allclose(q[:, 7:], parts[2], atol=1e-6)
        )
        if not same:
            raise MotionFormatError(
                f"{path}: ambiguous layout: a (T, {NQ}) qpos '{cands[0]}' and a split root + joints layout {list(split)} "
                f"that disagree (found {_shapes(data)}); choose one with {_LAYOUT_HINT}"
            )
    if cands:
        return "qpos", cands[0]
    if split is not None:
        return "root+dof", None
    if "qpos" in data:
        return "qpos", "qpos"  # wrong shape or content: check_qpos names the problem
    if kind == "qpos":
        raise MotionFormatError(
            f"{path}: layout 'qpos' but no (T, {NQ}) array with unit quaternions in columns 3:7; found {_shapes(data)}"
        )
    missing = [k for k in _MJLAB_KEYS if k not in data]
    raise MotionFormatError(
        f"{path}: missing keys {missing} (an mjlab motion npz needs {list(_MJLAB_KEYS)} and 'fps'; alternatively a "
        f"(T, {NQ}) qpos array = root pos, root quat, {C.NUM_JOINTS} joints, or root_pos (T, 3) + root_rot (T, 4) + "
        f"dof_pos (T, {C.NUM_JOINTS}), with 'fps'); found keys {sorted(data)}"
    )


#: two readings of a root quaternion closer than this (mean pelvis up-axis z, or mean |dot| with a
#: stored pelvis quaternion) are a tie: the order cannot be told from the content
QUAT_ORDER_TIE = 0.1


def detect_quat_order(
    quat: np.ndarray, source: str, what: str = "root quaternion", reference: np.ndarray | None = None
) -> str:
    """``"wxyz"`` or ``"xyzw"``: the better of the two readings of a (T, 4) root trajectory.

    With ``reference`` (the file's own stored root / pelvis body quaternion, (T, 4) w, x, y, z)
    the reading that agrees with it wins (mean |q . q_ref| over the frames, larger by at least
    ``QUAT_ORDER_TIE``). Otherwise, or when neither reading agrees with it, the more upright
    reading wins: a humanoid's pelvis z axis points up most of the time; its world z component
    is 1 - 2(x² + y²) in (w, x, y, z) terms, averaged over the finite frames. The better mean
    must be above 0 and ahead by ``QUAT_ORDER_TIE`` (a bent-over box lift reads +0.77 one way
    and +0.16 the other: decided). Stored x, y, z, w at heading ψ reads as w, x, y, z with
    mean up-axis z = mean cos ψ, so a clip that faces within ~25° of heading 0 (or of 180°)
    throughout is a real tie.

    Raises:
        MotionFormatError: a real tie (both readings equally upright and no stored pelvis
            quaternion to decide), or neither reading upright; the message names both options.
    """
    q = np.asarray(quat, dtype=np.float64)
    keep = np.isfinite(q).all(axis=1)
    norm = np.linalg.norm(q, axis=1)
    keep &= norm > 1e-9
    q = q[keep] / norm[keep, None]
    if len(q) == 0:
        return "wxyz"  # nothing to decide on: check_qpos reports the bad values
    readings = {"wxyz": q, "xyzw": xyzw_to_wxyz(q)}
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.shape == quat.shape:
            ref = ref[keep]
            ok = np.isfinite(ref).all(axis=1) & (np.linalg.norm(ref, axis=1) > 1e-9)
            if ok.any():
                r = ref[ok] / np.linalg.norm(ref[ok], axis=1, keepdims=True)
                agree = {k: float(np.mean(np.abs(np.sum(v[ok] * r, axis=1)))) for k, v in readings.items()}
                best, other = sorted(agree, key=agree.get, reverse=True)
                if agree[best] > 0.9 and agree[best] - agree[other] >= QUAT_ORDER_TIE:
                    return best
    up = {k: float(np.mean(1.0 - 2.0 * (v[:, 1] ** 2 + v[:, 2] ** 2))) for k, v in readings.items()}
    best, other = sorted(up, key=up.get, reverse=True)
    if up[best] > 0.0 and up[best] - up[other] >= QUAT_ORDER_TIE:
        return best
    raise MotionFormatError(
        f"{source}: cannot tell the order of {what} from the content (mean pelvis up-axis z {up['wxyz']:+.2f} read as "
        f"w,x,y,z, {up['xyzw']:+.2f} read as x,y,z,w, and no stored pelvis quaternion decides); state it with "
        f"quat_order='wxyz' or quat_order='xyzw' (CLI: --quat-order wxyz or --quat-order xyzw)"
    )


def _root_quat_wxyz(
    quat: np.ndarray, order: str, path: Path, what: str, default: str | None = None, reference: np.ndarray | None = None
) -> np.ndarray:
    """A (T, 4) root quaternion array in wxyz: ``order``, else ``default``, else detected (with
    the file's stored pelvis quaternion ``reference`` where it has one)."""
    if order == "auto":
        order = default or detect_quat_order(quat, str(path), what, reference=reference)
    quat = np.asarray(quat, dtype=np.float64)
    return xyzw_to_wxyz(quat) if order == "xyzw" else quat.copy()


def _qpos_from_parts(
    data: dict, keys: tuple[str, str, str], path: Path, quat_order: str, default_order: str | None
) -> np.ndarray:
    """(T, 36) wxyz qpos from a root position (T, 3), a root quaternion (T, 4) and joints (T, 29)."""
    pos_key, rot_key, dof_key = keys
    arrs = {k: _array(data, k, path) for k in keys}
    widths = {pos_key: 3, rot_key: 4}
    for k, width in widths.items():
        a = arrs[k]
        if a.ndim != 2 or a.shape[1] != width:
            raise MotionFormatError(f"{path}: {k} has shape {tuple(a.shape)}, expected (T, {width})")
    dof = arrs[dof_key]
    if dof.ndim != 2 or dof.shape[1] != C.NUM_JOINTS:
        raise MotionFormatError(
            f"{path}: {dof_key} has shape {tuple(dof.shape)}, expected (T, {C.NUM_JOINTS}) "
            f"({dof.shape[-1] if dof.ndim else 0} joints instead of {C.NUM_JOINTS})"
        )
    counts = {k: a.shape[0] for k, a in arrs.items()}
    if len(set(counts.values())) != 1:
        raise MotionFormatError(f"{path}: frame counts differ: {counts}")
    quat = _root_quat_wxyz(arrs[rot_key], quat_order, path, f"'{rot_key}'", default_order)
    return np.concatenate((arrs[pos_key].astype(np.float64), quat, dof.astype(np.float64)), axis=1)


# --------------------------------------------------------------------------- GMR pickle


def _load_pickle(path: Path, name: str, input_fps: float | None, quat_order: str) -> MotionClip:
    data = safe_load_pickle(path)
    if not isinstance(data, dict):
        raise MotionFormatError(
            f"{path}: a GMR motion pickle holds a dict (fps, root_pos, root_rot, dof_pos), got {type(data).__name__}"
        )
    data = {str(k): v for k, v in data.items()}
    needed = ("root_pos", "root_rot", "dof_pos")
    missing = [k for k in needed if k not in data]
    if missing:
        raise MotionFormatError(
            f"{path}: missing keys {missing} (a GMR motion pickle holds fps, root_pos (T, 3), root_rot (T, 4) x y z w, "
            f"dof_pos (T, {C.NUM_JOINTS})); found keys {sorted(data)}"
        )
    for key in (*needed, "fps"):
        if key in data and np.asarray(data[key]).dtype == object:
            raise MotionFormatError(f"{path}: '{key}' must be numeric, got {type(data[key]).__name__} of objects")
    arrays = {k: np.asarray(v) for k, v in data.items() if k in (*needed, "fps", "joint_names")}
    _check_joint_names(arrays, path)
    qpos = _qpos_from_parts(arrays, needed, path, quat_order, default_order="xyzw")  # GMR stores x, y, z, w
    fps = _fps_of(arrays, path, input_fps, default=None)
    return clip_from_qpos(qpos, fps, name, source=str(path))


def save_gmr_pickle(clip: MotionClip, path: str | Path, fps: float = 30.0) -> Path:
    """Write ``clip`` as a GMR motion pickle (dict of numpy arrays, root_rot x y z w),
    resampled to ``fps`` with the loader's lerp/slerp. Returns the path."""
    import pickle

    path = Path(path)
    qpos = resample_qpos(clip.qpos(), float(clip.fps), float(fps))
    payload = {
        "fps": float(fps),
        "root_pos": qpos[:, :3].copy(),
        "root_rot": wxyz_to_xyzw(qpos[:, 3:7]),
        "dof_pos": qpos[:, 7:].copy(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(payload, f)
    return path


def _unit_quats(quat: np.ndarray, path: Path, key: str) -> np.ndarray:
    """Reject |q| off by more than QUAT_NORM_TOL; renormalise deviations above float32 noise."""
    finite = np.isfinite(quat).all(axis=-1)
    norm = np.linalg.norm(quat.astype(np.float64), axis=-1)
    err = np.where(finite, np.abs(norm - 1.0), 0.0)
    if err.max() > QUAT_NORM_TOL:
        frame, body = (int(i) for i in np.unravel_index(np.argmax(err), err.shape))
        raise MotionFormatError(
            f"{path}: {key} is not unit norm (|q| = {norm[frame, body]:.6g} at frame {frame}, "
            f"body {body}; tolerance {QUAT_NORM_TOL})"
        )
    fix = finite & (err > 1e-6)
    if fix.any():
        quat = quat.copy()
        quat[fix] = (quat[fix] / norm[fix][:, None]).astype(np.float32)
    return quat


def save_motion(clip: MotionClip, path: str | Path) -> Path:
    """Write ``clip`` as a canonical mjlab npz (plus ``joint_names``/``body_names``).

    ``fps`` is stored as a (1,) float64 array like mjlab's converter. Returns the path.
    """
    clip.validate()
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise MotionFormatError(f"{path}: save_motion writes .npz files")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        fps=np.asarray([clip.fps], dtype=np.float64),
        **{k: np.ascontiguousarray(v, dtype=np.float32) for k, v in clip.arrays().items()},
        joint_names=np.asarray(clip.joint_names),
        body_names=np.asarray(clip.body_names),
    )
    return path
