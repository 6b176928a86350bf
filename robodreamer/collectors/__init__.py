"""Data collection helpers on top of TorchRL collectors.

- ``robodreamer.collectors.dagger``: :class:`TeacherRelabel` / :func:`make_dagger_policy`
  (per-step teacher labels and beta-mixing inside the collector policy),
  :class:`TeacherLabelHistory` (env transform carrying the label window for per-position
  distillation), :func:`make_dagger_transforms`, :class:`BetaSchedule`.
- ``robodreamer.collectors.distributed``: :func:`make_collector` (the stage configs'
  ``collector`` = single / multisync / multiasync / ray, with weight sync), :func:`init_ray`.
- ``robodreamer.collectors.storage``: :class:`CompactCollector` (a ``Collector`` whose batches
  leave out named ``("next", ...)`` copies) and :class:`DaggerCollector` (the student's: its
  windows stored once, at the root).
"""

from robodreamer.collectors.dagger import (
    TEACHER_ACTION_WINDOW,
    TEACHER_ACTION_WINDOW_VALID,
    BetaSchedule,
    TeacherLabelHistory,
    TeacherRelabel,
    make_dagger_policy,
    make_dagger_transforms,
)

__all__ = [
    "TeacherRelabel",
    "TeacherLabelHistory",
    "make_dagger_policy",
    "make_dagger_transforms",
    "BetaSchedule",
    "TEACHER_ACTION_WINDOW",
    "TEACHER_ACTION_WINDOW_VALID",
]
