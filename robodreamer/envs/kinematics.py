"""Forward kinematics of the N worlds' G1 bodies (positions, orientations, velocities) in C MuJoCo.

The physics backend hands back only (qpos, qvel) per world; this module turns them into
the world poses and origin velocities of all 30 robot bodies. Per world it runs MuJoCo's
own kinematics (``mj_kinematics``, ``mj_comPos``, ``mj_comVel``) on one scratch ``MjData``
and converts the com-based spatial velocities to body-origin velocities in one numpy pass
for all worlds. Measured (``docs/env_design.md``, profile table): 1.7 ms for 64 worlds,
against 10.3 ms for the batched torch tree pass it replaced, ~26 µs per world at any N.

Conventions: qpos = [root pos (3), root quat wxyz (4), 29 hinge angles], qvel = [root
linear velocity, world frame (3), root angular velocity, BODY frame (3), 29 rates].
Velocities are those of the body-frame ORIGIN in the world frame, equal to MuJoCo's
``mj_objectVelocity(mjOBJ_XBODY, flg_local=0)`` (``tests/test_kinematics.py``).

Domain randomisation moves the torso's centre of mass; that changes MuJoCo's com-based
intermediate quantities but not body poses or origin velocities, so the nominal model
serves every world.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch


class BodyKinematics:
    """Body poses and origin velocities of a floating-base model, batched over worlds.

    Args:
        model: a compiled MjModel whose robot bodies are 1..nbody-1 (body 0 = world) and
            hang from one root (true for the G1 scene).
        dtype: dtype of the returned tensors.
    """

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float32):
        if model.nbody < 2 or np.any(model.body_rootid[1:] != 1):
            raise ValueError("BodyKinematics needs every robot body to hang from body 1")
        self.model = model
        self.data = mujoco.MjData(model)
        self.num_bodies = model.nbody - 1
        self.dtype = dtype
        self._buffers: dict[int, tuple[np.ndarray, ...]] = {}

    def _buffer(self, n: int) -> tuple[np.ndarray, ...]:
        if n not in self._buffers:
            B = self.num_bodies
            self._buffers[n] = (np.empty((n, B, 3)), np.empty((n, B, 4)), np.empty((n, B, 6)), np.empty((n, 1, 3)))
        return self._buffers[n]

    def forward(self, qpos, qvel) -> tuple[torch.Tensor, ...]:
        """Body poses and origin velocities.

        Args:
            qpos: (N, nq); qvel: (N, nv) — numpy arrays or tensors (float64 is used inside).

        Returns:
            xpos (N, B, 3) m, xquat (N, B, 4) wxyz, lin_vel (N, B, 3) m/s, ang_vel (N, B, 3)
            rad/s, world frame, as new tensors of ``dtype``.
        """
        qpos = np.asarray(qpos, dtype=np.float64)
        qvel = np.asarray(qvel, dtype=np.float64)
        n = qpos.shape[0]
        xpos, xquat, cvel, com = self._buffer(n)
        m, d = self.model, self.data
        for i in range(n):
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_comVel(m, d)
            xpos[i] = d.xpos[1:]
            xquat[i] = d.xquat[1:]
            cvel[i] = d.cvel[1:]
            com[i, 0] = d.subtree_com[1]
        ang = cvel[..., :3]
        # cvel holds the velocity of the point at the root's subtree com, moving with the body:
        # the origin moves with v_com + ω × (x_origin − com)
        lin = cvel[..., 3:] + np.cross(ang, xpos - com)
        t = lambda a: torch.from_numpy(a).to(self.dtype, copy=True)  # noqa: E731  (the buffers are reused)
        return t(xpos), t(xquat), t(lin), t(ang)
