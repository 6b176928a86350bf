"""``robodreamer benchmark env``: full-env control steps/s vs. the raw physics ceiling.

Both numbers are measured in the same process on the same model, substeps and number of
worlds:

- **env**: ``G1TrackingEnv.rollout`` with uniform random actions in [-1, 1] — every
  observation, reward, termination, metric, domain randomisation, push and partial reset;
- **ceiling**: the same worlds stepped by ``mujoco.rollout`` on all cores (no Python per
  step), with the same control distribution (PD targets = default + scale · U(-1, 1),
  resampled every control step). So that both see the same mix of states, the ceiling
  rolls segments as long as the env's mean episode under random actions (measured in the
  same run), each from fresh reference-state-initialised start states drawn by the env;
  only the ``mujoco.rollout`` calls are timed.

The ratio env / ceiling is the share of the physics limit the env keeps.
"""

from __future__ import annotations

import time

import mujoco
import mujoco.rollout
import numpy as np
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.benchmarks import loadavg, write_record


def measure_env(num_envs: int, steps: int, motion: str, repeats: int, seed: int = 0) -> tuple[list[float], object]:
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    env = G1TrackingEnv(G1TrackingConfig(num_envs=num_envs, seed=seed), motion)
    env.reset()
    g = torch.Generator().manual_seed(seed)

    def policy(td):
        td.set("action", torch.rand(num_envs, C.NUM_JOINTS, generator=g) * 2 - 1)
        return td

    env.rollout(10, policy, break_when_any_done=False)  # warm-up
    rates, dones = [], 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        ro = env.rollout(steps, policy, break_when_any_done=False, tensordict=env.reset())
        rates.append(num_envs * steps / (time.perf_counter() - t0))
        dones += float(ro["next", "done"].float().sum())
    episode_len = num_envs * steps * repeats / max(dones, 1.0)
    return rates, env, episode_len


def measure_ceiling(env, steps: int, repeats: int, segment: int, seed: int = 0) -> list[float]:
    """Raw physics rate (control steps/s) of the env's worlds through ``mujoco.rollout``."""
    model = env.model
    models = env.physics._models  # the env's own (randomised) per-world models
    n = env.cfg.num_envs
    dec = env.cfg.decimation
    nthread = env.physics.num_threads
    rng = np.random.default_rng(seed)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    runner = mujoco.rollout.Rollout(nthread=nthread)
    segment = max(1, min(segment, steps))

    def start_states() -> np.ndarray:
        env.reset()  # fresh RSI states, exactly as the env draws them
        return env.physics.state.copy()

    def controls() -> np.ndarray:
        a = rng.uniform(-1, 1, size=(n, segment, C.NUM_JOINTS))
        return np.repeat(C.DEFAULT_JOINT_POS + C.ACTION_SCALE * a, dec, axis=1)  # held per substep

    runner.rollout(models, datas, start_states(), controls())  # warm-up
    rates = []
    for _ in range(repeats):
        elapsed, done = 0.0, 0
        while done < steps:
            init, ctrl = start_states(), controls()
            t0 = time.perf_counter()
            runner.rollout(models, datas, init, ctrl)
            elapsed += time.perf_counter() - t0
            done += segment
        rates.append(n * done / elapsed)
    runner.close()
    return rates


def run(num_envs: int = 64, steps: int = 200, repeats: int = 3, motion: str | None = None, json_path: str | None = None) -> dict:
    """Measure and print; returns the record written to ``json_path``."""
    from robodreamer.motion import DEFAULT_CLIP

    motion = motion or DEFAULT_CLIP
    load_before = loadavg(1)
    env_rates, env, episode_len = measure_env(num_envs, steps, motion, repeats)
    ceil_rates = measure_ceiling(env, steps, repeats, segment=int(round(episode_len)))
    env.close()
    env_rate, ceil_rate = float(np.median(env_rates)), float(np.median(ceil_rates))
    rec = {
        "num_envs": num_envs,
        "steps": steps,
        "repeats": repeats,
        "motion": motion,
        "threads": env.physics.num_threads,
        "env_steps_per_s": env_rate,
        "ceiling_steps_per_s": ceil_rate,
        "ratio": env_rate / ceil_rate,
        "mean_episode_steps_random_actions": episode_len,
        "env_steps_per_s_all": env_rates,
        "ceiling_steps_per_s_all": ceil_rates,
        "loadavg_before": load_before,
        "loadavg_after": loadavg(1),
    }
    print(f"G1TrackingEnv, {num_envs} envs, {steps} control steps x {repeats} repeats, motion '{motion}', {rec['threads']} threads")
    print(f"  full env (obs, rewards, terminations, DR, pushes): {env_rate:10.0f} env-steps/s   {[round(r) for r in env_rates]}")
    print(f"  physics ceiling (mujoco.rollout, all cores)      : {ceil_rate:10.0f} env-steps/s   {[round(r) for r in ceil_rates]}")
    print(f"  (ceiling rolled in segments of {int(round(episode_len))} control steps = the env's mean episode under random actions)")
    print(f"  ratio env / ceiling                              : {rec['ratio']:10.2f}   (target >= 0.8)")
    print(f"  loadavg before/after: {load_before} / {rec['loadavg_after']}")
    return write_record(rec, json_path)
