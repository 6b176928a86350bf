"""``robodreamer benchmark update``: one training iteration's update, fp32 against bf16.

The real losses and loops at a preset's sizes (default ``cpu-real``), on a synthetic batch of
the shapes the collectors hand over (no env runs):

- ``teacher``: :class:`~robodreamer.objectives.TeacherLoss` (clipped PPO + value + entropy +
  consistency) with the preset's Mamba teacher and MLP critic, GAE already done, then
  :func:`~robodreamer.objectives.ppo_update` (epochs x minibatches optimiser steps and the
  whole-batch KL pass), at the process's torch threads, as ``train_teacher`` runs it;
- ``student``: :class:`~robodreamer.objectives.DistillationLoss` (per-slot action MSE +
  consistency) with the preset's masked Mamba student, then
  :func:`~robodreamer.objectives.minibatch_update` (epochs x minibatches), at one thread
  (the main job trains its two students side by side, one core each).

Each round times one update per precision, the two interleaved, so a load change on a shared
machine hits both alike; the ratios are the medians of the per-round ratios. Prints seconds per
iteration and ``bf16 / fp32``; ``/proc/loadavg`` is recorded around the run.
"""

from __future__ import annotations

import statistics
import time

import torch
from tensordict import TensorDict

from robodreamer import keys
from robodreamer.benchmarks import loadavg, write_record
from robodreamer.envs.mdp.observations import POLICY_OBS_DIM, PRIVILEGED_OBS_DIM
from robodreamer.utils.threads import torch_threads

__all__ = ["run", "teacher_update", "student_update"]

PRECISIONS = ("float32", "bfloat16")


def _trailing_valid(n: int, steps: int, length: int, gen) -> torch.Tensor:
    """(n, steps, length) bool: each window's valid slots are its trailing ones (episode starts)."""
    since = torch.randint(0, 3 * length, (n, steps, 1), generator=gen)
    return torch.arange(length).flip(0).view(1, 1, length) < since + 1


def teacher_update(preset_name: str = "cpu-real", seed: int = 0):
    """``(fn, info)``: ``fn(precision)`` runs one teacher PPO update at that precision on a
    fixed synthetic batch of the preset's size; ``info`` holds its sizes."""
    from robodreamer.modules import make_critic, make_ppo_actor
    from robodreamer.objectives import KLAdaptiveLR, TeacherLoss, compute_advantages, ppo_update
    from robodreamer.training.config import preset
    from robodreamer.training.policies import TEACHER_OBS_DIM, make_teacher_policy, teacher_in_keys

    cfg = preset("teacher", preset_name)
    p = cfg.ppo
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = make_teacher_policy(cfg)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    critic = make_critic()
    loss = TeacherLoss(actor, critic, lambda_cons=p.lambda_cons, entropy_coeff=p.entropy_coeff)
    loss.consistency.target_transform = lambda x: policy.obs_norm(x)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-5)
    schedule = KLAdaptiveLR(optim, desired_kl=p.desired_kl)
    n, t, h = cfg.num_envs, cfg.steps_per_env, cfg.history
    obs = lambda *s: 3.0 + torch.randn(*s, generator=gen)  # noqa: E731  (raw observations are not centred)
    done = torch.rand(n, t, 1, generator=gen) < 0.02
    batch = TensorDict(
        {
            keys.TEACHER_WINDOW: obs(n, t, h, TEACHER_OBS_DIM),
            keys.TEACHER_WINDOW_VALID: _trailing_valid(n, t, h, gen),
            keys.TEACHER_OBS: obs(n, t, TEACHER_OBS_DIM),
            keys.PRIVILEGED_OBS: obs(n, t, PRIVILEGED_OBS_DIM),
            keys.POLICY_OBS: obs(n, t, POLICY_OBS_DIM),
            "next": {
                keys.TEACHER_OBS: obs(n, t, TEACHER_OBS_DIM),
                keys.PRIVILEGED_OBS: obs(n, t, PRIVILEGED_OBS_DIM),
                keys.POLICY_OBS: obs(n, t, POLICY_OBS_DIM),
                keys.REWARD: torch.rand(n, t, 1, generator=gen),
                keys.DONE: done,
                keys.TERMINATED: done.clone(),
                keys.TRUNCATED: torch.zeros_like(done),
            },
        },
        batch_size=[n, t],
        names=[None, "time"],
    )
    policy.update_normalizer(batch.get(keys.TEACHER_OBS))
    critic.module.update_normalizer(batch.get(keys.PRIVILEGED_OBS), batch.get(keys.POLICY_OBS))
    with torch.no_grad():
        actor(batch)
    compute_advantages(loss, batch)

    def fn(precision: str) -> None:
        loss.update_precision = precision
        ppo_update(loss, optim, batch, p.epochs, p.minibatches, p.max_grad_norm, schedule, kl_adapt=p.kl_adapt)

    info = {"samples": n * t, "window": h, "d_model": policy.d_model, "steps": p.epochs * p.minibatches}
    return fn, info


def student_update(preset_name: str = "cpu-real", seed: int = 0):
    """``(fn, info)``: ``fn(precision)`` runs one student DAgger update (every window slot
    supervised, the consistency term on) at that precision on a fixed synthetic batch."""
    from robodreamer.modules import make_policy_module
    from robodreamer.objectives import DistillationLoss, minibatch_update
    from robodreamer.training.config import preset
    from robodreamer.training.policies import TEACHER_OBS_DIM, make_student_policy

    cfg = preset("student", preset_name)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    student = make_student_policy(cfg)
    loss = DistillationLoss(make_policy_module(student), lambda_cons=cfg.lambda_cons)
    loss.consistency.set_keys(target_window=keys.CLEAN_WINDOW, target_valid=keys.CLEAN_WINDOW_VALID)
    loss.consistency.target_transform = lambda x: student.obs_norm(x[..., :POLICY_OBS_DIM])
    optim = torch.optim.Adam(student.parameters(), lr=1e-5)
    n, t, h = cfg.num_envs, cfg.steps_per_env, cfg.history
    obs = lambda *s: 3.0 + torch.randn(*s, generator=gen)  # noqa: E731
    valid = _trailing_valid(n, t, h, gen)
    mask = torch.zeros(n, t, h, dtype=torch.bool)
    mask[: n // 2, :, -cfg.mask_len :] = True
    done = torch.rand(n, t, 1, generator=gen) < 0.02
    batch = TensorDict(
        {
            keys.POLICY_WINDOW: obs(n, t, h, POLICY_OBS_DIM),
            keys.POLICY_WINDOW_VALID: valid,
            keys.POLICY_WINDOW_MASK: mask,
            keys.CLEAN_WINDOW: obs(n, t, h, TEACHER_OBS_DIM),
            keys.CLEAN_WINDOW_VALID: valid.clone(),
            keys.TEACHER_ACTION_WINDOW: torch.randn(n, t, h, 29, generator=gen),
            keys.TEACHER_ACTION_WINDOW_VALID: valid.clone(),
            "next": {keys.TEACHER_OBS: obs(n, t, TEACHER_OBS_DIM), keys.DONE: done},
        },
        batch_size=[n, t],
    )
    student.update_normalizer(batch.get(keys.POLICY_WINDOW)[..., -1, :])

    def fn(precision: str) -> None:
        loss.update_precision = precision
        minibatch_update(loss, optim, batch, cfg.epochs, cfg.minibatches, cfg.max_grad_norm)

    info = {"samples": n * t, "window": h, "d_model": student.d_model, "steps": cfg.epochs * cfg.minibatches}
    return fn, info


def _compare(name: str, fn, threads: int | None, rounds: int) -> dict:
    with torch_threads(threads):
        for precision in PRECISIONS:  # warm-up: allocator, oneDNN kernels, autocast caches
            fn(precision)
        times = {precision: [] for precision in PRECISIONS}
        for _ in range(rounds):
            for precision in PRECISIONS:
                t0 = time.perf_counter()
                fn(precision)
                times[precision].append(time.perf_counter() - t0)
    ratios = [b / a for a, b in zip(times["float32"], times["bfloat16"])]
    return {
        "name": name,
        "threads": torch.get_num_threads() if threads is None else threads,
        "float32_s": statistics.median(times["float32"]),
        "bfloat16_s": statistics.median(times["bfloat16"]),
        "ratio": statistics.median(ratios),
        "ratio_min": min(ratios),
        "ratio_max": max(ratios),
        "rounds": rounds,
        "float32_all": times["float32"],
        "bfloat16_all": times["bfloat16"],
    }


def run(preset_name: str = "cpu-real", rounds: int = 8, json_path: str | None = None) -> dict:
    """Time the teacher's and the student's update of ``preset_name`` in fp32 and bf16; print
    and return ``{"preset", "native_bf16", "loadavg_start", "loadavg_end", "records"}``."""
    from robodreamer.modules.precision import native_bf16_supported

    native = native_bf16_supported()
    rec = {"preset": preset_name, "native_bf16": native, "loadavg_start": loadavg(), "records": []}
    print(f"[benchmark update] preset {preset_name}, native bf16 matmuls: {native}, loadavg {rec['loadavg_start']}")
    if not native:
        print("  this CPU has no AVX512-BF16 / AMX: bf16 autocast is emulated here and slower than fp32")
    for name, build, threads in (("teacher", teacher_update, None), ("student", student_update, 1)):
        fn, info = build(preset_name)
        r = {**_compare(name, fn, threads, rounds), **info}
        rec["records"].append(r)
        print(
            f"  {name}: {r['samples']} samples, window {r['window']}, d_model {r['d_model']}, {r['steps']} optimiser "
            f"steps, {r['threads']} thread(s): fp32 {r['float32_s']:.3f} s, bf16 {r['bfloat16_s']:.3f} s per "
            f"iteration; bf16 / fp32 {r['ratio']:.2f} (rounds {r['ratio_min']:.2f}-{r['ratio_max']:.2f})",
            flush=True,
        )
    rec["loadavg_end"] = loadavg()
    print(f"  loadavg at the end {rec['loadavg_end']}")
    return write_record(rec, json_path)
