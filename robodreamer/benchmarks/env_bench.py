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

The ratio env / ceiling is the share of the physics limit the env keeps. The record also holds
the same pair at other widths (``scaling``: microseconds per env-step of each, so a reader sees
whether our per-env overhead grows with N) and the rate of both training collections
(``collection_steps_per_s`` / ``collection_ratio`` = teacher collection / env, and the same
``student_collection_*`` for DAgger with the frozen teacher), measured in the same process.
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


def measure_collection(stage: str, num_envs: int, batches: int, motion: str, seed: int = 0) -> float:
    """Env-steps/s of a training stage's collection, built as the training loop builds it (CPU
    preset, single collector), without the update: ``"teacher"`` = env + ``HistoryWindow`` +
    the sampling Mamba actor; ``"student"`` = env + noisy/masked/clean windows + the student
    + the frozen teacher relabelling every step (DAgger). Policies are freshly initialised:
    the cost of a forward pass does not depend on the weights."""
    import functools

    from robodreamer.collectors.distributed import make_collector
    from robodreamer.modules import make_ppo_actor
    from robodreamer.training.config import preset
    from robodreamer.training.teacher import make_teacher_env, make_teacher_policy, teacher_in_keys

    torch.manual_seed(seed)
    tcfg = preset("teacher", "cpu", clip=motion, num_envs=num_envs, collector="single", wandb="disabled", seed=seed)
    if stage == "teacher":
        cfg, make_env = tcfg, make_teacher_env
        policy = make_ppo_actor(make_teacher_policy(tcfg), in_keys=teacher_in_keys())
    else:
        from robodreamer.training.student import make_dagger_collection_policy, make_student_env, make_student_policy

        cfg = preset("student", "cpu", clip=motion, num_envs=num_envs, collector="single", wandb="disabled", seed=seed)
        make_env = functools.partial(make_student_env, teacher_history=tcfg.history)
        teacher = make_teacher_policy(tcfg).eval().requires_grad_(False)
        policy = make_dagger_collection_policy(make_student_policy(cfg), teacher, beta=cfg.beta0)
    collector, env = make_collector(cfg, make_env, policy, env=make_env(cfg))
    it = iter(collector)
    next(it)  # warm-up (first forward passes, kernel self-test)
    frames, t0 = 0, time.perf_counter()
    for _ in range(batches):
        frames += next(it).numel()
    rate = frames / (time.perf_counter() - t0)
    collector.shutdown()
    env.close()
    return rate


def run(num_envs: int = 64, steps: int = 200, repeats: int = 3, motion: str | None = None, json_path: str | None = None,
        scaling: tuple[int, ...] = (16, 64, 256, 1024), collection_batches: int = 8) -> dict:
    """Measure and print; returns the record written to ``json_path``.

    ``num_envs`` is the headline width (env, ceiling and both collections); ``scaling`` adds
    env and ceiling at other widths (each with ``max(20, steps * 64 // N)`` control steps, so
    every width costs about the same time); ``()`` / ``collection_batches=0`` skip those parts.
    """
    from robodreamer.motion import DEFAULT_CLIP

    motion = motion or DEFAULT_CLIP
    load_before = loadavg(1)

    def env_and_ceiling(n: int, n_steps: int) -> dict:
        env_rates, env, episode_len = measure_env(n, n_steps, motion, repeats)
        ceil_rates = measure_ceiling(env, n_steps, repeats, segment=int(round(episode_len)))
        threads = env.physics.num_threads
        env.close()
        env_rate, ceil_rate = float(np.median(env_rates)), float(np.median(ceil_rates))
        return {"num_envs": n, "steps": n_steps, "threads": threads, "env_steps_per_s": env_rate, "ceiling_steps_per_s": ceil_rate,
                "ratio": env_rate / ceil_rate, "env_us_per_env_step": 1e6 / env_rate, "ceiling_us_per_env_step": 1e6 / ceil_rate,
                "overhead_us_per_env_step": 1e6 / env_rate - 1e6 / ceil_rate, "mean_episode_steps_random_actions": episode_len,
                "env_steps_per_s_all": env_rates, "ceiling_steps_per_s_all": ceil_rates}

    head = env_and_ceiling(num_envs, steps)
    rec = {"steps": steps, "repeats": repeats, "motion": motion, "torch_threads": torch.get_num_threads(), **head}
    print(f"G1TrackingEnv, {num_envs} envs, {steps} control steps x {repeats} repeats, motion '{motion}', "
          f"{head['threads']} physics threads, {torch.get_num_threads()} torch threads")
    print(f"  full env (obs, rewards, terminations, DR, pushes): {head['env_steps_per_s']:10.0f} env-steps/s   {[round(r) for r in head['env_steps_per_s_all']]}")
    print(f"  physics ceiling (mujoco.rollout, all cores)      : {head['ceiling_steps_per_s']:10.0f} env-steps/s   {[round(r) for r in head['ceiling_steps_per_s_all']]}")
    print(f"  (ceiling rolled in segments of {int(round(head['mean_episode_steps_random_actions']))} control steps = the env's mean episode under random actions)")
    print(f"  ratio env / ceiling                              : {head['ratio']:10.2f}   (target >= 0.8)")
    if collection_batches > 0:
        for stage in ("teacher", "student"):
            rate = measure_collection(stage, num_envs, collection_batches, motion)
            prefix = "collection" if stage == "teacher" else "student_collection"
            rec[f"{prefix}_steps_per_s"] = rate
            rec[f"{prefix}_ratio"] = rate / head["env_steps_per_s"]
            what = "teacher collection (env + window + Mamba actor)" if stage == "teacher" else "student DAgger collection (+ frozen teacher)"
            print(f"  {what:49s}: {rate:10.0f} env-steps/s   ratio to the env {rate / head['env_steps_per_s']:.2f} (target >= 0.7)")
    rec["scaling"] = []
    for n in scaling:
        row = head if n == num_envs else env_and_ceiling(n, max(20, steps * 64 // n))
        rec["scaling"].append({k: v for k, v in row.items() if not k.endswith("_all")})
    if rec["scaling"]:
        print("  width | env steps/s | ceiling steps/s | ratio | us per env-step: env / ceiling / overhead")
        for r in rec["scaling"]:
            print(f"  {r['num_envs']:5d} | {r['env_steps_per_s']:11.0f} | {r['ceiling_steps_per_s']:15.0f} | {r['ratio']:5.2f} |"
                  f" {r['env_us_per_env_step']:7.1f} / {r['ceiling_us_per_env_step']:7.1f} / {r['overhead_us_per_env_step']:7.1f}")
    rec["loadavg_before"], rec["loadavg_after"] = load_before, loadavg(1)
    print(f"  loadavg before/after: {load_before} / {rec['loadavg_after']}")
    return write_record(rec, json_path)
