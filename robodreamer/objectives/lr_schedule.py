"""KL-adaptive learning rate (rsl_rl's rule, docs/task_spec.md §5) and the exact Gaussian KL.

rsl_rl adapts the rate after every minibatch with the minibatch's KL. Here it is applied
once per PPO iteration with the exact KL between the policy that collected the batch and
the policy after the update, over the whole batch: this works (docs/experiment_log.md, "2026-12-13, commit 03d1dd5"),
while per-minibatch adaptation on TorchRL's sample-based ``kl_approx`` drove the rate to
its floor.
"""

from __future__ import annotations

import math

import torch

__all__ = ["gaussian_kl", "KLAdaptiveLR"]


def gaussian_kl(old_loc, old_scale, new_loc, new_scale) -> torch.Tensor:
    """``KL(N(old) || N(new))`` of diagonal Gaussians, summed over the last (action) dim.

    ``sum_i log(s1_i / s0_i) + (s0_i^2 + (m0_i - m1_i)^2) / (2 s1_i^2) - 1/2`` with
    ``(m0, s0)`` the old and ``(m1, s1)`` the new parameters (the direction rsl_rl uses).
    Shapes broadcast; returns ``(...)``.
    """
    var_new = new_scale.pow(2)
    kl = torch.log(new_scale / old_scale) + (old_scale.pow(2) + (old_loc - new_loc).pow(2)) / (2.0 * var_new) - 0.5
    return kl.sum(-1)


class KLAdaptiveLR:
    """rsl_rl's adaptive learning rate, stepped with a measured KL.

    ``step(kl)``: ``lr /= factor`` if ``kl > 2 * desired_kl``; ``lr *= factor`` if
    ``0 < kl < desired_kl / 2``; clamped to ``[min_lr, max_lr]``; written to every param
    group of ``optimizer``. A non-finite KL leaves the rate unchanged.

    Args:
        optimizer: the optimiser whose rate is adapted.
        lr: initial rate (default: the optimiser's first group's ``lr``), clamped to the
            bounds and written to all groups.
        desired_kl: target KL (0.01).
        factor: multiplicative step (1.5).
        min_lr, max_lr: bounds (1e-5, 1e-2).
        groups: indices of the param groups the rate is written to (default: all); a group
            left out (e.g. a critic with a fixed rate) keeps its own ``lr``.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        lr: float | None = None,
        desired_kl: float = 0.01,
        factor: float = 1.5,
        min_lr: float = 1e-5,
        max_lr: float = 1e-2,
        groups: list[int] | None = None,
    ):
        if desired_kl <= 0:
            raise ValueError(f"desired_kl must be > 0, got {desired_kl}")
        if factor <= 1:
            raise ValueError(f"factor must be > 1, got {factor}")
        if not 0 < min_lr <= max_lr:
            raise ValueError(f"need 0 < min_lr <= max_lr, got {min_lr}, {max_lr}")
        self.optimizer = optimizer
        n_groups = len(optimizer.param_groups)
        self.groups = list(range(n_groups)) if groups is None else [int(g) for g in groups]
        if not self.groups or any(not 0 <= g < n_groups for g in self.groups):
            raise ValueError(f"groups must be a non-empty list of param-group indices in [0, {n_groups}), got {groups}")
        self.desired_kl = float(desired_kl)
        self.factor = float(factor)
        self.min_lr = float(min_lr)
        self.max_lr = float(max_lr)
        start = optimizer.param_groups[self.groups[0]]["lr"] if lr is None else lr
        self.lr = self._clamp(float(start))
        self._apply()

    def _clamp(self, lr: float) -> float:
        return min(self.max_lr, max(self.min_lr, lr))

    def _apply(self) -> None:
        for g in self.groups:
            self.optimizer.param_groups[g]["lr"] = self.lr

    def step(self, kl) -> float:
        """Adapt with the measured KL (float or 0-d tensor); returns the new rate."""
        kl = float(kl)
        if math.isfinite(kl):
            if kl > 2.0 * self.desired_kl:
                self.lr = self._clamp(self.lr / self.factor)
            elif 0.0 < kl < 0.5 * self.desired_kl:
                self.lr = self._clamp(self.lr * self.factor)
        self._apply()
        return self.lr

    def state_dict(self) -> dict:
        return {"lr": self.lr}

    def load_state_dict(self, state: dict) -> None:
        self.lr = self._clamp(float(state["lr"]))
        self._apply()

    def __repr__(self) -> str:
        return (
            f"KLAdaptiveLR(lr={self.lr:g}, desired_kl={self.desired_kl}, factor={self.factor}, "
            f"bounds=[{self.min_lr:g}, {self.max_lr:g}])"
        )
