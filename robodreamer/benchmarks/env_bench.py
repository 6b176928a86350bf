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

The ratio env / ceiling is the share of the physics limit the env keeps. A second reference,
the **per-step ceiling**, steps the same worlds from the same start states with the same
controls but with one ``mujoco.rollout`` call per control step, as any env must (the
ceiling rolls whole segments per call); ``per_step_ceiling_share`` is what that call pattern
alone keeps of the ceiling, and ``ratio_to_per_step_ceiling`` (env / per-step ceiling) is the
share our own code leaves (``docs/experiment_log.md``, "2026-12-21, commit d68ec6f"). A third, the **physics call**,
steps them through the env's own physics call with the kinematics of the new states, as its
``_step`` makes it (since commit 19d9468, 2026-12-21, the native ``step_worlds`` op, which beats a
``mujoco.rollout`` call per step): ``physics_call_share`` of the ceiling, and
``ratio_to_physics_call`` (env / it), the share the rest of our code (RSI, terms, TorchRL)
leaves. The same call is also timed inside the env's own timed rollouts (``physics_in_env_share``
of the ceiling: the env's ratio cannot exceed it, whatever the rest costs; ``ratio_to_physics_in_env``,
the share of the env's step spent in it). A fourth, the **TorchRL floor**, is ``env.rollout`` of an ``EnvBase`` with
the env's specs and
output keys that computes nothing (its steps copy preallocated zeros; worlds end at the env's rate
under random actions, so TorchRL's partial-reset merge runs as often): with the physics call it
gives ``ratio_bound``, the most any TorchRL env that makes that call once per control step can
reach here. The parts are timed in
paired rounds (env, ceiling, teacher collection, student collection, then again), each ratio is
taken within a round and the median over rounds is reported, so a slow spell of a shared machine
moves both sides of a ratio instead of one. The record also holds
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
from robodreamer.utils.threads import torch_threads


class _RandomActionRollouts:
    """Timed ``env.rollout`` calls from a fresh reset under uniform random actions in [-1, 1]
    (the benchmark's control distribution), drawn from a seeded generator."""

    def _start(self, env, num_envs: int, seed: int) -> None:
        self.env, self.num_envs = env, num_envs
        self._gen = torch.Generator().manual_seed(seed)
        self.env.rollout(10, self._policy, break_when_any_done=False)  # warm-up

    def _policy(self, td):
        td.set("action", torch.rand(self.num_envs, C.NUM_JOINTS, generator=self._gen) * 2 - 1)
        return td

    def _timed_rollout(self, steps: int):
        """(env-steps/s, the rollout) of one ``steps``-step rollout from a fresh reset."""
        t0 = time.perf_counter()
        ro = self.env.rollout(steps, self._policy, break_when_any_done=False, tensordict=self.env.reset())
        return self.num_envs * steps / (time.perf_counter() - t0), ro


class _EnvTimer(_RandomActionRollouts):
    """The full env under uniform random actions in [-1, 1]; ``time(steps)`` is one timed rollout
    from a fresh reset (env-steps/s), and the episodes it ends are counted."""

    def __init__(self, num_envs: int, motion: str, seed: int = 0):
        from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

        env = G1TrackingEnv(G1TrackingConfig(num_envs=num_envs, seed=seed), motion)
        env.reset()
        self.env_steps, self.dones = 0, 0.0
        self._start(env, num_envs, seed)

    def time(self, steps: int) -> float:
        """One timed rollout (env-steps/s). The env's physics calls inside it are timed too:
        ``physics_rate`` is then ``num_envs * steps`` over their summed time, the rate the env
        would reach if everything but its physics cost nothing."""
        physics, spent = self.env.physics, [0.0]
        step, own = physics.step, "step" in vars(physics)

        def timed_step(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return step(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - t0

        physics.step = timed_step  # this rollout only: the ceiling's physics-call timer calls it too
        try:
            rate, ro = self._timed_rollout(steps)
        finally:  # the physics' own step back (an instance attribute someone set, or the class's method)
            if own:
                physics.step = step
            else:
                del physics.step
        self.physics_rate = self.num_envs * steps / max(spent[0], 1e-12)
        self.env_steps += self.num_envs * steps
        self.dones += float(ro["next", "done"].float().sum())
        return rate

    @property
    def mean_episode_steps(self) -> float:
        """Mean episode length (control steps) of the timed rollouts so far."""
        return self.env_steps / max(self.dones, 1.0)


def _make_floor_env(env, episode_steps: float):
    """An ``EnvBase`` with ``env``'s batch, specs and output keys whose ``_step`` / ``_reset`` only
    copy preallocated zeros: what TorchRL's ``env.rollout`` (step, step_mdp, the partial-reset
    merge, the final stack) costs per step around an env that computes nothing. Worlds end on a
    fixed round-robin schedule at ``num_envs / episode_steps`` per step (the env's mean episode
    under random actions, measured in the same run), so the partial-reset path runs as often as
    in the env."""
    from tensordict import TensorDict
    from torchrl.envs import EnvBase

    class FrameworkFloorEnv(EnvBase):
        batch_locked = True

        def __init__(self):
            n = env.cfg.num_envs
            super().__init__(device=env.device, batch_size=env.batch_size)
            self.observation_spec = env.observation_spec.clone()
            self.action_spec = env.action_spec.clone()
            self.reward_spec = env.reward_spec.clone()
            self.done_spec = env.done_spec.clone()
            self._obs = {k: torch.zeros(spec.shape, dtype=spec.dtype) for k, spec in self.observation_spec.items()}
            self._reward = torch.zeros(n, 1)
            self._false = torch.zeros(n, 1, dtype=torch.bool)
            self._n, self._per_step, self._t = n, n / max(episode_steps, 1.0), 0

        def _outputs(self, done: torch.Tensor) -> TensorDict:
            out = TensorDict({k: v.clone() for k, v in self._obs.items()}, batch_size=self.batch_size)
            out.update({"done": done, "terminated": done.clone(), "truncated": self._false.clone()})
            return out

        def _reset(self, tensordict=None, **kwargs):
            return self._outputs(self._false.clone())

        def _step(self, tensordict):
            first = int(self._t * self._per_step)  # worlds ended so far, round robin
            self._t += 1
            done = self._false.clone()
            done[(first + torch.arange(int(self._t * self._per_step) - first)) % self._n] = True
            out = self._outputs(done)
            out.set("reward", self._reward.clone())
            return out

        def _set_seed(self, seed):
            return seed

    return FrameworkFloorEnv()


class _FloorTimer(_RandomActionRollouts):
    """:func:`_make_floor_env` under the same random policy and ``env.rollout`` call as
    :class:`_EnvTimer`; ``time(steps)`` in env-steps/s."""

    def __init__(self, env, episode_steps: float, seed: int = 0):
        self._start(_make_floor_env(env, episode_steps), env.cfg.num_envs, seed)

    def time(self, steps: int) -> float:
        return self._timed_rollout(steps)[0]


class _CeilingTimer:
    """The env's worlds (its own randomised models) through ``mujoco.rollout`` on the env's
    physics threads, in segments of ``segment`` control steps from fresh RSI start states drawn
    by the env, with the env's control distribution; only the rollout calls are timed."""

    def __init__(self, env, segment: int, seed: int = 0):
        self.env, self.models = env, env.physics._models
        self.n, self.dec = env.cfg.num_envs, env.cfg.decimation
        self.rng = np.random.default_rng(seed)
        nthread = env.physics.num_threads
        self.datas = [mujoco.MjData(env.model) for _ in range(nthread)]
        self.runner = mujoco.rollout.Rollout(nthread=nthread)
        self.segment = max(1, segment)
        self.runner.rollout(self.models, self.datas, self._start_states(), self._controls())  # warm-up

    def _start_states(self) -> np.ndarray:
        self.env.reset()  # fresh RSI states, exactly as the env draws them
        return self.env.physics.state.copy()

    def _controls(self) -> np.ndarray:
        a = self.rng.uniform(-1, 1, size=(self.n, self.segment, C.NUM_JOINTS))
        return np.repeat(C.DEFAULT_JOINT_POS + C.ACTION_SCALE * a, self.dec, axis=1)  # held per substep

    def time(self, steps: int) -> float:
        elapsed, done = 0.0, 0
        while done < steps:
            init, ctrl = self._start_states(), self._controls()
            t0 = time.perf_counter()
            self.runner.rollout(self.models, self.datas, init, ctrl)
            elapsed += time.perf_counter() - t0
            done += self.segment
        return self.n * done / elapsed

    def _time_control_steps(self, steps: int, call) -> float:
        """Segments from fresh start states (the env's worlds hold them after its reset) with the
        ceiling's controls, ``call(state, chunk)`` once per control step on the (N, decimation, 29)
        chunk; only the calls are timed. Env-steps/s."""
        elapsed, done = 0.0, 0
        while done < steps:
            state, ctrl = self._start_states(), self._controls()
            chunks = [np.ascontiguousarray(ctrl[:, k * self.dec : (k + 1) * self.dec]) for k in range(self.segment)]
            for chunk in chunks:
                t0 = time.perf_counter()
                call(state, chunk)
                elapsed += time.perf_counter() - t0
            done += self.segment
        return self.n * done / elapsed

    def time_per_step(self, steps: int) -> float:
        """The same worlds, start states and controls, but one ``mujoco.rollout`` call per control
        step (``decimation`` substeps, ``skip_checks`` into preallocated buffers, as the env
        calls it): the most an env that steps once per control step can keep. Env-steps/s."""
        state_out = np.empty((self.n, self.dec, self.env.physics.state.shape[1]))
        sens_out = np.empty((self.n, self.dec, self.env.model.nsensordata))

        def call(state, chunk):
            self.runner.rollout(
                self.models,
                self.datas,
                state,
                chunk,
                nstep=self.dec,
                skip_checks=True,
                state=state_out,
                sensordata=sens_out,
            )
            state[:] = state_out[:, -1]

        return self._time_control_steps(steps, call)

    def time_physics_call(self, steps: int) -> float:
        """The same worlds, start states and controls through the env's own physics call, as its
        ``_step`` makes it: ``physics.step`` (native ``step_worlds`` or ``mujoco.rollout``) and the
        kinematics of the new states (in that call, or ``_read_robot``). Env-steps/s; what the
        env would reach with no other code per step."""
        env, physics = self.env, self.env.physics
        imu = env.fused.imu_offset if env.fused is not None else None

        def call(state, chunk):  # the env's physics holds the start state after _start_states' reset
            if physics.step(chunk, self.dec, imu_offset=imu) is None:
                env._read_robot()

        rate = self._time_control_steps(steps, call)
        env.reset()  # the env's worlds hold its own states again
        return rate

    def close(self) -> None:
        self.runner.close()


class _CollectionTimer:
    """A training stage's collection, built as the training loop builds it (CPU preset, single
    collector), without the update: ``"teacher"`` = env + ``HistoryWindow`` + the sampling Mamba
    actor; ``"student"`` = env + noisy/masked/clean windows + the student + the frozen teacher
    relabelling every step (DAgger). Policies are freshly initialised: the cost of a forward pass
    does not depend on the weights. ``time(batches)``: env-steps/s over that many batches."""

    def __init__(self, stage: str, num_envs: int, motion: str, seed: int = 0):
        import functools

        from robodreamer.collectors.distributed import make_collector
        from robodreamer.modules import make_ppo_collection_actor
        from robodreamer.training.config import preset
        from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
        from robodreamer.training.teacher import make_teacher_env

        torch.manual_seed(seed)
        tcfg = preset("teacher", "cpu", clip=motion, num_envs=num_envs, collector="single", wandb="disabled", seed=seed)
        collector_class = None  # torchrl's Collector
        if stage == "teacher":
            cfg, make_env = tcfg, make_teacher_env
            policy = make_ppo_collection_actor(make_teacher_policy(tcfg), in_keys=teacher_in_keys())
        else:
            from robodreamer.collectors.storage import DaggerCollector
            from robodreamer.training.policies import make_student_policy
            from robodreamer.training.student import make_dagger_collection_policy, make_student_env

            collector_class = DaggerCollector
            cfg = preset(
                "student", "cpu", clip=motion, num_envs=num_envs, collector="single", wandb="disabled", seed=seed
            )
            make_env = functools.partial(make_student_env, teacher_history=tcfg.history)
            teacher = make_teacher_policy(tcfg).eval().requires_grad_(False)
            policy = make_dagger_collection_policy(make_student_policy(cfg), teacher, beta=cfg.beta0)
        self.collector, self.env = make_collector(
            cfg, make_env, policy, env=make_env(cfg), collector_class=collector_class
        )
        self.threads = cfg.collect_threads  # the torch intra-op threads the training loop collects with
        self._it = iter(self.collector)
        self._next()  # warm-up (first forward passes, kernel self-test)

    def _next(self):
        with torch_threads(self.threads):
            return next(self._it)

    def time(self, batches: int) -> float:
        frames, t0 = 0, time.perf_counter()
        for _ in range(batches):
            frames += self._next().numel()
        return frames / (time.perf_counter() - t0)

    def close(self) -> None:
        self.collector.shutdown()
        self.env.close()


def measure_env(
    num_envs: int, steps: int, motion: str, repeats: int, seed: int = 0
) -> tuple[list[float], object, float]:
    """``repeats`` timed random-action rollouts of the full env: (rates, the env, its mean episode length)."""
    timer = _EnvTimer(num_envs, motion, seed)
    rates = [timer.time(steps) for _ in range(repeats)]
    return rates, timer.env, timer.mean_episode_steps


def measure_paired(num_envs: int, steps: int, motion: str, rounds: int, collection_batches: int = 0) -> dict:
    """``rounds`` rounds, each timing the env, then the ceiling, then (``collection_batches`` > 0)
    the teacher's and the student's collection, one after the other: every ratio is taken within
    a round (a slow spell of a shared machine hits both sides of it) and the median over rounds is
    reported. The ceiling's segment is the env's mean episode in the first round."""
    env_t = _EnvTimer(num_envs, motion)
    colls = (
        {stage: _CollectionTimer(stage, num_envs, motion) for stage in ("teacher", "student")}
        if collection_batches > 0
        else {}
    )
    ceil_t, floor_t, rows = None, None, []
    for _ in range(rounds):
        row = {"env": env_t.time(steps)}
        row["physics_in_env"] = env_t.physics_rate
        if ceil_t is None:
            ceil_t = _CeilingTimer(env_t.env, min(int(round(env_t.mean_episode_steps)), steps))
            floor_t = _FloorTimer(env_t.env, env_t.mean_episode_steps)
        row["ceiling"] = ceil_t.time(steps)
        row["per_step_ceiling"] = ceil_t.time_per_step(steps)
        row["physics_call"] = ceil_t.time_physics_call(steps)
        row["framework_floor"] = floor_t.time(steps)
        for stage, timer in colls.items():
            row[stage] = timer.time(collection_batches)
        rows.append(row)
    for timer in colls.values():
        timer.close()
    ceil_t.close()
    floor_t.env.close()
    threads, env_torch_threads = env_t.env.physics.num_threads, env_t.env.cfg.torch_threads
    from robodreamer.envs.fused import fused_status
    from robodreamer.envs.physics import native_step_status

    env_terms = "fused kernel" if env_t.env.fused is not None else f"PyTorch terms ({fused_status()})"
    env_physics = (
        "native step_worlds"
        if getattr(env_t.env.physics, "native", False)
        else f"mujoco.rollout ({native_step_status()})"
    )
    collect_threads = next(iter(colls.values())).threads if colls else None
    env_t.env.close()

    def median(values):
        return float(np.median(values))

    env_all = [r["env"] for r in rows]
    ceil_all = [r["ceiling"] for r in rows]
    env_rate, ceil_rate = median(env_all), median(ceil_all)
    ratio_all = [e / c for e, c in zip(env_all, ceil_all)]
    rec = {
        "num_envs": num_envs,
        "steps": steps,
        "threads": threads,
        "env_torch_threads": env_torch_threads,
        "collect_threads": collect_threads,
        "env_terms": env_terms,
        "env_physics": env_physics,
        "env_steps_per_s": env_rate,
        "ceiling_steps_per_s": ceil_rate,
        "ratio": median(ratio_all),
        "env_us_per_env_step": 1e6 / env_rate,
        "ceiling_us_per_env_step": 1e6 / ceil_rate,
        "overhead_us_per_env_step": 1e6 / env_rate - 1e6 / ceil_rate,
        "mean_episode_steps_random_actions": env_t.mean_episode_steps,
        "env_steps_per_s_all": env_all,
        "ceiling_steps_per_s_all": ceil_all,
        "ratio_all": ratio_all,
    }

    def reference(name):
        """A reference timed in the same rounds: its rate, its share of the ceiling
        (``{name}_share``) and env / it (``ratio_to_{name}``), per round and as medians."""
        rates = [r[name] for r in rows]
        rec[f"{name}_steps_per_s"], rec[f"{name}_steps_per_s_all"] = median(rates), rates
        rec[f"{name}_share_all"] = [p / c for p, c in zip(rates, ceil_all)]
        rec[f"{name}_share"] = median(rec[f"{name}_share_all"])
        rec[f"ratio_to_{name}_all"] = [e / p for e, p in zip(env_all, rates)]
        rec[f"ratio_to_{name}"] = median(rec[f"ratio_to_{name}_all"])
        return rates

    # the second reference: one physics call per control step, as the env must make (the ceiling
    # above rolls whole segments per call); env / it is the share our own code leaves
    reference("per_step_ceiling")
    # the third: the env's own physics call (native or rollout) with the kinematics; env / it is
    # the share the rest of our code (RSI, terms, TorchRL) leaves
    call_all = reference("physics_call")
    # the same physics call timed inside the env's own rollouts (the env's states, after its Python
    # work between calls): env / it is the share of the env's step spent in physics, and its share of
    # the ceiling bounds the env's ratio from above whatever the rest costs
    reference("physics_in_env")
    # the fourth: TorchRL's own cost per step around an env that computes nothing; with the physics
    # call it bounds the ratio any env of this shape can reach here (docs/experiment_log.md, "2026-12-23, commit cd5826e")
    floor_all = [r["framework_floor"] for r in rows]
    rec["framework_floor_steps_per_s"], rec["framework_floor_steps_per_s_all"] = median(floor_all), floor_all
    rec["framework_floor_us_per_env_step"] = 1e6 / rec["framework_floor_steps_per_s"]
    rec["ratio_bound_all"] = [1.0 / (c * (1.0 / p + 1.0 / f)) for c, p, f in zip(ceil_all, call_all, floor_all)]
    rec["ratio_bound"] = median(rec["ratio_bound_all"])
    for stage in colls:
        prefix = "collection" if stage == "teacher" else "student_collection"
        coll_all = [r[stage] for r in rows]
        rec[f"{prefix}_steps_per_s"] = median(coll_all)
        rec[f"{prefix}_steps_per_s_all"] = coll_all
        rec[f"{prefix}_ratio_all"] = [c / e for c, e in zip(coll_all, env_all)]
        rec[f"{prefix}_ratio"] = median(rec[f"{prefix}_ratio_all"])
    return rec


def run(
    num_envs: int = 64,
    steps: int = 200,
    repeats: int = 3,
    motion: str | None = None,
    json_path: str | None = None,
    scaling: tuple[int, ...] = (16, 64, 256, 1024),
    collection_batches: int = 8,
) -> dict:
    """Measure and print; returns the record written to ``json_path``.

    ``num_envs`` is the headline width (env, ceiling and both collections, in ``repeats``
    paired rounds: :func:`measure_paired`); ``scaling`` adds env and ceiling at other widths
    (each with ``max(20, steps * 64 // N)`` control steps, so every width costs about the same
    time); ``()`` / ``collection_batches=0`` skip those parts.
    """
    from robodreamer.motion import DEFAULT_CLIP

    if repeats < 1 or steps < 1 or num_envs < 1 or collection_batches < 0:
        raise ValueError(
            f"benchmark env needs num_envs, steps and repeats >= 1 and collection_batches >= 0, "
            f"got {num_envs}, {steps}, {repeats}, {collection_batches}"
        )
    motion = motion or DEFAULT_CLIP
    load_before = loadavg(1)

    def rounded(values):
        return [round(v) for v in values]

    head = measure_paired(num_envs, steps, motion, repeats, collection_batches)
    rec = {"steps": steps, "repeats": repeats, "motion": motion, "torch_threads": torch.get_num_threads(), **head}
    print(
        f"G1TrackingEnv, {num_envs} envs, {repeats} paired rounds (env {steps} control steps, ceiling, "
        f"{collection_batches} batches of each collection), motion '{motion}', "
        f"{head['threads']} physics threads, torch threads: {head['env_torch_threads']} in the env, "
        f"{head['collect_threads']} in the collections, {torch.get_num_threads()} in the process; env terms: "
        f"{head['env_terms']}; env physics: {head['env_physics']}; medians over rounds, per round in brackets"
    )
    print(
        f"  full env (obs, rewards, terminations, DR, pushes): {head['env_steps_per_s']:10.0f} env-steps/s   "
        f"{rounded(head['env_steps_per_s_all'])}"
    )
    print(
        f"  physics ceiling (mujoco.rollout, all cores)      : {head['ceiling_steps_per_s']:10.0f} env-steps/s  "
        f" {rounded(head['ceiling_steps_per_s_all'])}"
    )
    print(
        f"  (ceiling rolled in segments of {int(round(head['mean_episode_steps_random_actions']))} control "
        "steps = the env's mean episode under random actions)"
    )
    print(
        f"  ratio env / ceiling                              : {head['ratio']:10.2f}   (target >= 0.8)   "
        f"{[round(r, 2) for r in head['ratio_all']]}"
    )
    print(
        f"  per-step ceiling (one rollout call per control step): {head['per_step_ceiling_steps_per_s']:7.0f} env-steps/s, "
        f"{head['per_step_ceiling_share']:.2f} of the ceiling   {[round(r, 2) for r in head['per_step_ceiling_share_all']]}"
    )
    print(
        f"  ratio env / per-step ceiling (our code's share)  : {head['ratio_to_per_step_ceiling']:10.2f}   "
        f"{[round(r, 2) for r in head['ratio_to_per_step_ceiling_all']]}"
    )
    print(
        f"  env's physics call + kinematics ({head['env_physics'].split(' (')[0]}): {head['physics_call_steps_per_s']:7.0f} "
        f"env-steps/s, {head['physics_call_share']:.2f} of the ceiling   {[round(r, 2) for r in head['physics_call_share_all']]}"
    )
    print(
        f"  ratio env / that call (the rest of our code's share): {head['ratio_to_physics_call']:7.2f}   "
        f"{[round(r, 2) for r in head['ratio_to_physics_call_all']]}"
    )
    print(
        f"  the same call timed inside the env's rollouts     : {head['physics_in_env_steps_per_s']:10.0f} env-steps/s, "
        f"{head['physics_in_env_share']:.2f} of the ceiling (the env's ratio cannot exceed it)   "
        f"{[round(r, 2) for r in head['physics_in_env_share_all']]}"
    )
    print(
        f"  share of the env's step spent in that call       : {head['ratio_to_physics_in_env']:10.2f}   "
        f"{[round(r, 2) for r in head['ratio_to_physics_in_env_all']]}"
    )
    print(
        f"  TorchRL floor (env.rollout of an env with these specs that computes nothing): "
        f"{head['framework_floor_us_per_env_step']:.1f} us per env-step"
    )
    print(
        f"  ratio bound (the physics call + that floor, nothing else): {head['ratio_bound']:6.2f}   "
        f"{[round(r, 2) for r in head['ratio_bound_all']]}"
    )
    for prefix, what in (
        ("collection", "teacher collection (env + window + Mamba actor)"),
        ("student_collection", "student DAgger collection (+ frozen teacher)"),
    ):
        if f"{prefix}_ratio" in head:
            print(
                f"  {what:49s}: {head[f'{prefix}_steps_per_s']:10.0f} env-steps/s   ratio to the env "
                f"{head[f'{prefix}_ratio']:.2f} (target >= 0.7)   {[round(r, 2) for r in head[f'{prefix}_ratio_all']]}"
            )
    rec["scaling"] = []
    for n in scaling:
        row = head if n == num_envs else measure_paired(n, max(20, steps * 64 // n), motion, repeats)
        rec["scaling"].append({k: v for k, v in row.items() if not k.endswith("_all") and "collection" not in k})
    if rec["scaling"]:
        print(
            "  width | env steps/s | ceiling steps/s | ratio | per-step ceiling share | env / per-step ceiling |"
            " physics call share | env / physics call | physics in env share | ratio bound | us per env-step: "
            "env / ceiling / overhead / TorchRL floor"
        )
        for r in rec["scaling"]:
            print(
                f"  {r['num_envs']:5d} | {r['env_steps_per_s']:11.0f} | {r['ceiling_steps_per_s']:15.0f} | {r['ratio']:5.2f} |"
                f" {r['per_step_ceiling_share']:22.2f} | {r['ratio_to_per_step_ceiling']:22.2f} |"
                f" {r['physics_call_share']:18.2f} | {r['ratio_to_physics_call']:18.2f} |"
                f" {r['physics_in_env_share']:20.2f} | {r['ratio_bound']:11.2f} |"
                f" {r['env_us_per_env_step']:7.1f} / {r['ceiling_us_per_env_step']:7.1f} / {r['overhead_us_per_env_step']:7.1f}"
                f" / {r['framework_floor_us_per_env_step']:7.1f}"
            )
    rec["loadavg_before"], rec["loadavg_after"] = load_before, loadavg(1)
    print(f"  loadavg before/after: {load_before} / {rec['loadavg_after']}")
    return write_record(rec, json_path)
