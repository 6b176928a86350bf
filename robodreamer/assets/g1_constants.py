"""Unitree G1 (29 DoF) constants: joint/body order, actuator model, default pose.

All numbers follow mjlab's G1 tracking task (see ``docs/robot_model.md`` and the shared
``docs/task_spec.md`` §1). Arrays are in :data:`JOINT_NAMES` order unless stated otherwise.
Units: rad, rad/s, N·m, kg·m².
"""

from __future__ import annotations

import math

import numpy as np

#: The 29 actuated joints, in the order used by actions, observations and motion files.
JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
NUM_JOINTS = len(JOINT_NAMES)

#: The 30 robot bodies (MuJoCo body ids 1..30, ``world`` excluded), in XML order.
BODY_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip_pitch_link",
    "left_hip_roll_link",
    "left_hip_yaw_link",
    "left_knee_link",
    "left_ankle_pitch_link",
    "left_ankle_roll_link",
    "right_hip_pitch_link",
    "right_hip_roll_link",
    "right_hip_yaw_link",
    "right_knee_link",
    "right_ankle_pitch_link",
    "right_ankle_roll_link",
    "waist_yaw_link",
    "waist_roll_link",
    "torso_link",
    "left_shoulder_pitch_link",
    "left_shoulder_roll_link",
    "left_shoulder_yaw_link",
    "left_elbow_link",
    "left_wrist_roll_link",
    "left_wrist_pitch_link",
    "left_wrist_yaw_link",
    "right_shoulder_pitch_link",
    "right_shoulder_roll_link",
    "right_shoulder_yaw_link",
    "right_elbow_link",
    "right_wrist_roll_link",
    "right_wrist_pitch_link",
    "right_wrist_yaw_link",
)
NUM_BODIES = len(BODY_NAMES)

#: The 14 tracked bodies (rewards, privileged observation); index 0 must be the pelvis.
TRACKED_BODY_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip_roll_link",
    "left_knee_link",
    "left_ankle_roll_link",
    "right_hip_roll_link",
    "right_knee_link",
    "right_ankle_roll_link",
    "torso_link",
    "left_shoulder_roll_link",
    "left_elbow_link",
    "left_wrist_yaw_link",
    "right_shoulder_roll_link",
    "right_elbow_link",
    "right_wrist_yaw_link",
)
ANCHOR_BODY_NAME = "torso_link"
END_EFFECTOR_NAMES: tuple[str, ...] = (
    "left_ankle_roll_link",
    "right_ankle_roll_link",
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
)
FOOT_BODY_NAMES: tuple[str, ...] = ("left_ankle_roll_link", "right_ankle_roll_link")

#: Indices into BODY_NAMES (i.e. MuJoCo body id - 1).
TRACKED_BODY_IDS: tuple[int, ...] = tuple(BODY_NAMES.index(n) for n in TRACKED_BODY_NAMES)
ANCHOR_BODY_ID: int = BODY_NAMES.index(ANCHOR_BODY_NAME)
#: Index of the anchor inside TRACKED_BODY_NAMES.
ANCHOR_TRACKED_INDEX: int = TRACKED_BODY_NAMES.index(ANCHOR_BODY_NAME)
END_EFFECTOR_TRACKED_INDICES: tuple[int, ...] = tuple(TRACKED_BODY_NAMES.index(n) for n in END_EFFECTOR_NAMES)

# --- actuator model (mjlab g1_constants) --------------------------------------------

_PI = 3.1415926535  # mjlab writes pi with these digits
NATURAL_FREQ = 10.0 * 2.0 * _PI  # rad/s
DAMPING_RATIO = 2.0


def _reflected_inertia(rotor: tuple[float, float, float], gears: tuple[float, float, float]) -> float:
    """Armature of a two-stage planetary gearbox: I1 (g2 g3)^2 + I2 g3^2 + I3 (kg·m²)."""
    i1, i2, i3 = rotor
    _, g2, g3 = gears
    return i1 * (g2 * g3) ** 2 + i2 * g3**2 + i3


#: motor name -> (armature kg·m², effort limit N·m)
MOTORS: dict[str, tuple[float, float]] = {
    "5020": (_reflected_inertia((0.139e-4, 0.017e-4, 0.169e-4), (1.0, 1 + 46 / 18, 1 + 56 / 16)), 25.0),
    "7520_14": (_reflected_inertia((0.489e-4, 0.098e-4, 0.533e-4), (1.0, 4.5, 1 + 48 / 22)), 88.0),
    "7520_22": (_reflected_inertia((0.489e-4, 0.109e-4, 0.738e-4), (1.0, 4.5, 5.0)), 139.0),
    "4010": (_reflected_inertia((0.068e-4, 0.0, 0.0), (1.0, 5.0, 5.0)), 5.0),
}


def _motor_of(joint: str) -> tuple[str, float]:
    """(motor name, multiplier) of a joint; ankles and waist roll/pitch use two 5020 motors."""
    if "hip_pitch" in joint or "hip_yaw" in joint or joint == "waist_yaw_joint":
        return "7520_14", 1.0
    if "hip_roll" in joint or "knee" in joint:
        return "7520_22", 1.0
    if "ankle" in joint or joint in ("waist_roll_joint", "waist_pitch_joint"):
        return "5020", 2.0
    if "wrist_pitch" in joint or "wrist_yaw" in joint:
        return "4010", 1.0
    return "5020", 1.0  # shoulders, elbows, wrist roll


def _actuator_arrays() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    arm, kp, kd, eff = [], [], [], []
    for j in JOINT_NAMES:
        motor, mult = _motor_of(j)
        a, e = MOTORS[motor]
        a *= mult
        arm.append(a)
        kp.append(a * NATURAL_FREQ**2)
        kd.append(2.0 * DAMPING_RATIO * a * NATURAL_FREQ)
        eff.append(e * mult)
    return tuple(np.asarray(v, dtype=np.float64) for v in (arm, kp, kd, eff))  # type: ignore[return-value]


ARMATURE, KP, KD, EFFORT_LIMIT = _actuator_arrays()
#: Raw action -> joint target offset, per joint (rad per unit action).
ACTION_SCALE: np.ndarray = 0.25 * EFFORT_LIMIT / KP

#: The "knees bent" default pose (rad), used as action offset and for relative joint observations.
_DEFAULT = {
    "hip_pitch": -0.312,
    "knee": 0.669,
    "ankle_pitch": -0.363,
    "shoulder_pitch": 0.2,
    "elbow": 0.6,
}
DEFAULT_JOINT_POS: np.ndarray = np.array(
    [
        next((v for k, v in _DEFAULT.items() if k in j), 0.0)
        + (0.2 if j == "left_shoulder_roll_joint" else -0.2 if j == "right_shoulder_roll_joint" else 0.0)
        for j in JOINT_NAMES
    ],
    dtype=np.float64,
)
DEFAULT_ROOT_HEIGHT = 0.76  # m (keyframe value; with feet on the floor the pelvis is at ~0.757)

SOFT_JOINT_LIMIT_FACTOR = 0.9

assert NUM_JOINTS == 29 and NUM_BODIES == 30 and len(TRACKED_BODY_NAMES) == 14
assert math.isclose(KP[0], 40.179, rel_tol=1e-3) and math.isclose(KD[3], 6.3088, rel_tol=1e-3)
