"""Termination terms (docs/task_spec.md §4.3). Each returns a bool (N,) tensor."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from robodreamer.assets import g1_constants as C
from robodreamer.envs.mdp.state import ReferenceState, RobotState
from robodreamer.utils.quat import projected_gravity

#: The failure terms of :func:`compute_terminations`, in its order.
TERMINATION_TERMS = ("anchor_pos", "anchor_ori", "ee_body_pos")


@dataclass
class TerminationConfig:
    anchor_height_threshold: float = 0.25  # m
    # horizontal torso drift that also ends an episode (m; None: off, the task's z-only check).
    # Training-only option: with the z-only check a walk teacher learned to stay up while lagging
    # the clip's travel by > 1 m (docs/motion.md, "A teacher that survives without tracking")
    anchor_xy_threshold: float | None = None
    anchor_gravity_threshold: float = 0.8  # gap of the projected-gravity z component
    end_effector_height_threshold: float = 0.25  # m
    episode_length_s: float = 10.0
    enabled: bool = True
    end_effector: bool = True  # False: only the anchor height / orientation terms end an episode
    # the first episode of every env (after the env's first reset) times out after a uniform
    # random 1..max_episode_steps steps instead of all at once (IsaacLab / rsl_rl's
    # init_at_random_ep_len): envs that all survive otherwise reset together every episode
    # length, and the batch after is all fresh windows (docs/experiment_log.md, "2026-12-15, commit 8898ff2")
    random_first_time_out: bool = False

    def __post_init__(self):
        if self.anchor_xy_threshold is not None and not self.anchor_xy_threshold > 0:
            raise ValueError(
                f"TerminationConfig.anchor_xy_threshold must be > 0 m (or None: off), got {self.anchor_xy_threshold}"
            )


def anchor_pos(
    robot: RobotState, ref: ReferenceState, threshold: float, xy_threshold: float | None = None
) -> torch.Tensor:
    """|p̂_A,z − p_A,z| > threshold, or (when ``xy_threshold`` is set) ‖p̂_A,xy − p_A,xy‖ > xy_threshold."""
    gap = ref.anchor_pos_w - robot.anchor_pos_w
    failed = gap[:, 2].abs() > threshold
    if xy_threshold is not None:
        failed = failed | (gap[:, :2].norm(dim=-1) > xy_threshold)
    return failed


def anchor_ori(robot: RobotState, ref: ReferenceState, threshold: float) -> torch.Tensor:
    """|(R̂_Aᵀ g)_z − (R_Aᵀ g)_z| > threshold, g = (0, 0, −1)."""
    gap = projected_gravity(ref.anchor_quat_w)[:, 2] - projected_gravity(robot.anchor_quat_w)[:, 2]
    return gap.abs() > threshold


def end_effector_pos(robot: RobotState, ref: ReferenceState, threshold: float) -> torch.Tensor:
    """Any foot/hand (re-anchored reference) height off by more than threshold."""
    idx = list(C.END_EFFECTOR_TRACKED_INDICES)
    ref_z = ref.aligned_pos_w[:, idx, 2]
    robot_z = robot.tracked("body_pos_w")[:, idx, 2]
    return ((ref_z - robot_z).abs() > threshold).any(-1)


def compute_terminations(cfg: TerminationConfig, robot: RobotState, ref: ReferenceState) -> dict[str, torch.Tensor]:
    """Failure terms, name -> bool (N,). All False when ``cfg.enabled`` is False."""
    terms = {
        "anchor_pos": anchor_pos(robot, ref, cfg.anchor_height_threshold, cfg.anchor_xy_threshold),
        "anchor_ori": anchor_ori(robot, ref, cfg.anchor_gravity_threshold),
        "ee_body_pos": end_effector_pos(robot, ref, cfg.end_effector_height_threshold),
    }
    if not cfg.enabled:
        terms = {k: torch.zeros_like(v) for k, v in terms.items()}
    elif not cfg.end_effector:
        terms["ee_body_pos"] = torch.zeros_like(terms["ee_body_pos"])
    return terms
