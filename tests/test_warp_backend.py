"""MuJoCo Warp backend (WarpBatch, CPU device) against the C MuJoCo backend (MujocoBatch).

Same seed, so both envs draw the same start states and the same domain randomisation
(foot friction, contact damping, torso COM offset); the same actions for 25 control steps
(100 physics substeps); then qpos / qvel, the observations and the rewards are compared.
MJWarp computes in float32 and keeps its solver warm start between steps, so the tolerances
are float32-sized (measured: qpos 4e-6, qvel 3e-4 after 25 steps; one step from the same
state: qpos 1e-6, qvel 1.5e-4). A third env, C MuJoCo with the same draws but the nominal
physics parameters, shows that the randomised parameters move the rollout by far more than
those tolerances, so matching it means they did reach MJWarp's batched model fields.

The first run compiles Warp's kernels (~30 s on a 2-core CPU; cached by Warp afterwards).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from robodreamer import keys
from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

_MISSING = [m for m in ("warp", "mujoco_warp") if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(
    bool(_MISSING),
    reason=f"MuJoCo Warp backend not installed ({', '.join(_MISSING)} missing): pip install 'robodreamer[warp]'",
)

N, STEPS = 6, 25
TOL = {"qpos": 5e-5, "qvel": 5e-3, "policy": 5e-3, "privileged": 5e-3, "reward": 1e-5}


def make_env(backend: str) -> G1TrackingEnv:
    cfg = G1TrackingConfig(num_envs=N, seed=3, num_threads=1, physics_backend=backend)
    cfg.events.push.enabled = False
    # the paper's restitution range (off by default): every randomised field must reach Warp's batched model
    cfg.events.domain_randomization.restitution = (0.0, 0.5)
    return G1TrackingEnv(cfg, "arm_wave")


@pytest.fixture(scope="module")
def envs():
    nominal = make_env("mujoco")
    nominal.physics.set_params(None)  # nominal physics; same draws otherwise (encoder bias, start states)
    made = {"c": make_env("mujoco"), "warp": make_env("warp"), "c_nominal": nominal}
    yield made
    for e in made.values():
        e.close()


def max_diff(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).max())


def test_backend_selected(envs):
    from robodreamer.envs.physics import MujocoBatch
    from robodreamer.envs.physics_warp import WarpBatch

    assert isinstance(envs["warp"].physics, WarpBatch) and isinstance(envs["c"].physics, MujocoBatch)
    with pytest.raises(ValueError, match="physics_backend"):
        G1TrackingConfig(physics_backend="jax")


def test_domain_randomisation_reaches_batched_model(envs):
    c, w = envs["c"].physics, envs["warp"].physics
    torso, feet, robot = w._torso_body, w._foot_geoms, w._robot_geoms
    ipos = w.wmodel.body_ipos.numpy()
    fric = w.wmodel.geom_friction.numpy()
    solref = w.wmodel.geom_solref.numpy()
    for i in range(N):
        np.testing.assert_allclose(ipos[i, torso], c._models[i].body_ipos[torso], atol=1e-6)
        np.testing.assert_allclose(fric[i, feet, 0], c._models[i].geom_friction[feet, 0], atol=1e-6)
        np.testing.assert_allclose(solref[i, robot, 1], c._models[i].geom_solref[robot, 1], atol=1e-6)
    assert np.ptp(ipos[:, torso], axis=0).max() > 1e-3  # the worlds really differ
    # the host model of a world (for mjdata) carries the same parameters
    np.testing.assert_allclose(w.host_model(2).body_ipos[torso], c._models[2].body_ipos[torso])


def test_rollout_matches_c_mujoco(envs):
    c, w, nominal = envs["c"], envs["warp"], envs["c_nominal"]
    tds = {name: e.reset() for name, e in envs.items()}
    assert np.array_equal(c.physics.state, w.physics.state)
    assert np.array_equal(c.physics.state, nominal.physics.state)
    g = torch.Generator().manual_seed(0)
    worst = dict.fromkeys(TOL, 0.0)
    dr_effect, terminated = 0.0, 0
    for _ in range(STEPS):
        action = 0.3 * torch.randn(N, 29, generator=g)
        for name, e in envs.items():
            tds[name].set(keys.ACTION, action.clone())
            tds[name] = e.step(tds[name])
        nc, nw = tds["c"]["next"], tds["warp"]["next"]
        # env.step does not reset: a world that terminates keeps being simulated by both backends
        assert torch.equal(nc[keys.TERMINATED], nw[keys.TERMINATED]) and torch.equal(
            nc[keys.TRUNCATED], nw[keys.TRUNCATED]
        )
        terminated += int(nc[keys.TERMINATED].sum())
        assert not w.physics.diverged.any() and w.physics.overflow_count == 0
        np.testing.assert_array_equal(c.physics.contact_count, w.physics.contact_count)
        worst["qpos"] = max(worst["qpos"], max_diff(c.physics.qpos, w.physics.qpos))
        worst["qvel"] = max(worst["qvel"], max_diff(c.physics.qvel, w.physics.qvel))
        for key in (keys.POLICY_OBS, keys.PRIVILEGED_OBS, keys.REWARD):
            worst[key] = max(worst[key], max_diff(nc[key], nw[key]))
        dr_effect = max(dr_effect, max_diff(c.physics.qvel, nominal.physics.qvel))
        tds = {name: step_mdp(td) for name, td in tds.items()}
    print(
        f"max |warp - C| over {STEPS} steps: {worst}; DR effect on qvel {dr_effect:.3g}; terminated world-steps {terminated}"
    )
    for name, tol in TOL.items():
        assert worst[name] < tol, f"{name}: max |warp - C| = {worst[name]:.3g} over {STEPS} steps (tolerance {tol})"
    np.testing.assert_allclose(c.physics.state[:, 0], w.physics.state[:, 0], atol=1e-5)  # time advanced alike
    # randomisation changes the rollout far beyond the backend tolerance
    assert dr_effect > 20 * worst["qvel"], (dr_effect, worst["qvel"])


def test_one_step_from_same_state(envs):
    """From identical states (warm start cleared), one control step agrees to float32 precision."""
    c, w = envs["c"], envs["warp"]
    c.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        w.physics.set_state(np.arange(N), c.physics.qpos.copy(), c.physics.qvel.copy())
        w.physics.state[:, 0] = c.physics.state[:, 0]
        targets = c._pd_targets(0.3 * torch.randn(N, 29, generator=g))
        c.physics.step(targets, 4)
        w.physics.step(targets, 4)
        assert max_diff(c.physics.qpos, w.physics.qpos) < 1e-5
        assert max_diff(c.physics.qvel, w.physics.qvel) < 2e-3


def test_warp_benchmark_runs_on_cpu(capsys):
    from robodreamer.cli import main

    assert (
        main(["benchmark", "warp", "--device", "cpu", "--widths", "4", "--cpu-widths", "4", "--batch-steps", "2"]) == 0
    )
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("mujoco ", "warp "))]
    assert [r[0] for r in rows] == ["mujoco", "warp"] and float(rows[0][4]) > 0 and float(rows[1][4]) > 0
    assert float(rows[0][5]) == 1.0  # the C row is its own baseline
