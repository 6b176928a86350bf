"""What both training stages share: the env config a stage runs with, the iteration loop and
its logged figures, budget progress, policy averaging and the optimiser.

- :func:`make_env_config`: the ``G1TrackingConfig`` of a stage config (``StageConfig``: a
  ``TeacherConfig`` or a ``StudentConfig``), for training or evaluation;
- :func:`run_stage_loop`: collect -> update -> log -> save, until the budget is spent, with
  :func:`batch_statistics`, :func:`env_statistics` and :func:`stage_summary` for its rows and
  its summary; :func:`budget_progress`: the share of the budget spent (curricula, schedules);
- :class:`PolicyAverage`: the exponential average of a policy that a stage may deploy;
- :func:`make_adam`: the Adam both stages step.

The stages themselves are ``robodreamer.training.teacher`` and ``robodreamer.training.student``;
the teacher's curricula are ``robodreamer.training.curricula``.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import torch

from robodreamer import keys
from robodreamer.training.checkpoint import load_module_state
from robodreamer.training.config import StageConfig, StudentConfig, TeacherConfig, env_steps_per_iteration
from robodreamer.utils.threads import torch_threads


def make_env_config(stage: StageConfig, num_envs: int, seed: int, *, noise: bool = False, evaluation: bool = False):
    """The G1TrackingConfig a training stage (or its evaluation) runs with: ``num_envs`` envs
    seeded ``seed``, observation noise when ``noise``, and the simulation and task options of
    ``stage``. With ``evaluation`` the task keeps the evaluation's starts (frame 0, no
    perturbation) and every termination: the stage's start and termination options (reset
    noise, end-effector termination, start sampling, first-frame starts, random first time-out,
    drift termination) are training-only."""
    from robodreamer.envs import G1TrackingConfig
    from robodreamer.envs.mdp.events import ActionDelayConfig

    make = G1TrackingConfig.evaluation if evaluation else G1TrackingConfig
    cfg = make(num_envs=num_envs, seed=seed)
    cfg.observation_noise = noise
    cfg.num_threads = stage.num_threads
    cfg.physics_backend = stage.physics_backend
    cfg.warp_device = stage.warp_device
    cfg.events.action_delay = ActionDelayConfig(*stage.action_delay_substeps)  # validates
    cfg.__post_init__()  # validates the backend name
    if not stage.domain_randomization:
        cfg.events.domain_randomization.enabled = False
    if not stage.pushes:
        cfg.events.push.enabled = False
    if not evaluation:  # evaluation keeps its own starts (frame 0, no perturbation) and every termination
        cfg.events.reset_noise.enabled = stage.reset_noise
        cfg.terminations.end_effector = stage.end_effector_termination
        cfg.sampling.mode = stage.start_sampling
        cfg.sampling.first_frame_prob = stage.first_frame_prob
        cfg.terminations.random_first_time_out = stage.random_first_time_out
        cfg.terminations.anchor_xy_threshold = stage.anchor_xy_termination
        cfg.terminations.__post_init__()  # validates the threshold
    return cfg


def batch_statistics(batch) -> dict[str, float]:
    """Reward, episode and tracking figures of one collected batch [N, T]."""
    from robodreamer.envs import metric_columns, reward_term_columns
    from robodreamer.envs.mdp.terminations import TERMINATION_TERMS

    nxt = batch.get("next")
    done = nxt.get(keys.DONE).squeeze(-1)
    out = {"reward": float(nxt.get(keys.REWARD).mean())}
    metrics = metric_columns(nxt)
    if done.any():
        out["episode_length"] = float(nxt.get("step_count").squeeze(-1)[done].float().mean())
        out["fall_rate"] = float(nxt.get(keys.TERMINATED).squeeze(-1)[done].float().mean())
        for term in TERMINATION_TERMS:  # share of the ended episodes each term ended
            out[f"ended_by/{term}"] = float(metrics[f"fail_{term}"].squeeze(-1)[done].mean())
    for name in ("mpkpe", "mpjpe", "vel", "yaw_vel"):
        out[f"metrics/{name}"] = float(metrics[name].mean())
    out["metrics/diverged"] = float(metrics["diverged"].sum())
    for name, term in reward_term_columns(nxt).items():
        out[f"reward_terms/{name}"] = float(term.mean())
    return out


def stage_summary(
    rows: list[dict], iterations: int, env_steps: int, elapsed: float, update_precision: str = "float32"
) -> dict:
    """Iterations, env steps, wall-clock, the collection / update split of a training stage and
    the precision its update ran in."""
    collect = sum(r.get("collect_s", 0.0) for r in rows)
    return {
        "iterations": iterations,
        "env_steps": env_steps,
        "wall_clock_s": elapsed,
        "collect_s": collect,
        "update_s": sum(r.get("update_s", 0.0) for r in rows),
        "env_steps_per_s_collection": env_steps / max(collect, 1e-9),
        "update_precision": update_precision,
    }


def run_stage_loop(
    cfg, name: str, collector, env, logger, update, save_latest, start_it: int, env_steps: int, elapsed0: float
) -> tuple[int, int, float]:
    """The iteration loop both stages run, from ``start_it`` to ``cfg.iterations``.

    Each batch is collected with ``cfg.collect_threads`` torch intra-op threads. Per batch:
    ``update(batch, it)`` (``it`` = the iteration being completed; it updates the
    modules, syncs the collector's weights and returns the stats to log), then one logged row
    (batch statistics, the stats, env steps, collection / update time and rates) and
    ``save_latest(it, env_steps, elapsed)`` every ``cfg.save_every`` iterations and at the end.
    Stops at ``cfg.iterations``, at ``cfg.max_env_steps`` env steps, or after ``cfg.max_minutes``
    of wall clock (resumed time included). Shuts the collector, the logger and ``env`` (when not None) down.

    Returns ``(iterations done, env steps, elapsed seconds)``.
    """
    t_start = t_collect = time.time()
    it = start_it
    budget_left = it < cfg.iterations and (cfg.max_env_steps is None or env_steps < cfg.max_env_steps)
    batches = iter(collector) if budget_left else iter(())
    try:
        while True:
            with torch_threads(cfg.collect_threads):  # the update below runs at the process's count
                batch = next(batches, None)
            if batch is None:
                break
            collect_s = time.time() - t_collect
            frames = batch.numel()  # num_envs x steps_per_env (multiasync: one worker's share)
            t_update = time.time()
            stats = update(batch, it + 1)
            update_s = time.time() - t_update - stats.get("eval_s", 0.0)  # a periodic evaluation is not update time
            it += 1
            env_steps += frames
            row = batch_statistics(batch)
            row.update(stats)
            row.update(
                {
                    "env_steps": env_steps,
                    "collect_s": collect_s,
                    "update_s": update_s,
                    "steps_per_s": frames / max(collect_s + update_s, 1e-9),
                    "collect_steps_per_s": frames / max(collect_s, 1e-9),
                }
            )
            logger.log(it, row)
            elapsed = elapsed0 + time.time() - t_start
            out_of_time = cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes
            if it % cfg.save_every == 0:
                save_latest(it, env_steps, elapsed)
            steps_spent = cfg.max_env_steps is not None and env_steps >= cfg.max_env_steps
            if out_of_time:
                what = "guard" if cfg.max_env_steps is not None else "budget"
                print(
                    f"[{name}] wall-clock {what} of {cfg.max_minutes} min reached at iteration {it} "
                    f"({env_steps} env steps)",
                    flush=True,
                )
            elif steps_spent:
                print(
                    f"[{name}] env-step budget of {cfg.max_env_steps} reached at iteration {it} "
                    f"({elapsed / 60:.1f} min)",
                    flush=True,
                )
            if out_of_time or steps_spent or it >= cfg.iterations:
                break
            t_collect = time.time()
    finally:
        collector.shutdown()
        logger.close()
        if env is not None:
            env.close()
    elapsed = elapsed0 + time.time() - t_start
    save_latest(it, env_steps, elapsed)
    return it, env_steps, elapsed


def budget_progress(cfg: TeacherConfig | StudentConfig, it: int, elapsed_s: float) -> float:
    """The fraction of the stage's budget spent: the larger of ``it / iterations`` and
    ``elapsed_s / max_minutes`` (the latter only when ``max_minutes`` is set), or with
    ``max_env_steps`` set the larger of ``it / iterations`` and the env steps of ``it``
    iterations (``env_steps_per_iteration``) over ``max_env_steps`` (``max_minutes`` then only
    guards the run)."""
    frac = it / cfg.iterations
    if cfg.max_env_steps is not None:
        return max(frac, it * env_steps_per_iteration(cfg) / cfg.max_env_steps)
    if cfg.max_minutes is not None:
        frac = max(frac, elapsed_s / (60.0 * cfg.max_minutes))
    return frac


def env_statistics(env) -> dict[str, float]:
    """The adaptive sampler's statistics (empty without an env here): bin entropy and top-1
    probability; with several clips the clip-draw entropy and, per clip, ``sampling/clip_mass/<name>``
    and ``sampling/clip_fail_rate/<name>``."""
    base = getattr(env, "base_env", env)
    sampler = getattr(base, "sampler", None)
    if sampler is None or sampler.cfg.mode != "adaptive":
        return {}
    return {f"sampling/{k}": v for k, v in sampler.stats().items()}


class PolicyAverage:
    """An exponential moving average of a policy's parameters (Polyak averaging).

    ``update(policy)`` moves every parameter of ``average`` (a frozen copy of the policy)
    towards the policy's: ``avg <- decay * avg + (1 - decay) * param``, and copies the
    buffers (the observation normaliser's statistics) as they are. With ``decay`` d the
    average spans about ``1 / (1 - d)`` iterations, which smooths the iterate-to-iterate
    wander of a PPO policy trained on small batches (docs/experiment_log.md, "2026-12-15, commit 47655a3").
    """

    def __init__(self, policy: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"PolicyAverage decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.average = copy.deepcopy(policy).requires_grad_(False)

    @torch.no_grad()
    def update(self, policy: torch.nn.Module) -> None:
        for avg, param in zip(self.average.parameters(), policy.parameters(), strict=True):
            avg.lerp_(param.detach(), 1.0 - self.decay)
        for avg, buf in zip(self.average.buffers(), policy.buffers(), strict=True):
            avg.copy_(buf)

    @torch.no_grad()
    def reset(self, policy: torch.nn.Module) -> None:
        """Restart the average at ``policy``."""
        self.average.load_state_dict(policy.state_dict())

    def resume(self, payload: dict, path: str | Path, policy: torch.nn.Module) -> None:
        """Restore the average from a loaded ``latest.pt`` payload (its ``policy_average``
        module); a checkpoint without one (averaging turned on when resumed) restarts it at
        the resumed ``policy``."""
        if "policy_average" in payload["modules"]:
            load_module_state(self.average, payload, "policy_average", path)
        else:
            self.reset(policy)


def make_adam(params, **kwargs) -> torch.optim.Adam:
    """Adam with the fused (one kernel for every tensor) step where torch has one for the
    parameters' device, else torch's default; the same update either way. A few per cent of
    the CPU update time (docs/experiment_log.md, "2026-12-15, commit 92a6e04")."""
    params = [{**g, "params": list(g["params"])} if isinstance(g, dict) else g for g in params]
    tensors = [q for g in params for q in (g["params"] if isinstance(g, dict) else [g])]
    fused = bool(tensors) and all(q.is_floating_point() and q.device.type in ("cpu", "cuda") for q in tensors)
    return torch.optim.Adam(params, fused=fused or None, **kwargs)
