"""Stage I: train the teacher with PPO + next-observation consistency (docs/method.md §4).

The teacher reads a clean window of ``history`` tokens, each the 154-d policy observation
concatenated with the 286-d privileged observation (``"teacher_obs"``), built by a
:class:`~robodreamer.envs.transforms.HistoryWindow` on the env. The critic is an MLP on the
current privileged + policy observation. One iteration: collect ``num_envs × steps_per_env``
transitions with TorchRL's ``Collector`` -> GAE on the unflattened batch -> ``epochs`` ×
``minibatches`` PPO updates (clipped surrogate + value + entropy + λ·consistency) -> the
KL-adaptive learning rate -> fold the batch into the observation normalisers (after the
update, so stored and recomputed log-probs always use the same statistics) -> sync the
collector's weights.

The teacher policy and its loaders are in ``robodreamer.training.policies``, the loop both
stages run in ``robodreamer.training.stage``, the curricula in ``robodreamer.training.curricula``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, StepCounter, TransformedEnv

from robodreamer import keys
from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import TeacherConfig
from robodreamer.training.curricula import (
    ActionStdCurriculum,
    DriftTerminationCurriculum,
    EasyStartCurriculum,
    PerturbationCurriculum,
    RandomizationCurriculum,
    apply_static_curricula,
)
from robodreamer.training.logger import RunLogger
from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
from robodreamer.training.stage import (
    PolicyAverage,
    env_statistics,
    make_adam,
    make_env_config,
    run_stage_loop,
    stage_summary,
)


def make_teacher_env_config(cfg: TeacherConfig, num_envs: int, seed: int, evaluation: bool = False):
    """The G1TrackingConfig the teacher trains (or is evaluated) in: the stage's
    (:func:`~robodreamer.training.stage.make_env_config`) with the reward of ``cfg.rewards``, the
    token of ``cfg.reference_preview`` and, for training, the task of the curricula that never switch
    (:func:`~robodreamer.training.curricula.apply_static_curricula`)."""
    env_cfg = make_env_config(cfg, num_envs, seed, evaluation=evaluation)
    for name, value in cfg.rewards.items():  # validated by TeacherConfig
        setattr(env_cfg.rewards, name, float(value))
    env_cfg.reference_preview = cfg.reference_preview
    if not evaluation:
        apply_static_curricula(cfg, env_cfg)
    return env_cfg


def make_teacher_env(
    cfg: TeacherConfig, num_envs: int | None = None, seed: int | None = None, evaluation: bool = False
):
    from robodreamer.envs import G1TrackingEnv
    from robodreamer.envs.transforms import HistoryWindow

    env_cfg = make_teacher_env_config(
        cfg, num_envs or cfg.num_envs, cfg.seed if seed is None else seed, evaluation=evaluation
    )
    base = G1TrackingEnv(env_cfg, cfg.clip)
    return TransformedEnv(
        base, Compose(HistoryWindow(keys.TEACHER_OBS, keys.TEACHER_WINDOW, cfg.history), StepCounter())
    )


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
        policy.action_head.bias.copy_(
            torch.as_tensor(gravity_compensation_action(), dtype=policy.action_head.bias.dtype)
        )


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
            stats = evaluate(
                "teacher", policy, "clean", EvalConfig(clip=cfg.clip, num_envs=cfg.eval_episodes), history=cfg.history
            )
    finally:
        policy.train(was_training)
    r = stats.to_report()
    return {
        "eval/success_rate": r["success_rate"],
        "eval/episode_length": r["episode_length"],
        "eval/mpkpe_mm": r["mpkpe_mm"],
        "eval_s": time.time() - t0,
        **{f"eval/{k}": v for k, v in r.items() if k.startswith("ended_by_")},
    }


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
    from robodreamer.modules.precision import resolve_update_precision
    from robodreamer.objectives import TeacherLoss, compute_advantages, ppo_update

    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    env = make_teacher_env(cfg) if cfg.collector == "single" else None  # other collectors: envs in the workers
    policy = make_teacher_policy(cfg)
    init_action_mean(policy, cfg.init_action)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    critic = make_critic()
    p = cfg.ppo
    loss = TeacherLoss(
        actor,
        critic,
        lambda_cons=p.lambda_cons,
        clip_epsilon=p.clip_epsilon,
        entropy_coeff=p.entropy_coeff,
        critic_coeff=p.critic_coeff,
        gamma=p.gamma,
        lmbda=p.lmbda,
        update_precision=resolve_update_precision(p.update_precision),
    )
    print(f"[teacher] update precision: {loss.update_precision} (ppo.update_precision={p.update_precision!r})")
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
    drift_curriculum = DriftTerminationCurriculum(cfg, env)
    drift_curriculum.update(start_it, elapsed0)
    perturbation_curriculum = PerturbationCurriculum(cfg, env)
    perturbation_curriculum.update(start_it, elapsed0)
    std_curriculum = ActionStdCurriculum(cfg, policy, applied=std_applied)
    std_curriculum.update(start_it, elapsed0)
    # the collection writes only what the loss reads back (the loss recomputes every head): the same
    # policy's last-slot actor, without the action sequence and the next-observation prediction
    collecting = make_ppo_collection_actor(policy, in_keys=teacher_in_keys())
    collector, env = make_collector(cfg, make_teacher_env, collecting, env=env)
    logger = RunLogger(
        run_dir,
        "teacher",
        cfg.wandb,
        dataclasses.asdict(cfg),
        total=cfg.iterations,
        env_step_budget=cfg.max_env_steps,
        print_keys=(
            "reward",
            "episode_length",
            "metrics/mpkpe",
            "loss",
            "kl",
            "lr",
            "steps_per_s",
            "eval/success_rate",
        ),
        start_step=start_it,
    )

    t_run = time.time()

    def update(batch, it):
        if it == 1 and p.normalizer_warmup:
            # the first batch only fills the normalisers: no update on raw (unnormalised) inputs
            stats = {"normalizer_warmup": 1.0}
        else:
            compute_advantages(loss, batch)
            stats = ppo_update(
                loss, optim, batch, p.epochs, p.minibatches, p.max_grad_norm, schedule, kl_adapt=p.kl_adapt
            )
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
        stats.update(drift_curriculum.stats)  # the drift end this batch was collected with
        stats.update(perturbation_curriculum.stats)  # the perturbation scale this batch was collected with
        curriculum.update(it, elapsed0 + time.time() - t_run)  # the task of the next batch
        dr_curriculum.update(it, elapsed0 + time.time() - t_run)
        drift_curriculum.update(it, elapsed0 + time.time() - t_run)
        perturbation_curriculum.update(it, elapsed0 + time.time() - t_run)
        stats.update(env_statistics(env))
        if cfg.eval_every and it % cfg.eval_every == 0:
            stats.update(periodic_evaluation(cfg, deployed))
        return stats

    def save_latest(it, env_steps, elapsed):
        save_checkpoint(
            latest,
            modules=modules,
            optimizer=optim,
            config=cfg,
            step=it,
            extra={
                "env_steps": env_steps,
                "lr_schedule": schedule.state_dict(),
                "elapsed_s": elapsed,
                "final_std_applied": std_curriculum.applied,
            },
        )

    it, env_steps, elapsed = run_stage_loop(
        cfg, "teacher", collector, env, logger, update, save_latest, start_it, env_steps, elapsed0
    )
    save_checkpoint(
        run_dir / "teacher.pt",
        modules={"policy": deployed},
        optimizer=None,
        config=cfg,
        step=it,
        extra={"env_steps": env_steps, "kind": "teacher"},
    )
    return stage_summary(logger.rows, it, env_steps, elapsed, loss.update_precision)
