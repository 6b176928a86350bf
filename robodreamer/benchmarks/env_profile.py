"""Where the time of one teacher training collection step goes, section by section.

``python -m robodreamer.benchmarks.env_profile [BATCHES]`` builds the teacher's training
collection exactly as ``train_teacher`` does (CPU preset, single collector, 64 envs x 24
steps) with one physics and one torch thread, so that timed sections do not overlap, wraps
timers around the env's parts, the transforms and the policy, and prints milliseconds per
control step. Each section is exclusive of the timed sections nested in it (kinematics and
observations of reset rows count as kinematics and observations). ``other`` is what no timer
covers: TorchRL's step / reset machinery and the collector. The table in
``docs/env_design.md`` ("Where the time goes") was made with it.
"""

from __future__ import annotations

import collections
import sys
import time

import torch

SECTIONS = ("physics", "kinematics", "observations", "rewards", "terminations", "metrics", "resets", "env_step",
            "transforms", "policy")


class _Timers:
    """Exclusive wall-clock time per label of wrapped callables (nesting aware)."""

    def __init__(self):
        self.total = collections.defaultdict(float)
        self.nested = collections.defaultdict(float)
        self._stack: list[str] = []

    def wrap(self, obj, name: str, label: str) -> None:
        fn = getattr(obj, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            self._stack.append(label)
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self._stack.pop()
                self.total[label] += dt
                if self._stack:
                    self.nested[self._stack[-1]] += dt

        setattr(obj, name, timed)

    def exclusive(self) -> dict[str, float]:
        return {k: v - self.nested.get(k, 0.0) for k, v in self.total.items()}

    def clear(self) -> None:
        self.total.clear()
        self.nested.clear()


def run(batches: int = 8, clip: str | None = None) -> dict[str, float]:
    """Profile ``batches`` collection batches; returns ms per control step by section."""
    import robodreamer.envs.g1_tracking as env_module
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.envs.transforms import HistoryWindow
    from robodreamer.modules import make_ppo_actor
    from robodreamer.motion import DEFAULT_CLIP
    from robodreamer.training.config import preset
    from robodreamer.training.teacher import make_teacher_env, make_teacher_policy, teacher_in_keys

    torch.set_num_threads(1)
    cfg = preset("teacher", "cpu", clip=clip or DEFAULT_CLIP, collector="single", wandb="disabled", num_threads=1)
    actor = make_ppo_actor(make_teacher_policy(cfg), in_keys=teacher_in_keys())
    env = make_teacher_env(cfg)
    base = env.base_env
    timers = _Timers()
    timers.wrap(base.physics, "step", "physics")
    timers.wrap(base.kinematics, "forward", "kinematics")
    timers.wrap(base, "_observe", "observations")
    for fn, label in (("compute_rewards", "rewards"), ("total_reward", "rewards"),
                      ("compute_terminations", "terminations"), ("tracking_metrics", "metrics")):
        timers.wrap(env_module, fn, label)  # the env module's own references, so the env's calls are timed
    timers.wrap(base, "_reset", "resets")
    timers.wrap(base, "_step", "env_step")
    timers.wrap(HistoryWindow, "_step", "transforms")
    timers.wrap(HistoryWindow, "_reset", "transforms")
    timers.wrap(actor, "forward", "policy")
    collector, env = make_collector(cfg, make_teacher_env, actor, env=env)
    it = iter(collector)
    next(it), next(it)  # warm-up: first forward passes, kernel self-test, allocator
    timers.clear()
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    wall = time.perf_counter() - t0
    collector.shutdown()
    env.close()
    steps = batches * cfg.steps_per_env
    out = {k: 1e3 * timers.exclusive().get(k, 0.0) / steps for k in SECTIONS}
    out["other"] = 1e3 * wall / steps - sum(out.values())
    out["total"] = 1e3 * wall / steps
    print(f"teacher collection, {cfg.num_envs} envs x {cfg.steps_per_env} steps, {batches} batches, 1 physics + 1 torch thread")
    for k, v in out.items():
        print(f"  {k:13s} {v:7.2f} ms per control step")
    print(f"  env-steps/s   {cfg.num_envs * steps / wall:7.0f}")
    return out


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
