"""Speed-ups keep the env's values: a fixed-seed 50-step rollout equals a recorded reference.

The reference (``tests/data/env_reference_50.npz``) was recorded from the env before its
throughput work (2026-12-15, commit a9cda4a; ``python tests/test_env_reference.py --record``). Every
observation, reward, reward term, metric and done flag of the rollout is compared:

- rewards, reward terms, metrics and done flags as they are, (N, T) each;
- the observations (N, T, 154 / 286), before and after each step, through 16 fixed random projections per step and env,
  which keeps the file small (~125 kB) while any change of a single element beyond the
  tolerance still shows (each projection weights every element with a Gaussian).

The rollout exercises everything the env does: observation noise, domain randomisation,
pushes, reset noise, adaptive start sampling and partial resets (random actions make
robots fall every few steps). Both ways of computing the post-physics terms are held to it:
the fused C++ kernel (``robodreamer.envs.fused``, the default) and the PyTorch terms.
Re-record only for an intended change of the task's values.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from robodreamer import keys

REFERENCE = Path(__file__).parent / "data" / "env_reference_50.npz"
NUM_ENVS, STEPS, NUM_PROJECTIONS = 8, 50, 16


def _rollout(fused: bool = False) -> dict[str, np.ndarray]:
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv, metric_columns, reward_term_columns

    cfg = G1TrackingConfig(num_envs=NUM_ENVS, seed=3, observation_noise=True, num_threads=1, fused_terms=fused)
    cfg.events.domain_randomization.restitution = (0.0, 0.5)  # the range the reference was recorded with
    env = G1TrackingEnv(cfg, "arm_wave")
    assert (env.fused is not None) == fused
    g = torch.Generator().manual_seed(5)

    def policy(td):
        td.set(keys.ACTION, torch.rand(NUM_ENVS, 29, generator=g) * 2.0 - 1.0)
        return td

    ro = env.rollout(STEPS, policy, break_when_any_done=False, tensordict=env.reset())
    env.close()
    nxt = ro["next"]
    out = {
        "reward": nxt[keys.REWARD][..., 0],
        "done": nxt[keys.DONE][..., 0].float(),
        "terminated": nxt[keys.TERMINATED][..., 0].float(),
    }
    for group, columns in ((keys.REWARD_TERMS, reward_term_columns(nxt)), (keys.METRICS, metric_columns(nxt))):
        for name, value in columns.items():
            out[f"{group}/{name}"] = value[..., 0]
    rng = np.random.default_rng(0)
    for name in (keys.POLICY_OBS, keys.PRIVILEGED_OBS):
        for where, td in (("root", ro), ("next", nxt)):
            x = td[name].double().numpy()  # (N, T, D)
            proj = rng.normal(size=(x.shape[-1], NUM_PROJECTIONS))
            out[f"{where}/{name}@proj"] = torch.from_numpy(x @ proj)
    return {k: v.double().numpy() for k, v in out.items()}


@pytest.mark.parametrize("fused", [False, True], ids=["torch_terms", "fused_kernel"])
def test_fixed_seed_rollout_equals_recorded_reference(fused):
    if fused:
        from robodreamer.envs.fused import fused_available, fused_status

        if not fused_available():
            pytest.skip(f"fused env kernel unavailable: {fused_status()}")
    ref = np.load(REFERENCE)
    got = _rollout(fused)
    assert sorted(got) == sorted(ref.files), "the env's output keys changed"
    # the rollout must actually exercise falls and partial resets, or the check is weak
    assert ref["done"].sum() >= 5
    for name in ref.files:
        r, g = ref[name], got[name]
        assert g.shape == r.shape, name
        scale = 1.0 + np.abs(r)
        err = np.abs(g - r) / scale
        assert err.max() < 1e-4, (
            f"{name}: max relative deviation {err.max():.2e} at {np.unravel_index(err.argmax(), err.shape)}"
        )


def record() -> None:
    REFERENCE.parent.mkdir(exist_ok=True)
    data = _rollout()
    np.savez_compressed(REFERENCE, **{k: v.astype(np.float32) for k, v in data.items()})
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size / 1e3:.0f} kB), {int(data['done'].sum())} episode ends")


if __name__ == "__main__":
    if "--record" in sys.argv:
        record()
    else:
        print("usage: python tests/test_env_reference.py --record   (only for an intended change of the env's values)")


def test_profile_timers_are_exclusive_of_nested_sections(monkeypatch):
    """The env profile's timers (robodreamer.benchmarks.env_profile) charge a nested call to
    its own section only: outer = 30 ms of its own + a 20 ms inner call, twice, and a second
    inner call of 5 ms made outside ``outer``. The timers read ``time.perf_counter`` of their
    module, here a simulated clock that moves only when the work says so: no wall-clock bound
    for load to break, and the sections' exclusive times are exact."""
    import types

    import robodreamer.benchmarks.env_profile as env_profile

    clock = types.SimpleNamespace(now=100.0)
    monkeypatch.setattr(env_profile, "time", types.SimpleNamespace(perf_counter=lambda: clock.now))

    class Work:
        def inner(self, seconds=0.02):
            clock.now += seconds

        def outer(self):
            clock.now += 0.01
            self.inner()
            clock.now += 0.02  # after the nested call: still outer's own time

    w, timers = Work(), env_profile._Timers()
    timers.wrap(w, "inner", "inner")
    timers.wrap(w, "outer", "outer")
    w.outer()
    w.outer()
    w.inner(0.005)
    ex = timers.exclusive()
    assert ex == pytest.approx({"inner": 0.045, "outer": 0.06}, abs=1e-9)
    assert dict(timers.total) == pytest.approx({"inner": 0.045, "outer": 0.1}, abs=1e-9)  # outer's total includes inner
    timers.clear()
    assert timers.exclusive() == {}


def test_env_benchmark_record_holds_the_ratios_and_the_per_n_table(tmp_path):
    """``robodreamer benchmark env --json`` writes the env and ceiling rates, their ratio, both
    collection rates against the env, and one row per width (tiny sizes: a smoke run). Every
    ratio is taken within a round and the median over rounds is reported."""
    import json
    import statistics

    from robodreamer.cli import main

    path = tmp_path / "env.json"
    assert (
        main(
            [
                "benchmark",
                "env",
                "--num-envs",
                "4",
                "--steps",
                "6",
                "--repeats",
                "3",
                "--scaling",
                "2",
                "4",
                "--collection-batches",
                "1",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    rec = json.loads(path.read_text())
    assert rec["num_envs"] == 4 and rec["repeats"] == 3
    assert rec["env_torch_threads"] == 1 and rec["collect_threads"] == 1  # as the env and the training loop run
    from robodreamer.envs.fused import fused_available

    assert rec["env_terms"].startswith("fused kernel" if fused_available() else "PyTorch terms (")  # the path measured
    env_all, ceil_all = rec["env_steps_per_s_all"], rec["ceiling_steps_per_s_all"]
    assert len(env_all) == len(ceil_all) == 3
    assert rec["ratio_all"] == [e / c for e, c in zip(env_all, ceil_all)]
    assert rec["ratio"] == statistics.median(rec["ratio_all"])
    # the second reference, one physics call per control step: paired with the same rounds
    step_all = rec["per_step_ceiling_steps_per_s_all"]
    assert len(step_all) == 3 and min(step_all) > 0
    assert rec["per_step_ceiling_share_all"] == [s / c for s, c in zip(step_all, ceil_all)]
    assert rec["ratio_to_per_step_ceiling_all"] == [e / s for e, s in zip(env_all, step_all)]
    assert rec["ratio_to_per_step_ceiling"] == statistics.median(rec["ratio_to_per_step_ceiling_all"])
    # the third, the env's own physics call with the kinematics, names the path it timed
    call_all = rec["physics_call_steps_per_s_all"]
    assert len(call_all) == 3 and min(call_all) > 0
    assert rec["physics_call_share_all"] == [p / c for p, c in zip(call_all, ceil_all)]
    assert rec["ratio_to_physics_call_all"] == [e / p for e, p in zip(env_all, call_all)]
    assert rec["ratio_to_physics_call"] == statistics.median(rec["ratio_to_physics_call_all"])
    assert rec["env_physics"].startswith("native step_worlds" if fused_available() else "mujoco.rollout (")
    assert all("physics_call_share" in r and "ratio_to_physics_call" in r for r in rec["scaling"])
    # the same call timed inside the env's rollouts: a part of each rollout's time, so the env's rate
    # is below the rate of its physics alone in every round
    inenv_all = rec["physics_in_env_steps_per_s_all"]
    assert len(inenv_all) == 3 and all(p > e > 0 for p, e in zip(inenv_all, env_all))
    assert rec["physics_in_env_share_all"] == [p / c for p, c in zip(inenv_all, ceil_all)]
    assert rec["ratio_to_physics_in_env_all"] == [e / p for e, p in zip(env_all, inenv_all)]
    assert rec["ratio_to_physics_in_env"] == statistics.median(rec["ratio_to_physics_in_env_all"])
    assert all(0 < r["ratio_to_physics_in_env"] < 1 and "physics_in_env_share" in r for r in rec["scaling"])
    # the fourth, TorchRL's floor: with the physics call it bounds the ratio, per round
    floor_all = rec["framework_floor_steps_per_s_all"]
    assert len(floor_all) == 3 and min(floor_all) > 0
    assert rec["framework_floor_us_per_env_step"] == 1e6 / statistics.median(floor_all)
    assert rec["ratio_bound_all"] == [1.0 / (c * (1.0 / p + 1.0 / f)) for c, p, f in zip(ceil_all, call_all, floor_all)]
    assert rec["ratio_bound"] == statistics.median(rec["ratio_bound_all"])
    assert all("ratio_bound" in r and "framework_floor_us_per_env_step" in r for r in rec["scaling"])
    assert rec["env_steps_per_s"] == statistics.median(env_all)
    for prefix in ("collection", "student_collection"):
        coll_all = rec[f"{prefix}_steps_per_s_all"]
        assert len(coll_all) == 3 and min(coll_all) > 0
        assert rec[f"{prefix}_steps_per_s"] == statistics.median(coll_all)
        assert rec[f"{prefix}_ratio_all"] == [c / e for c, e in zip(coll_all, env_all)]  # paired within a round
        assert rec[f"{prefix}_ratio"] == statistics.median(rec[f"{prefix}_ratio_all"])
    assert [r["num_envs"] for r in rec["scaling"]] == [2, 4]
    for r in rec["scaling"]:
        assert abs(r["env_us_per_env_step"] - 1e6 / r["env_steps_per_s"]) < 1e-6
        assert abs(r["overhead_us_per_env_step"] - (r["env_us_per_env_step"] - r["ceiling_us_per_env_step"])) < 1e-6
        assert not any("collection" in k for k in r)
    assert rec["scaling"][1]["env_steps_per_s"] == rec["env_steps_per_s"]  # the headline width is not measured twice


def test_framework_floor_env_has_the_envs_outputs_and_ends_worlds_at_the_given_rate():
    """The benchmark's TorchRL floor: the env's keys, shapes and dtypes, every output a zero copy,
    and exactly num_envs / episode_steps worlds ending per step, round robin (so the partial-reset
    merge runs as often as in the env)."""
    from robodreamer.benchmarks.env_bench import _make_floor_env
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    env = G1TrackingEnv(G1TrackingConfig(num_envs=8))
    floor = _make_floor_env(env, episode_steps=4.0)
    ro = floor.rollout(6, break_when_any_done=False)
    td = env.reset()
    for key in env.observation_spec.keys():
        assert ro[key].shape == (8, 6, *td[key].shape[1:]) and ro[key].dtype == td[key].dtype
        assert not ro["next", key].any()
    done = ro["next", "done"].squeeze(-1)  # (8 worlds, 6 steps)
    assert done.sum(0).tolist() == [2] * 6
    assert done[:, 0].nonzero().squeeze(-1).tolist() == [0, 1] and done[:, 1].nonzero().squeeze(-1).tolist() == [2, 3]
    assert (done.sum(1) >= 1).all()  # round robin: every world ends within num_envs / per-step steps
    floor.close()
    env.close()


def test_env_timer_times_only_the_physics_calls_of_its_own_rollouts():
    """``_EnvTimer.time`` sums the env's physics calls made inside its timed rollout (one per control
    step), and afterwards the env's physics has its own method back: a physics call made outside
    (the ceiling's physics-call reference steps the same object) is not counted."""
    from robodreamer.benchmarks.env_bench import _EnvTimer
    from robodreamer.motion import DEFAULT_CLIP

    timer = _EnvTimer(2, DEFAULT_CLIP)
    physics = timer.env.physics
    calls = []
    step = physics.step
    physics.step = lambda *a, **k: calls.append(1) or step(*a, **k)  # counts every call below the timer's wrapper
    rate = timer.time(5)
    assert len(calls) == 5 and timer.physics_rate > rate > 0
    assert physics.step.__name__ == "<lambda>"  # the timer removed only its own wrapper
    del physics.step
    assert "step" not in vars(physics)
    timer.env.close()


def test_env_benchmark_rejects_impossible_sizes(capsys):
    from robodreamer.cli import main

    assert main(["benchmark", "env", "--repeats", "0"]) == 2
    assert "repeats >= 1" in capsys.readouterr().err
