"""Seeded learning test: the project's PPO (``TeacherLoss`` + ``compute_advantages`` +
``ppo_update`` + ``KLAdaptiveLR``) improves a policy on a cheap env.

The env is a batched 2-D point mass (single integrator) that must be driven to the origin:

- observation ``x`` in R^2, start uniform in [-1, 1]^2 (drawn from the env's own generator);
- action ``a`` in R^2, unbounded; the env clips it to [-1, 1] and moves ``x <- x + 0.1 * a``;
- reward ``-||x_{t+1}||^2`` per step; every episode lasts ``HORIZON = 20`` steps and ends
  with ``truncated=True`` (a time-out, never ``terminated``).

The best achievable per-step reward from a start ``x0`` is known in closed form (each
coordinate moves to 0 at the top speed 0.1 per step), so the test measures the learned policy
against the optimum on a fixed set of start states: the deterministic policy after training
must close at least 80% of the gap between the untrained policy and the optimum.

Collection uses TorchRL's ``Collector`` (the project's ``"single"`` collector) with a
``ProbabilisticActor`` (``IndependentNormal``, ``action_log_prob``) like ``make_ppo_actor``.
Everything runs on one CPU thread in well under a minute.
"""

from __future__ import annotations

import math
import time

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, check_env_specs
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from robodreamer import keys
from robodreamer.objectives import KLAdaptiveLR, TeacherLoss, compute_advantages, ppo_update

OBS = "observation"
DIM, HORIZON, DT = 2, 20, 0.1
STEP_COUNT = "step_count"


# --------------------------------------------------------------------------------------
# the env
# --------------------------------------------------------------------------------------
class PointMassEnv(EnvBase):
    """``num_envs`` 2-D point masses; state in the tensordict (``observation``, ``step_count``)."""

    def __init__(self, num_envs: int = 8, horizon: int = HORIZON, dt: float = DT, dim: int = DIM):
        super().__init__(batch_size=torch.Size([num_envs]))
        self.num_envs, self.horizon, self.dt, self.dim = num_envs, horizon, dt, dim
        self._gen = torch.Generator()
        n = num_envs
        self.observation_spec = Composite(
            {
                OBS: Unbounded(shape=(n, dim), dtype=torch.float32),
                STEP_COUNT: Unbounded(shape=(n, 1), dtype=torch.int64),
            },
            shape=(n,),
        )
        self.action_spec = Unbounded(shape=(n, dim), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {
                keys.DONE: Categorical(2, shape=(n, 1), dtype=torch.bool),
                keys.TERMINATED: Categorical(2, shape=(n, 1), dtype=torch.bool),
                keys.TRUNCATED: Categorical(2, shape=(n, 1), dtype=torch.bool),
            },
            shape=(n,),
        )

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed) if seed is not None else 0)

    def _not_done(self):
        return torch.zeros(self.num_envs, 1, dtype=torch.bool)

    def _reset(self, tensordict, **kwargs):
        # fresh values for every env: reset() keeps the old rows where "_reset" is False
        x = torch.rand(self.num_envs, self.dim, generator=self._gen) * 2.0 - 1.0
        return TensorDict(
            {
                OBS: x,
                STEP_COUNT: torch.zeros(self.num_envs, 1, dtype=torch.int64),
                keys.DONE: self._not_done(),
                keys.TERMINATED: self._not_done(),
                keys.TRUNCATED: self._not_done(),
            },
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        action = tensordict.get(keys.ACTION).clamp(-1.0, 1.0)
        x = tensordict.get(OBS) + self.dt * action
        count = tensordict.get(STEP_COUNT) + 1
        truncated = count >= self.horizon
        return TensorDict(
            {
                OBS: x,
                STEP_COUNT: count,
                keys.REWARD: -x.pow(2).sum(-1, keepdim=True),
                keys.DONE: truncated.clone(),
                keys.TERMINATED: self._not_done(),
                keys.TRUNCATED: truncated,
            },
            batch_size=self.batch_size,
        )


def optimal_mean_reward(x0: torch.Tensor, horizon: int = HORIZON, dt: float = DT) -> float:
    """Best mean per-step reward from the starts ``x0`` (N, dim): every coordinate goes to 0
    at the top speed ``dt`` per step (the clipped action bounds each coordinate separately)."""
    t = torch.arange(1, horizon + 1, dtype=x0.dtype)  # reward after steps 1..horizon
    left = (x0.abs().unsqueeze(1) - dt * t.view(1, -1, 1)).clamp_min(0.0)  # (N, T, dim)
    return float(-left.pow(2).sum(-1).mean())


# --------------------------------------------------------------------------------------
# actor, critic, evaluation
# --------------------------------------------------------------------------------------
class GaussianHead(nn.Module):
    """obs -> (loc = MLP(obs), scale = exp(state-independent learnable log-std))."""

    def __init__(self, obs_dim: int = DIM, act_dim: int = DIM, hidden: int = 32, init_std: float = 0.5):
        super().__init__()
        self.net = MLP(in_features=obs_dim, out_features=act_dim, num_cells=[hidden, hidden], activation_class=nn.Tanh)
        self.log_std = nn.Parameter(torch.full((act_dim,), math.log(init_std)))

    def forward(self, obs):
        loc = self.net(obs)
        return loc, self.log_std.exp().expand_as(loc)


def make_actor_critic(hidden: int = 32, init_std: float = 0.5):
    head = TensorDictModule(
        GaussianHead(hidden=hidden, init_std=init_std), in_keys=[OBS], out_keys=[keys.LOC, keys.SCALE]
    )
    actor = ProbabilisticActor(
        head,
        in_keys=[keys.LOC, keys.SCALE],
        out_keys=[keys.ACTION],
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
        log_prob_key=keys.ACTION_LOG_PROB,
    )
    critic = ValueOperator(
        MLP(in_features=DIM, out_features=1, num_cells=[hidden, hidden], activation_class=nn.Tanh), in_keys=[OBS]
    )
    return actor, critic


EVAL_ENVS, EVAL_SEED = 128, 12345


@torch.no_grad()
def evaluate(policy, num_envs: int = EVAL_ENVS, seed: int = EVAL_SEED) -> tuple[float, torch.Tensor]:
    """Mean per-step reward of ``policy`` (deterministic: the Gaussian's mean) over one
    episode from a fixed set of starts (the same ``seed`` gives the same starts); returns it
    with the starts (N, dim)."""
    env = PointMassEnv(num_envs)
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(HORIZON, policy, break_when_any_done=False)
    assert rollout.batch_size == (num_envs, HORIZON) and rollout["next", keys.TRUNCATED][:, -1].all()
    return float(rollout["next", keys.REWARD].mean()), rollout[OBS][:, 0]


def zero_policy(td):
    td.set(keys.ACTION, torch.zeros(*td.batch_size, DIM))
    return td


# --------------------------------------------------------------------------------------
# the training loop under test
# --------------------------------------------------------------------------------------
def train(
    seed: int = 0,
    iterations: int = 20,
    num_envs: int = 64,
    lr: float = 3e-3,
    min_lr: float = 1e-5,
    max_lr: float = 1e-2,
    desired_kl: float = 0.01,
    epochs: int = 4,
    minibatches: int = 4,
):
    """PPO with the project's loss and update on ``PointMassEnv``; returns
    ``(mean reward before, after, optimum, zero-action baseline, log)``."""
    torch.manual_seed(seed)
    actor, critic = make_actor_critic()
    loss = TeacherLoss(actor, critic, lambda_cons=0.0, entropy_coeff=0.0, gamma=0.95, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    sched = KLAdaptiveLR(optim, desired_kl=desired_kl, min_lr=min_lr, max_lr=max_lr)
    before, starts = evaluate(actor)
    zero, _ = evaluate(zero_policy)
    env = PointMassEnv(num_envs)
    env.set_seed(seed)
    collector = Collector(
        env,
        actor,
        frames_per_batch=num_envs * HORIZON,
        total_frames=iterations * num_envs * HORIZON,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    gen = torch.Generator().manual_seed(seed)
    log = []
    try:
        for batch in collector:
            assert batch.batch_size == (num_envs, HORIZON)
            compute_advantages(loss, batch)
            stats = ppo_update(
                loss,
                optim,
                batch,
                epochs=epochs,
                minibatches=minibatches,
                max_grad_norm=1.0,
                lr_schedule=sched,
                generator=gen,
            )
            collector.update_policy_weights_()
            log.append({"reward": float(batch["next", keys.REWARD].mean()), "kl": stats["kl"], "lr": stats["lr"]})
    finally:
        collector.shutdown()
        env.close()
    after, _ = evaluate(actor)
    return before, after, optimal_mean_reward(starts), zero, log


# --------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------
def test_point_mass_env_specs():
    env = PointMassEnv(4)
    env.set_seed(0)
    check_env_specs(env)
    rollout = env.rollout(HORIZON + 5, break_when_any_done=False)  # random actions, crosses one time-out
    assert rollout["next", keys.TRUNCATED][:, HORIZON - 1].all() and not rollout["next", keys.TERMINATED].any()
    assert (rollout[STEP_COUNT][:, HORIZON] == 0).all()  # auto-reset after the time-out
    # the starts come from the env's own generator: same seed, same starts
    env.set_seed(0)
    a = env.reset()[OBS]
    env.set_seed(0)
    assert torch.equal(env.reset()[OBS], a) and a.abs().max() <= 1.0
    assert optimal_mean_reward(torch.zeros(3, DIM)) == 0.0


# Measured on the 128 fixed evaluation starts (mean per-step reward; seeds 0-4 of the
# training loop): untrained deterministic policy -0.56 to -0.95 (-0.604 for seed 0), zero
# action -0.664, closed-form optimum -0.068. After 20 iterations (25 600 env steps) the
# policy scores -0.076 to -0.079: 98-99% of the way from its untrained score to the optimum
# (90-96% after 12 iterations, 74-90% after 8).
# MARGIN: the trained policy must close at least 80% of the gap between its untrained score
# and the optimum, i.e. after >= before + 0.8 * (optimum - before), and beat the zero-action
# baseline by at least ZERO_MARGIN (measured: by 0.59).
MARGIN = 0.8
ZERO_MARGIN = 0.3


def test_ppo_learns_point_mass(one_thread):
    """20 PPO iterations (64 envs x 20 steps each; 4 epochs x 4 minibatches; KL-adaptive Adam)
    must close >= 80% of the gap between the untrained deterministic policy's mean per-step
    reward (-0.604 for seed 0) and the optimum (-0.068), i.e. reach >= -0.175 (measured -0.076),
    and beat the zero action (-0.664) by >= 0.3."""
    t0 = time.perf_counter()
    before, after, optimum, zero, log = train(seed=0)
    elapsed = time.perf_counter() - t0
    gap_before, gap_after = optimum - before, optimum - after
    print(
        f"before {before:.4f} after {after:.4f} optimum {optimum:.4f} zero {zero:.4f} "
        f"closed {1 - gap_after / gap_before:.2f} ({elapsed:.1f} s)"
    )
    assert gap_before > 0.1  # the untrained policy is far from the optimum
    assert after >= before + MARGIN * gap_before
    assert after >= zero + ZERO_MARGIN
    assert after <= optimum + 1e-6  # sanity: nothing beats the closed-form optimum
    assert log[-1]["reward"] > log[0]["reward"]  # the collected (stochastic) reward rose too


def test_ppo_with_frozen_rate_does_not_learn(one_thread):
    """Negative control: the same loop (same seed, 20 iterations) with the rate pinned at 1e-7
    (measured: closes 0.2% of the gap) does not reach the margin, so the test can fail."""
    before, after, optimum, zero, log = train(seed=0, lr=1e-7, min_lr=1e-7, max_lr=1e-7)
    assert all(entry["lr"] == pytest.approx(1e-7) for entry in log)
    assert after < before + MARGIN * (optimum - before)
    assert abs(after - before) < 0.02
