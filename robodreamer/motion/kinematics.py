"""Forward kinematics of the G1 with MuJoCo, and whole-body centre of mass.

One :class:`mujoco.MjModel` / :class:`mujoco.MjData` pair is built on first use and
cached for the process (:func:`fk_model`). FK runs MuJoCo's position and velocity
stages (``mj_kinematics``, ``mj_comPos``, ``mj_comVel``), which produce exactly the
``xpos``/``xquat``/``cvel``/``subtree_com`` that ``mj_forward`` would (collision and
dynamics are skipped because nothing here needs them; a test checks the equality).

Body linear velocity is the velocity of the body frame origin, shifted from MuJoCo's
com-based ``cvel`` (expressed at the subtree CoM of the tree root, ``subtree_com[rootid]``):
``v_o = v_c - ω × (c - p_o)``, as mjlab does. This equals
``mj_objectVelocity(model, data, mjOBJ_XBODY, id, res, 0)`` exactly (checked in the
tests). Note that ``mjOBJ_BODY`` would give the velocity of the body's *inertial* frame
(its own CoM, ``xipos``), not of its origin.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.assets.g1 import PRIMITIVE_COLLIDERS, G1ModelConfig, load_g1_model
from robodreamer.motion.rotations import quat_rotate

#: MuJoCo body ids of the 30 robot bodies (world = 0 excluded).
BODY_IDS = np.arange(1, C.NUM_BODIES + 1)


@functools.lru_cache(maxsize=1)
def fk_model() -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The process-wide G1 model and scratch data used for FK (built once).

    Visual meshes are dropped where the asset builder supports it (bodies carry explicit
    inertials, so masses and kinematics are unchanged; the build takes 0.04 s, not 1 s).
    """
    options = {"visuals": False} if "visuals" in getattr(G1ModelConfig, "__dataclass_fields__", {}) else {}
    model = load_g1_model(G1ModelConfig(**options))
    return model, mujoco.MjData(model)


@dataclass(frozen=True)
class BodyKinematics:
    """FK results for T frames (float64).

    Attributes:
        body_pos_w: (T, 30, 3) body origin positions, m.
        body_quat_w: (T, 30, 4) body orientations, wxyz.
        body_lin_vel_w: (T, 30, 3) world linear velocity of each body origin, m/s.
        body_ang_vel_w: (T, 30, 3) world angular velocity, rad/s.
        com_w: (T, 3) whole-robot centre of mass (``subtree_com`` of the pelvis), m.
    """

    body_pos_w: np.ndarray
    body_quat_w: np.ndarray
    body_lin_vel_w: np.ndarray
    body_ang_vel_w: np.ndarray
    com_w: np.ndarray


def forward_kinematics(
    qpos: np.ndarray,
    qvel: np.ndarray | None = None,
    *,
    model: mujoco.MjModel | None = None,
    data: mujoco.MjData | None = None,
) -> BodyKinematics:
    """Run MuJoCo FK frame by frame (also the env's per-step body kinematics,
    ``robodreamer.envs.kinematics``).

    Args:
        qpos: (T, 36) root position (m), root quaternion wxyz, 29 joint angles (rad).
        qvel: (T, 35) root linear velocity (world, m/s), root angular velocity (**body
            frame**, rad/s, MuJoCo's free-joint convention), 29 joint velocities (rad/s).
            None gives zero velocities.

        model, data: the model to run FK on and a scratch ``MjData`` of it (default: the
            cached :func:`fk_model`).

    Returns:
        :class:`BodyKinematics` for the 30 robot bodies.
    """
    if model is None or data is None:
        model, data = fk_model()
    qpos = np.asarray(qpos, dtype=np.float64)
    num = qpos.shape[0]
    qvel = np.zeros((num, model.nv)) if qvel is None else np.asarray(qvel, dtype=np.float64)
    pos = np.empty((num, C.NUM_BODIES, 3))
    quat = np.empty((num, C.NUM_BODIES, 4))
    cvel = np.empty((num, C.NUM_BODIES, 6))
    com = np.empty((num, 3))
    if np.any(model.body_rootid[BODY_IDS] != 1):
        raise ValueError("forward_kinematics needs every robot body to hang from body 1 (the pelvis)")
    for k in range(num):
        data.qpos[:] = qpos[k]
        data.qvel[:] = qvel[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        pos[k] = data.xpos[1:]
        quat[k] = data.xquat[1:]
        cvel[k] = data.cvel[1:]
        com[k] = data.subtree_com[1]
    ang = cvel[..., :3]
    # every body's cvel is expressed at the tree root's subtree com (one tree: the pelvis's)
    lin = cvel[..., 3:] - np.cross(ang, com[:, None] - pos)
    return BodyKinematics(pos, quat, lin, ang, com)


def center_of_mass(body_pos_w: np.ndarray, body_quat_w: np.ndarray) -> np.ndarray:
    """Whole-robot CoM from body poses (no FK call).

    Args:
        body_pos_w: (T, 30, 3) body origins, m.
        body_quat_w: (T, 30, 4) body orientations, wxyz.

    Returns:
        (T, 3) CoM, m; equals MuJoCo's ``subtree_com`` of the pelvis.
    """
    model, _ = fk_model()
    mass = model.body_mass[BODY_IDS]
    ipos = model.body_ipos[BODY_IDS]
    body_com = np.asarray(body_pos_w, np.float64) + quat_rotate(np.asarray(body_quat_w, np.float64), ipos)
    return np.einsum("b,tbk->tk", mass, body_com) / mass.sum()


@dataclass(frozen=True)
class FootCapsule:
    """One foot collision capsule in its body frame."""

    body_index: int  # index into BODY_NAMES
    p0: np.ndarray  # (3,) first end point, m
    p1: np.ndarray  # (3,) second end point, m
    radius: float  # m


@functools.lru_cache(maxsize=1)
def foot_capsules() -> tuple[FootCapsule, ...]:
    """The foot capsules of ``PRIMITIVE_COLLIDERS`` (3 per foot, left first)."""
    caps = []
    for name, body, _gtype, radius, fromto in PRIMITIVE_COLLIDERS:
        if "foot" in name:
            caps.append(
                FootCapsule(
                    C.BODY_NAMES.index(body),
                    np.asarray(fromto[:3], np.float64),
                    np.asarray(fromto[3:], np.float64),
                    float(radius),
                )
            )
    return tuple(caps)


def foot_points(body_pos_w: np.ndarray, body_quat_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World end points of the foot capsules and the height of their lowest surface point.

    Args:
        body_pos_w: (T, 30, 3), body_quat_w: (T, 30, 4).

    Returns:
        points: (T, P, 3) capsule end points (P = 2 per capsule, 12 for the G1), m.
        bottom: (T, P) height of the capsule surface below each end point (z - radius), m.
            The lowest point of a capsule is at one of its end points, so
            ``bottom.min(axis=1)`` is the exact lowest foot point per frame.
    """
    pos = np.asarray(body_pos_w, np.float64)
    quat = np.asarray(body_quat_w, np.float64)
    points, radii = [], []
    for cap in foot_capsules():
        for p in (cap.p0, cap.p1):
            points.append(pos[:, cap.body_index] + quat_rotate(quat[:, cap.body_index], p))
            radii.append(cap.radius)
    points_arr = np.stack(points, axis=1)
    return points_arr, points_arr[..., 2] - np.asarray(radii)
