"""Motion files: read mjlab npz, qpos npz and LAFAN1 CSV; write npz and CSV.

Formats (tracking_spec §2):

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
from robodreamer.motion.rotations import wxyz_to_xyzw, xyzw_to_wxyz

#: Frame rate assumed for LAFAN1 CSV files when ``input_fps`` is not given.
CSV_DEFAULT_FPS = 30.0
MOTION_EXTENSIONS = (".npz", ".csv")
_MJLAB_KEYS = tuple(CLIP_ARRAYS)


def load_motion(path: str | Path, input_fps: float | None = None, name: str | None = None) -> MotionClip:
    """Read a motion file into a canonical 50 Hz :class:`MotionClip`.

    Args:
        path: ``.npz`` (mjlab layout or ``qpos`` layout) or ``.csv`` (LAFAN1 layout).
        input_fps: frame rate of the file's frames (Hz). Overrides the npz ``fps`` entry;
            CSV default 30. Non-50 Hz data is resampled to 50 Hz.
        name: clip name; defaults to the file stem.

    Raises:
        MotionFormatError: unknown extension, unreadable file, missing keys, wrong shapes,
            wrong joint count or names, NaN/inf, non-unit quaternions, too few frames.
    """
    path = Path(path)
    name = name or path.stem
    if input_fps is not None and not (np.isfinite(input_fps) and input_fps > 0):
        raise MotionFormatError(f"{path}: input_fps must be a positive number, got {input_fps!r}")
    suffix = path.suffix.lower()
    if suffix not in MOTION_EXTENSIONS:
        raise MotionFormatError(
            f"{path}: unknown motion file extension '{path.suffix}' (expected one of {', '.join(MOTION_EXTENSIONS)})"
        )
    if not path.is_file():
        raise MotionFormatError(f"{path}: no such motion file")
    if suffix == ".csv":
        return _load_csv(path, name, input_fps)
    return _load_npz(path, name, input_fps)


# --------------------------------------------------------------------------- CSV


def _load_csv(path: Path, name: str, input_fps: float | None) -> MotionClip:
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


def _load_npz(path: Path, name: str, input_fps: float | None) -> MotionClip:
    data = _read_npz(path)
    _check_joint_names(data, path)
    if "qpos" in data:
        qpos = _array(data, "qpos", path)
        fps = _fps_of(data, path, input_fps, default=None)
        return clip_from_qpos(qpos, fps, name, source=str(path))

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
        raise MotionFormatError(
            f"{path}: joint_pos has shape {tuple(jp.shape)}, expected (T, {C.NUM_JOINTS}) "
            f"({jp.shape[-1] if jp.ndim else 0} joints instead of {C.NUM_JOINTS})"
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
        return clip.validate(str(path))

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
    qpos = np.concatenate(
        (arrays["body_pos_w"][:, root], arrays["body_quat_w"][:, root], jp), axis=1
    ).astype(np.float64)
    return clip_from_qpos(qpos, fps, name, source=str(path))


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
