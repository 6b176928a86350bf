"""Observation terms (docs/task_spec.md §3). One pure function per term; shapes (N, dim).

The two groups:

- :func:`policy_observation` (154): command 58, motion_anchor_ori_b 6, base_ang_vel 3,
  joint_pos 29 (relative to the default pose, encoder bias included), joint_vel 29,
  last action 29 — mjlab's ``No-State-Estimation`` actor group.
- :func:`privileged_observation` (286): command 58, motion_anchor_pos_b 3,
  motion_anchor_ori_b 6, body_pos 42, body_ori 84, base_lin_vel 3, base_ang_vel 3,
  joint_pos 29 (unbiased), joint_vel 29, last action 29 — the critic group.
"""

from __future__ import annotations

import torch

from robodreamer.envs.mdp.state import ReferenceState, RobotState
from robodreamer.utils.quat import matrix_to_6d, quat_apply_inverse, quat_to_matrix

POLICY_OBS_DIM = 154
PRIVILEGED_OBS_DIM = 286

#: (name, dim) of the policy observation terms in order; used for noise ranges and masking scopes.
POLICY_OBS_TERMS: tuple[tuple[str, int], ...] = (
    ("command_joint_pos", 29),
    ("command_joint_vel", 29),
    ("motion_anchor_ori_b", 6),
    ("base_ang_vel", 3),
    ("joint_pos", 29),
    ("joint_vel", 29),
    ("actions", 29),
)

#: (name, dim) of the privileged observation terms in order (:func:`privileged_observation`).
PRIVILEGED_OBS_TERMS: tuple[tuple[str, int], ...] = (
    ("command_joint_pos", 29),
    ("command_joint_vel", 29),
    ("motion_anchor_pos_b", 3),
    ("motion_anchor_ori_b", 6),
    ("body_pos_b", 42),
    ("body_ori_b", 84),
    ("base_lin_vel", 3),
    ("base_ang_vel", 3),
    ("joint_pos_unbiased", 29),
    ("joint_vel", 29),
    ("actions", 29),
)

#: (name, dim, actor noise half-width) of the state estimate that mjlab's state-estimation actor
#: (``Mjlab-Tracking-Flat-Unitree-G1``) reads on top of the 154-d policy observation: the reference
#: anchor position in the robot anchor frame (m) and the pelvis linear velocity (m/s). A robot gets
#: them from a state estimator (odometry, motion capture); the students read them only with
#: ``StudentConfig.state_estimate`` (:class:`robodreamer.envs.transforms.StateEstimate`).
STATE_ESTIMATE_TERMS: tuple[tuple[str, int, float], ...] = (
    ("motion_anchor_pos_b", 3, 0.25),
    ("base_lin_vel", 3, 0.5),
)
STATE_ESTIMATE_DIM = 6


def privileged_columns(name: str) -> slice:
    """The columns of the privileged term ``name`` in the 286-d privileged observation."""
    start = 0
    for term, dim in PRIVILEGED_OBS_TERMS:
        if term == name:
            return slice(start, start + dim)
        start += dim
    raise KeyError(f"no privileged observation term {name!r}; the terms: {[t for t, _ in PRIVILEGED_OBS_TERMS]}")


def state_estimate_half_widths() -> torch.Tensor:
    """(6,) the actor noise half-width of each state-estimate value (``STATE_ESTIMATE_TERMS`` in order)."""
    return torch.cat([torch.full((dim,), hw, dtype=torch.float32) for _, dim, hw in STATE_ESTIMATE_TERMS])


def state_estimate_of_privileged(privileged: torch.Tensor) -> torch.Tensor:
    """The clean state estimate (..., 6) (``STATE_ESTIMATE_TERMS`` in order) read from a privileged
    observation (..., 286)."""
    if privileged.shape[-1] != PRIVILEGED_OBS_DIM:
        raise ValueError(
            f"expected a privileged observation of {PRIVILEGED_OBS_DIM} values, got {privileged.shape[-1]}"
        )
    return torch.cat([privileged[..., privileged_columns(name)] for name, _, _ in STATE_ESTIMATE_TERMS], dim=-1)


def command(ref: ReferenceState) -> torch.Tensor:
    """Reference joint positions (absolute, rad) then velocities (rad/s): (N, 58)."""
    return torch.cat((ref.joint_pos, ref.joint_vel), dim=-1)


def motion_anchor_pos_b(robot: RobotState, ref: ReferenceState) -> torch.Tensor:
    """Reference anchor position in the robot anchor frame, R_Aᵀ(p̂_A − p_A): (N, 3) m."""
    return quat_apply_inverse(robot.anchor_quat_w, ref.anchor_pos_w - robot.anchor_pos_w)


def motion_anchor_pos_preview_b(robot: RobotState, future_anchor_pos_w: torch.Tensor) -> torch.Tensor:
    """Reference anchor positions of K future frames in the robot anchor frame, R_Aᵀ(p̂_A(t+k) − p_A),
    flattened frame after frame: ``future_anchor_pos_w`` (N, K, 3) m -> (N, 3K) m (the teacher token's
    reference preview, ``G1TrackingConfig.reference_preview``)."""
    n, k, _ = future_anchor_pos_w.shape
    q = robot.anchor_quat_w[:, None].expand(-1, k, -1)
    return quat_apply_inverse(q, future_anchor_pos_w - robot.anchor_pos_w[:, None]).reshape(n, 3 * k)


def teacher_obs_dim(reference_preview: tuple[int, ...] = ()) -> int:
    """Size of the teacher token: the 154-d policy observation, the 286-d privileged observation and
    3 values per reference preview offset."""
    return POLICY_OBS_DIM + PRIVILEGED_OBS_DIM + 3 * len(reference_preview)


#: the longest reference preview offset, in policy steps (5 s at 50 Hz)
MAX_PREVIEW_STEPS = 250


def check_reference_preview(offsets, name: str) -> tuple[int, ...]:
    """``offsets`` as a tuple of ints in [1, MAX_PREVIEW_STEPS], or a one-line ValueError naming ``name``."""
    try:
        values = tuple(offsets)
    except TypeError:
        raise ValueError(f"{name} must be a tuple of frame offsets, got {offsets!r}") from None
    for k in values:
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_PREVIEW_STEPS:
            raise ValueError(f"{name}: every offset must be an int in [1, {MAX_PREVIEW_STEPS}] policy steps, got {k!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"{name}: repeated offsets in {values}")
    return values


def motion_anchor_ori_b(robot: RobotState, ref: ReferenceState) -> torch.Tensor:
    """6D of R_Aᵀ R̂_A (first two columns, row-major): (N, 6)."""
    R_a = quat_to_matrix(robot.anchor_quat_w)
    R_ref = quat_to_matrix(ref.anchor_quat_w)
    return matrix_to_6d(R_a.transpose(-1, -2) @ R_ref)


def base_ang_vel(robot: RobotState) -> torch.Tensor:
    """Pelvis gyro: pelvis-frame angular velocity (N, 3) rad/s."""
    return robot.root_ang_vel_b


def base_lin_vel(robot: RobotState) -> torch.Tensor:
    """Pelvis IMU velocimeter: site linear velocity in the pelvis frame (N, 3) m/s."""
    return robot.root_lin_vel_b


def joint_pos_rel(
    robot: RobotState, default_joint_pos: torch.Tensor, encoder_bias: torch.Tensor | None = None
) -> torch.Tensor:
    """(q + b) − q_default (N, 29) rad; b = encoder bias (actor only) or None (critic)."""
    q = robot.joint_pos if encoder_bias is None else robot.joint_pos + encoder_bias
    return q - default_joint_pos


def joint_vel(robot: RobotState) -> torch.Tensor:
    return robot.joint_vel


def body_pos_b(robot: RobotState) -> torch.Tensor:
    """Tracked robot bodies in the robot anchor frame, R_Aᵀ(p_i − p_A), flattened: (N, 42)."""
    rel = robot.tracked("body_pos_w") - robot.anchor_pos_w[:, None]
    q = robot.anchor_quat_w[:, None].expand(-1, rel.shape[1], -1)
    return quat_apply_inverse(q, rel).flatten(1)


def body_ori_b(robot: RobotState) -> torch.Tensor:
    """6D of R_Aᵀ R_i per tracked robot body, flattened: (N, 84)."""
    R_a = quat_to_matrix(robot.anchor_quat_w)[:, None]
    R_i = quat_to_matrix(robot.tracked("body_quat_w"))
    return matrix_to_6d(R_a.transpose(-1, -2) @ R_i).flatten(1)


def policy_observation(
    robot: RobotState,
    ref: ReferenceState,
    last_action: torch.Tensor,
    default_joint_pos: torch.Tensor,
    encoder_bias: torch.Tensor,
    anchor_ori_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """The 154-d actor observation (no state estimation), noise-free. ``anchor_ori_b``: the
    :func:`motion_anchor_ori_b` term when the caller already has it (the env shares it
    between both groups), else computed here."""
    return torch.cat(
        (
            command(ref),
            motion_anchor_ori_b(robot, ref) if anchor_ori_b is None else anchor_ori_b,
            base_ang_vel(robot),
            joint_pos_rel(robot, default_joint_pos, encoder_bias),
            joint_vel(robot),
            last_action,
        ),
        dim=-1,
    )


def privileged_observation(
    robot: RobotState,
    ref: ReferenceState,
    last_action: torch.Tensor,
    default_joint_pos: torch.Tensor,
    anchor_ori_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """The 286-d critic / teacher observation (never noisy, no encoder bias); ``anchor_ori_b``
    as in :func:`policy_observation`."""
    return torch.cat(
        (
            command(ref),
            motion_anchor_pos_b(robot, ref),
            motion_anchor_ori_b(robot, ref) if anchor_ori_b is None else anchor_ori_b,
            body_pos_b(robot),
            body_ori_b(robot),
            base_lin_vel(robot),
            base_ang_vel(robot),
            joint_pos_rel(robot, default_joint_pos),
            joint_vel(robot),
            last_action,
        ),
        dim=-1,
    )
