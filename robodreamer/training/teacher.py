"""Stage I: train the teacher with PPO + next-observation consistency (method.md §4).

The teacher reads a clean window of ``history`` tokens, each the 154-d policy observation
concatenated with the 286-d privileged observation (``"teacher_obs"``), built by a
:class:`~robodreamer.envs.transforms.HistoryWindow` on the env. The critic is an MLP on the
current privileged + policy observation. One iteration: collect ``num_envs × steps_per_env``
transitions with TorchRL's ``Collector`` -> GAE on the unflattened batch -> ``epochs`` ×
``minibatches`` PPO updates (clipped surrogate + value + entropy + λ·consistency) -> the
KL-adaptive learning rate -> fold the batch into the observation normalisers (after the
update, so stored and recomputed log-probs always use the same statistics) -> sync the
collector's weights.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, StepCounter, TransformedEnv

from robodreamer import keys
from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import TeacherConfig
from robodreamer.training.logger import RunLogger
from robodreamer.utils.threads import torch_threads

TEACHER_OBS_DIM = 154 + 286


def make_env_config(clip_cfg, num_envs: int, seed: int, *, noise: bool = False, evaluation: bool = False):
    """The G1TrackingConfig a training stage (or evaluation) runs with."""
    from robodreamer.envs import G1TrackingConfig

    cfg = G1TrackingConfig.evaluation(num_envs=num_envs, seed=seed) if evaluation else G1TrackingConfig(num_envs=num_envs, seed=seed)
    cfg.observation_noise = noise
    cfg.num_threads = getattr(clip_cfg, "num_threads", None)
    cfg.physics_backend = getattr(clip_cfg, "physics_backend", "mujoco")
    cfg.warp_device = getattr(clip_cfg, "warp_device", "cpu")
    from robodreamer.envs.mdp.events import ActionDelayConfig

    cfg.events.action_delay = ActionDelayConfig(*getattr(clip_cfg, "action_delay_substeps", (0, 0)))  # validates
    cfg.__post_init__()  # validates the backend name
    if not getattr(clip_cfg, "domain_randomization", True) or (not evaluation and getattr(clip_cfg, "dr_start", 0.0) >= 1.0):
        cfg.events.domain_randomization.enabled = False
    if not getattr(clip_cfg, "pushes", True):
        cfg.events.push.enabled = False
    if not evaluation:  # evaluation keeps its own starts (frame 0, no perturbation) and every termination
        easy = getattr(clip_cfg, "easy_fraction", 0.0) >= 1.0  # easy starts for the whole budget
        cfg.events.reset_noise.enabled = getattr(clip_cfg, "reset_noise", True) and not easy
        cfg.terminations.end_effector = getattr(clip_cfg, "end_effector_termination", True) and not easy
        cfg.sampling.mode = getattr(clip_cfg, "start_sampling", "adaptive")
        cfg.sampling.first_frame_prob = getattr(clip_cfg, "first_frame_prob", 0.0)
        cfg.terminations.random_first_time_out = getattr(clip_cfg, "random_first_time_out", False)
        cfg.terminations.anchor_xy_threshold = getattr(clip_cfg, "anchor_xy_termination", None)
        cfg.terminations.__post_init__()  # validates the threshold
    return cfg


def make_teacher_env(cfg: TeacherConfig, num_envs: int | None = None, seed: int | None = None, evaluation: bool = False):
    from robodreamer.envs import G1TrackingEnv
    from robodreamer.envs.transforms import HistoryWindow

    env_cfg = make_env_config(cfg, num_envs or cfg.num_envs, cfg.seed if seed is None else seed, evaluation=evaluation)
    base = G1TrackingEnv(env_cfg, cfg.clip)
    return TransformedEnv(base, Compose(HistoryWindow(keys.TEACHER_OBS, keys.TEACHER_WINDOW, cfg.history), StepCounter()))


def make_teacher_policy(cfg: TeacherConfig):
    from robodreamer.modules import TemporalPolicy
    from robodreamer.training.config import backbone_kwargs

    return TemporalPolicy(TEACHER_OBS_DIM, backbone=cfg.backbone, role="teacher", window=cfg.history,
                          d_model=getattr(cfg, "d_model", None), init_log_std=cfg.init_log_std,
                          backbone_kwargs=backbone_kwargs(cfg), reference_action=cfg.reference_action)


def teacher_in_keys() -> list:
    return [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID]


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


def stage_summary(rows: list[dict], iterations: int, env_steps: int, elapsed: float) -> dict:
    """Iterations, env steps, wall-clock and the collection / update split of a training stage."""
    collect = sum(r.get("collect_s", 0.0) for r in rows)
    return {
        "iterations": iterations,
        "env_steps": env_steps,
        "wall_clock_s": elapsed,
        "collect_s": collect,
        "update_s": sum(r.get("update_s", 0.0) for r in rows),
        "env_steps_per_s_collection": env_steps / max(collect, 1e-9),
    }


def run_stage_loop(cfg, name: str, collector, env, logger, update, save_latest, start_it: int, env_steps: int,
                   elapsed0: float) -> tuple[int, int, float]:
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
            row.update({"env_steps": env_steps, "collect_s": collect_s, "update_s": update_s,
                        "steps_per_s": frames / max(collect_s + update_s, 1e-9),
                        "collect_steps_per_s": frames / max(collect_s, 1e-9)})
            logger.log(it, row)
            elapsed = elapsed0 + time.time() - t_start
            out_of_time = cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes
            if it % cfg.save_every == 0:
                save_latest(it, env_steps, elapsed)
            steps_spent = cfg.max_env_steps is not None and env_steps >= cfg.max_env_steps
            if out_of_time:
                what = "guard" if cfg.max_env_steps is not None else "budget"
                print(f"[{name}] wall-clock {what} of {cfg.max_minutes} min reached at iteration {it} "
                      f"({env_steps} env steps)", flush=True)
            elif steps_spent:
                print(f"[{name}] env-step budget of {cfg.max_env_steps} reached at iteration {it} "
                      f"({elapsed / 60:.1f} min)", flush=True)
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


def init_action_mean(policy, init_action: str) -> None:
    """Set the action head's bias: 0 ("zero") or the gravity-compensating standing action
    ("gravity", :func:`robodreamer.assets.statics.gravity_compensation_action`). The head's
    weights start at 1 % of their default scale, so the initial mean is close to the bias."""
    if init_action == "zero":
        return
    if init_action != "gravity":
        raise ValueError(f"init_action must be 'zero' or 'gravity', got {init_action!r}")
    from robodreamer.assets.statics import gravity_compensation_action

    with torch.no_grad():
        policy.action_head.bias.copy_(torch.as_tensor(gravity_compensation_action(), dtype=policy.action_head.bias.dtype))


def budget_progress(cfg: TeacherConfig, it: int, elapsed_s: float) -> float:
    """The fraction of the stage's budget spent: the larger of ``it / iterations`` and
    ``elapsed_s / max_minutes`` (the latter only when ``max_minutes`` is set), or with
    ``max_env_steps`` set the larger of ``it / iterations`` and the env steps of ``it``
    iterations over ``max_env_steps`` (``max_minutes`` then only guards the run)."""
    frac = it / cfg.iterations
    if cfg.max_env_steps is not None:
        return max(frac, it * cfg.num_envs * cfg.steps_per_env / cfg.max_env_steps)
    if cfg.max_minutes is not None:
        frac = max(frac, elapsed_s / (60.0 * cfg.max_minutes))
    return frac


class EasyStartCurriculum:
    """Easy starts for the first ``cfg.easy_fraction`` of the budget, then the configured task.

    While easy, the training env writes the reference state at reset without perturbation and
    only the anchor height / orientation terms end an episode (perf_anchors §6.1: with the
    paper's starts an untrained policy falls before it learns anything). Afterwards the env
    runs ``cfg.reset_noise`` / ``cfg.end_effector_termination`` (the paper's task by default),
    so the final policy has met the terminations and starts that evaluation applies. Progress
    is the larger of ``it / iterations`` and ``elapsed / max_minutes``. ``env`` is the
    training env of this process (None with multi-process collectors: no curriculum).
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.easy = cfg, None
        self.base = getattr(env, "base_env", env)

    def progress(self, it: int, elapsed_s: float) -> float:
        return budget_progress(self.cfg, it, elapsed_s)

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the env's task for the coming iteration; returns ``{"curriculum/easy": 0 or 1}``."""
        if self.base is None or self.cfg.easy_fraction <= 0:
            return {}
        easy = self.progress(it, elapsed_s) < self.cfg.easy_fraction
        if easy != self.easy:
            env_cfg = self.base.cfg
            env_cfg.events.reset_noise.enabled = False if easy else self.cfg.reset_noise
            env_cfg.terminations.end_effector = False if easy else self.cfg.end_effector_termination
            if self.easy is not None:
                print(f"[teacher] curriculum: easy starts end at iteration {it}; training on the configured task from now on")
            self.easy = easy
        return {"curriculum/easy": float(easy)}


class RandomizationCurriculum:
    """The nominal model for the first ``cfg.dr_start`` of the budget, then start-up domain
    randomisation (when ``cfg.domain_randomization``): new world parameters for every env at
    the switch (``G1TrackingEnv.set_domain_randomization``). Progress as in
    :class:`EasyStartCurriculum`. ``dr_start`` 0 and 1 never switch: ``make_env_config``
    builds those envs randomised / nominal. Measured in docs/training.md ("Which
    randomisation term holds the teacher back").
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.randomized = cfg, None
        self.base = getattr(env, "base_env", env)

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the env's worlds for the coming iteration; returns ``{"curriculum/dr": 0 or 1}``."""
        cfg = self.cfg
        if self.base is None or not 0 < cfg.dr_start < 1 or not cfg.domain_randomization:
            return {}
        on = budget_progress(cfg, it, elapsed_s) >= cfg.dr_start
        if on != self.randomized:
            self.base.set_domain_randomization(on)
            if on and self.randomized is not None:
                print(f"[teacher] curriculum: domain randomisation starts at iteration {it}")
            self.randomized = on
        return {"curriculum/dr": float(on)}


class ActionStdCurriculum:
    """The exploration std set to ``cfg.final_std`` once ``cfg.final_std_start`` of the budget
    is spent (progress as in :class:`EasyStartCurriculum`), once per run: every entry of the
    policy's ``log_std`` becomes ``log(final_std)``, and PPO learns it on from there.

    The CPU teacher's learned std stays near its initial 0.5 (0.47 after 530 iterations);
    setting it to 0.3 at the end of a main-job teacher took its clean evaluation from
    0.19-0.72 to 0.94-1.00 within 20-40 iterations (docs/experiment_log.md, "2026-12-15, commit 47655a3").
    ``applied`` is saved in ``latest.pt``, so a resumed run does not set it twice.
    """

    def __init__(self, cfg: TeacherConfig, policy, applied: bool = False):
        self.cfg, self.policy, self.applied = cfg, policy, applied

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the std if the switch point is reached; returns ``{"curriculum/final_std": 0 or 1}``."""
        cfg = self.cfg
        if cfg.final_std is None:
            return {}
        if not self.applied and budget_progress(cfg, it, elapsed_s) >= cfg.final_std_start:
            with torch.no_grad():
                self.policy.log_std.fill_(math.log(cfg.final_std))
            print(f"[teacher] curriculum: action std set to {cfg.final_std} at iteration {it}")
            self.applied = True
        return {"curriculum/final_std": float(self.applied)}


def env_statistics(env) -> dict[str, float]:
    """The adaptive sampler's statistics (empty without an env here): bin entropy and top-1
    probability; with several clips the clip-draw entropy and, per clip, ``sampling/clip_mass/<name>``
    and ``sampling/clip_fail_rate/<name>``."""
    base = getattr(env, "base_env", env)
    sampler = getattr(base, "sampler", None)
    if sampler is None or sampler.cfg.mode != "adaptive":
        return {}
    return {f"sampling/{k}": v for k, v in sampler.stats().items()}


def periodic_evaluation(cfg: TeacherConfig, policy) -> dict[str, float]:
    """A cheap clean evaluation of the current teacher: ``cfg.eval_episodes`` episodes from
    frame 0 with every termination (the main job's evaluation, fewer episodes). Restores the
    policy's training mode. Returns eval/{success_rate, episode_length, mpkpe_mm, ended_by_<term>}
    and eval_s."""
    from robodreamer.evaluation.protocols import EvalConfig, evaluate

    t0 = time.time()
    was_training = policy.training
    try:
        with torch.no_grad():
            stats = evaluate("teacher", policy, "clean", EvalConfig(clip=cfg.clip, num_envs=cfg.eval_episodes), history=cfg.history)
    finally:
        policy.train(was_training)
    r = stats.to_report()
    return {"eval/success_rate": r["success_rate"], "eval/episode_length": r["episode_length"],
            "eval/mpkpe_mm": r["mpkpe_mm"], "eval_s": time.time() - t0,
            **{f"eval/{k}": v for k, v in r.items() if k.startswith("ended_by_")}}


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
        from robodreamer.training.checkpoint import load_module_state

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


def make_teacher_optimizer(loss, critic, p):
    """Adam over the loss's parameters and the KL-adaptive rate of the actor.

    With ``p.critic_lr`` the critic's parameters get their own group at that fixed rate (the
    KL rule then adapts the actor's group only); otherwise one group shares the adapted rate.
    """
    from robodreamer.objectives import KLAdaptiveLR

    if p.critic_lr is None:
        optim = make_adam(loss.parameters(), lr=p.lr)
        return optim, KLAdaptiveLR(optim, desired_kl=p.desired_kl)
    critic_ids = {id(q) for q in critic.parameters()}
    actor_params = [q for q in loss.parameters() if id(q) not in critic_ids]
    critic_params = [q for q in loss.parameters() if id(q) in critic_ids]
    optim = make_adam([{"params": actor_params, "lr": p.lr}, {"params": critic_params, "lr": p.critic_lr}])
    return optim, KLAdaptiveLR(optim, desired_kl=p.desired_kl, groups=[0])


def train_teacher(cfg: TeacherConfig, run_dir: str | Path, resume: bool = False) -> dict:
    """Train a teacher; writes ``run_dir/{latest.pt, teacher.pt, metrics.jsonl, metrics.csv}``.

    Returns a summary dict (iterations, env steps, wall-clock, steps/s split into
    collection and update).
    """
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.modules import make_critic, make_ppo_actor, make_ppo_collection_actor
    from robodreamer.objectives import TeacherLoss, compute_advantages, ppo_update

    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    env = make_teacher_env(cfg) if cfg.collector == "single" else None  # other collectors: envs in the workers
    policy = make_teacher_policy(cfg)
    init_action_mean(policy, cfg.init_action)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    critic = make_critic()
    p = cfg.ppo
    loss = TeacherLoss(actor, critic, lambda_cons=p.lambda_cons, clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coeff,
                       critic_coeff=p.critic_coeff, gamma=p.gamma, lmbda=p.lmbda)
    loss.consistency.target_transform = lambda x: policy.obs_norm(x)  # Psi predicts normalised observations
    optim, schedule = make_teacher_optimizer(loss, critic, p)
    start_it, env_steps, elapsed0 = 0, 0, 0.0
    std_applied = False
    latest = run_dir / "latest.pt"
    modules = {"policy": policy, "critic": critic}
    average = PolicyAverage(policy, cfg.policy_average) if cfg.policy_average > 0 else None
    if resume and latest.is_file():
        payload = load_checkpoint(latest, modules=modules, optimizer=optim)
        start_it, env_steps = payload["step"], payload["extra"]["env_steps"]
        elapsed0 = payload["extra"].get("elapsed_s", 0.0)
        schedule.load_state_dict(payload["extra"]["lr_schedule"])
        std_applied = bool(payload["extra"].get("final_std_applied", False))
        if average is not None:
            average.resume(payload, latest, policy)
        print(f"[teacher] resumed from {latest} at iteration {start_it}")
    if average is not None:
        modules["policy_average"] = average.average
    deployed = policy if average is None else average.average  # what is evaluated and written to teacher.pt
    curriculum = EasyStartCurriculum(cfg, env)
    curriculum.update(start_it, elapsed0)
    dr_curriculum = RandomizationCurriculum(cfg, env)
    dr_curriculum.update(start_it, elapsed0)
    std_curriculum = ActionStdCurriculum(cfg, policy, applied=std_applied)
    std_curriculum.update(start_it, elapsed0)
    # the collection writes only what the loss reads back (the loss recomputes every head): the same
    # policy's last-slot actor, without the action sequence and the next-observation prediction
    collecting = make_ppo_collection_actor(policy, in_keys=teacher_in_keys())
    collector, env = make_collector(cfg, make_teacher_env, collecting, env=env)
    logger = RunLogger(run_dir, "teacher", cfg.wandb, dataclasses.asdict(cfg), total=cfg.iterations,
                       env_step_budget=cfg.max_env_steps,
                       print_keys=("reward", "episode_length", "metrics/mpkpe", "loss", "kl", "lr", "steps_per_s",
                               "eval/success_rate"), start_step=start_it)

    t_run = time.time()

    def update(batch, it):
        if it == 1 and p.normalizer_warmup:
            # the first batch only fills the normalisers: no update on raw (unnormalised) inputs
            stats = {"normalizer_warmup": 1.0}
        else:
            compute_advantages(loss, batch)
            stats = ppo_update(loss, optim, batch, p.epochs, p.minibatches, p.max_grad_norm, schedule, kl_adapt=p.kl_adapt)
        policy.update_normalizer(batch.get(keys.TEACHER_OBS))
        critic.module.update_normalizer(batch.get(keys.PRIVILEGED_OBS), batch.get(keys.POLICY_OBS))
        std_stats = std_curriculum.update(it, elapsed0 + time.time() - t_run)  # the std of the next batch
        collector.update_policy_weights_()
        if average is not None:
            average.update(policy)
        stats["action_std"] = float(policy.log_std.detach().exp().mean())
        stats.update(std_stats)
        if curriculum.easy is not None:
            stats["curriculum/easy"] = float(curriculum.easy)  # the task this batch was collected on
        if dr_curriculum.randomized is not None:
            stats["curriculum/dr"] = float(dr_curriculum.randomized)  # the worlds this batch was collected in
        curriculum.update(it, elapsed0 + time.time() - t_run)  # the task of the next batch
        dr_curriculum.update(it, elapsed0 + time.time() - t_run)
        stats.update(env_statistics(env))
        if cfg.eval_every and it % cfg.eval_every == 0:
            stats.update(periodic_evaluation(cfg, deployed))
        return stats

    def save_latest(it, env_steps, elapsed):
        save_checkpoint(latest, modules=modules, optimizer=optim, config=cfg, step=it,
                        extra={"env_steps": env_steps, "lr_schedule": schedule.state_dict(), "elapsed_s": elapsed,
                               "final_std_applied": std_curriculum.applied})

    it, env_steps, elapsed = run_stage_loop(cfg, "teacher", collector, env, logger, update, save_latest,
                                            start_it, env_steps, elapsed0)
    save_checkpoint(run_dir / "teacher.pt", modules={"policy": deployed}, optimizer=None, config=cfg, step=it,
                    extra={"env_steps": env_steps, "kind": "teacher"})
    return stage_summary(logger.rows, it, env_steps, elapsed)


def teacher_from_payload(payload: dict, path: str | Path):
    """The frozen teacher TemporalPolicy and its config from a loaded checkpoint payload."""
    from robodreamer.training.checkpoint import config_from_dict, load_module_state

    cfg = config_from_dict(TeacherConfig, payload["config"], path)
    policy = make_teacher_policy(cfg)
    load_module_state(policy, payload, "policy", path)
    policy.eval().requires_grad_(False)
    return policy, cfg


def load_teacher(path: str | Path):
    """The frozen teacher TemporalPolicy of a ``teacher.pt`` (or ``latest.pt``) checkpoint, and its
    config; loads with ``weights_only=True``."""
    from robodreamer.training.checkpoint import load_payload

    return teacher_from_payload(load_payload(path), path)
