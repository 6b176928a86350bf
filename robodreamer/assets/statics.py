"""Static equilibrium of the G1 standing on both feet: the gravity-compensating action.

With mjlab's soft position actuators (kp = armature · (2π · 10 Hz)², docs/task_spec.md §1.3) a
PD target equal to the pose does not hold the pose: the legs sag under the robot's weight
and a zero-action G1 collapses within about 1.5 s. The joint torques that hold a pose
statically on flat ground solve

    J_rootᵀ w = g_root,        τ = g_joint − J_jointᵀ w,

where g = ``qfrc_bias`` (gravity; velocities are zero), J (12 × nv) stacks the translational
and rotational Jacobians of the two ankle-roll bodies at their origins, and w (12,) are the
ground's wrenches on the feet. The root rows say the feet carry the whole weight; of the
many such w, the minimum-norm one (least squares) splits it evenly between symmetric feet.
A PD actuator produces τ at the pose q when its target is q + τ / kp, so the raw action
that holds q is a = (q − q_default + τ / kp) / action_scale (docs/task_spec.md §1.4).

Used to initialise the teacher's action mean (``TeacherConfig.init_action = "gravity"``):
PPO then starts from a robot that stands instead of one that sinks (``docs/training.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from robodreamer.assets import g1_constants as C

__all__ = ["StandingStatics", "standing_statics", "gravity_compensation_action"]

FOOT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link")
STANDING_PELVIS_HEIGHT = 0.7565  # m: both feet's capsules touch flat ground in the knees-bent pose


@dataclass
class StandingStatics:
    """The static solution at one pose (all numpy, float64).

    Attributes:
        joint_pos: (29,) the pose, rad.
        torque: (29,) joint torques τ that hold it, N·m.
        foot_wrenches: (2, 6) ground force (N) and moment (N·m) on each foot, world frame.
        action: (29,) the raw policy action whose PD target produces ``torque`` at the pose.
    """

    joint_pos: np.ndarray
    torque: np.ndarray
    foot_wrenches: np.ndarray
    action: np.ndarray


def standing_statics(
    model: mujoco.MjModel | None = None,
    joint_pos: np.ndarray | None = None,
    pelvis_height: float = STANDING_PELVIS_HEIGHT,
) -> StandingStatics:
    """Solve the static equilibrium of the G1 standing upright at ``joint_pos`` (default: the
    knees-bent default pose) with its pelvis at ``pelvis_height`` (see the module docstring)."""
    if model is None:
        from robodreamer.assets import G1ModelConfig, load_g1_model

        model = load_g1_model(G1ModelConfig(visuals=False))
    q = np.asarray(C.DEFAULT_JOINT_POS if joint_pos is None else joint_pos, dtype=np.float64)
    if q.shape != (C.NUM_JOINTS,) or not np.isfinite(q).all():
        raise ValueError(f"joint_pos must be {C.NUM_JOINTS} finite angles, got shape {q.shape}")
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    data.qpos[2] = pelvis_height
    data.qpos[3] = 1.0
    data.qpos[7:] = q
    mujoco.mj_forward(model, data)
    jac = []
    for name in FOOT_BODIES:
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacBody(model, data, jp, jr, model.body(name).id)
        jac += [jp, jr]
    J = np.vstack(jac)  # (12, nv)
    g = data.qfrc_bias.copy()  # gravity only: qvel = 0
    w, *_ = np.linalg.lstsq(J[:, :6].T, g[:6], rcond=None)
    tau = g[6:] - J[:, 6:].T @ w
    action = (q - C.DEFAULT_JOINT_POS + tau / C.KP) / C.ACTION_SCALE
    return StandingStatics(joint_pos=q, torque=tau, foot_wrenches=w.reshape(2, 6), action=action)


def gravity_compensation_action(model: mujoco.MjModel | None = None) -> np.ndarray:
    """(29,) the raw action that holds the default standing pose against gravity."""
    return standing_statics(model).action
