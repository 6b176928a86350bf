"""``robodreamer benchmark collector``: collection env-steps/s, one process vs several.

The stage-II collection of ``distill_student`` without the teacher: the real ``G1TrackingEnv``
(``num_envs`` worlds, observation noise, domain randomisation, no pushes: the CPU preset)
with the student's transforms (the CPU student preset's noisy policy window, continuous masking,
the clean windows) and a student-sized Mamba ``TemporalPolicy`` (154-d tokens, d_model 128, 2 layers,
deterministic), built through :func:`robodreamer.collectors.distributed.make_collector`
exactly as the training loops build it:

- ``single``: one process, ``Collector`` on one env of ``num_envs`` worlds (physics on all
  cores through ``mujoco.rollout``, torch on all cores);
- ``multisync``: ``MultiSyncCollector``, ``workers`` processes of ``num_envs / workers``
  worlds (``cpu_count / workers`` physics threads and 1 torch thread each);
- ``multiasync``: ``MultiAsyncCollector``, the same workers, batches as they come;
- ``single-1t``: ``single`` with one physics thread and one torch thread (what each worker
  gets on a 2-core machine), to separate the gain from parallel processes from the cost of
  two-thread OpenMP / rollout pools under contention from other jobs.

Every mode runs the same total number of envs and collects the same number of frames per
timed window (``batches × num_envs × steps``) after ``warmup`` batches; worker start-up is
timed separately. No update runs between batches, so this is collection throughput (in
training, sync workers wait during the update; async ones keep collecting). ``single`` is
measured first and again last, and the ratios use the mean of the two, so a load change on
a shared machine during the run shows up as the drift between them. ``/proc/loadavg`` is
recorded around every mode.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from robodreamer.benchmarks import loadavg, write_record

MODES = ("single", "multisync", "multiasync", "single-1t")


def _student_env(cfg):
    from robodreamer.training.student import make_student_env

    return make_student_env(cfg, cfg.history)


def measure(
    mode: str, num_envs: int, steps: int, batches: int, warmup: int, workers: int, clip: str, repeats: int
) -> dict:
    """Start-up seconds and env-steps/s of ``repeats`` timed windows for one collector mode."""
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.collectors.storage import DaggerCollector
    from robodreamer.modules import make_policy_module
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_student_policy

    torch.manual_seed(0)
    one_thread = mode == "single-1t"
    kind = "single" if one_thread else mode
    n_workers = 1 if kind == "single" else workers
    cfg = preset(
        "student",
        "cpu",
        clip=clip,
        num_envs=num_envs,
        steps_per_env=steps,
        collector=kind,
        num_workers=n_workers,
        wandb="disabled",
        num_threads=1 if one_thread else None,
    )
    policy = make_policy_module(make_student_policy(cfg))
    load_before = loadavg()
    threads = torch.get_num_threads()
    if one_thread:
        torch.set_num_threads(1)
    t0 = time.perf_counter()
    collector, env = make_collector(cfg, _student_env, policy, collector_class=DaggerCollector)
    frames_target = batches * num_envs * steps
    rates: list[float] = []
    try:
        it = iter(collector)
        first = next(it)
        startup_s = time.perf_counter() - t0
        shape = tuple(first.batch_size)
        for _ in range(warmup):
            next(it)
        for _ in range(repeats):
            frames, t = 0, time.perf_counter()
            while frames < frames_target:
                frames += next(it).numel()
            rates.append(frames / (time.perf_counter() - t))
    finally:
        collector.shutdown()
        if env is not None:
            env.close()
        torch.set_num_threads(threads)
    from robodreamer.collectors.distributed import worker_threads

    physics_threads = (cfg.num_threads or os.cpu_count() or 1) if kind == "single" else worker_threads(cfg)
    return {
        "mode": mode,
        "workers": n_workers,
        "envs_per_worker": num_envs // n_workers,
        "history": cfg.history,
        "batch_shape": shape,
        "threads_per_process": f"{physics_threads} physics / {1 if one_thread or kind != 'single' else threads} torch",
        "startup_s": startup_s,
        "env_steps_per_s": float(np.median(rates)),
        "env_steps_per_s_all": rates,
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
    }


def run(
    num_envs: int = 64,
    steps: int = 24,
    batches: int = 4,
    warmup: int = 1,
    workers: int = 2,
    repeats: int = 3,
    clip: str | None = None,
    json_path: str | None = None,
    modes: tuple[str, ...] = MODES,
) -> dict:
    """Measure every mode (``single`` first and last) and print rates and ratios vs ``single``."""
    from robodreamer.motion import DEFAULT_CLIP

    clip = clip or DEFAULT_CLIP
    if "single" not in modes:
        modes = ("single", *modes)
    order = ["single", *[m for m in modes if m != "single"], "single"]
    records = [measure(m, num_envs, steps, batches, warmup, workers, clip, repeats) for m in order]
    first, last = records[0], records[-1]
    base = 0.5 * (first["env_steps_per_s"] + last["env_steps_per_s"])
    drift = last["env_steps_per_s"] / first["env_steps_per_s"] - 1.0
    print(
        f"Collection: student env ({num_envs} envs in all, {steps} steps per batch, clip '{clip}'), student-sized Mamba "
        f"(history {records[0]['history']}), {batches} batches per timed window x {repeats} (median), torch {torch.__version__}"
    )
    print(
        f"  {'mode':<11} {'workers':>7} {'envs/w':>6} {'threads/process':>20} {'batch':>12} {'start-up s':>10} "
        f"{'env-steps/s':>12} "
        f"{'x single':>9}  loadavg before -> after"
    )
    for r in records:
        r["ratio_vs_single"] = r["env_steps_per_s"] / base
        print(
            f"  {r['mode']:<11} {r['workers']:>7} {r['envs_per_worker']:>6} {r['threads_per_process']:>20} "
            f"{str(list(r['batch_shape'])):>12} "
            f"{r['startup_s']:>10.1f} {r['env_steps_per_s']:>12.0f} {r['ratio_vs_single']:>9.2f}  "
            f"{r['loadavg_before']} -> {r['loadavg_after']}"
        )
    print(f"  single baseline = mean of the first and last single runs; drift between them {100 * drift:+.1f} %")
    rec = {
        "num_envs": num_envs,
        "steps": steps,
        "batches": batches,
        "warmup": warmup,
        "workers": workers,
        "repeats": repeats,
        "clip": clip,
        "single_baseline_steps_per_s": base,
        "single_drift": drift,
        "records": records,
    }
    return write_record(rec, json_path)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    run(a.num_envs, a.steps, a.batches, workers=a.workers, repeats=a.repeats, json_path=a.json)
