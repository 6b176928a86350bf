"""Reward terms (docs/method.md §1, docs/task_spec.md §4.2). One pure function per term, each (N,).

Tracking terms are exp(−err / σ²) and equal exactly 1 on a perfect track. The env sums
weight × value × dt (dt = 0.02 s) and also reports every unweighted value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from robodreamer.envs.mdp.state import ReferenceState, RobotState
from robodreamer.utils.quat import quat_error_angle


@dataclass
class RewardConfig:
    """Weights (w) and widths (sigma) of the reward terms (paper table)."""

    body_pos_sigma: float = 0.3
    body_pos_weight: float = 1.0
    body_ori_sigma: float = 0.4
    body_ori_weight: float = 1.0
    body_lin_vel_sigma: float = 1.0
    body_lin_vel_weight: float = 1.0
    body_ang_vel_sigma: float = 3.14
    body_ang_vel_weight: float = 1.0
    anchor_pos_sigma: float = 0.3
    anchor_pos_weight: float = 0.5
    anchor_ori_sigma: float = 0.4
    anchor_ori_weight: float = 0.5
    action_rate_weight: float = -0.1
    joint_limit_weight: float = -10.0
    undesired_contacts_weight: float = -0.1
    undesired_contact_threshold: float = 1.0  # N
    scale_by_dt: bool = True

    def weights(self) -> dict[str, float]:
        """Term name -> weight, in the order the env reports them."""
        return {
            "body_pos": self.body_pos_weight,
            "body_ori": self.body_ori_weight,
            "body_lin_vel": self.body_lin_vel_weight,
            "body_ang_vel": self.body_ang_vel_weight,
            "anchor_pos": self.anchor_pos_weight,
            "anchor_ori": self.anchor_ori_weight,
            "action_rate": self.action_rate_weight,
            "joint_limit": self.joint_limit_weight,
            "undesired_contacts": self.undesired_contacts_weight,
        }


#: The reward terms in the order the env reports them: the columns of its ``"reward_terms"`` output.
REWARD_TERM_NAMES = tuple(RewardConfig().weights())


def body_pos(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−mean_i ‖p̃_i − p_i‖² / σ²) over the 14 tracked bodies, re-anchored reference."""
    err = (ref.aligned_pos_w - robot.tracked("body_pos_w")).square().sum(-1).mean(-1)
    return torch.exp(-err / sigma**2)


def body_ori(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−mean_i e(q̃_i, q_i)² / σ²), e = rotation angle of q̃ ⊗ q*."""
    err = quat_error_angle(ref.aligned_quat_w, robot.tracked("body_quat_w")).square().mean(-1)
    return torch.exp(-err / sigma**2)


def body_lin_vel(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−mean_i ‖v̂_i − v_i‖² / σ²), world frame (not re-anchored)."""
    err = (ref.tracked("body_lin_vel_w") - robot.tracked("body_lin_vel_w")).square().sum(-1).mean(-1)
    return torch.exp(-err / sigma**2)


def body_ang_vel(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−mean_i ‖ω̂_i − ω_i‖² / σ²), world frame."""
    err = (ref.tracked("body_ang_vel_w") - robot.tracked("body_ang_vel_w")).square().sum(-1).mean(-1)
    return torch.exp(-err / sigma**2)


def anchor_pos(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−‖p̂_A − p_A‖² / σ²), world frame (motion_global_root_pos)."""
    err = (ref.anchor_pos_w - robot.anchor_pos_w).square().sum(-1)
    return torch.exp(-err / sigma**2)


def anchor_ori(robot: RobotState, ref: ReferenceState, sigma: float) -> torch.Tensor:
    """exp(−e(q̂_A, q_A)² / σ²) (motion_global_root_ori)."""
    err = quat_error_angle(ref.anchor_quat_w, robot.anchor_quat_w).square()
    return torch.exp(-err / sigma**2)


def action_rate(action: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
    """‖a_t − a_{t−1}‖² on raw actions."""
    return (action - last_action).square().sum(-1)


def joint_limit(joint_pos: torch.Tensor, soft_limits: torch.Tensor) -> torch.Tensor:
    """Σ_j max(0, lo_j − q_j) + max(0, q_j − hi_j) (rad), soft limits (29, 2)."""
    lo, hi = soft_limits[:, 0], soft_limits[:, 1]
    return ((lo - joint_pos).clamp_min(0) + (joint_pos - hi).clamp_min(0)).sum(-1)


def undesired_contacts(contact_count: torch.Tensor) -> torch.Tensor:
    """Number of non-end-effector bodies with a contact force above the threshold (counted by the
    simulator, see ``G1TrackingEnv``), as float (N,)."""
    return contact_count.to(torch.float32)


def compute_rewards(
    cfg: RewardConfig,
    robot: RobotState,
    ref: ReferenceState,
    action: torch.Tensor,
    last_action: torch.Tensor,
    soft_limits: torch.Tensor,
    contact_count: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """All unweighted term values, name -> (N,)."""
    return {
        "body_pos": body_pos(robot, ref, cfg.body_pos_sigma),
        "body_ori": body_ori(robot, ref, cfg.body_ori_sigma),
        "body_lin_vel": body_lin_vel(robot, ref, cfg.body_lin_vel_sigma),
        "body_ang_vel": body_ang_vel(robot, ref, cfg.body_ang_vel_sigma),
        "anchor_pos": anchor_pos(robot, ref, cfg.anchor_pos_sigma),
        "anchor_ori": anchor_ori(robot, ref, cfg.anchor_ori_sigma),
        "action_rate": action_rate(action, last_action),
        "joint_limit": joint_limit(robot.joint_pos, soft_limits),
        "undesired_contacts": undesired_contacts(contact_count),
    }


def total_reward(cfg: RewardConfig, terms: dict[str, torch.Tensor], dt: float) -> torch.Tensor:
    """Σ weight × value (× dt when ``scale_by_dt``); non-finite terms count as 0. (N,)."""
    scale = dt if cfg.scale_by_dt else 1.0
    weights = cfg.weights()
    values = torch.stack([terms[name] for name in weights], dim=-1)  # (N, terms)
    values = torch.where(torch.isfinite(values), values, torch.zeros((), dtype=values.dtype))
    w = torch.tensor([scale * v for v in weights.values()], dtype=values.dtype)
    return values @ w
