"""Joint-space trajectory -> canonical 50 Hz :class:`MotionClip` (resample, differentiate, FK).

This is mjlab's ``csv_to_npz`` algorithm (docs/task_spec.md §2.3), shared by every input
path (CSV, qpos npz, non-50 Hz mjlab npz, built-in clips):

1. resample root position / joints by linear interpolation and the root quaternion by
   slerp onto the 50 Hz grid t_k = k / 50, t_k < (N - 1) / fps_in;
2. root linear velocity and joint velocities by central differences
   (``torch.gradient`` / ``np.gradient`` with first-order one-sided ends);
   root angular velocity (world) = axis-angle(q_{k+1} ⊗ q_{k-1}*) / (2 dt), ends copied
   from their neighbours;
3. FK of all 30 bodies with MuJoCo (origin poses and origin velocities).
"""

from __future__ import annotations

import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.motion.clip import CANONICAL_FPS, MIN_FRAMES, QUAT_NORM_TOL, MotionClip, MotionFormatError
from robodreamer.motion.kinematics import forward_kinematics
from robodreamer.motion.rotations import quat_conj, quat_mul, quat_rotate_inverse, quat_slerp, quat_to_axis_angle

NQ = 7 + C.NUM_JOINTS  # 36


def resample_times(num_frames: int, fps_in: float, fps_out: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices and blends of the output grid t_k = k / fps_out, t_k < (N - 1) / fps_in.

    Returns:
        i0, i1: (T_out,) int source frame indices (i1 = min(i0 + 1, N - 1)).
        blend: (T_out,) fractional part in [0, 1).
    """
    # count of k with k / fps_out < (N - 1) / fps_in, computed like np.arange (tiny slack
    # against float noise when the ratio is an integer)
    num_out = int(np.ceil((num_frames - 1) * fps_out / fps_in - 1e-9))
    x = np.arange(num_out, dtype=np.float64) * (fps_in / fps_out)  # t_k * fps_in
    i0 = np.floor(x + 1e-9).astype(np.int64)
    i0 = np.clip(i0, 0, num_frames - 1)
    blend = np.clip(x - i0, 0.0, 1.0)
    i1 = np.minimum(i0 + 1, num_frames - 1)
    return i0, i1, blend


def resample_qpos(qpos: np.ndarray, fps_in: float, fps_out: float = CANONICAL_FPS) -> np.ndarray:
    """Resample a (N, 36) wxyz qpos trajectory from fps_in to fps_out (lerp + slerp).

    Equal rates return a float64 copy unchanged (all frames kept).
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if abs(fps_in - fps_out) < 1e-9:
        return qpos.copy()
    i0, i1, blend = resample_times(qpos.shape[0], fps_in, fps_out)
    b = blend[:, None]
    out = (1.0 - b) * qpos[i0] + b * qpos[i1]
    out[:, 3:7] = quat_slerp(qpos[i0, 3:7], qpos[i1, 3:7], blend)
    return out


def finite_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """d/dt along axis 0: central differences inside, first-order one-sided at the ends."""
    return np.gradient(np.asarray(x, dtype=np.float64), dt, axis=0, edge_order=1)


def quat_angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """World angular velocity (T, 3) of a (T, 4) wxyz quaternion trajectory (rad/s).

    ω_k = axis-angle(q_{k+1} ⊗ q_{k-1}*) / (2 dt) for 0 < k < T - 1; ω_0 = ω_1 and
    ω_{T-1} = ω_{T-2} (mjlab's convention). Needs T >= 3.
    """
    quat = np.asarray(quat, dtype=np.float64)
    omega = np.empty((quat.shape[0], 3))
    omega[1:-1] = quat_to_axis_angle(quat_mul(quat[2:], quat_conj(quat[:-2]))) / (2.0 * dt)
    omega[0] = omega[1]
    omega[-1] = omega[-2]
    return omega


def check_qpos(qpos: np.ndarray, source: str) -> np.ndarray:
    """Validate a (T, 36) wxyz qpos array; return it as float64 with unit root quaternions.

    Raises:
        MotionFormatError: wrong shape, too few frames, NaN/inf, or root quaternions whose
            norm differs from 1 by more than ``QUAT_NORM_TOL``.
    """
    qpos = np.asarray(qpos)
    if qpos.ndim != 2 or qpos.shape[1] != NQ:
        cols = qpos.shape[1] if qpos.ndim == 2 else None
        detail = (
            f"{cols - 7} joints instead of {C.NUM_JOINTS}" if cols is not None and cols > 7 else f"shape {qpos.shape}"
        )
        raise MotionFormatError(
            f"{source}: qpos must have shape (T, {NQ}) = root pos 3 + root quat 4 + {C.NUM_JOINTS} joints, "
            f"got {tuple(qpos.shape)} ({detail})"
        )
    if not np.issubdtype(qpos.dtype, np.number):
        raise MotionFormatError(f"{source}: qpos must be numeric, got dtype {qpos.dtype}")
    qpos = qpos.astype(np.float64)
    if qpos.shape[0] < MIN_FRAMES:
        raise MotionFormatError(f"{source}: clip has {qpos.shape[0]} frames, at least {MIN_FRAMES} are needed")
    bad = ~np.isfinite(qpos)
    if bad.any():
        frame, col = (int(i) for i in np.argwhere(bad)[0])
        raise MotionFormatError(
            f"{source}: contains NaN/inf ({int(bad.sum())} values, first at frame {frame}, column {col})"
        )
    norm = np.linalg.norm(qpos[:, 3:7], axis=1)
    err = np.abs(norm - 1.0)
    if err.max() > QUAT_NORM_TOL:
        frame = int(np.argmax(err))
        raise MotionFormatError(
            f"{source}: root quaternion is not unit norm (|q| = {norm[frame]:.6g} at frame {frame}, "
            f"tolerance {QUAT_NORM_TOL})"
        )
    qpos[:, 3:7] /= norm[:, None]
    return qpos


def clip_from_qpos(qpos: np.ndarray, fps: float, name: str, source: str | None = None) -> MotionClip:
    """Build a canonical 50 Hz clip from a joint-space trajectory.

    Args:
        qpos: (T, 36) root position (world, m), root quaternion **wxyz**, 29 joint angles
            (rad, ``JOINT_NAMES`` order), sampled at ``fps``.
        fps: frame rate of ``qpos`` (Hz). Anything but 50 is resampled to 50 Hz.
        name: clip name.
        source: where the data came from (for error messages); defaults to ``name``.

    Returns:
        A validated float32 :class:`MotionClip` at 50 Hz whose body poses and velocities
        come from MuJoCo FK and whose velocities are finite differences on the 50 Hz grid.

    Raises:
        MotionFormatError: bad shape, NaN/inf, non-unit quaternions, too few frames.
    """
    source = source or f"motion '{name}'"
    if not (np.isfinite(fps) and fps > 0):
        raise MotionFormatError(f"{source}: fps must be a positive number, got {fps!r}")
    qpos = check_qpos(qpos, source)
    qpos = resample_qpos(qpos, float(fps), CANONICAL_FPS)
    if qpos.shape[0] < MIN_FRAMES:
        raise MotionFormatError(
            f"{source}: only {qpos.shape[0]} frames after resampling to {CANONICAL_FPS:g} Hz, "
            f"at least {MIN_FRAMES} are needed"
        )
    dt = 1.0 / CANONICAL_FPS
    root_lin_vel = finite_difference(qpos[:, 0:3], dt)
    root_ang_vel_w = quat_angular_velocity(qpos[:, 3:7], dt)
    joint_vel = finite_difference(qpos[:, 7:], dt)
    qvel = np.concatenate((root_lin_vel, quat_rotate_inverse(qpos[:, 3:7], root_ang_vel_w), joint_vel), axis=1)
    kin = forward_kinematics(qpos, qvel)
    f32 = np.float32
    clip = MotionClip(
        name=name,
        fps=CANONICAL_FPS,
        joint_pos=qpos[:, 7:].astype(f32),
        joint_vel=joint_vel.astype(f32),
        body_pos_w=kin.body_pos_w.astype(f32),
        body_quat_w=kin.body_quat_w.astype(f32),
        body_lin_vel_w=kin.body_lin_vel_w.astype(f32),
        body_ang_vel_w=kin.body_ang_vel_w.astype(f32),
    )
    return clip.validate(source)
