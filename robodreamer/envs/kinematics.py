"""Forward kinematics of the N worlds' G1 bodies (positions, orientations, velocities) in C MuJoCo.

The physics backend hands back only (qpos, qvel) per world; this module turns them into
the world poses and origin velocities of all 30 robot bodies. Per world it runs MuJoCo's
own kinematics on one scratch ``MjData`` through the motion library's
:func:`robodreamer.motion.kinematics.forward_kinematics` (``mj_kinematics``, ``mj_comPos``,
``mj_comVel``, then the com-based velocities moved to the body origins in one numpy pass). Measured
(``docs/env_design.md``, profile table): 1.7 ms for 64 worlds,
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

from robodreamer.motion.kinematics import forward_kinematics


class BodyKinematics:
    """Body poses and origin velocities of a floating-base model, batched over worlds.

    Args:
        model: a compiled MjModel whose robot bodies are 1..nbody-1 (body 0 = world) and
            hang from body 1 (true for the G1 scene; ``forward_kinematics`` checks it).
        dtype: dtype of the returned tensors.
    """

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float32):
        self.model = model
        self.data = mujoco.MjData(model)
        self.dtype = dtype

    def forward(self, qpos, qvel) -> tuple[torch.Tensor, ...]:
        """Body poses and origin velocities.

        Args:
            qpos: (N, nq); qvel: (N, nv) — numpy arrays or tensors (float64 is used inside).

        Returns:
            xpos (N, B, 3) m, xquat (N, B, 4) wxyz, lin_vel (N, B, 3) m/s, ang_vel (N, B, 3)
            rad/s, world frame, as tensors of ``dtype``.
        """
        kin = forward_kinematics(np.asarray(qpos), np.asarray(qvel), model=self.model, data=self.data)
        t = lambda a: torch.from_numpy(a).to(self.dtype)  # noqa: E731
        return t(kin.body_pos_w), t(kin.body_quat_w), t(kin.body_lin_vel_w), t(kin.body_ang_vel_w)
