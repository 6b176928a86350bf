"""Quaternion helpers on numpy arrays (w, x, y, z), Hamilton product.

All functions broadcast over leading dimensions: a quaternion array has shape (..., 4),
a vector array shape (..., 3). Angles are in radians.
"""

from __future__ import annotations

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (..., 4) wxyz quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse for unit quaternions) of (..., 4) wxyz quaternions."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Scale (..., 4) quaternions to unit norm."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors v by unit (..., 4) quaternions q (world = R(q) v)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by the inverse of unit quaternions q (R(q)ᵀ v)."""
    return quat_rotate(quat_conj(q), v)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis · angle, rad, angle in [0, π]) of unit (..., 4) quaternions.

    The sign is normalised first (w >= 0) so the shortest rotation is returned.
    """
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    # angle / s -> 2 / w as s -> 0 (first-order expansion, exact enough below 1e-8)
    scale = np.where(s > 1e-8, angle / np.maximum(s, 1e-12), 2.0 / np.maximum(q[..., :1], 1e-12))
    return v * scale


def axis_angle_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit wxyz quaternions (..., 4) of rotation vectors r (..., 3) (axis · angle, rad)."""
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate((np.cos(half), r * k), axis=-1)


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Heading-only quaternions (..., 4) for yaw angles (...) about world z (rad)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack((np.cos(0.5 * yaw), zeros, zeros, np.sin(0.5 * yaw)), axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, shortest arc.

    Args:
        q0, q1: (..., 4) wxyz unit quaternions.
        t: (...) blend in [0, 1] (0 -> q0, 1 -> q1).

    Returns:
        (..., 4) unit quaternions. q1 is negated where q0·q1 < 0; nearly parallel pairs
        fall back to normalised linear interpolation.
    """
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit (..., 4) wxyz quaternions."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from (x, y, z, w) to (w, x, y, z)."""
    return np.concatenate((q[..., 3:4], q[..., 0:3]), axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from (w, x, y, z) to (x, y, z, w)."""
    return np.concatenate((q[..., 1:4], q[..., 0:1]), axis=-1)
