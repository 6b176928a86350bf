"""Stage II: distil a student from the frozen teacher with DAgger under masking (docs/method.md §4).

The student (trained from scratch) acts on a window of noisy 154-d policy tokens (160-d with
``StudentConfig.state_estimate``: :class:`~robodreamer.envs.transforms.StateEstimate`) whose
trailing slots are masked at random (``ContinuousMasking``: per episode rho ~ U(0, c), each
step an activated env masks its last m ~ U{1..m_max} slots). The frozen teacher labels every
step from its clean privileged window (``TeacherRelabel``); with probability beta (decaying to
0) the teacher's action is executed instead (DAgger's mixing). The loss is the per-position
MSE to the teacher's labels + λ·consistency (next clean observation).

The student policy and its loaders are in ``robodreamer.training.policies``, the loop both
stages run in ``robodreamer.training.stage``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import torch
from torchrl.envs import StepCounter, TransformedEnv

from robodreamer import keys
from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import StudentConfig
from robodreamer.training.logger import RunLogger
from robodreamer.training.policies import load_teacher, make_student_policy, teacher_in_keys
from robodreamer.training.stage import (
    PolicyAverage,
    budget_progress,
    env_statistics,
    make_adam,
    make_env_config,
    run_stage_loop,
    stage_summary,
)


def make_student_env(cfg: StudentConfig, teacher_history: int, teacher_preview: tuple[int, ...] = ()):
    """The student's DAgger env: its windows and masking, and the teacher's tokens (with the
    teacher's reference preview ``teacher_preview``) for the labels."""
    from robodreamer.collectors import make_dagger_transforms
    from robodreamer.envs import G1TrackingEnv

    env_cfg = make_env_config(cfg, cfg.num_envs, cfg.seed, noise=cfg.observation_noise)
    env_cfg.reference_preview = tuple(teacher_preview)
    base = G1TrackingEnv(env_cfg, cfg.clip)
    from robodreamer.envs.transforms import HistoryWindow

    t = make_dagger_transforms(
        cfg.history, teacher_history, cfg.mask_prob, cfg.mask_len, seed=cfg.seed, masking=cfg.masking
    )
    if cfg.state_estimate:  # before the policy window: the student's tokens get the 6-d state estimate
        from robodreamer.envs.transforms import StateEstimate

        t.insert(0, StateEstimate(noise=cfg.observation_noise, seed=cfg.seed))
    if teacher_history != cfg.history:
        # the consistency target needs the clean observations of the student's own window length
        t.append(HistoryWindow(keys.TEACHER_OBS, keys.CLEAN_WINDOW, cfg.history))
    t.append(StepCounter())
    return TransformedEnv(base, t)


def student_token_of_teacher_token(teacher_token: torch.Tensor, state_estimate: bool) -> torch.Tensor:
    """The clean student token (..., 154), or (..., 160) with ``state_estimate``, inside a clean
    teacher token (..., 440) = policy observation ++ privileged observation: the consistency
    target of a student."""
    from robodreamer.envs.mdp.observations import POLICY_OBS_DIM, state_estimate_of_privileged

    clean = teacher_token[..., :POLICY_OBS_DIM]
    if not state_estimate:
        return clean
    return torch.cat([clean, state_estimate_of_privileged(teacher_token[..., POLICY_OBS_DIM:])], dim=-1)


def make_dagger_collection_policy(student, teacher, beta: float):
    """The DAgger collector's policy: the student's acting module (the last slot's action only),
    then :class:`~robodreamer.collectors.TeacherRelabel` with the frozen ``teacher``'s acting
    module on its own window. The distillation loss recomputes the student's heads from the
    stored inputs (``make_policy_module`` of the same ``student``), so collection writes
    neither the action sequence nor the next-observation prediction; ``distill_student`` and
    ``robodreamer benchmark env`` / ``env_profile --student`` build it here alike."""
    from robodreamer.collectors import make_dagger_policy
    from robodreamer.modules import make_acting_module

    return make_dagger_policy(
        make_acting_module(student), make_acting_module(teacher, in_keys=teacher_in_keys()), beta=beta
    )


class ReplayOfBatches:
    """DAgger's data aggregation over the last ``size`` batches, in a ring buffer.

    ``add(batch)`` copies the entries of ``batch`` that the loss reads (``in_keys``, flattened
    to ``(num_envs * steps,)``) over the oldest batch held and returns the batches held as one
    tensordict (at most ``size`` x the batch; slot ``k`` holds the ``k``-th batch added modulo
    ``size``); with ``size=1`` it returns ``batch`` itself. The frozen teacher's labels never go
    stale, so older batches stay valid targets. The replay is not checkpointed: a resumed run
    starts with an empty one.
    """

    def __init__(self, in_keys, size: int = 1):
        if size < 1:
            raise ValueError(f"ReplayOfBatches needs size >= 1, got {size}")
        self.in_keys, self.size = list(in_keys), int(size)
        self.buffer = None
        self.added = 0

    def add(self, batch):
        if self.size == 1:
            return batch
        flat = batch.select(*self.in_keys).reshape(-1)
        n = flat.numel()
        if self.buffer is None:
            self.buffer = torch.cat([flat] * self.size)  # a new buffer, allocated once
        elif self.buffer.numel() != self.size * n:
            raise ValueError(f"ReplayOfBatches holds batches of {self.buffer.numel() // self.size} samples, got {n}")
        slot = self.added % self.size
        self.buffer[slot * n : (slot + 1) * n] = flat
        self.added += 1
        return self.buffer[: min(self.added, self.size) * n]


def student_lr(cfg: StudentConfig, it: int, elapsed_s: float) -> float:
    """The student's learning rate after ``it`` iterations and ``elapsed_s`` seconds:
    ``cfg.lr`` falling linearly to ``cfg.lr_final`` over the budget (``budget_progress``),
    ``cfg.lr`` throughout when ``lr_final`` is None."""
    if cfg.lr_final is None:
        return cfg.lr
    frac = min(1.0, budget_progress(cfg, it, elapsed_s))
    return cfg.lr + (cfg.lr_final - cfg.lr) * frac


def distill_student(
    cfg: StudentConfig, teacher_path: str | Path, run_dir: str | Path, resume: bool = False, name: str = "student"
) -> dict:
    """Distil a student from ``teacher_path``; writes ``run_dir/{latest.pt, student.pt, metrics.*}``.
    ``name`` is the progress prefix and the wandb run name (the main job's two students run
    side by side as ``student_masked`` and ``student_unmasked``)."""
    from robodreamer.collectors import BetaSchedule
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.collectors.storage import DaggerCollector
    from robodreamer.modules import make_policy_module
    from robodreamer.modules.precision import resolve_update_precision
    from robodreamer.objectives import DistillationLoss, minibatch_update

    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    teacher, tcfg = load_teacher(teacher_path)
    make_env = functools.partial(make_student_env, teacher_history=tcfg.history, teacher_preview=tcfg.reference_preview)
    env = make_env(cfg) if cfg.collector == "single" else None  # other collectors: envs in the workers
    student = make_student_policy(cfg)
    student_module = make_policy_module(student)  # the loss's: every slot's action and next-observation prediction
    policy = make_dagger_collection_policy(student, teacher, beta=cfg.beta0)
    relabel = policy[-1]
    loss = DistillationLoss(
        student_module, lambda_cons=cfg.lambda_cons, update_precision=resolve_update_precision(cfg.update_precision)
    )
    if cfg.update_precision != "float32":
        print(f"[{name}] update precision: {loss.update_precision} (update_precision={cfg.update_precision!r})")
    if tcfg.history != cfg.history:
        loss.consistency.set_keys(target_window=keys.CLEAN_WINDOW, target_valid=keys.CLEAN_WINDOW_VALID)
    loss.consistency.target_transform = lambda x: student.obs_norm(
        student_token_of_teacher_token(x, cfg.state_estimate)
    )
    optim = make_adam(student.parameters(), lr=cfg.lr)
    beta = BetaSchedule(cfg.beta0, cfg.beta_iterations, kind="linear")
    start_it, env_steps, elapsed0 = 0, 0, 0.0
    latest = run_dir / "latest.pt"
    modules = {"policy": student}
    average = PolicyAverage(student, cfg.policy_average) if cfg.policy_average > 0 else None
    if resume and latest.is_file():
        payload = load_checkpoint(latest, modules=modules, optimizer=optim)
        start_it, env_steps = payload["step"], payload["extra"]["env_steps"]
        elapsed0 = payload["extra"].get("elapsed_s", 0.0)
        if average is not None:
            average.resume(payload, latest, student)
        print(f"[{name}] resumed from {latest} at iteration {start_it}")
    if average is not None:
        modules["policy_average"] = average.average
    deployed = student if average is None else average.average  # what student.pt holds
    relabel.beta = beta.value(start_it)
    collector, env = make_collector(cfg, make_env, policy, env=env, collector_class=DaggerCollector)
    logger = RunLogger(
        run_dir,
        name,
        cfg.wandb,
        dataclasses.asdict(cfg),
        total=cfg.iterations,
        env_step_budget=cfg.max_env_steps,
        print_keys=("reward", "episode_length", "metrics/mpkpe", "loss_distill", "beta", "steps_per_s"),
        start_step=start_it,
    )

    t_run = time.time()
    replay = ReplayOfBatches(loss.in_keys, cfg.replay_batches)

    def update(batch, it):
        lr = student_lr(cfg, it - 1, elapsed0 + time.time() - t_run)  # the rate of this update
        for group in optim.param_groups:
            group["lr"] = lr
        data = replay.add(batch)
        stats = minibatch_update(
            loss, optim, data, cfg.epochs, cfg.minibatches, cfg.max_grad_norm, samples_per_epoch=batch.numel()
        )  # one batch's worth, whatever the replay holds
        stats["lr"] = lr
        stats["replay_samples"] = data.numel()
        student.update_normalizer(batch.get(keys.POLICY_OBS))
        b = beta.value(it)
        relabel.beta = b
        collector.update_policy_weights_()
        if average is not None:
            average.update(student)
        mask = batch.get(keys.POLICY_WINDOW_MASK, None)
        stats.update(
            {
                "beta": b,
                "masked_fraction": float(mask.float().mean()) if mask is not None else 0.0,
                "beta_executed": float(batch.get(keys.BETA_MASK).float().mean())
                if keys.BETA_MASK in batch.keys()
                else 0.0,
            }
        )
        stats.update(env_statistics(env))  # adaptive sampling, per-clip mass and failure rate with several clips
        return stats

    def save_latest(it, env_steps, elapsed):
        save_checkpoint(
            latest,
            modules=modules,
            optimizer=optim,
            config=cfg,
            step=it,
            extra={"env_steps": env_steps, "elapsed_s": elapsed, "teacher": str(teacher_path)},
        )

    it, env_steps, elapsed = run_stage_loop(
        cfg, name, collector, env, logger, update, save_latest, start_it, env_steps, elapsed0
    )
    save_checkpoint(
        run_dir / "student.pt",
        modules={"policy": deployed},
        optimizer=None,
        config=cfg,
        step=it,
        extra={"env_steps": env_steps, "kind": "student", "teacher": str(teacher_path)},
    )
    return stage_summary(logger.rows, it, env_steps, elapsed, loss.update_precision)
