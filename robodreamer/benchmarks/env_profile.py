"""Where the time of one training collection step goes, section by section.

``python -m robodreamer.benchmarks.env_profile [BATCHES] [--student] [--torch-terms] [--rollout-physics]`` builds the teacher's
training collection exactly as ``train_teacher`` does (CPU preset, single collector, 64 envs
x 24 steps), or with ``--student`` the student's DAgger collection as ``distill_student``
builds it (student env with its windows, masking and label history; the student's acting
module and the frozen teacher's label), with one physics and one torch thread, so that timed
sections do not overlap, wraps timers around the env's parts, the transforms and the
policies, and prints milliseconds per control step. Each section is exclusive of the timed
sections nested in it (kinematics and observations of reset rows count as kinematics and
observations). With the fused post-physics kernel (the default, ``robodreamer.envs.fused``)
``kinematics`` is its ``read_robot``, ``observations`` includes its ``observe``, and ``rewards``
is its ``score``, which computes rewards, terminations and metrics in one call (so those two
read 0); ``--torch-terms`` profiles the PyTorch terms instead. With the native physics step (the
default, ``robodreamer.envs.physics``) and the kernel's terms, ``physics`` includes the
kinematics of the new states, read in the same threaded pass (``kinematics`` is then only the
rows re-read after resets); ``--rollout-physics`` steps through ``mujoco.rollout`` instead. ``other`` is what no
timer covers: TorchRL's step / reset machinery and the
collector. The tables in ``docs/env_design.md`` ("Where the time goes") were made with it.
Policies are freshly initialised: the cost of a forward pass does not depend on the weights.
"""

from __future__ import annotations

import collections
import sys
import time

import torch

SECTIONS = (
    "physics",
    "kinematics",
    "observations",
    "rewards",
    "terminations",
    "metrics",
    "resets",
    "env_step",
    "transforms",
    "policy",
    "teacher_label",
)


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


def run(
    batches: int = 8, clip: str | None = None, stage: str = "teacher", fused: bool = True, native_physics: bool = True
) -> dict[str, float]:
    """Profile ``batches`` collection batches of ``stage`` ("teacher": PPO collection,
    "student": DAgger collection); returns ms per control step by section ("teacher_label"
    is the frozen teacher's forward inside DAgger's relabelling, 0 for the teacher stage).
    ``fused`` False: the env computes its terms with PyTorch instead of the fused kernel;
    ``native_physics`` False: its physics steps through ``mujoco.rollout``."""
    import functools

    import robodreamer.envs.g1_tracking as env_module
    from robodreamer.collectors.dagger import TeacherLabelHistory
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.envs.transforms import ContinuousMasking, HistoryWindow
    from robodreamer.modules import make_ppo_collection_actor
    from robodreamer.motion import DEFAULT_CLIP
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
    from robodreamer.training.teacher import make_teacher_env

    if stage not in ("teacher", "student"):
        raise ValueError(f"stage must be 'teacher' or 'student', got {stage!r}")
    torch.set_num_threads(1)
    common = dict(clip=clip or DEFAULT_CLIP, collector="single", wandb="disabled", num_threads=1)
    tcfg = preset("teacher", "cpu", **common)
    collector_class = None  # torchrl's Collector
    if stage == "teacher":
        cfg, make_env = tcfg, make_teacher_env
        policy = make_ppo_collection_actor(make_teacher_policy(tcfg), in_keys=teacher_in_keys())
        acting, label = policy, None
    else:
        from robodreamer.collectors.storage import DaggerCollector
        from robodreamer.training.policies import make_student_policy
        from robodreamer.training.student import make_dagger_collection_policy, make_student_env

        collector_class = DaggerCollector
        cfg = preset("student", "cpu", **common)
        make_env = functools.partial(make_student_env, teacher_history=tcfg.history)
        teacher = make_teacher_policy(tcfg).eval().requires_grad_(False)
        policy = make_dagger_collection_policy(make_student_policy(cfg), teacher, beta=cfg.beta0)
        acting, label = policy[0], policy[-1].teacher
    env = make_env(cfg)
    base = env.base_env
    if not fused:
        base.fused = None
    if not native_physics and base.physics.native:
        from robodreamer.envs.physics import MujocoBatch

        old = base.physics
        base.physics = MujocoBatch(old.model, old.num_worlds, old.num_threads, old.contact_threshold, native=False)
        base.physics.set_params(old.params)
        base.physics.state[:] = old.state
        old.close()
    timers = _Timers()
    timers.wrap(base.physics, "step", "physics")
    timers.wrap(base.kinematics, "forward", "kinematics")
    if base.fused is not None:
        timers.wrap(base.fused, "read_robot", "kinematics")
        timers.wrap(base.fused, "score", "rewards")  # rewards, terminations and metrics in one call
    timers.wrap(base, "_observe", "observations")
    for fn, label_name in (
        ("compute_rewards", "rewards"),
        ("total_reward", "rewards"),
        ("compute_terminations", "terminations"),
        ("tracking_metrics", "metrics"),
    ):
        timers.wrap(env_module, fn, label_name)  # the env module's own references, so the env's calls are timed
    timers.wrap(base, "_reset", "resets")
    timers.wrap(base, "_step", "env_step")
    for cls in (HistoryWindow, ContinuousMasking, TeacherLabelHistory):
        timers.wrap(cls, "_step", "transforms")
        timers.wrap(cls, "_reset", "transforms")
    timers.wrap(acting, "forward", "policy")
    if label is not None:
        timers.wrap(label, "forward", "teacher_label")
    collector, env = make_collector(cfg, make_env, policy, env=env, collector_class=collector_class)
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
    terms = "fused kernel" if base.fused is not None else "PyTorch terms"
    physics = "native step_worlds" if base.physics.native else "mujoco.rollout"
    print(
        f"{stage} collection, {cfg.num_envs} envs x {cfg.steps_per_env} steps, {batches} batches, "
        f"1 physics + 1 torch thread, {terms}, {physics}"
    )
    for k, v in out.items():
        print(f"  {k:13s} {v:7.2f} ms per control step")
    print(f"  env-steps/s   {cfg.num_envs * steps / wall:7.0f}")
    return out


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    run(
        int(args[0]) if args else 8,
        stage="student" if "--student" in sys.argv[1:] else "teacher",
        fused="--torch-terms" not in sys.argv[1:],
        native_physics="--rollout-physics" not in sys.argv[1:],
    )
