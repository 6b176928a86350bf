"""What a collected batch stores: :class:`CompactCollector` leaves named ``("next", ...)``
entries out of the batches it returns.

A TorchRL collector stores every step's whole carrier: the root entries (what the policy
read) and the ``"next"`` entries (what the env returned). An entry the env carries from step
to step, such as a history window, is then stored twice: ``("next", window)`` at step t is the
root ``window`` at step t + 1 (unless the episode ended at t), and the DAgger label window's
``"next"`` entry is the root one of the same step. For the student's DAgger batches the
windows are most of the bytes: at 64 envs x 24 steps (the CPU preset), 156 MB per batch with
both copies against 84 MB without the ``"next"`` ones. The distillation loss reads only the
root windows (and ``("next", "teacher_obs")``), so the student's collector,
:class:`DaggerCollector`, does not store the ``"next"`` copies.

This is TorchRL's own ``compact_obs`` mechanism (the collector excludes the keys from each
step's stored snapshot and from its preallocated batch; the env, the transforms and the
policy see the full carrier) with our own key list: ``compact_obs=True`` drops every
observation under ``"next"``, including the tracking metrics and reward terms the training
log reads and the clean observation the consistency loss reads.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

from tensordict.utils import NestedKey
from torchrl.collectors import Collector

from robodreamer import keys

__all__ = ["CompactCollector", "DaggerCollector"]


class CompactCollector(Collector):
    """``torchrl.collectors.Collector`` whose batches leave out ``("next", key)`` for each of
    ``drop_next_keys`` (default: the class attribute; other arguments as ``Collector``).

    Only what is stored changes: each step still runs on the full carrier, so the env, its
    transforms and the policy see exactly what a plain ``Collector`` gives them, and every
    stored entry holds the same values. On a TorchRL without the ``compact_obs`` hook this
    relies on, it warns and stores everything. A subclass that sets ``drop_next_keys`` is a
    plain class, so process and Ray collectors can build it in their workers
    (``robodreamer.collectors.distributed.make_collector(collector_class=...)``).
    """

    drop_next_keys: tuple[NestedKey, ...] = ()

    def __init__(self, *args, drop_next_keys: Sequence[NestedKey] | None = None, **kwargs):
        if kwargs.get("compact_obs"):
            raise ValueError("CompactCollector drops its own keys: do not pass compact_obs=True")
        drop = self.drop_next_keys if drop_next_keys is None else tuple(drop_next_keys)
        self._drop_next = tuple(("next", *k) if isinstance(k, tuple) else ("next", k) for k in drop)
        super().__init__(*args, **kwargs)
        if self._drop_next and getattr(self, "_compact_next_keys", None) != self._drop_next:
            warnings.warn(
                "this TorchRL's Collector has no compact_obs hook (_setup_compact_obs): the batches "
                f"store {[k[1:] for k in self._drop_next]} under 'next' as well",
                stacklevel=2,
            )

    def _setup_compact_obs(self, compact_obs: bool) -> None:  # TorchRL's hook, called from Collector.__init__
        self.compact_obs = bool(self._drop_next)
        self._compact_next_keys = self._drop_next


class DaggerCollector(CompactCollector):
    """The student's DAgger collection: its batches keep the windows (policy, teacher, clean,
    the teacher's labels, with their valid / mask entries) at the root only. The distillation
    loss reads the root windows and ``("next", "teacher_obs")``; the training log reads the
    ``"next"`` rewards, dones, step counts and metrics, all still stored."""

    drop_next_keys = (
        keys.POLICY_WINDOW,
        keys.POLICY_WINDOW_VALID,
        keys.POLICY_WINDOW_MASK,
        keys.TEACHER_WINDOW,
        keys.TEACHER_WINDOW_VALID,
        keys.TEACHER_ACTION_WINDOW,
        keys.TEACHER_ACTION_WINDOW_VALID,
        keys.CLEAN_WINDOW,
        keys.CLEAN_WINDOW_VALID,
    )
