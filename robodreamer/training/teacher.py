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

import dataclasses
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, StepCounter, TransformedEnv

from robodreamer import keys
from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import TeacherConfig
from robodreamer.training.logger import RunLogger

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
    if not getattr(clip_cfg, "domain_randomization", True):
        cfg.events.domain_randomization.enabled = False
    if not getattr(clip_cfg, "pushes", True):
        cfg.events.push.enabled = False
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
                          init_log_std=cfg.init_log_std, backbone_kwargs=backbone_kwargs(cfg))


def teacher_in_keys() -> list:
    return [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID]


def batch_statistics(batch) -> dict[str, float]:
    """Reward, episode and tracking figures of one collected batch [N, T]."""
    nxt = batch.get("next")
    done = nxt.get(keys.DONE).squeeze(-1)
    out = {"reward": float(nxt.get(keys.REWARD).mean())}
    if done.any():
        out["episode_length"] = float(nxt.get("step_count").squeeze(-1)[done].float().mean())
        out["fall_rate"] = float(nxt.get(keys.TERMINATED).squeeze(-1)[done].float().mean())
    for name in ("mpkpe", "mpjpe", "vel", "yaw_vel"):
        out[f"metrics/{name}"] = float(nxt.get((keys.METRICS, name)).mean())
    out["metrics/diverged"] = float(nxt.get((keys.METRICS, "diverged")).sum())
    for name in nxt.get(keys.REWARD_TERMS).keys():
        out[f"reward_terms/{name}"] = float(nxt.get((keys.REWARD_TERMS, name)).mean())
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

    Per batch: ``update(batch, it)`` (``it`` = the iteration being completed; it updates the
    modules, syncs the collector's weights and returns the stats to log), then one logged row
    (batch statistics, the stats, env steps, collection / update time and rates) and
    ``save_latest(it, env_steps, elapsed)`` every ``cfg.save_every`` iterations and at the end.
    Stops at ``cfg.iterations`` or after ``cfg.max_minutes`` of wall clock (resumed time
    included). Shuts the collector, the logger and ``env`` (when not None) down.

    Returns ``(iterations done, env steps, elapsed seconds)``.
    """
    t_start = t_collect = time.time()
    it = start_it
    try:
        for batch in collector if it < cfg.iterations else ():
            collect_s = time.time() - t_collect
            frames = batch.numel()  # num_envs x steps_per_env (multiasync: one worker's share)
            t_update = time.time()
            stats = update(batch, it + 1)
            update_s = time.time() - t_update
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
            if out_of_time:
                print(f"[{name}] wall-clock budget of {cfg.max_minutes} min reached at iteration {it}")
            if out_of_time or it >= cfg.iterations:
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


def train_teacher(cfg: TeacherConfig, run_dir: str | Path, resume: bool = False) -> dict:
    """Train a teacher; writes ``run_dir/{latest.pt, teacher.pt, metrics.jsonl, metrics.csv}``.

    Returns a summary dict (iterations, env steps, wall-clock, steps/s split into
    collection and update).
    """
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.modules import make_critic, make_ppo_actor
    from robodreamer.objectives import KLAdaptiveLR, TeacherLoss, compute_advantages, ppo_update

    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    env = make_teacher_env(cfg) if cfg.collector == "single" else None  # other collectors: envs in the workers
    policy = make_teacher_policy(cfg)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    critic = make_critic()
    p = cfg.ppo
    loss = TeacherLoss(actor, critic, lambda_cons=p.lambda_cons, clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coeff,
                       critic_coeff=p.critic_coeff, gamma=p.gamma, lmbda=p.lmbda)
    loss.consistency.target_transform = lambda x: policy.obs_norm(x)  # Psi predicts normalised observations
    optim = torch.optim.Adam(loss.parameters(), lr=p.lr)
    schedule = KLAdaptiveLR(optim, desired_kl=p.desired_kl)
    start_it, env_steps, elapsed0 = 0, 0, 0.0
    latest = run_dir / "latest.pt"
    modules = {"policy": policy, "critic": critic}
    if resume and latest.is_file():
        payload = load_checkpoint(latest, modules=modules, optimizer=optim)
        start_it, env_steps = payload["step"], payload["extra"]["env_steps"]
        elapsed0 = payload["extra"].get("elapsed_s", 0.0)
        schedule.load_state_dict(payload["extra"]["lr_schedule"])
        print(f"[teacher] resumed from {latest} at iteration {start_it}")
    collector, env = make_collector(cfg, make_teacher_env, actor, env=env)
    logger = RunLogger(run_dir, "teacher", cfg.wandb, dataclasses.asdict(cfg), total=cfg.iterations,
                       print_keys=("reward", "episode_length", "metrics/mpkpe", "loss", "kl", "lr", "steps_per_s"))

    def update(batch, it):
        compute_advantages(loss, batch)
        stats = ppo_update(loss, optim, batch, p.epochs, p.minibatches, p.max_grad_norm, schedule)
        policy.update_normalizer(batch.get(keys.TEACHER_OBS))
        critic.module.update_normalizer(batch.get(keys.PRIVILEGED_OBS), batch.get(keys.POLICY_OBS))
        collector.update_policy_weights_()
        stats["action_std"] = float(policy.log_std.detach().exp().mean())
        return stats

    def save_latest(it, env_steps, elapsed):
        save_checkpoint(latest, modules=modules, optimizer=optim, config=cfg, step=it,
                        extra={"env_steps": env_steps, "lr_schedule": schedule.state_dict(), "elapsed_s": elapsed})

    it, env_steps, elapsed = run_stage_loop(cfg, "teacher", collector, env, logger, update, save_latest,
                                            start_it, env_steps, elapsed0)
    save_checkpoint(run_dir / "teacher.pt", modules={"policy": policy}, optimizer=None, config=cfg, step=it,
                    extra={"env_steps": env_steps, "kind": "teacher"})
    return stage_summary(logger.rows, it, env_steps, elapsed)


def load_teacher(path: str | Path):
    """The frozen teacher TemporalPolicy of a ``teacher.pt`` (or ``latest.pt``) checkpoint, and its config."""
    from robodreamer.training.config import PPOConfig

    payload = torch.load(path, map_location="cpu", weights_only=False)
    raw = dict(payload["config"])
    raw["ppo"] = PPOConfig(**raw.get("ppo", {}))
    cfg = TeacherConfig(**raw)
    policy = make_teacher_policy(cfg)
    policy.load_state_dict(payload["modules"]["policy"])
    policy.eval().requires_grad_(False)
    return policy, cfg
