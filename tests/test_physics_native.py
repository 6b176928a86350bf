"""The native physics step (the env kernel's ``step_worlds`` op, robodreamer.envs.physics) gives
exactly the states and contact counts of the ``mujoco.rollout`` path, with any thread count,
randomised worlds and diverging worlds, and its kinematics equal ``FusedTerms.read_robot``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robodreamer import keys
from robodreamer.assets import G1ModelConfig, load_g1_model
from robodreamer.envs import fused as F
from robodreamer.envs import physics
from robodreamer.envs.physics import MujocoBatch, WorldParams, random_start_states

pytestmark = pytest.mark.skipif(
    physics.native_step_ops() is None, reason=f"env kernel unavailable: {physics.native_step_status()}"
)


@pytest.fixture(scope="module")
def model():
    return load_g1_model(G1ModelConfig(visuals=False))


def _pair(model, n, threads=(2, 2), params=None):
    batches = [
        MujocoBatch(model, n, num_threads=threads[0], native=True),
        MujocoBatch(model, n, num_threads=threads[1], native=False),
    ]
    assert batches[0].native and not batches[1].native
    for b in batches:
        b.set_params(params)
    return batches


def _random_params(n, rng):
    return WorldParams(
        foot_friction=rng.uniform(0.3, 1.2, n),
        restitution_dampratio=rng.uniform(0.5, 1.0, n),
        torso_com_offset=rng.uniform(-0.05, 0.05, (n, 3)),
    )


@pytest.mark.parametrize("n, threads", [(11, (1, 2)), (11, (2, 1)), (11, (3, 2)), (1, (4, 2))])
def test_native_step_equals_rollout_bit_for_bit(model, n, threads):
    """Randomised worlds, per-substep and held targets, 12 control steps: identical states,
    contact counts and divergence flags, whatever the thread counts of either side (also more
    threads than worlds)."""
    rng = np.random.default_rng(0)
    native, plain = _pair(model, n, threads, _random_params(n, rng))
    qpos, qvel = random_start_states(model, n, rng)
    qpos[0, 2] = 0.3  # world 0 starts in the floor: contacts
    for b in (native, plain):
        b.set_state(np.arange(n), qpos, qvel)
    touched = 0
    for step in range(12):
        shape = (n, 4, model.nu) if step % 3 else (n, model.nu)
        targets = rng.normal(size=shape) * 0.6
        assert native.step(targets, 4) is None  # no imu offset: no kinematics
        plain.step(targets, 4)
        assert np.array_equal(native.state, plain.state), step
        assert np.array_equal(native.contact_count, plain.contact_count), step
        assert np.array_equal(native.diverged, plain.diverged), step
        touched += int(native.contact_count.sum())
    assert touched > 0  # the contact count was exercised
    assert (native.state[:, 0] > 0.2).all()  # 12 x 4 x 5 ms of physics time passed


def test_native_kinematics_equal_read_robot(model):
    """The RobotState the step returns is read_robot's on the new states, bit for bit, also
    with randomised torso coms (the kinematics use the nominal model, as read_robot)."""
    rng = np.random.default_rng(1)
    n = 7
    native = MujocoBatch(model, n, num_threads=2, native=True)
    native.set_params(_random_params(n, rng))
    qpos, qvel = random_start_states(model, n, rng)
    native.set_state(np.arange(n), qpos, qvel)
    terms = F.FusedTerms(model, 0.02, np.array([0.04, -0.01, 0.2]), np.zeros(29), np.zeros((29, 2)))
    for _ in range(3):
        robot = native.step(rng.normal(size=(n, model.nu)) * 0.4, 4, imu_offset=terms.imu_offset)
        want = terms.read_robot(native.qpos, native.qvel)
        assert len(robot) == len(F.ROBOT_FIELDS)
        for f, got in zip(F.ROBOT_FIELDS, robot):
            assert got.dtype == torch.float32 and torch.equal(got, getattr(want, f)), f


def test_a_diverging_world_is_stopped_and_flagged_as_rollout_does(model):
    """A world with a NaN velocity makes MuJoCo warn and reset it; both paths stop it there, keep
    the other worlds going and flag only it."""
    rng = np.random.default_rng(2)
    n = 4
    native, plain = _pair(model, n)
    qpos, qvel = random_start_states(model, n, rng)
    qvel[2] = np.nan
    qvel[1, 6:] = 1e9  # velocities that blow up the accelerations
    for b in (native, plain):
        b.set_state(np.arange(n), qpos, qvel)
    targets = np.tile(model.qpos0[7:], (n, 1))
    native.step(targets, 4)
    plain.step(targets, 4)
    assert np.array_equal(native.state, plain.state, equal_nan=True)
    assert native.diverged.tolist() == plain.diverged.tolist()
    assert native.diverged[1] and native.diverged[2] and not native.diverged[0] and not native.diverged[3]


def test_model_edits_take_effect_at_the_next_step(model):
    """The worlds' model addresses are read at every call: swapping a world's model (as
    set_params or a tool does) steps it in the new model on both paths alike."""
    rng = np.random.default_rng(5)
    n = 3
    native, plain = _pair(model, n)
    heavy = load_g1_model(G1ModelConfig(visuals=False))
    heavy.opt.gravity[2] = -30.0
    for b in (native, plain):
        b._models[1] = heavy
    qpos, qvel = random_start_states(model, n, rng)
    for b in (native, plain):
        b.set_state(np.arange(n), qpos, qvel)
    targets = rng.normal(size=(n, model.nu)) * 0.3
    native.step(targets, 4)
    plain.step(targets, 4)
    assert np.array_equal(native.state, plain.state)
    nominal = MujocoBatch(model, n, num_threads=1, native=True)
    nominal.set_state(np.arange(n), qpos, qvel)
    nominal.step(targets, 4)
    assert np.array_equal(nominal.state[[0, 2]], native.state[[0, 2]])
    assert not np.array_equal(nominal.state[1], native.state[1])  # world 1 fell under the heavier gravity


def test_native_true_without_the_kernel_is_a_clear_error(model, monkeypatch):
    monkeypatch.setattr(physics, "native_step_ops", lambda: None)
    with pytest.raises(RuntimeError, match="native physics step unavailable"):
        MujocoBatch(model, 2, native=True)
    assert not MujocoBatch(model, 2).native  # the default falls back to mujoco.rollout


def test_env_on_either_physics_path_gives_the_same_outputs():
    """Two envs, same seed and actions, native and rollout physics: every output key is equal at
    every step (random actions: falls, partial resets, divergence-free pushes, DR, noise)."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    envs = [
        G1TrackingEnv(G1TrackingConfig(num_envs=6, seed=4, observation_noise=True, num_threads=2, native_physics=flag))
        for flag in (True, False)
    ]
    assert envs[0].physics.native and not envs[1].physics.native
    tds = [e.reset() for e in envs]
    g = torch.Generator().manual_seed(0)
    dones = 0
    for _ in range(40):
        a = (torch.rand(6, 29, generator=g) * 2 - 1) * 3.0
        outs = []
        for i, e in enumerate(envs):
            out, tds[i] = e.step_and_maybe_reset(tds[i].set(keys.ACTION, a.clone()))
            outs.append(out["next"])
        for key in outs[1].keys(include_nested=True, leaves_only=True):
            assert torch.equal(outs[0][key], outs[1][key]), key
        dones += int(outs[1][keys.DONE].sum())
    assert dones >= 3
    for e in envs:
        e.close()
