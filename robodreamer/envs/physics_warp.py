"""Batched G1 physics on MuJoCo Warp (``mujoco-warp`` + ``warp-lang``): the GPU backend.

:class:`WarpBatch` has the interface of :class:`robodreamer.envs.physics.MujocoBatch`, so
``G1TrackingEnv`` runs on either (``G1TrackingConfig.physics_backend = "mujoco" | "warp"``):
the env keeps the (N, 1+nq+nv) float64 host state (``time, qpos, qvel``) as the source of
truth and edits it in place (resets, pushes); each :meth:`step` uploads it, runs ``nsub``
``mujoco_warp.step`` calls over all N worlds with the substep's PD targets in ``ctrl``,
and downloads the new state, the per-world capacity-overflow flags and the contact
sensors of every substep. Observations, rewards and terminations stay the env's torch
code on the host (forward kinematics from qpos/qvel, as with the C backend).

Domain randomisation maps onto MJWarp's batched model fields (leading dim N, world w
reads row ``w % N``): foot-geom sliding friction -> ``geom_friction``, contact damping
ratio -> ``geom_solref``, torso COM offset -> ``body_ipos`` (docs/scale_out.md lists what
is and is not supported).

Differences from the C backend, by construction:
- MJWarp computes in float32 (C MuJoCo in float64); the host state is float64 but is
  rounded to float32 at every upload;
- the solver warm start (``qacc_warmstart``) lives on the device and carries over from one
  control step to the next (``mujoco.rollout`` starts every call cold); a world whose state
  is rewritten (:meth:`set_state`) gets a zero warm start;
- a world whose constraint or contact buffers overflow (``nefc > njmax``, broadphase /
  narrowphase / CCD capacity) has dropped constraints for that step: it is reported as
  diverged (the env re-initialises it) and counted in :attr:`overflow_count`.

On a CUDA device the substep loop (ctrl copy, ``step``, sensor copy) is captured into a CUDA
graph at the second step (the first runs uncaptured, so that every kernel is loaded) and
replayed from then on (not yet run on a GPU: docs/scale_out.md); on the CPU device it is launched kernel by kernel
(Warp's CPU backend runs each kernel on one thread: it is for development and tests only).

Kernels are compiled on first use (about 30 s on this 2-core CPU for the G1 model) and
cached by Warp in ``warp.config.kernel_cache_dir``: ``$WARP_CACHE_PATH`` when set, else the
user cache dir (``~/.cache/warp/<version>``); later processes load them in about 1 s.
"""

from __future__ import annotations

import copy
import os

import mujoco
import numpy as np

from robodreamer.envs.physics import DIVERGENCE_QVEL_LIMIT, WorldParams, init_model_lookups

#: Per-world constraint / contact capacity. The C backend peaked at 10 contacts and 40
#: constraint rows per world over 150 random-action steps of 32 worlds (falls included).
DEFAULT_NCONMAX = 64
DEFAULT_NJMAX = 128

_INSTALL_HINT = "the 'warp' physics backend needs mujoco-warp and warp-lang: pip install 'robodreamer[warp]'"


def import_warp():
    """``(warp, mujoco_warp)``, initialised quietly; ImportError with the install hint when missing."""
    try:
        import mujoco_warp as mjw
        import warp as wp
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(f"{_INSTALL_HINT} ({exc})") from exc
    if "WARP_LOG_LEVEL" not in os.environ:
        wp.config.log_level = wp.LOG_WARNING  # no line per compiled / loaded module
    wp.init()
    return wp, mjw


class WarpBatch:
    """N G1 worlds on MuJoCo Warp; same interface as :class:`~robodreamer.envs.physics.MujocoBatch`.

    Args:
        model: the compiled G1 scene (``robodreamer.assets.load_g1_model``).
        num_worlds: N.
        num_threads: accepted for interface compatibility and ignored (Warp schedules the
            device; its CPU backend is single-threaded).
        contact_threshold: net contact force (N) above which a body counts as touching.
        device: Warp device (``"cpu"``, ``"cuda"``, ``"cuda:0"``, ...).
        nconmax, njmax: per-world contact / constraint-row capacity.
        graph: capture the substep loop in a CUDA graph (CUDA devices only; None = on CUDA).

    Attributes:
        state: (N, 1+nq+nv) float64 host state ``[time, qpos, qvel]``.
        qpos, qvel: (N, nq) / (N, nv) views into ``state``; editing them edits the worlds.
        diverged: (N,) bool, set by the last :meth:`step`.
        contact_count: (N,) number of non-end-effector bodies with a net contact force above
            the threshold in any substep of the last step.
        overflow_count: worlds reported diverged because MJWarp's buffers overflowed.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        num_worlds: int,
        num_threads: int | None = None,
        contact_threshold: float = 1.0,
        device: str = "cpu",
        nconmax: int = DEFAULT_NCONMAX,
        njmax: int = DEFAULT_NJMAX,
        graph: bool | None = None,
    ):
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if model.na or model.nmocap:
            raise ValueError("WarpBatch expects a model without actuator activations or mocap bodies")
        wp, mjw = import_warp()
        self._wp, self._mjw = wp, mjw
        self.device = wp.get_device(device)
        self.model = model
        self.num_worlds = num_worlds
        self.num_threads = 1
        self.contact_threshold = contact_threshold
        nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        assert nstate == 1 + model.nq + model.nv, "unexpected physics state layout"
        self.state = np.zeros((num_worlds, nstate))
        self.qpos = self.state[:, 1 : 1 + model.nq]
        self.qvel = self.state[:, 1 + model.nq :]

        init_model_lookups(self, model, num_worlds)
        self.overflow_count = 0

        from mujoco_warp._src.types import OverflowType

        self._capacity_flags = int(
            OverflowType.NEFC
            | OverflowType.NJMAX_NNZ
            | OverflowType.BROADPHASE
            | OverflowType.NARROWPHASE
            | OverflowType.CCD
        )
        with wp.ScopedDevice(self.device):
            batched = {"geom_friction": num_worlds, "geom_solref": num_worlds, "body_ipos": num_worlds}
            self.wmodel = mjw.put_model(model, batch_sizes=batched)
            self.wmodel.opt.warn_overflow = 0  # overflows are read back per world instead of printed
            self.wdata = mjw.make_data(model, nworld=num_worlds, nconmax=nconmax, njmax=njmax)
        self._nominal = {
            "geom_friction": np.repeat(model.geom_friction[None].astype(np.float32), num_worlds, axis=0),
            "geom_solref": np.repeat(model.geom_solref[None].astype(np.float32), num_worlds, axis=0),
            "body_ipos": np.repeat(model.body_ipos[None].astype(np.float32), num_worlds, axis=0),
        }
        self._fresh = np.ones(num_worlds, dtype=bool)  # worlds whose warm start must be cleared
        self._graph_enabled = self.device.is_cuda if graph is None else bool(graph) and self.device.is_cuda
        self._graphs: dict[int, object] = {}
        self._warm: set[int] = set()  # nsub values already stepped once without a graph
        self._targets = None  # (nsub, N, nu) device buffer
        self._sensors = None  # (nsub, N, nsensordata) device buffer
        self._nsub = 0

    # ------------------------------------------------------------------ parameters
    def set_params(self, params: WorldParams | None) -> None:
        """Write every world's randomised parameters into the batched model fields."""
        self.params = params
        fields = {k: v.copy() for k, v in self._nominal.items()}
        if params is not None:
            fields["geom_friction"][:, self._foot_geoms, 0] = params.foot_friction[:, None]
            fields["geom_solref"][:, self._robot_geoms, 1] = params.restitution_dampratio[:, None]
            fields["body_ipos"][:, self._torso_body] = self._base_ipos + params.torso_com_offset
        for name, value in fields.items():
            getattr(self.wmodel, name).assign(value)

    # ------------------------------------------------------------------ state io
    def set_state(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Overwrite the state of worlds ``ids`` (qpos (k, 36), qvel (k, 35)); time restarts at 0."""
        self.state[ids, 0] = 0.0
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self.diverged[ids] = False
        self._fresh[ids] = True

    def _buffers(self, nsub: int) -> None:
        if nsub == self._nsub:
            return
        self._graphs.clear()  # captured graphs point at the old buffers
        self._warm.clear()
        wp = self._wp
        n, nu, ns = self.num_worlds, self.model.nu, max(1, self.model.nsensordata)
        self._targets = wp.zeros((nsub, n, nu), dtype=float, device=self.device)
        self._sensors = wp.zeros((nsub, n, ns), dtype=float, device=self.device)
        self._nsub = nsub

    def _substeps(self, nsub: int) -> None:
        wp, mjw, d = self._wp, self._mjw, self.wdata
        for s in range(nsub):
            wp.copy(d.ctrl, self._targets[s])
            mjw.step(self.wmodel, d)
            if self.model.nsensordata:
                wp.copy(self._sensors[s], d.sensordata)

    def step(self, targets: np.ndarray, nsub: int, imu_offset=None) -> None:
        """Advance every world by ``nsub`` physics steps.

        Args:
            targets: (N, nsub, 29) PD position targets for each substep (rad), or (N, 29)
                to hold one target for all substeps.
            imu_offset: ignored (``MujocoBatch.step``'s signature; this backend returns no
                kinematics, the env reads them from the states).
        """
        wp, d = self._wp, self.wdata
        if targets.ndim == 2:
            targets = np.repeat(targets[:, None], nsub, axis=1)
        self._buffers(nsub)
        t_expected = self.state[:, 0] + nsub * self.model.opt.timestep
        with wp.ScopedDevice(self.device):
            d.time.assign(self.state[:, 0].astype(np.float32))
            d.qpos.assign(self.qpos.astype(np.float32))
            d.qvel.assign(self.qvel.astype(np.float32))
            if self._fresh.any():
                warm = d.qacc_warmstart.numpy()
                warm[self._fresh] = 0.0
                d.qacc_warmstart.assign(warm)
                self._fresh[:] = False
            d.overflow.zero_()
            self._targets.assign(np.ascontiguousarray(targets.transpose(1, 0, 2), dtype=np.float32))
            graph = self._graphs.get(nsub)
            if graph is not None:
                wp.capture_launch(graph)
            elif self._graph_enabled and nsub in self._warm:
                # capture after one uncaptured step, so every kernel is compiled and loaded already
                with wp.ScopedCapture() as capture:
                    self._substeps(nsub)
                graph = self._graphs[nsub] = capture.graph
                wp.capture_launch(graph)
            else:
                self._substeps(nsub)
                self._warm.add(nsub)
            wp.synchronize_device(self.device)
            new_time = d.time.numpy().astype(np.float64)
            new_qpos = d.qpos.numpy().astype(np.float64)
            new_qvel = d.qvel.numpy().astype(np.float64)
            overflow = (d.overflow.numpy() & self._capacity_flags) != 0
            sens = self._sensors.numpy()  # (nsub, N, nsensordata)
        new = np.concatenate([new_time[:, None], new_qpos, new_qvel], axis=1)
        finite = np.isfinite(new).all(axis=1)
        with np.errstate(invalid="ignore"):
            bad = ~finite | (np.abs(new_qvel).max(axis=1) > DIVERGENCE_QVEL_LIMIT)
        bad |= np.abs(new_time - t_expected) > 0.5 * self.model.opt.timestep
        self.overflow_count += int((overflow & ~bad).sum())
        self.diverged = bad | overflow
        self.state[:] = new
        forces = sens[:, :, self._contact_adr[:, None] + np.arange(3)]  # (nsub, N, bodies, 3)
        touching = (np.linalg.norm(forces, axis=-1) > self.contact_threshold).any(axis=0)
        self.contact_count = touching.sum(axis=1)

    def host_model(self, i: int) -> mujoco.MjModel:
        """A C ``MjModel`` with world ``i``'s randomised parameters (built on demand)."""
        if self.params is None:
            return self.model
        m, p = copy.copy(self.model), self.params
        m.geom_friction[self._foot_geoms, 0] = p.foot_friction[i]
        m.geom_solref[self._robot_geoms, 1] = p.restitution_dampratio[i]
        m.body_ipos[self._torso_body] = self._base_ipos + p.torso_com_offset[i]
        return m

    def mjdata(self, i: int) -> mujoco.MjData:
        """A fresh C ``MjData`` holding world ``i``'s state with kinematics computed (for tools)."""
        m = self.host_model(i)
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, self.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(m, d)
        return d

    def close(self) -> None:
        self._graphs.clear()
        self.wdata = None
        self.wmodel = None
