"""Training objectives (docs/method.md §4).

- :class:`ConsistencyLoss` / :func:`consistency_loss`: next-observation consistency.
- :class:`TeacherLoss` (stage I): ``ClipPPOLoss`` + lambda * consistency, with
  :func:`compute_advantages` (GAE before flattening), :func:`ppo_update` and the
  KL-adaptive learning rate :class:`KLAdaptiveLR` (:func:`gaussian_kl`).
- :class:`DistillationLoss` (stage II): per-position action MSE to the teacher's labels +
  lambda * consistency.

Every loss returns a TensorDict whose ``loss_*`` entries sum to the total
(:func:`total_loss`). See ``docs/objectives.md``.
"""

from robodreamer.objectives.consistency import ConsistencyLoss, consistency_loss, consistency_targets, masked_mean
from robodreamer.objectives.distill import TEACHER_ACTION_WINDOW, TEACHER_ACTION_WINDOW_VALID, DistillationLoss
from robodreamer.objectives.lr_schedule import KLAdaptiveLR, gaussian_kl
from robodreamer.objectives.ppo import (
    TeacherLoss,
    compute_advantages,
    minibatch_update,
    policy_kl,
    ppo_update,
    total_loss,
)

__all__ = [
    "ConsistencyLoss",
    "consistency_loss",
    "consistency_targets",
    "masked_mean",
    "TeacherLoss",
    "compute_advantages",
    "ppo_update",
    "minibatch_update",
    "policy_kl",
    "total_loss",
    "KLAdaptiveLR",
    "gaussian_kl",
    "DistillationLoss",
    "TEACHER_ACTION_WINDOW",
    "TEACHER_ACTION_WINDOW_VALID",
]
