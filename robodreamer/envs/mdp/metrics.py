"""Per-step tracking metrics (docs/method.md §6), SI units, each (N,).

- ``mpkpe``: mean over the 14 tracked bodies of ‖p_i − p̂_i‖, world frame, drift included (m);
- ``r_mpkpe``: the same against the yaw/xy re-anchored reference (m);
- ``mpjpe``: mean over the 29 joints of |q − q̂| (rad; the paper reports it ×1000);
- ``vel``: ‖v_root,xy − v̂_root,xy‖ of the pelvis (m/s);
- ``yaw_vel``: |ω_z − ω̂_z| of the pelvis, world frame (rad/s);
- ``anchor_pos`` / ``anchor_ori``: torso position error (m) and angle error (rad);
- ``joint_vel``: RMS over joints of q̇ − q̂̇ (rad/s).
"""

from __future__ import annotations

import torch

from robodreamer.envs.mdp.state import ReferenceState, RobotState
from robodreamer.utils.quat import quat_error_angle

METRIC_NAMES = ("mpkpe", "r_mpkpe", "mpjpe", "vel", "yaw_vel", "anchor_pos", "anchor_ori", "joint_vel")


def tracking_metrics(robot: RobotState, ref: ReferenceState) -> dict[str, torch.Tensor]:
    p, p_ref = robot.tracked("body_pos_w"), ref.tracked("body_pos_w")
    return {
        "mpkpe": (p - p_ref).norm(dim=-1).mean(-1),
        "r_mpkpe": (p - ref.aligned_pos_w).norm(dim=-1).mean(-1),
        "mpjpe": (robot.joint_pos - ref.joint_pos).abs().mean(-1),
        "vel": (robot.body_lin_vel_w[:, 0, :2] - ref.body_lin_vel_w[:, 0, :2]).norm(dim=-1),
        "yaw_vel": (robot.body_ang_vel_w[:, 0, 2] - ref.body_ang_vel_w[:, 0, 2]).abs(),
        "anchor_pos": (robot.anchor_pos_w - ref.anchor_pos_w).norm(dim=-1),
        "anchor_ori": quat_error_angle(robot.anchor_quat_w, ref.anchor_quat_w),
        "joint_vel": (robot.joint_vel - ref.joint_vel).square().mean(-1).sqrt(),
    }
