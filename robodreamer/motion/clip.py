"""One reference motion in the canonical mjlab layout: :class:`MotionClip`.

A clip holds T frames sampled at :data:`CANONICAL_FPS` (50 Hz, one frame per control
step). Joint axes follow :data:`g1_constants.JOINT_NAMES`, body axes follow
:data:`g1_constants.BODY_NAMES` (body 0 = pelvis = the free-joint root). Quaternions are
(w, x, y, z). Body velocities are world-frame velocities of the body frame *origin*
(MuJoCo ``xpos``), as mjlab stores them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robodreamer.assets import g1_constants as C

CANONICAL_FPS = 50.0
#: Clips with fewer frames are rejected (finite differences and the filter need a few).
MIN_FRAMES = 5
#: Largest accepted | |q| - 1 | of a stored quaternion; smaller deviations are renormalised.
QUAT_NORM_TOL = 1e-3


class MotionFormatError(ValueError):
    """A motion file or clip is malformed. The message names the problem and the source."""


# field name -> trailing shape (after the frame axis)
CLIP_ARRAYS: dict[str, tuple[int, ...]] = {
    "joint_pos": (C.NUM_JOINTS,),
    "joint_vel": (C.NUM_JOINTS,),
    "body_pos_w": (C.NUM_BODIES, 3),
    "body_quat_w": (C.NUM_BODIES, 4),
    "body_lin_vel_w": (C.NUM_BODIES, 3),
    "body_ang_vel_w": (C.NUM_BODIES, 3),
}


@dataclass
class MotionClip:
    """A reference motion at a fixed frame rate (float32 numpy arrays, T frames).

    Attributes:
        name: label (file stem or built-in name).
        fps: frames per second; 50.0 for everything the library produces.
        joint_pos: (T, 29) joint angles, rad.
        joint_vel: (T, 29) joint velocities, rad/s.
        body_pos_w: (T, 30, 3) world positions of the body frame origins, m.
        body_quat_w: (T, 30, 4) world orientations, wxyz, unit norm.
        body_lin_vel_w: (T, 30, 3) world linear velocity of each body origin, m/s.
        body_ang_vel_w: (T, 30, 3) world angular velocity of each body, rad/s.
        joint_names: the 29 joint names (must equal ``JOINT_NAMES``).
        body_names: the 30 body names (must equal ``BODY_NAMES``).
    """

    name: str
    fps: float
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    body_pos_w: np.ndarray
    body_quat_w: np.ndarray
    body_lin_vel_w: np.ndarray
    body_ang_vel_w: np.ndarray
    joint_names: tuple[str, ...] = field(default=C.JOINT_NAMES)
    body_names: tuple[str, ...] = field(default=C.BODY_NAMES)

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.joint_pos.shape[0])

    @property
    def duration(self) -> float:
        """Time spanned by the frames, (T - 1) / fps seconds."""
        return (self.num_frames - 1) / float(self.fps)

    @property
    def dt(self) -> float:
        """Frame spacing 1 / fps (s)."""
        return 1.0 / float(self.fps)

    def root_pos(self) -> np.ndarray:
        """(T, 3) pelvis (free-joint root) position, m."""
        return self.body_pos_w[:, 0]

    def root_quat(self) -> np.ndarray:
        """(T, 4) pelvis orientation, wxyz."""
        return self.body_quat_w[:, 0]

    def qpos(self) -> np.ndarray:
        """(T, 36) MuJoCo qpos: root position, root quaternion wxyz, 29 joints (float64)."""
        return np.concatenate((self.body_pos_w[:, 0], self.body_quat_w[:, 0], self.joint_pos), axis=1).astype(
            np.float64
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The six per-frame arrays by field name (no copies)."""
        return {k: getattr(self, k) for k in CLIP_ARRAYS}

    def validate(self, source: str | None = None) -> MotionClip:
        """Check shapes, dtypes, names, finiteness, unit quaternions, fps and length.

        Args:
            source: where the clip came from (file path), named in error messages.

        Returns:
            self, so calls can be chained.

        Raises:
            MotionFormatError: on the first problem found, naming it and the source.
        """
        where = f"motion '{self.name}'" + (f" ({source})" if source else "")
        if not (isinstance(self.fps, (int, float, np.floating)) and np.isfinite(self.fps) and self.fps > 0):
            raise MotionFormatError(f"{where}: fps must be a positive number, got {self.fps!r}")
        if tuple(self.joint_names) != C.JOINT_NAMES:
            raise MotionFormatError(f"{where}: {describe_name_mismatch(self.joint_names, C.JOINT_NAMES, 'joint')}")
        if tuple(self.body_names) != C.BODY_NAMES:
            raise MotionFormatError(f"{where}: {describe_name_mismatch(self.body_names, C.BODY_NAMES, 'body')}")
        num_frames = None
        for key, trailing in CLIP_ARRAYS.items():
            arr = getattr(self, key)
            if not isinstance(arr, np.ndarray):
                raise MotionFormatError(f"{where}: {key} must be a numpy array, got {type(arr).__name__}")
            if arr.ndim != 1 + len(trailing) or tuple(arr.shape[1:]) != trailing:
                raise MotionFormatError(
                    f"{where}: {key} has shape {tuple(arr.shape)}, expected (T, {', '.join(map(str, trailing))})"
                )
            if arr.dtype != np.float32:
                raise MotionFormatError(f"{where}: {key} has dtype {arr.dtype}, expected float32")
            if num_frames is None:
                num_frames = arr.shape[0]
            elif arr.shape[0] != num_frames:
                raise MotionFormatError(f"{where}: {key} has {arr.shape[0]} frames but joint_pos has {num_frames}")
            bad = ~np.isfinite(arr)
            if bad.any():
                frame = int(np.argwhere(bad)[0][0])
                raise MotionFormatError(
                    f"{where}: {key} contains NaN/inf ({int(bad.sum())} values, first at frame {frame})"
                )
        if num_frames < MIN_FRAMES:
            raise MotionFormatError(f"{where}: clip has {num_frames} frames, at least {MIN_FRAMES} are needed")
        norm_err = np.abs(np.linalg.norm(self.body_quat_w.astype(np.float64), axis=-1) - 1.0)
        if norm_err.max() > QUAT_NORM_TOL:
            frame, body = (int(i) for i in np.unravel_index(np.argmax(norm_err), norm_err.shape))
            raise MotionFormatError(
                f"{where}: body_quat_w is not unit norm (| |q| - 1 | = {norm_err.max():.3g} > {QUAT_NORM_TOL} "
                f"at frame {frame}, body {C.BODY_NAMES[body]})"
            )
        return self


def describe_name_mismatch(got, expected: tuple[str, ...], kind: str) -> str:
    """Human-readable difference between a stored name list and the canonical one."""
    got = tuple(str(n) for n in got)
    unexpected = [n for n in got if n not in expected]
    missing = [n for n in expected if n not in got]
    parts = [f"{kind} names do not match the G1 {kind} order ({len(got)} given, {len(expected)} expected)"]
    if unexpected:
        parts.append(f"unknown: {unexpected}")
    if missing:
        parts.append(f"missing: {missing}")
    if not unexpected and not missing:
        moved = [f"{i}: {g} (expected {e})" for i, (g, e) in enumerate(zip(got, expected)) if g != e]
        parts.append(f"same names in a different order, first differences: {moved[:5]}")
    return "; ".join(parts)
