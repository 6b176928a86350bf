"""Learning through the real pipeline on the G1: ``train_teacher`` on the built-in clip ``stand``
raises the training reward, and ``distill_student`` from that teacher lowers its distillation
loss. Seeded, one torch thread (on a shared 2-core machine a second OpenMP thread mostly spins).

The teacher (the ``smoke`` preset, adjusted by config fields): 16 envs x 24 steps, 70 PPO
iterations (27k env steps), a GRU backbone (d_model 32, history 4), 4 epochs x 4 minibatches,
lr 1e-3 under the KL rule with desired_kl 0.05, the critic at a fixed 1e-3, no entropy bonus,
the first batch only filling the normalisers; the easy task of the CPU preset (no reset
noise, no end-effector termination, no pushes, the nominal model). 16-110 s on the 2-core
development machine, depending on its load.

What is measured is the per-step training reward (``reward`` in metrics.jsonl: the batch
mean), last 15 iterations against iterations 2-16. Measured with this config (iterations 2-16
-> 56-70, ratio):

- seed 0: 0.0311 -> 0.0392 (x1.26); seed 1: 0.0301 -> 0.0386 (x1.28); seed 2: 0.0321 -> 0.0392 (x1.22);
- a control that does not learn (the same with lr held at the KL rule's 1e-5 floor, desired_kl 1e-9;
  the normalisers and the critic still adapt): seed 0 x1.07, seed 1 x1.06.

The test asserts x1.15: below every learning seed by >= 0.07, above the control by >= 0.08.
The training episode length rose too (seeds 0 / 1 / 2: 72.9 -> 90.3, 72.5 -> 94.7, 73.2 -> 98.3
steps) but moved +9 to +12 in the control as well (71.1 -> 83.0, 70.7 -> 80.2: the first
batches can only end short episodes, and the normalisers still move), so it is not asserted.

DAgger (``distill_student`` from the seed-0 teacher above; the ``smoke`` student preset with
16 envs x 24 steps, GRU d_model 32, 20 iterations): ``loss_distill`` of iteration 1 over
the mean of iterations 16-20, measured for student seeds 0 / 1 / 2: 0.0353 -> 0.0065 (/5.47),
0.0340 -> 0.0065 (/5.20), 0.0365 -> 0.0061 (/6.01); with lr 1e-7 (no learning) /0.88. The
test asserts /3. 3-20 s.

The pipeline is deterministic for a seed on a given machine (two runs of seed 0 logged the
same 70 rewards), so on the development machine the test reproduces the seed-0 numbers;
the margins are for another machine's float rounding, which acts like another seed.
"""

from __future__ import annotations

import json
import math
import time

import pytest

from robodreamer.training.config import preset

ITERATIONS, WINDOW = 70, 15
TEACHER = dict(
    clip="stand",
    num_envs=16,
    steps_per_env=24,
    iterations=ITERATIONS,
    history=4,
    backbone="gru",
    d_model=32,
    seed=0,
    wandb="disabled",
    save_every=1000,
    reset_noise=False,
    end_effector_termination=False,
    pushes=False,
    domain_randomization=False,
    ppo=dict(
        epochs=4, minibatches=4, lr=1e-3, desired_kl=0.05, critic_lr=1e-3, entropy_coeff=0.0, normalizer_warmup=True
    ),
)
REWARD_RATIO = 1.15  # measured 1.22-1.28 (3 seeds), 1.06-1.07 without learning

STUDENT = dict(
    clip="stand",
    num_envs=16,
    steps_per_env=24,
    iterations=20,
    backbone="gru",
    d_model=32,
    seed=0,
    wandb="disabled",
    save_every=1000,
)
DISTILL_FACTOR = 3.0  # measured 5.2-6.0 (3 seeds), 0.88 without learning


def _rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def stand_teacher(tmp_path_factory, one_thread_module):
    from robodreamer.training.teacher import train_teacher

    run = tmp_path_factory.mktemp("stand_teacher")
    t0 = time.perf_counter()
    summary = train_teacher(preset("teacher", "smoke", **TEACHER), run)
    print(f"teacher: {ITERATIONS} iterations in {time.perf_counter() - t0:.1f} s")
    return run, summary


@pytest.mark.slow
def test_ppo_teacher_raises_the_training_reward_on_stand(stand_teacher):
    run, summary = stand_teacher
    rows = _rows(run)
    cfg = preset("teacher", "smoke", **TEACHER)
    frames = cfg.num_envs * cfg.steps_per_env
    assert summary["iterations"] == ITERATIONS and summary["env_steps"] == ITERATIONS * frames
    assert [r["step"] for r in rows] == list(range(1, ITERATIONS + 1))
    assert rows[0]["normalizer_warmup"] == 1.0 and "kl" not in rows[0]  # the first batch only fed the normalisers
    rewards = [r["reward"] for r in rows]
    assert all(math.isfinite(x) for x in rewards)
    early = sum(rewards[1 : 1 + WINDOW]) / WINDOW
    late = sum(rewards[-WINDOW:]) / WINDOW
    lengths = [r["episode_length"] for r in rows if "episode_length" in r]
    print(
        f"reward {early:.4f} -> {late:.4f} (x{late / early:.3f}); episode length "
        f"{sum(lengths[1 : 1 + WINDOW]) / WINDOW:.1f} -> {sum(lengths[-WINDOW:]) / WINDOW:.1f}"
    )
    assert early > 0
    assert late >= REWARD_RATIO * early, (early, late)
    # the update ran: a finite KL, a rate kept within the KL rule's bounds, the exploration std learned
    assert all(math.isfinite(r["kl"]) and 1e-5 <= r["lr"] <= 1e-2 for r in rows[1:])
    assert rows[-1]["action_std"] != pytest.approx(0.5, abs=1e-4)


@pytest.mark.slow
def test_dagger_student_lowers_its_distillation_loss(stand_teacher, tmp_path):
    from robodreamer.training.student import distill_student

    run, _ = stand_teacher
    cfg = preset("student", "smoke", **STUDENT)
    t0 = time.perf_counter()
    summary = distill_student(cfg, run / "teacher.pt", tmp_path / "student")
    print(f"student: {cfg.iterations} iterations in {time.perf_counter() - t0:.1f} s")
    rows = _rows(tmp_path / "student")
    assert summary["iterations"] == cfg.iterations and [r["step"] for r in rows] == list(range(1, cfg.iterations + 1))
    loss = [r["loss_distill"] for r in rows]
    assert all(math.isfinite(x) and x > 0 for x in loss)
    first, last = loss[0], sum(loss[-5:]) / 5
    print(f"loss_distill {first:.5f} -> {last:.5f} (/{first / last:.2f})")
    assert first >= DISTILL_FACTOR * last, (first, last)
    # DAgger's mixing decayed linearly from beta0 = 1 over beta_iterations
    assert [r["beta"] for r in rows] == pytest.approx(
        [max(0.0, 1.0 - s / cfg.beta_iterations) for s in range(1, cfg.iterations + 1)]
    )
