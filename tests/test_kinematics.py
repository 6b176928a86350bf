"""The env's batched body kinematics and the torch quaternion helpers equal MuJoCo."""

import mujoco
import numpy as np
import torch

from robodreamer.assets import G1ModelConfig, load_g1_model
from robodreamer.envs.kinematics import BodyKinematics
from robodreamer.utils.quat import (
    matrix_to_quat,
    projected_gravity,
    quat_apply,
    quat_apply_inverse,
    quat_error_angle,
    quat_mul,
    quat_to_matrix,
)


def _random_states(n, rng):
    qpos = np.zeros((n, 36))
    qpos[:, :3] = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    qpos[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    qpos[:, 7:] = rng.uniform(-3, 3, size=(n, 29))
    return qpos, rng.normal(size=(n, 35))


def test_fk_matches_mujoco_poses_and_origin_velocities():
    model = load_g1_model(G1ModelConfig(visuals=False))
    data = mujoco.MjData(model)
    fk = BodyKinematics(model, torch.float64)
    qpos, qvel = _random_states(6, np.random.default_rng(0))
    xpos, xquat, lin, ang = fk.forward(qpos, qvel)
    again = fk.forward(qpos[:2], qvel[:2])  # another batch size must not disturb the first result
    torch.testing.assert_close(again[2], lin[:2], rtol=0, atol=0)
    for i in range(6):
        data.qpos[:] = qpos[i]
        data.qvel[:] = qvel[i]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(xpos[i].numpy(), data.xpos[1:], atol=1e-12)
        sign = np.sign((xquat[i].numpy() * data.xquat[1:]).sum(-1, keepdims=True))
        np.testing.assert_allclose(xquat[i].numpy() * sign, data.xquat[1:], atol=1e-12)
        for b in range(1, model.nbody):  # origin velocity = MuJoCo's xbody object velocity
            v = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, v, 0)
            np.testing.assert_allclose(ang[i, b - 1].numpy(), v[:3], atol=1e-10)
            np.testing.assert_allclose(lin[i, b - 1].numpy(), v[3:], atol=1e-10)


def test_quaternion_helpers_match_mujoco():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = rng.normal(size=(20, 4))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    v = rng.normal(size=(20, 3))
    tq, tp = torch.tensor(q), torch.tensor(p)
    for i in range(20):
        res = np.zeros(4)
        mujoco.mju_mulQuat(res, q[i], p[i])
        np.testing.assert_allclose(quat_mul(tq, tp)[i].numpy(), res, atol=1e-12)
        r = np.zeros(3)
        mujoco.mju_rotVecQuat(r, v[i], q[i])
        np.testing.assert_allclose(quat_apply(tq, torch.tensor(v))[i].numpy(), r, atol=1e-12)
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q[i])
        np.testing.assert_allclose(quat_to_matrix(tq)[i].numpy(), m.reshape(3, 3), atol=1e-12)
    # gravity in the body frame: the written-out last row of R(q) equals rotating (0, 0, -1) back
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand(20, 3)
    torch.testing.assert_close(projected_gravity(tq), quat_apply_inverse(tq, down), rtol=0, atol=1e-12)
    # the rotation angle against an independent formula, including tiny angles where acos fails
    for angle in (1e-4, 0.3, 3.0):
        axis = torch.tensor(v[:5] / np.linalg.norm(v[:5], axis=1, keepdims=True))
        dq = torch.cat((torch.full((5, 1), np.cos(angle / 2), dtype=torch.float64), np.sin(angle / 2) * axis), dim=-1)
        torch.testing.assert_close(
            quat_error_angle(quat_mul(dq, tq[:5]), tq[:5]),
            torch.full((5,), angle, dtype=torch.float64),
            rtol=1e-9,
            atol=1e-12,
        )
    back = matrix_to_quat(quat_to_matrix(tq))
    sign = torch.sign((back * tq).sum(-1, keepdim=True))
    torch.testing.assert_close(back * sign, tq)
    assert torch.all(back[:, 0] >= 0)
    # rotation angle of a known rotation, and sign invariance
    half = torch.tensor(0.3)
    rz = torch.stack((half.cos(), torch.tensor(0.0), torch.tensor(0.0), half.sin()))[None]
    ident = torch.tensor([[1.0, 0, 0, 0]])
    torch.testing.assert_close(quat_error_angle(rz, ident), torch.tensor([0.6]))
    torch.testing.assert_close(quat_error_angle(-rz, ident), torch.tensor([0.6]))
