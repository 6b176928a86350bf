"""Batched C-MuJoCo physics for N G1 worlds.

Each control step is one C++ call over all worlds (threads, no Python per world or per
substep): it takes the (N, 1+nq+nv) physics state and the (N, decimation, 29) PD targets and
advances every world by ``decimation`` substeps. Two paths give bit-identical states:

- the env kernel's ``step_worlds`` op (``csrc/step_worlds.cpp``, built by
  ``robodreamer.envs.kernel``; the default where the kernel builds and the step passes its
  check, :func:`native_step_status`): per world exactly what ``mujoco.rollout`` does, plus the
  undesired-contact count and, on request, the body kinematics of the new states in the same
  threaded pass;
- ``mujoco.rollout`` (``native=False``, ``ROBODREAMER_FUSED_ENV=0`` or no compiler), which
  returns the state after every substep and the sensor readings, from which the contact count
  is taken in numpy.

With the kinematics, the native path keeps ~0.68-0.70 of the ``mujoco.rollout`` ceiling at
64 worlds against ~0.57-0.64 for the rollout call plus the kinematics pass
(``docs/experiment_log.md``, "2026-12-21, commit 19d9468"). The backend only holds states; the env reads kinematics through
``robodreamer.envs.fused`` or ``robodreamer.envs.kinematics``.

Why not Python threads around ``mj_step``? Measured in ``docs/env_design.md``: ``mj_step``
releases the GIL, but the per-world Python work (ctrl writes, kinematics calls, copies)
serialises on it; a threaded loop took ~2x the time of the same rollout call.

Before the first native step in a process, the step is checked against ``mujoco.rollout``
(bit-identical states and contact counts) and its kinematics against ``FusedTerms.read_robot``;
if that check fails, :class:`MujocoBatch` steps with ``mujoco.rollout``.

Domain randomisation gives every world its own small ``MjModel`` copy (foot friction,
torso COM offset, contact restitution when its range is set); physics models carry no visual meshes (<0.1 MB).
Both paths start every control step's solver cold (``mujoco.rollout`` without a warm start,
like a fresh ``MjData``); this was measured to cost ~0-13 % against one long
rollout, and keeping the warm start per world would change the trajectories.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.envs.kernel import MUJOCO_FUNCTIONS, mujoco_function_addresses, require_env_ops
from robodreamer.utils.native import LazyOps, OpsUnavailable

#: Robot bodies whose contacts are allowed (end effectors): the undesired-contact term ignores them.
ALLOWED_CONTACT_BODIES = (
    "left_ankle_roll_link",
    "right_ankle_roll_link",
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
)

#: A world whose |qvel| exceeds this (rad/s or m/s) is declared diverged.
DIVERGENCE_QVEL_LIMIT = 1.0e3


@dataclass
class WorldParams:
    """Per-world physical parameters (domain randomisation), arrays with batch dim N."""

    foot_friction: np.ndarray  # (N,) sliding friction of the foot geoms
    restitution_dampratio: np.ndarray  # (N,) contact solref damping ratio (1 = no bounce)
    torso_com_offset: np.ndarray  # (N, 3) m, added to torso_link body_ipos


def restitution_to_dampratio(e: np.ndarray) -> np.ndarray:
    """Map a coefficient of restitution e in [0, 1) to a contact damping ratio ζ.

    MuJoCo's soft contact is a mass-spring-damper; its bounce for damping ratio ζ is
    e = exp(−ζπ / sqrt(1 − ζ²)), so ζ = −ln e / sqrt(π² + ln² e). e = 0 gives ζ = 1 (MuJoCo's
    default, critically damped).
    """
    e = np.clip(np.asarray(e, dtype=np.float64), 1e-6, 0.999)
    log_e = np.log(e)
    zeta = -log_e / np.sqrt(math.pi**2 + log_e**2)
    return np.where(e <= 1e-6, 1.0, zeta)


def init_model_lookups(batch, model: mujoco.MjModel, num_worlds: int) -> None:
    """The model indices both physics backends need (foot / robot geoms, torso body, the
    contact sensors of the undesired-contact bodies) and the per-world outputs."""
    batch._foot_geoms = np.array(
        [
            g
            for g in range(model.ngeom)
            if model.body(model.geom_bodyid[g]).name in C.FOOT_BODY_NAMES and model.geom_contype[g]
        ],
        dtype=int,
    )
    batch._robot_geoms = np.array(
        [g for g in range(model.ngeom) if model.geom_bodyid[g] != 0 and model.geom_contype[g]], dtype=int
    )
    batch._torso_body = model.body(C.ANCHOR_BODY_NAME).id
    batch._base_ipos = model.body_ipos[batch._torso_body].copy()
    undesired = [n for n in C.BODY_NAMES if n not in ALLOWED_CONTACT_BODIES]
    batch._contact_adr = np.array([model.sensor_adr[model.sensor(f"contact_{n}").id] for n in undesired])
    batch.diverged = np.zeros(num_worlds, dtype=bool)
    batch.contact_count = np.zeros(num_worlds, dtype=np.int64)
    batch.params = None  # WorldParams | None


class MujocoBatch:
    """N MuJoCo G1 worlds.

    Args:
        model: the compiled G1 scene (``robodreamer.assets.load_g1_model``).
        num_worlds: N.
        num_threads: physics threads (default: ``os.cpu_count()``).
        contact_threshold: N, the contact force above which a body counts as touching.
        native: step through the env kernel's ``step_worlds`` op; None (default): where it is
            available (:func:`native_step_status`), else ``mujoco.rollout``. True raises if it
            is not available.

    Attributes:
        qpos, qvel: (N, nq) / (N, nv) views into the state; editing them edits the worlds.
        diverged: (N,) bool, set by the last :meth:`step`.
        contact_count: (N,) number of non-end-effector bodies with a net contact force
            above the threshold in any substep of the last step.
        native: True if :meth:`step` runs the C++ ``step_worlds`` op.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        num_worlds: int,
        num_threads: int | None = None,
        contact_threshold: float = 1.0,
        native: bool | None = None,
    ):
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if model.na or model.nmocap:
            raise ValueError("MujocoBatch expects a model without actuator activations or mocap bodies")
        self.model = model
        self.num_worlds = num_worlds
        self.num_threads = max(1, int(num_threads or os.cpu_count() or 1))
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        nstate = mujoco.mj_stateSize(model, self._spec)
        assert nstate == 1 + model.nq + model.nv, "unexpected physics state layout"
        self.state = np.zeros((num_worlds, nstate))
        self.qpos = self.state[:, 1 : 1 + model.nq]
        self.qvel = self.state[:, 1 + model.nq :]
        self._datas = [mujoco.MjData(model) for _ in range(self.num_threads)]
        self._runner = mujoco.rollout.Rollout(nthread=self.num_threads)
        self._out: tuple[np.ndarray, np.ndarray] | None = None  # the rollout's output buffers
        self._models: list[mujoco.MjModel] = [model] * num_worlds
        self.contact_threshold = contact_threshold

        init_model_lookups(self, model, num_worlds)
        self._ops = native_step_ops() if native or native is None else None
        if self._ops is None and native:
            raise RuntimeError(f"native physics step unavailable: {native_step_status()}")
        if self._ops is not None:
            fns = mujoco_function_addresses()
            self._fns = [fns[name] for name in MUJOCO_FUNCTIONS]  # step_worlds's order
            warning = self._datas[0].warning.number
            self._nwarning, self._warning_stride = warning.shape[0], warning.strides[0] // warning.itemsize
            self._bufs = [
                a.ctypes.data
                for d in self._datas
                for a in (
                    d.qpos,
                    d.qvel,
                    d.ctrl,
                    d.qacc_warmstart,
                    d.sensordata,
                    d.warning.number,
                    d.xpos,
                    d.xquat,
                    d.cvel,
                    d.subtree_com,
                )
            ]
            self._data_adr = [d._address for d in self._datas]
            self._contact_adr_t = torch.from_numpy(self._contact_adr.astype(np.int64))
        self.native = self._ops is not None

    # ------------------------------------------------------------------ parameters
    def set_params(self, params: WorldParams | None) -> None:
        """Give every world its randomised model copy (None: all share the nominal model)."""
        self.params = params
        if params is None:
            self._models = [self.model] * self.num_worlds
            return
        models = []
        for i in range(self.num_worlds):
            m = copy.copy(self.model)
            m.geom_friction[self._foot_geoms, 0] = params.foot_friction[i]
            m.geom_solref[self._robot_geoms, 1] = params.restitution_dampratio[i]
            m.body_ipos[self._torso_body] = self._base_ipos + params.torso_com_offset[i]
            models.append(m)
        self._models = models

    # ------------------------------------------------------------------ state io
    def set_state(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Overwrite the state of worlds ``ids`` (qpos (k, 36), qvel (k, 35)); time restarts at 0."""
        self.state[ids, 0] = 0.0
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self.diverged[ids] = False

    def step(self, targets: np.ndarray, nsub: int, imu_offset: torch.Tensor | None = None) -> list[torch.Tensor] | None:
        """Advance every world by ``nsub`` physics steps.

        Args:
            targets: (N, nsub, 29) PD position targets for each substep (rad), or (N, 29)
                to hold one target for all substeps.
            imu_offset: (3,) float32 pelvis IMU offset (m): on the native path, also return
                the RobotState tensors of the new states (``robodreamer.envs.fused.ROBOT_FIELDS``
                order, kinematics of the nominal model as ``FusedTerms.read_robot``).

        Returns:
            those eight tensors, or None (no ``imu_offset``, or the ``mujoco.rollout`` path).
        """
        given = targets.shape
        if targets.ndim == 2:
            targets = np.repeat(targets[:, None], nsub, axis=1)
        targets = np.ascontiguousarray(targets, dtype=np.float64)
        if targets.shape != (self.num_worlds, nsub, self.model.nu):
            raise ValueError(
                f"targets must be ({self.num_worlds}, {nsub}, {self.model.nu}) or ({self.num_worlds}, "
                f"{self.model.nu}), got {given}"
            )
        t_expected = self.state[:, 0] + nsub * self.model.opt.timestep
        if self._ops is not None:
            # addresses read per call (~7 us at 64 worlds), so edits of _models take effect; the
            # op updates self.state in place (from_numpy shares its memory)
            models = [m._address for m in self._models]
            res = self._ops.step_worlds(
                self._fns,
                models,
                self.model._address,
                self._data_adr,
                self._bufs,
                torch.from_numpy(self.state),
                torch.from_numpy(targets),
                self._contact_adr_t,
                float(self.contact_threshold),
                int(self._spec),
                self.model.nv,
                self._nwarning,
                self._warning_stride,
                imu_offset,
            )
            self.contact_count = res[0].numpy()
            self.diverged = self._diverged(self.state, t_expected)
            return res[1:] if imu_offset is not None else None
        out, sens = self._outputs(nsub)
        # shapes and dtypes are checked above and the outputs preallocated, so the wrapper's own
        # checks are skipped: they cost ~10-15 % of the physics rate at 64 worlds (docs/env_design.md)
        self._runner.rollout(
            self._models, self._datas, self.state, targets, nstep=nsub, skip_checks=True, state=out, sensordata=sens
        )
        new = out[:, -1]
        self.diverged = self._diverged(new, t_expected)
        self.state[:] = new
        forces = sens[:, :, self._contact_adr[:, None] + np.arange(3)]  # (N, nsub, bodies, 3)
        touching = (np.linalg.norm(forces, axis=-1) > self.contact_threshold).any(axis=1)
        self.contact_count = touching.sum(axis=1)
        return None

    def _diverged(self, new: np.ndarray, t_expected: np.ndarray) -> np.ndarray:
        """(N,) bool: MuJoCo resets a world whose accelerations blow up, or a warning stops it (its
        time is then off): divergence, together with non-finite states and exploding velocities."""
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(new).all(axis=1) | (
                np.abs(new[:, 1 + self.model.nq :]).max(axis=1) > DIVERGENCE_QVEL_LIMIT
            )
        bad |= np.abs(new[:, 0] - t_expected) > 0.5 * self.model.opt.timestep
        return bad

    def _outputs(self, nsub: int) -> tuple[np.ndarray, np.ndarray]:
        """Preallocated (N, nsub, nstate) state and (N, nsub, nsensordata) sensor records."""
        if self._out is None or self._out[0].shape[1] != nsub:
            self._out = (
                np.empty((self.num_worlds, nsub, self.state.shape[1])),
                np.empty((self.num_worlds, nsub, self.model.nsensordata)),
            )
        return self._out

    def mjdata(self, i: int) -> mujoco.MjData:
        """A fresh ``MjData`` holding world ``i``'s state with kinematics computed (for tools)."""
        d = mujoco.MjData(self._models[i])
        mujoco.mj_setState(self._models[i], d, self.state[i], self._spec)
        mujoco.mj_forward(self._models[i], d)
        return d

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None


# ------------------------------------------------------------------ the native step's check before first use
def random_start_states(model, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (n, 36), qvel (n, 35)): the G1 at ``qpos0`` with pelvis heights in [0.3, 0.9] m
    (some worlds start in the floor: contacts), joint noise (0.3 rad) and random velocities;
    for the native step's check and the tests."""
    qpos = np.tile(model.qpos0, (n, 1))
    qpos[:, 2] = rng.uniform(0.3, 0.9, n)
    qpos[:, 7:] += rng.normal(size=(n, model.nq - 7)) * 0.3
    return qpos, rng.normal(size=(n, model.nv))


def _self_test() -> None:
    """The native physics step against ``mujoco.rollout`` (bit-identical states and contact counts
    over two control steps, two threads) and its kinematics against ``FusedTerms.read_robot``; a
    miscompiled step is never used. Runs inside :data:`_NATIVE_STEP`'s first ``get``, whose
    thread it hands the ops under test. Without the kernel's checked terms (the reference for the
    kinematics) the step is unavailable too, for their reason."""
    from robodreamer.assets import G1ModelConfig, load_g1_model, soft_joint_limits
    from robodreamer.envs import fused

    if not fused.fused_available():
        raise OpsUnavailable(fused.fused_status())
    model = load_g1_model(G1ModelConfig(visuals=False))
    terms = fused.FusedTerms(
        model, 0.02, np.array([0.04, -0.01, 0.2]), np.asarray(C.DEFAULT_JOINT_POS), soft_joint_limits(model)
    )
    rng = np.random.default_rng(3)
    n, nsub = 5, 4
    native = MujocoBatch(model, n, num_threads=2, native=True)
    plain = MujocoBatch(model, n, num_threads=2, native=False)
    qpos, qvel = random_start_states(model, n, rng)
    for batch in (native, plain):
        batch.set_state(np.arange(n), qpos, qvel)
    for _ in range(2):
        targets = rng.normal(size=(n, nsub, model.nu)) * 0.5
        robot = native.step(targets, nsub, imu_offset=terms.imu_offset)
        plain.step(targets, nsub)
        if not (
            np.array_equal(native.state, plain.state) and np.array_equal(native.contact_count, plain.contact_count)
        ):
            raise RuntimeError("fused env kernel failed its physics self-test (states differ from mujoco.rollout)")
    want = terms.read_robot(native.qpos, native.qvel)
    for f, a in zip(fused.ROBOT_FIELDS, robot):
        if not torch.equal(a, getattr(want, f)):
            raise RuntimeError(f"fused env kernel failed its physics self-test ({f} differs from read_robot)")
    native.close()
    plain.close()


#: the kernel's op namespace once its step passed :func:`_self_test` (``ROBODREAMER_FUSED_ENV=0``: never)
_NATIVE_STEP = LazyOps(
    require_env_ops,
    "ROBODREAMER_FUSED_ENV",
    "native physics step unavailable; MujocoBatch steps with mujoco.rollout",
    check=_self_test,
)


def native_step_ops():
    """The env kernel's op namespace once its ``step_worlds`` passed its check (builds and checks
    it on first call); None if unavailable (:func:`native_step_status` says why)."""
    return _NATIVE_STEP.get()


def native_step_status() -> str:
    """'ok' or the reason :class:`MujocoBatch` does not step through the native ``step_worlds``."""
    return _NATIVE_STEP.status()
