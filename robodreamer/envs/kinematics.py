"""Batched forward kinematics of the G1 tree in torch (positions, orientations, velocities).

The physics backend hands back only (qpos, qvel) per world; this module turns them into
the world poses and origin velocities of all 30 bodies in one vectorised pass per tree
depth (10 levels), instead of one ``mj_kinematics`` Python call per world. It equals
MuJoCo's ``xpos``/``xquat`` and the origin velocities derived from ``cvel`` to float
precision (``tests/test_kinematics.py``).

Conventions: qpos = [root pos (3), root quat wxyz (4), 29 hinge angles], qvel = [root
linear velocity, world frame (3), root angular velocity, BODY frame (3), 29 rates].
Every hinge of the G1 sits at its body origin (``jnt_pos`` = 0, asserted).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from robodreamer.utils.quat import matrix_to_quat, quat_to_matrix


class TreeKinematics:
    """Forward kinematics for a floating-base tree of hinge joints.

    Args:
        model: a compiled MjModel whose body 1 carries a free joint and every other body
            exactly one hinge (true for the G1 scene).
    """

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float32):
        nb = model.nbody - 1  # robot bodies (world excluded)
        if model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE or model.body_jntnum[1] != 1:
            raise ValueError("TreeKinematics needs body 1 to carry the free joint")
        for b in range(2, model.nbody):
            if model.body_jntnum[b] != 1 or model.jnt_type[model.body_jntadr[b]] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"body {model.body(b).name} must have exactly one hinge joint")
            if np.abs(model.jnt_pos[model.body_jntadr[b]]).max() > 0:
                raise ValueError(f"joint of body {model.body(b).name} is not at the body origin")
        self.num_bodies = nb
        parent = model.body_parentid[1:] - 1  # index into robot bodies; pelvis -> -1
        depth = np.zeros(nb, dtype=int)
        for i in range(1, nb):
            depth[i] = depth[parent[i]] + 1
        self.levels = []
        for d in range(1, depth.max() + 1):
            ids = np.nonzero(depth == d)[0]
            jnt = model.body_jntadr[ids + 1]
            axis = model.jnt_axis[jnt]  # (k, 3) in the body frame
            K = np.zeros((len(ids), 3, 3))  # skew(axis): Rodrigues R(q) = I + sin q K + (1 - cos q) K²
            K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
            K = K - K.transpose(0, 2, 1)
            R_off = np.stack([_quat_to_mat(q) for q in model.body_quat[ids + 1]])
            t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
            self.levels.append(
                (
                    torch.as_tensor(ids, dtype=torch.long),
                    torch.as_tensor(parent[ids], dtype=torch.long),
                    torch.as_tensor(model.jnt_qposadr[jnt], dtype=torch.long),
                    torch.as_tensor(model.jnt_dofadr[jnt], dtype=torch.long),
                    t(model.body_pos[ids + 1][..., None]),  # (k, 3, 1) offset in the parent frame
                    t(R_off),  # (k, 3, 3) body frame in the parent frame at q = 0
                    t(R_off @ K),  # so that R_off R(q) = R_off + sin q (R_off K) + (1 - cos q) (R_off K²)
                    t(R_off @ K @ K),
                    t((R_off @ axis[..., None])),  # (k, 3, 1) joint axis in the parent frame
                )
            )
        self.dtype = dtype

    def forward(self, qpos: torch.Tensor, qvel: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Body poses and origin velocities.

        Args:
            qpos: (N, nq); qvel: (N, nv).

        Returns:
            xpos (N, B, 3), xquat (N, B, 4), lin_vel (N, B, 3), ang_vel (N, B, 3), world frame.
        """
        n = qpos.shape[0]
        B = self.num_bodies
        rot = qpos.new_empty((n, B, 3, 3))
        xpos = qpos.new_empty((n, B, 3))
        lin = qpos.new_empty((n, B, 3))
        ang = qpos.new_empty((n, B, 3))
        rot[:, 0] = quat_to_matrix(qpos[:, 3:7])
        xpos[:, 0] = qpos[:, 0:3]
        lin[:, 0] = qvel[:, 0:3]
        ang[:, 0] = (rot[:, 0] @ qvel[:, 3:6, None])[..., 0]
        for ids, par, qadr, dadr, bpos, R_off, R_off_K, R_off_K2, axis_p in self.levels:
            angle = qpos[:, qadr][..., None, None]  # (n, k, 1, 1)
            local = R_off + angle.sin() * R_off_K + (1.0 - angle.cos()) * R_off_K2
            Rp = rot[:, par]  # (n, k, 3, 3)
            pp = xpos[:, par]
            pw = ang[:, par]
            p = pp + _matvec(Rp, bpos)
            rot[:, ids] = _matmul(Rp, local)
            xpos[:, ids] = p
            ang[:, ids] = pw + _matvec(Rp, axis_p) * qvel[:, dadr][..., None]
            lin[:, ids] = lin[:, par] + torch.cross(pw, p - pp, dim=-1)
        return xpos, matrix_to_quat(rot), lin, ang


def _matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched 3x3 products as broadcast-multiply-sum: much faster than ``@`` on CPU for
    many tiny matrices (measured 25 ms -> see docs/env_design.md at N = 256)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def _matvec(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """a (..., 3, 3) times v (..., 3, 1) -> (..., 3)."""
    return (a * v[..., 0][..., None, :]).sum(-1)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)
