"""Batched robot and reference state containers read by the observation/reward/termination terms.

All tensors are float32 with batch dim N first. Body arrays hold the 30 robot bodies in
``g1_constants.BODY_NAMES`` order (world frame; positions m, velocities of the body-frame
ORIGIN in m/s and rad/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from robodreamer.assets import g1_constants as C
from robodreamer.utils.quat import quat_apply, quat_conj, quat_mul, yaw_quat

_TRACKED = torch.tensor(C.TRACKED_BODY_IDS, dtype=torch.long)


class _BodyArrays:
    """Accessors shared by the robot and reference states (both hold 30-body world arrays)."""

    body_pos_w: torch.Tensor
    body_quat_w: torch.Tensor

    def tracked(self, field: str) -> torch.Tensor:
        """One body field restricted to the 14 tracked bodies: (N, 14, k)."""
        return getattr(self, field).index_select(1, _TRACKED)

    @property
    def anchor_pos_w(self) -> torch.Tensor:
        return self.body_pos_w[:, C.ANCHOR_BODY_ID]

    @property
    def anchor_quat_w(self) -> torch.Tensor:
        return self.body_quat_w[:, C.ANCHOR_BODY_ID]


@dataclass
class RobotState(_BodyArrays):
    """Simulated robot state after a control step."""

    joint_pos: torch.Tensor  # (N, 29) rad
    joint_vel: torch.Tensor  # (N, 29) rad/s
    body_pos_w: torch.Tensor  # (N, 30, 3)
    body_quat_w: torch.Tensor  # (N, 30, 4) wxyz
    body_lin_vel_w: torch.Tensor  # (N, 30, 3)
    body_ang_vel_w: torch.Tensor  # (N, 30, 3)
    root_ang_vel_b: torch.Tensor  # (N, 3) pelvis-frame angular velocity (the pelvis gyro)
    root_lin_vel_b: torch.Tensor  # (N, 3) pelvis-IMU-site linear velocity in the pelvis frame

    def rows(self, ids: torch.Tensor) -> RobotState:
        """The state of envs ``ids`` only."""
        return RobotState(**{f: getattr(self, f)[ids] for f in self.__dataclass_fields__})

    def set_rows(self, ids: torch.Tensor, other: RobotState) -> None:
        """Overwrite the rows ``ids`` with ``other`` (which holds exactly those rows)."""
        for f in self.__dataclass_fields__:
            getattr(self, f)[ids] = getattr(other, f)


@dataclass
class ReferenceState(_BodyArrays):
    """Reference motion at the current frame, plus the yaw/xy re-anchored tracked bodies.

    ``body_*`` hold all 30 bodies as stored in the motion file; ``aligned_pos_w`` /
    ``aligned_quat_w`` are the 14 tracked bodies moved so the reference anchor sits at the
    robot anchor's xy and heading (docs/task_spec.md §4.1), keeping the reference heights.
    """

    joint_pos: torch.Tensor  # (N, 29)
    joint_vel: torch.Tensor  # (N, 29)
    body_pos_w: torch.Tensor  # (N, 30, 3)
    body_quat_w: torch.Tensor  # (N, 30, 4)
    body_lin_vel_w: torch.Tensor  # (N, 30, 3)
    body_ang_vel_w: torch.Tensor  # (N, 30, 3)
    aligned_pos_w: torch.Tensor  # (N, 14, 3)
    aligned_quat_w: torch.Tensor  # (N, 14, 4)


def make_reference(frames, robot_anchor_pos_w: torch.Tensor, robot_anchor_quat_w: torch.Tensor) -> ReferenceState:
    """Build the :class:`ReferenceState` of motion ``frames`` relative to the robot anchor.

    Args:
        frames: an object with ``joint_pos``, ``joint_vel``, ``body_pos_w``, ``body_quat_w``,
            ``body_lin_vel_w``, ``body_ang_vel_w`` tensors (a :class:`robodreamer.motion.MotionFrames`).
        robot_anchor_pos_w: (N, 3) robot torso position.
        robot_anchor_quat_w: (N, 4) robot torso orientation.
    """
    ref_pos = frames.body_pos_w.index_select(1, _TRACKED)
    ref_quat = frames.body_quat_w.index_select(1, _TRACKED)
    ref_anchor_pos = frames.body_pos_w[:, C.ANCHOR_BODY_ID]
    ref_anchor_quat = frames.body_quat_w[:, C.ANCHOR_BODY_ID]
    delta_q = yaw_quat(quat_mul(robot_anchor_quat_w, quat_conj(ref_anchor_quat)))  # (N, 4)
    delta_p = torch.cat((robot_anchor_pos_w[:, :2], ref_anchor_pos[:, 2:3]), dim=-1)  # (N, 3)
    dq = delta_q[:, None].expand_as(ref_quat)
    aligned_pos = delta_p[:, None] + quat_apply(dq, ref_pos - ref_anchor_pos[:, None])
    aligned_quat = quat_mul(dq, ref_quat)
    return ReferenceState(
        joint_pos=frames.joint_pos,
        joint_vel=frames.joint_vel,
        body_pos_w=frames.body_pos_w,
        body_quat_w=frames.body_quat_w,
        body_lin_vel_w=frames.body_lin_vel_w,
        body_ang_vel_w=frames.body_ang_vel_w,
        aligned_pos_w=aligned_pos,
        aligned_quat_w=aligned_quat,
    )
