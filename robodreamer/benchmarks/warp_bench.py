"""``robodreamer benchmark warp``: G1TrackingEnv steps/s on MuJoCo Warp vs C MuJoCo, same run.

For the GPU machine: the env with ``physics_backend="warp"`` at ``widths`` worlds (default
1024, 2048, 4096) on ``device`` against the C backend (``mujoco.rollout`` on all cores) at
its best CPU width, found by sweeping ``cpu_widths`` in the same process. Each measurement
builds the env (CPU preset physics and randomisation, pushes on), resets, runs ``warmup``
random-action steps (Warp compiles or loads its kernels and captures the CUDA graph then),
and times ``steps`` control steps of ``env.rollout`` with actions U(-1, 1) (partial resets
included). Reported per row:

- ``env_steps_per_s``: worlds × steps / wall time of the whole env step (physics +
  the host-side torch code for observations, rewards, terminations, resets);
- ``physics_steps_per_s``: the same count over the time spent inside ``physics.step``
  only (for Warp: state upload, ``decimation`` MJWarp steps, state / sensor download);
- ratios of both against the best C width.

On a CPU-only machine, ``device="cpu"`` with small widths checks that the script runs
(Warp's CPU backend is single-threaded and not meant to be fast). ``/proc/loadavg`` is
recorded at the start and the end.
"""

from __future__ import annotations

import time

import torch

from robodreamer.assets import g1_constants as C
from robodreamer.benchmarks import loadavg, write_record


def measure(
    backend: str,
    num_envs: int,
    steps: int,
    device: str = "cpu",
    warmup: int = 5,
    motion: str | None = None,
    seed: int = 0,
) -> dict:
    """One row: env and physics-only env-steps/s of ``backend`` at ``num_envs`` worlds."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.motion import DEFAULT_CLIP

    t0 = time.perf_counter()
    env = G1TrackingEnv(
        G1TrackingConfig(num_envs=num_envs, seed=seed, physics_backend=backend, warp_device=device),
        motion or DEFAULT_CLIP,
    )
    g = torch.Generator().manual_seed(seed)

    def policy(td):
        td.set("action", torch.rand(num_envs, C.NUM_JOINTS, generator=g) * 2 - 1)
        return td

    physics_s = [0.0]
    step = env.physics.step

    def timed_step(targets, nsub, **kwargs):
        t = time.perf_counter()
        out = step(targets, nsub, **kwargs)
        physics_s[0] += time.perf_counter() - t
        return out

    env.physics.step = timed_step
    try:
        env.rollout(warmup, policy, break_when_any_done=False)
        setup_s = time.perf_counter() - t0
        td = env.reset()
        physics_s[0] = 0.0
        t = time.perf_counter()
        env.rollout(steps, policy, break_when_any_done=False, tensordict=td)
        wall = time.perf_counter() - t
    finally:
        env.close()
    frames = num_envs * steps
    return {
        "backend": backend,
        "device": device if backend == "warp" else "cpu",
        "num_envs": num_envs,
        "steps": steps,
        "setup_s": setup_s,
        "env_steps_per_s": frames / wall,
        "physics_steps_per_s": frames / max(physics_s[0], 1e-12),
        "physics_share": physics_s[0] / wall,
        "threads": env.physics.num_threads,
    }


def run(
    widths: tuple[int, ...] = (1024, 2048, 4096),
    device: str = "cuda",
    steps: int = 24,
    cpu_widths: tuple[int, ...] = (64, 256, 1024, 4096),
    warmup: int = 5,
    json_path: str | None = None,
) -> dict:
    """Sweep the C backend over ``cpu_widths``, then Warp over ``widths``; print rates and ratios."""
    load_before = loadavg()
    c_rows = [measure("mujoco", n, steps, warmup=warmup) for n in cpu_widths]
    best = max(c_rows, key=lambda r: r["env_steps_per_s"])
    best_phys = max(r["physics_steps_per_s"] for r in c_rows)
    w_rows = [measure("warp", n, steps, device=device, warmup=warmup) for n in widths]
    for r in c_rows + w_rows:
        r["env_ratio_vs_best_c"] = r["env_steps_per_s"] / best["env_steps_per_s"]
        r["physics_ratio_vs_best_c"] = r["physics_steps_per_s"] / best_phys
    print(f"G1TrackingEnv steps/s, {steps} timed control steps after {warmup} warm-up steps, random actions U(-1, 1)")
    print(
        f"  {'backend':<8} {'device':<8} {'worlds':>6} {'setup s':>8} {'env-steps/s':>12} {'x best C':>8} "
        f"{'physics-steps/s':>16} {'x best C':>8} {'physics %':>9}"
    )
    for r in c_rows + w_rows:
        print(
            f"  {r['backend']:<8} {r['device']:<8} {r['num_envs']:>6} {r['setup_s']:>8.1f} {r['env_steps_per_s']:>12.0f} "
            f"{r['env_ratio_vs_best_c']:>8.2f} {r['physics_steps_per_s']:>16.0f} {r['physics_ratio_vs_best_c']:>8.2f} "
            f"{100 * r['physics_share']:>8.0f}%"
        )
    print(
        f"  best C width: {best['num_envs']} worlds on {best['threads']} threads; loadavg {load_before} -> {loadavg()}"
    )
    rec = {
        "device": device,
        "steps": steps,
        "warmup": warmup,
        "best_c_num_envs": best["num_envs"],
        "rows": c_rows + w_rows,
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
    }
    return write_record(rec, json_path)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--widths", type=int, nargs="+", default=[1024, 2048, 4096])
    ap.add_argument("--cpu-widths", type=int, nargs="+", default=[64, 256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    run(tuple(a.widths), a.device, a.steps, tuple(a.cpu_widths), json_path=a.json)
