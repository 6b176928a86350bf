"""PPO's two clips, by hand (``robodreamer.objectives.ppo.TeacherLoss``, TorchRL's ``ClipPPOLoss``):

- the clipped value loss: ``max((R - V)^2, (R - (V_old + clip(V - V_old, -e, e)))^2)``,
  mean over the samples, times ``critic_coeff``; a prediction that moves past the clip range
  towards its target is charged at the clipped prediction and gets no gradient;
- the surrogate for a negative advantage: with ``r < 1 - epsilon`` and ``A < 0`` the objective
  is ``min(r A, (1 - epsilon) A) = (1 - epsilon) A`` and its gradient is exactly zero.

Every expected number is worked out in the comments; the critic's prediction of sample ``i`` is
its weight ``w_i`` (a bias-free linear layer on a one-hot input), so ``d loss / d w_i`` is the
per-sample gradient.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import LastLocScale
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from robodreamer import keys
from robodreamer.objectives.ppo import TeacherLoss

ONE_HOT = "one_hot"
C = 0.5 * math.log(2 * math.pi)  # log N(a | loc, 1) = -(a - loc)^2 / 2 - C


def make_actor():
    """N(loc = last slot of the action sequence, scale = 1), one action dim."""
    head = TensorDictModule(LastLocScale(1, 1.0), in_keys=[keys.ACTION_SEQUENCE], out_keys=[keys.LOC, keys.SCALE])
    return ProbabilisticActor(
        head, in_keys=[keys.LOC, keys.SCALE], distribution_class=IndependentNormal, return_log_prob=True
    )


def make_value_critic(values):
    """V(sample i) = w_i: a bias-free Linear(n, 1) on a one-hot input, weights = ``values``."""
    net = nn.Linear(len(values), 1, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([values]))
    return ValueOperator(net, in_keys=[ONE_HOT]), net


def make_batch(old_values, targets, ratios=None, advantages=None, seq=None):
    n = len(old_values)
    ratios = torch.ones(n) if ratios is None else torch.tensor(ratios)
    new_lp = torch.full((n,), -0.5 - C)  # a = 1, loc = 0
    return TensorDict(
        {
            keys.ACTION_SEQUENCE: torch.zeros(n, 2, 1) if seq is None else seq,
            keys.ACTION: torch.ones(n, 1),
            keys.ACTION_LOG_PROB: new_lp - ratios.log(),  # the stored log-probs give the ratios r
            keys.LOC: torch.zeros(n, 1),
            keys.SCALE: torch.ones(n, 1),
            ONE_HOT: torch.eye(n),
            "advantage": torch.zeros(n, 1) if advantages is None else torch.tensor(advantages).reshape(n, 1),
            "value_target": torch.tensor(targets).reshape(n, 1),
            keys.STATE_VALUE: torch.tensor(old_values).reshape(n, 1),  # V_old, the clip's centre
        },
        batch_size=[n],
    )


# sample | V_old | V (new) | R    | (R - V)^2 | V clipped (e 0.2) | (R - V_clip)^2 | charged | d charged / dV
#   0    |  0.0  |  1.0    |  2.0 | 1.00      | 0.2               | 3.24           | 3.24    | 0   (past the clip, towards R)
#   1    |  0.0  |  1.0    |  0.5 | 0.25      | 0.2               | 0.09           | 0.25    | 2 (1.0 - 0.5) = 1.0
#   2    |  1.0  |  0.5    |  1.5 | 1.00      | 0.8               | 0.49           | 1.00    | 2 (0.5 - 1.5) = -2.0
# (past, away from R)
#   3    |  0.0  |  0.1    |  1.0 | 0.81      | 0.1 (inside)      | 0.81           | 0.81    | 2 (0.1 - 1.0) = -1.8
#   4    |  1.0  |  0.5    | -1.0 | 2.25      | 0.8               | 3.24           | 3.24    | 0   (past the clip, down towards R)
OLD = [0.0, 0.0, 1.0, 0.0, 1.0]
NEW = [1.0, 1.0, 0.5, 0.1, 0.5]
TARGET = [2.0, 0.5, 1.5, 1.0, -1.0]


def test_clipped_value_loss_by_hand():
    critic, net = make_value_critic(NEW)
    loss = TeacherLoss(
        make_actor(),
        critic,
        lambda_cons=0.0,
        entropy_coeff=0.0,
        clip_epsilon=0.2,
        critic_coeff=0.5,
        advantage_normalization="none",
    )
    out = loss(make_batch(OLD, TARGET))
    charged = torch.tensor([3.24, 0.25, 1.00, 0.81, 3.24])
    # mean 8.54 / 5 = 1.708, times critic_coeff 0.5 = 0.854
    assert out["loss_critic"].item() == pytest.approx(0.5 * charged.mean().item(), abs=1e-6)
    assert out["loss_critic"].item() == pytest.approx(0.854, abs=1e-6)
    # four of the five predictions moved more than 0.2 from V_old (sample 3 moved 0.1)
    assert out["value_clip_fraction"].item() == pytest.approx(0.8, abs=1e-7)
    out["loss_critic"].backward()
    # d loss / d w_i = critic_coeff / n * d charged_i / dV_i = 0.1 * (0, 1.0, -2.0, -1.8, 0)
    grad = net.weight.grad.flatten()
    assert torch.allclose(grad, torch.tensor([0.0, 0.1, -0.2, -0.18, 0.0]), atol=1e-6)
    assert grad[0].item() == 0.0 and grad[4].item() == 0.0  # exactly zero past the clip, towards the target


def test_value_clip_as_a_float_and_off():
    # clip_value=0.5: sample 0's V_clip = 0.5 -> (2 - 0.5)^2 = 2.25 > 1.0; sample 1: 0.5 -> 0 < 0.25;
    # sample 2: V - V_old = -0.5 is inside -> 1.0; sample 3 -> 0.81; sample 4: V_clip = 0.5 = V -> 2.25
    critic, _ = make_value_critic(NEW)
    loose = TeacherLoss(
        make_actor(),
        critic,
        lambda_cons=0.0,
        entropy_coeff=0.0,
        clip_epsilon=0.2,
        clip_value=0.5,
        critic_coeff=1.0,
        advantage_normalization="none",
    )
    out = loose(make_batch(OLD, TARGET))
    assert out["loss_critic"].item() == pytest.approx((2.25 + 0.25 + 1.0 + 0.81 + 2.25) / 5, abs=1e-6)  # 1.312
    assert out["value_clip_fraction"].item() == pytest.approx(0.4, abs=1e-7)  # samples 0 and 1 (|dV| = 1 > 0.5)
    # clip_value=False: the plain squared error (1 + 0.25 + 1 + 0.81 + 2.25) / 5
    critic, _ = make_value_critic(NEW)
    plain = TeacherLoss(
        make_actor(),
        critic,
        lambda_cons=0.0,
        entropy_coeff=0.0,
        clip_epsilon=0.2,
        clip_value=False,
        critic_coeff=1.0,
        advantage_normalization="none",
    )
    out = plain(make_batch(OLD, TARGET))
    assert out["loss_critic"].item() == pytest.approx(5.31 / 5, abs=1e-6)
    assert "value_clip_fraction" not in out.keys()


def test_negative_advantage_below_the_clip_is_one_minus_epsilon_times_a_with_zero_gradient():
    eps = 0.2
    critic, _ = make_value_critic([0.0] * 5)
    loss = TeacherLoss(
        make_actor(), critic, lambda_cons=0.0, entropy_coeff=0.0, clip_epsilon=eps, advantage_normalization="none"
    )
    # sample | r   | A    | r A   | clip(r) A        | min    | clipped branch chosen?
    #   0    | 0.5 | -1.0 | -0.5  | 0.8 x -1 = -0.8  | -0.8   | yes: (1 - eps) A, no gradient
    #   1    | 0.5 | +1.0 | +0.5  | 0.8              | +0.5   | no (r A is smaller)
    #   2    | 1.5 | -1.0 | -1.5  | 1.2 x -1 = -1.2  | -1.5   | no (a harmful move is never clipped)
    #   3    | 0.6 | -2.0 | -1.2  | 0.8 x -2 = -1.6  | -1.6   | yes: (1 - eps) A
    #   4    | 0.9 | +1.0 | +0.9  | 0.9 (inside)     | +0.9   | inside the range: nothing to clip
    ratios, adv = [0.5, 0.5, 1.5, 0.6, 0.9], [-1.0, 1.0, -1.0, -2.0, 1.0]
    seq = torch.zeros(5, 2, 1, requires_grad=True)  # loc_i = seq[i, -1]: the per-sample gradient lands here
    out = loss(make_batch([0.0] * 5, [0.0] * 5, ratios, adv, seq=seq))
    gains = torch.tensor([(1 - eps) * -1.0, 0.5, -1.5, (1 - eps) * -2.0, 0.9])
    # -(-0.8 + 0.5 - 1.5 - 1.6 + 0.9) / 5 = 0.5
    assert out["loss_objective"].item() == pytest.approx(-gains.mean().item(), abs=1e-6)
    assert out["loss_objective"].item() == pytest.approx(0.5, abs=1e-6)
    # the objective of sample 0 alone is exactly (1 - eps) A
    one_critic, _ = make_value_critic([0.0])
    one_loss = TeacherLoss(
        make_actor(), one_critic, lambda_cons=0.0, entropy_coeff=0.0, clip_epsilon=eps, advantage_normalization="none"
    )
    one = one_loss(make_batch([0.0], [0.0], [0.5], [-1.0]))
    assert one["loss_objective"].item() == pytest.approx(-(1 - eps) * -1.0, abs=1e-6)
    # log-weights clamped: samples 0, 1 (0.5 < 0.8), 2 (1.5 > 1.2) and 3 (0.6 < 0.8), not 4
    assert out["clip_fraction"].item() == pytest.approx(0.8, abs=1e-7)
    out["loss_objective"].backward()
    # unclipped samples: d(-r A / n) / d loc = -A r (a - loc) / n with a - loc = 1:
    # sample 1: -0.5 / 5 = -0.1; sample 2: 1.5 / 5 = 0.3; sample 4: -0.9 / 5 = -0.18; clipped 0 and 3: exactly 0
    g = seq.grad[:, -1, 0]
    assert g[0].item() == 0.0 and g[3].item() == 0.0
    assert torch.allclose(g, torch.tensor([0.0, -0.1, 0.3, 0.0, -0.18]), atol=1e-6)
    assert torch.equal(seq.grad[:, 0], torch.zeros(5, 1))  # only the last slot is the action's mean
