"""Batched quaternion / rotation helpers in torch. Quaternions are (w, x, y, z), Hamilton.

Every function accepts arbitrary leading dims: q (..., 4), v (..., 3), R (..., 3, 3).
"""

from __future__ import annotations

import torch


def _bilinear(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Σ_ij a_i b_j table[i, j, :] as one outer product and one matmul (3 tensor ops instead
    of ~30 for the written-out products; the env calls these on small batches where the
    per-op overhead is the cost, docs/env_design.md)."""
    outer = a[..., :, None] * b[..., None, :]
    return outer.flatten(-2) @ table.flatten(0, 1)


def _hamilton_table() -> torch.Tensor:
    """(4, 4, 4): (a ⊗ b)_k = Σ_ij a_i b_j T[i, j, k]."""
    T = torch.zeros(4, 4, 4, dtype=torch.float64)
    # w = aw bw − ax bx − ay by − az bz
    for i, sgn in ((0, 1), (1, -1), (2, -1), (3, -1)):
        T[i, i, 0] = sgn
    # x = aw bx + ax bw + ay bz − az by
    T[0, 1, 1], T[1, 0, 1], T[2, 3, 1], T[3, 2, 1] = 1, 1, 1, -1
    # y = aw by − ax bz + ay bw + az bx
    T[0, 2, 2], T[1, 3, 2], T[2, 0, 2], T[3, 1, 2] = 1, -1, 1, 1
    # z = aw bz + ax by − ay bx + az bw
    T[0, 3, 3], T[1, 2, 3], T[2, 1, 3], T[3, 0, 3] = 1, 1, -1, 1
    return T


def _rotation_table() -> torch.Tensor:
    """(4, 4, 9): R(q) row-major = Σ_ij q_i q_j T[i, j, :], the homogeneous form of the
    rotation matrix of a unit quaternion (R00 = w² + x² − y² − z², R01 = 2(xy − wz), ...)."""
    T = torch.zeros(4, 4, 9, dtype=torch.float64)
    w, x, y, z = range(4)
    for k, signs in ((0, (1, 1, -1, -1)), (4, (1, -1, 1, -1)), (8, (1, -1, -1, 1))):
        for i, sg in enumerate(signs):
            T[i, i, k] = sg
    for k, (i, j, sg) in {1: (x, y, 1), 3: (x, y, 1), 2: (x, z, 1), 6: (x, z, 1), 5: (y, z, 1), 7: (y, z, 1)}.items():
        T[i, j, k] += sg
        T[j, i, k] += sg
    for k, (i, sg) in {1: (z, -1), 3: (z, 1), 2: (y, 1), 6: (y, -1), 5: (x, -1), 7: (x, 1)}.items():
        T[w, i, k] += sg
        T[i, w, k] += sg
    return T


_TABLES: dict[tuple[str, torch.dtype, torch.device], torch.Tensor] = {}


def _table(name: str, like: torch.Tensor) -> torch.Tensor:
    key = (name, like.dtype, like.device)
    if key not in _TABLES:
        src = _hamilton_table() if name == "hamilton" else _rotation_table()
        _TABLES[key] = src.to(dtype=like.dtype, device=like.device)
    return _TABLES[key]


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b."""
    a, b = torch.broadcast_tensors(a, b)
    return _bilinear(a, b, _table("hamilton", a))


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (= inverse for unit quaternions)."""
    return torch.cat((q[..., :1], -q[..., 1:]), dim=-1)


def quat_apply(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v by unit quaternions q."""
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v + w * t + torch.cross(xyz, t, dim=-1)


def quat_apply_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v by the inverse of unit quaternions q (world -> body frame)."""
    return quat_apply(quat_conj(q), v)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    return _bilinear(q, q, _table("rotation", q)).reshape(q.shape[:-1] + (3, 3))


def matrix_to_6d(R: torch.Tensor) -> torch.Tensor:
    """First two columns of R flattened row by row: [R00, R01, R10, R11, R20, R21] (..., 6)."""
    return R[..., :, :2].reshape(R.shape[:-2] + (6,))


def quat_to_6d(q: torch.Tensor) -> torch.Tensor:
    return matrix_to_6d(quat_to_matrix(q))


def quat_error_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle of a ⊗ b* in [0, pi] (rad), sign-invariant, for unit a, b. Shape (...).

    With φ the angle between a and b as 4-vectors, the rotation angle is 2·min(φ, π − φ) and
    ‖a − b‖ = 2 sin(φ/2), ‖a + b‖ = 2 cos(φ/2); so angle = 4·atan2(min, max) of the two norms,
    which stays accurate for small angles (unlike 2·acos|a·b|)."""
    d = (a - b).norm(dim=-1)
    s = (a + b).norm(dim=-1)
    return 4.0 * torch.atan2(torch.minimum(d, s), torch.maximum(d, s))


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    """Heading angle atan2(2(wz + xy), 1 - 2(y² + z²)) (rad)."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quat(q: torch.Tensor) -> torch.Tensor:
    """Heading-only quaternion of q."""
    half = 0.5 * yaw_of(q)
    zeros = torch.zeros_like(half)
    return torch.stack((half.cos(), zeros, zeros, half.sin()), dim=-1)


def quat_from_euler_xyz(roll: torch.Tensor, pitch: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Quaternion of extrinsic X-Y-Z Euler angles (q = qz ⊗ qy ⊗ qx)."""
    cr, sr = (0.5 * roll).cos(), (0.5 * roll).sin()
    cp, sp = (0.5 * pitch).cos(), (0.5 * pitch).sin()
    cy, sy = (0.5 * yaw).cos(), (0.5 * yaw).sin()
    return quat_from_half_angle_trig(cr, sr, cp, sp, cy, sy, torch.stack)


def quat_from_half_angle_trig(cr, sr, cp, sp, cy, sy, stack):
    """:func:`quat_from_euler_xyz` from the cos / sin of the half angles, as torch tensors or
    numpy arrays (``stack`` = ``torch.stack`` or ``numpy.stack``): the same products in the same
    order either way, so float32 inputs give the same values."""
    return stack(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ),
        -1,
    )


def projected_gravity(q: torch.Tensor) -> torch.Tensor:
    """Gravity direction (0, 0, -1) expressed in the frame of unit q (..., 3): minus the last
    row of R(q), written out (5 small ops instead of a rotation)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack((2.0 * (w * y - x * z), -2.0 * (w * x + y * z), 2.0 * (x * x + y * y) - 1.0), dim=-1)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w >= 0) of rotation matrices (..., 3, 3), branch-free (Shepperd-style:
    the best-conditioned of the four candidate solutions per element)."""
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w², x², y², z²)
    diag = torch.stack((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), dim=-1)
    cands = torch.stack(
        (
            torch.stack((diag[..., 0], m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, diag[..., 1], m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, diag[..., 2], m21 + m12), dim=-1),
            torch.stack((m10 - m01, m02 + m20, m21 + m12, diag[..., 3]), dim=-1),
        ),
        dim=-2,
    )  # (..., 4, 4): row i = 4 q_i q
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(cands, -2, best[..., None].expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
