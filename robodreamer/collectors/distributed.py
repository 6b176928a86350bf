"""The collector a training stage runs with: one process, several on this machine, or Ray.

:func:`make_collector` builds, from a stage config (``collector``, ``num_workers``,
``num_envs``, ``steps_per_env``, ``ray_address``):

- ``"single"``: ``Collector(env, policy)`` on one env of ``num_envs`` worlds (the default;
  the env is built by the caller, in this process);
- ``"multisync"``: ``MultiSyncCollector`` with ``num_workers`` processes of
  ``num_envs / num_workers`` worlds each; a batch is ``[num_workers, envs_per_worker, T]``
  (``num_envs × steps_per_env`` frames, as with ``"single"``);
- ``"multiasync"``: ``MultiAsyncCollector`` with the same workers; each batch is the
  ``[envs_per_worker, T]`` rollout of whichever worker finished first, so an iteration
  trains on ``1 / num_workers`` of the frames while the other workers keep collecting
  (their data may come from the policy of one update earlier);
- ``"ray"``: ``RayCollector`` (``sync=True``) with ``num_workers`` remote ``Collector``
  actors of ``envs_per_worker`` worlds each, batches ``[num_workers, envs_per_worker, T]``,
  on the cluster at ``ray_address`` (else ``$RAY_ADDRESS``, else a local one started here).

Weights: the stages call ``collector.update_policy_weights_()`` after every update. The
process collectors use ``SharedMemWeightSyncScheme(atomic=True)`` (workers keep private
copies and see new weights only at that call, never a half-written update); Ray uses
TorchRL's default ``RayWeightSyncScheme``. Both ship the whole module state, buffers
included (observation normalisers, the DAgger ``beta``).

Workers: each builds its env from a picklable :class:`WorkerEnvFactory` with its own seed
(``seed + worker``), ``num_envs / num_workers`` worlds and ``num_threads`` physics threads
(default: ``cpu_count / num_workers`` on this machine, 1 per Ray worker), and seeds its process's torch generator
with the same seed (exploration noise, DAgger beta draws: spawned processes would otherwise
all start from torch's fixed default seed and draw identical noise).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable

import torch

from robodreamer.training.config import COLLECTORS, envs_per_worker

__all__ = ["COLLECTORS", "WorkerEnvFactory", "make_collector", "init_ray", "ray_address", "worker_threads"]


def worker_threads(cfg) -> int | None:
    """Physics threads of one worker's env: ``cfg.num_threads`` when set; else, for the process
    collectors, this machine's ``cpu_count / num_workers``, and 1 for Ray (whose workers may sit
    on other machines; each Ray worker reserves that many CPUs)."""
    if cfg.num_threads is not None or cfg.collector == "single":
        return cfg.num_threads
    if cfg.collector == "ray":
        return 1
    return max(1, (os.cpu_count() or 1) // cfg.num_workers)


class WorkerEnvFactory:
    """Picklable env constructor for collector worker ``worker`` of ``cfg.num_workers``.

    Calls ``make_env(worker_cfg)`` where ``worker_cfg`` is ``cfg`` with ``num_envs / num_workers``
    envs, seed ``cfg.seed + worker``, the worker's physics threads and ``collector="single"``.
    Called in another process (a collector worker or a Ray actor), it first seeds that process's
    torch generator with the worker seed.
    """

    def __init__(self, make_env: Callable, cfg, worker: int):
        self.make_env = make_env
        self.worker = int(worker)
        self.cfg = dataclasses.replace(
            cfg,
            num_envs=envs_per_worker(cfg),
            seed=cfg.seed + self.worker,
            num_threads=worker_threads(cfg),
            collector="single",
            num_workers=1,
            ray_address=None,
        )
        self._creator_pid = os.getpid()

    def __call__(self):
        if os.getpid() != self._creator_pid:
            torch.manual_seed(self.cfg.seed)
        return self.make_env(self.cfg)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(worker={self.worker}, num_envs={self.cfg.num_envs}, seed={self.cfg.seed})"


def ray_address(cfg) -> str | None:
    """The Ray cluster to join: ``cfg.ray_address``, else ``$RAY_ADDRESS``, else None (start a local one)."""
    return cfg.ray_address or os.environ.get("RAY_ADDRESS") or None


def init_ray(address: str | None = None, num_cpus: int | None = None, **kwargs) -> bool:
    """Connect to the Ray cluster at ``address``, or start a local one (``num_cpus`` CPUs).

    A local cluster is bound to the loopback interface only (127.0.0.1; Ray's own
    single-machine mode, which it otherwise uses only on macOS / Windows), starts no
    dashboard and does not forward the workers' output (``kwargs`` override both). Returns True when this call
    started Ray, False when it was already running.
    """
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, **kwargs)
        return True
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # read by the raylet / GCS processes started below
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False  # this process has already read the variable at import
    kwargs.setdefault("include_dashboard", False)
    kwargs.setdefault("log_to_driver", False)  # errors still reach us as exceptions; this drops actor banners
    ray.init(num_cpus=num_cpus, **kwargs)
    return True


def make_collector(cfg, make_env: Callable, policy, *, env=None, collector_class=None):
    """The collector ``cfg.collector`` selects; ``make_env(cfg)`` builds one env of ``cfg.num_envs`` worlds.

    Args:
        cfg: a ``TeacherConfig`` / ``StudentConfig`` (collector, num_workers, num_envs,
            steps_per_env, seed, num_threads, ray_address).
        make_env: module-level function ``cfg -> env`` (picklable: workers call it).
        policy: the collector policy (a module; workers get a copy and receive its weights
            through ``update_policy_weights_()``).
        env: for ``"single"``, an env already built by the caller (else ``make_env(cfg)``).
        collector_class: the ``torchrl.collectors.Collector`` subclass that collects in this
            process (``"single"``) or in each worker (the others); default ``Collector``. The
            student passes :class:`robodreamer.collectors.storage.DaggerCollector`, whose batches
            leave out the ``"next"`` copies of its windows.

    Returns:
        ``(collector, env)``: ``env`` is the in-process env of ``"single"`` (the caller closes
        it after ``collector.shutdown()``), None for the others (their envs live in the workers).
    """
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

    epw = envs_per_worker(cfg)
    steps = cfg.steps_per_env
    worker_class = Collector if collector_class is None else collector_class
    if not (isinstance(worker_class, type) and issubclass(worker_class, Collector)):
        raise TypeError(f"collector_class must be a subclass of torchrl.collectors.Collector, got {worker_class!r}")
    if cfg.collector == "single":
        env = make_env(cfg) if env is None else env
        # Each batch is stacked into new tensors (use_buffers=False), so it can be handed out as
        # it is (return_same_td=True): no batch is ever written again, and the default's second
        # copy (stack into a preallocated buffer, then clone it) is saved. docs/env_design.md,
        # "2026-12-22, commit 29db147".
        return worker_class(
            env,
            policy,
            frames_per_batch=cfg.num_envs * steps,
            total_frames=-1,
            auto_register_policy_transforms=False,
            use_buffers=False,
            return_same_td=True,
        ), env
    if env is not None:
        env.close()
    factories = [WorkerEnvFactory(make_env, cfg, i) for i in range(cfg.num_workers)]
    if cfg.collector in ("multisync", "multiasync"):
        from torchrl.weight_update import SharedMemWeightSyncScheme

        cls = MultiSyncCollector if cfg.collector == "multisync" else MultiAsyncCollector
        frames = cfg.num_envs * steps if cfg.collector == "multisync" else epw * steps
        collector = cls(
            factories,
            policy,
            frames_per_batch=frames,
            total_frames=-1,
            auto_register_policy_transforms=False,
            collector_class=worker_class,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            num_threads=torch.get_num_threads(),  # this process keeps its threads for the update
        )
        return collector, None
    # ray
    from datetime import timedelta

    import torchrl.weight_update._ray as ray_sync
    from torchrl.collectors.distributed import RayCollector

    # TorchRL's Ray weight sync waits 60 s (a private module constant) for every remote
    # collector to join its TCP store; a worker that is still importing torch and building
    # its env on a loaded machine misses that and the run dies with DistStoreError (seen in
    # CI-like runs at load ~4 on 2 cores). Allow RAY_WEIGHT_SYNC_TIMEOUT_S (default 600 s).
    ray_sync._DIST_TIMEOUT = timedelta(seconds=float(os.environ.get("RAY_WEIGHT_SYNC_TIMEOUT_S", 600)))

    address = ray_address(cfg)
    init_ray(address, num_cpus=None if address else max(os.cpu_count() or 1, cfg.num_workers))
    cpus = worker_threads(cfg) or 1
    # total_frames=-1 is documented as endless, but RayCollector 0.15's iterators test
    # `collected_frames < total_frames` and so stop at once: pass a frame count never reached
    collector = RayCollector(
        factories,
        policy,
        frames_per_batch=cfg.num_envs * steps,
        total_frames=sys.maxsize,
        sync=True,
        collector_class=worker_class,
        collector_kwargs={"auto_register_policy_transforms": False},
        remote_configs={"num_cpus": cpus},
        num_collectors=cfg.num_workers,
    )
    collector.update_policy_weights_()  # connect the weight sync before the first batch
    return collector, None
