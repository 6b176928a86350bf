"""Robot interfaces for the deployment runner: the simulated G1 and a real-robot bridge.

Split of responsibilities (``robodreamer.deploy.runner``):

- the **robot side** (:class:`RobotInterface`) owns the hardware or the simulator and the
  reference motion; each control step it produces a :class:`RobotState` holding the policy
  observation token(s) and, in simulation, the tracking metrics;
- the **runner** owns the window / validity / mask buffers, the policy and the 50 Hz clock;
  it turns a read without a new observation (``state.fresh == False``) into a masked [M]
  slot and sends joint position targets back with :meth:`RobotInterface.write_targets`.

Implementations:

- :class:`MujocoRobot`: the simulated G1, i.e. :class:`robodreamer.envs.G1TrackingEnv` with
  one world and the evaluation preset, so the observation terms, noise, domain
  randomisation and tracking metrics are exactly those of training and evaluation. It adds
  an actuation latency line at physics-substep resolution (5 ms) with optional jitter, and
  observation dropouts.
- :class:`UnitreeBridge`: a documented stub for the real robot over ``unitree_sdk2py``
  (DDS ``rt/lowcmd`` / ``rt/lowstate``); it checks for the SDK and raises a clear error.
"""

from __future__ import annotations

import abc
import collections
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.evaluation.video import VideoRecorder, display_available, visual_model

__all__ = ["RobotState", "RobotInterface", "MujocoRobot", "UnitreeBridge", "ReplayRobot", "SDK_EXTRA"]

#: the pip extra holding the real-robot SDK (pyproject.toml)
SDK_EXTRA = "robot"


@dataclass
class RobotState:
    """One read of the robot at the start of a control step.

    Attributes:
        timestamp: robot clock of this sample (s; simulation time for :class:`MujocoRobot`).
        step: control steps since the last :meth:`RobotInterface.reset`.
        fresh: ``False`` when no new observation arrived for this step (a dropped read);
            the runner then feeds a masked [M] slot, and the observation fields are ``None``.
        joint_pos, joint_vel: ``(29,)`` rad, rad/s in ``g1_constants.JOINT_NAMES`` order
            (as the encoders read them, encoder bias included in simulation).
        base_quat: ``(4,)`` pelvis orientation, w x y z (IMU).
        base_ang_vel: ``(3,)`` pelvis angular velocity in the pelvis frame (gyro), rad/s.
        policy_obs: ``(154,)`` student observation token (noisy when the interface adds noise).
        state_estimate: ``(6,)`` the reference anchor position in the robot anchor frame (m) and the
            pelvis linear velocity (m/s), as a state estimator gives them (noisy when the interface
            adds noise); a student with ``StudentConfig.state_estimate`` reads ``policy_obs`` ++ it.
        teacher_obs: ``(440,)`` clean policy observation ++ privileged observation (simulation
            only; ``None`` on a real robot).
        metrics: tracking errors of the step that led here, SI units (simulation only):
            ``mpkpe`` (m), ``mpjpe`` (rad), ``vel`` (m/s), ``yaw_vel`` (rad/s), ...
        terminated: the episode failed (fall / tracking failure) at this step.
        truncated: the episode reached its time limit (or the simulator re-initialised a
            diverged world) at this step.
    """

    timestamp: float
    step: int
    fresh: bool = True
    joint_pos: np.ndarray | None = None
    joint_vel: np.ndarray | None = None
    base_quat: np.ndarray | None = None
    base_ang_vel: np.ndarray | None = None
    policy_obs: np.ndarray | None = None
    state_estimate: np.ndarray | None = None
    teacher_obs: np.ndarray | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    terminated: bool = False
    truncated: bool = False

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def token(self, kind: str, obs_dim: int | None = None) -> np.ndarray | None:
        """The observation token a ``"student"`` or ``"teacher"`` policy reads (None if dropped);
        ``obs_dim`` 160 for a student: ``policy_obs`` ++ ``state_estimate``."""
        if not self.fresh:
            return None
        tok = self.policy_obs if kind == "student" else self.teacher_obs
        if tok is None:
            raise RuntimeError(f"this robot interface does not provide the {kind} observation token")
        if kind == "student" and obs_dim is not None and obs_dim != len(tok):
            if self.state_estimate is None or obs_dim != len(tok) + len(self.state_estimate):
                raise RuntimeError(
                    f"the student reads a {obs_dim}-d token; this robot interface gives the {len(tok)}-d policy "
                    "observation"
                    + ("" if self.state_estimate is None else f" and a {len(self.state_estimate)}-d state estimate")
                )
            tok = np.concatenate([tok, np.asarray(self.state_estimate, dtype=tok.dtype)])
        return tok


class RobotInterface(abc.ABC):
    """What the runner needs from a robot (real or simulated).

    Protocol per episode: ``s = reset()``; then per control step ``write_targets(q*)`` and
    ``s = read_state()`` until ``s.done`` (or the runner's time limit); ``close()`` at the end.

    Timing: :attr:`control_dt` is the control period the interface expects (0.02 s). A
    simulated robot advances its clock inside :meth:`write_targets` (one control step per
    call); a real robot runs on its own clock, ``write_targets`` only sends, and the runner
    paces the loop with ``time.perf_counter``.
    """

    control_dt: float = 0.02

    @abc.abstractmethod
    def reset(self) -> RobotState:
        """Start an episode (simulation: reference-state initialisation; real robot: wait for a
        valid state at the motion's first frame) and return its first state (always fresh)."""

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """The newest state; ``fresh=False`` when no new observation arrived since the last read."""

    @abc.abstractmethod
    def write_targets(self, joint_targets: np.ndarray) -> None:
        """Send ``(29,)`` joint position targets (rad, ``JOINT_NAMES`` order) to the PD loop."""

    @property
    @abc.abstractmethod
    def timestamp(self) -> float:
        """Robot clock (s)."""

    def close(self) -> None:  # noqa: B027 (an optional hook: a robot with nothing to release keeps it)
        """Release the hardware / simulator (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------
# simulated G1
# ----------------------------------------------------------------------------------------


def _make_delayed_env_class():
    from robodreamer.envs import G1TrackingEnv

    class DelayedActuationEnv(G1TrackingEnv):
        """G1TrackingEnv whose PD targets pass through a latency line (one world).

        A target written at control step k (sim time t_k = k * control_dt) becomes active at
        ``t_k + latency + U(-jitter, +jitter)`` (clipped to >= t_k, and never before the
        previous command: the link keeps the order), on the 5 ms physics-substep grid; until
        then the actuators keep the previous active target. ``applied_targets`` holds the
        (decimation, 29) targets the actuators got in the last step (encoder bias included,
        exactly what ``mujoco.rollout`` received as ctrl). The env's own per-episode
        ``action_delay`` (per-episode, no jitter) is not used here: it stays at 0.
        """

        def setup_latency(self, latency_s: float, jitter_s: float, rng: np.random.Generator) -> None:
            self.latency_s, self.jitter_s, self._lat_rng = float(latency_s), float(jitter_s), rng
            self._queue: collections.deque = collections.deque()
            self._active = None
            self._last_activation = 0.0
            self.sim_time = 0.0
            self.applied_targets = None
            self.activation_log: list[tuple[float, float]] = []  # (write time, activation time) per command

        def reset_latency(self) -> None:
            self._queue.clear()
            self._active = self.prev_target[0].double().numpy().copy()  # the reset pose (RSI joint positions)
            self._last_activation = 0.0
            self.sim_time = 0.0
            self.activation_log = []

        def _pd_targets(self, action):
            new = super()._pd_targets(action)[0, 0].copy()  # env delay is 0: every substep holds the new target
            dt = self.model.opt.timestep
            t_write = self.sim_time
            lat = self.latency_s
            if self.jitter_s > 0:
                lat += float(self._lat_rng.uniform(-self.jitter_s, self.jitter_s))
            act = max(t_write + max(lat, 0.0), self._last_activation)
            self._last_activation = act
            self.activation_log.append((t_write, act))
            self._queue.append((act, new))
            dec = self.cfg.decimation
            out = np.empty((dec, new.shape[0]))
            for s in range(dec):
                ts = t_write + s * dt
                while self._queue and self._queue[0][0] <= ts + 1e-9:
                    self._active = self._queue.popleft()[1]
                out[s] = self._active
            self.sim_time = t_write + dec * dt
            self.applied_targets = out.copy()
            return out[None]

    return DelayedActuationEnv


class MujocoRobot(RobotInterface):
    """The simulated G1 behind the :class:`RobotInterface`.

    Args:
        clip: motion to track (built-in clip name, motion file, ...; see ``G1TrackingEnv``).
        latency_ms: actuation latency of each written target (real G1: 18-30 ms).
        jitter_ms: per-command latency jitter, uniform in ``[-jitter, +jitter]``.
        dropout: probability that a read returns no new observation (``fresh=False``); the
            first state of an episode is never dropped (a deployment waits for it).
        seed: seeds the env (start-up domain randomisation, observation noise) and the
            latency / dropout draws; episode ``i`` after construction uses ``seed + i``.
        episode_s: episode time limit (s): reaching it is ``truncated``.
        observation_noise: the actor's uniform observation noise on ``policy_obs`` (on in the
            evaluation protocol; ``teacher_obs`` is always clean).
        domain_randomization: start-up randomisation (foot friction, torso CoM, encoder
            bias; restitution when its range is set) as in evaluation.
        viewer: open ``mujoco.viewer`` (needs a display) and sync it every step.
        video_path: record an offscreen video (``.gif`` via Pillow, ``.mp4`` via imageio)
            rendered at ``video_fps``; needs an OpenGL backend (``MUJOCO_GL=egl`` here).
        num_threads: physics threads (1 keeps a single world cheapest).

    The metrics in each :class:`RobotState` are the env's per-step tracking metrics
    (``robodreamer.envs.mdp.metrics``), so the runner's averages match ``evaluate_policy``.
    """

    def __init__(
        self,
        clip="arm_wave",
        latency_ms: float = 0.0,
        jitter_ms: float = 0.0,
        dropout: float = 0.0,
        seed: int = 0,
        episode_s: float = 10.0,
        observation_noise: bool = True,
        domain_randomization: bool = True,
        viewer: bool = False,
        video_path: str | None = None,
        video_fps: float = 25.0,
        video_size: tuple[int, int] = (360, 480),
        num_threads: int = 1,
    ):
        if latency_ms < 0 or jitter_ms < 0:
            raise ValueError("latency_ms and jitter_ms must be >= 0")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        import torch

        from robodreamer.envs import G1TrackingConfig

        self._torch = torch
        self.seed, self.dropout = int(seed), float(dropout)
        self.latency_ms, self.jitter_ms = float(latency_ms), float(jitter_ms)
        cfg = G1TrackingConfig.evaluation(num_envs=1, seed=self.seed)
        cfg.num_threads = num_threads
        cfg.observation_noise = observation_noise
        cfg.terminations.episode_length_s = float(episode_s)
        if not domain_randomization:
            cfg.events.domain_randomization.enabled = False
        self.env = _make_delayed_env_class()(cfg, clip)
        self.control_dt = float(cfg.step_dt)
        self._rng = np.random.default_rng(self.seed)
        self._estimate_rng = np.random.default_rng(
            (self.seed, 5)
        )  # its own stream: the others' draws stay as they were
        self.env.setup_latency(latency_ms / 1000.0, jitter_ms / 1000.0, self._rng)
        self._episode = 0
        self._step = 0
        self._last: RobotState | None = None
        self._pending: RobotState | None = None
        self.dropped: list[bool] = []  # per control step of the current episode (0 = reset): True = dropped
        self._closed = False
        self._viewer = None
        self._video = None
        if viewer:
            self._viewer = _LiveViewer(self.env)
        if video_path:
            self._video = VideoRecorder(self.env, video_path, video_fps, video_size, self.control_dt)

    # -------------------------------------------------------------- RobotInterface
    @property
    def timestamp(self) -> float:
        return float(self.env.sim_time)

    @property
    def applied_targets(self) -> np.ndarray | None:
        """(decimation, 29) actuator targets of the last control step (see ``DelayedActuationEnv``)."""
        return self.env.applied_targets

    def reset(self) -> RobotState:
        if self._episode > 0:
            self.env.set_seed(self.seed + self._episode)  # a new start-up randomisation per episode
        self._episode += 1
        td = self.env.reset()
        self.env.reset_latency()
        self._step = 0
        self.dropped = [False]
        self._td = td
        self._last = self._state_from(td, fresh=True, terminated=False, truncated=False)
        self._pending = None
        self._render()
        return self._last

    def write_targets(self, joint_targets: np.ndarray) -> None:
        torch = self._torch
        q = np.asarray(joint_targets, dtype=np.float64).reshape(C.NUM_JOINTS)
        # the env takes raw actions: a = (q* - q_default) / action_scale (exact inverse of its mapping)
        action = (q - C.DEFAULT_JOINT_POS) / C.ACTION_SCALE
        td = self._td.clone(False)
        td.set("action", torch.as_tensor(action, dtype=torch.float32).reshape(1, -1))
        nxt = self.env.step(td).get("next")
        self._step += 1
        term = bool(nxt.get("terminated").reshape(-1)[0])
        trunc = bool(nxt.get("truncated").reshape(-1)[0])
        self._td = nxt.exclude("reward", "done", "terminated", "truncated", "metrics", "reward_terms")
        fresh = not (self.dropout > 0 and self._rng.random() < self.dropout)
        self.dropped.append(not fresh)
        self._pending = self._state_from(nxt, fresh=fresh, terminated=term, truncated=trunc)
        self._render()

    def read_state(self) -> RobotState:
        if self._pending is None:  # read again without a step in between: nothing new
            last = self._last
            return RobotState(
                timestamp=self.timestamp,
                step=self._step,
                fresh=False,
                metrics=dict(last.metrics),
                terminated=last.terminated,
                truncated=last.truncated,
            )
        self._last, self._pending = self._pending, None
        return self._last

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._video is not None:
            self._video.close()
        if self._viewer is not None:
            self._viewer.close()
        self.env.close()

    # -------------------------------------------------------------- helpers
    def _state_from(self, td, fresh: bool, terminated: bool, truncated: bool) -> RobotState:
        from robodreamer import keys
        from robodreamer.envs import metric_columns

        metrics = {}
        if keys.METRICS in td.keys():
            metrics = {k: float(v.reshape(-1)[0]) for k, v in metric_columns(td).items()}
        if not fresh:
            return RobotState(
                timestamp=self.timestamp,
                step=self._step,
                fresh=False,
                metrics=metrics,
                terminated=terminated,
                truncated=truncated,
            )
        robot = self.env.robot_state()
        return RobotState(
            timestamp=self.timestamp,
            step=self._step,
            fresh=True,
            joint_pos=(robot.joint_pos[0] + self.env.encoder_bias[0]).numpy().astype(np.float64),
            joint_vel=robot.joint_vel[0].numpy().astype(np.float64),
            base_quat=robot.body_quat_w[0, 0].numpy().astype(np.float64),
            base_ang_vel=robot.root_ang_vel_b[0].numpy().astype(np.float64),
            policy_obs=td.get(keys.POLICY_OBS)[0].numpy().astype(np.float32),
            state_estimate=self._state_estimate(td),
            teacher_obs=td.get(keys.TEACHER_OBS)[0].numpy().astype(np.float32)
            if keys.TEACHER_OBS in td.keys()
            else None,
            metrics=metrics,
            terminated=terminated,
            truncated=truncated,
        )

    def _state_estimate(self, td) -> np.ndarray | None:
        """The (6,) state estimate of env 0 from its privileged observation, with the actor noise of
        ``envs.mdp.observations.STATE_ESTIMATE_TERMS`` when the observation noise is on."""
        from robodreamer import keys
        from robodreamer.envs.mdp.observations import state_estimate_half_widths, state_estimate_of_privileged

        if keys.PRIVILEGED_OBS not in td.keys():
            return None
        estimate = state_estimate_of_privileged(td.get(keys.PRIVILEGED_OBS)[0]).numpy().astype(np.float32)
        if self.env.cfg.observation_noise:
            hw = state_estimate_half_widths().numpy().astype(np.float64)
            estimate = estimate + self._estimate_rng.uniform(-hw, hw).astype(np.float32)
        return estimate

    def _render(self) -> None:
        if self._viewer is not None:
            self._viewer.sync()
        if self._video is not None:
            self._video.capture()


class _LiveViewer:
    """``mujoco.viewer.launch_passive`` on a copy of world 0 with visual meshes."""

    def __init__(self, env):
        if not display_available():
            raise RuntimeError(
                "the live viewer needs a display (DISPLAY / WAYLAND_DISPLAY); use video_path for "
                "offscreen recording instead"
            )
        import mujoco
        import mujoco.viewer

        self.env = env
        self.model = visual_model()
        self.data = mujoco.MjData(self.model)
        self.handle = mujoco.viewer.launch_passive(self.model, self.data)

    def sync(self) -> None:
        import mujoco

        self.data.qpos[:] = self.env.physics.qpos[0]
        self.data.qvel[:] = self.env.physics.qvel[0]
        mujoco.mj_forward(self.model, self.data)
        self.handle.sync()

    def close(self) -> None:
        self.handle.close()


# ----------------------------------------------------------------------------------------
# a replayed observation stream (tests, offline analysis)
# ----------------------------------------------------------------------------------------


class ReplayRobot(RobotInterface):
    """Replays recorded :class:`RobotState` s (e.g. ``Runner`` traces); ignores the targets.

    ``states[0]`` is returned by :meth:`reset`, ``states[k]`` by the k-th :meth:`read_state`;
    written targets are stored in :attr:`written`.
    """

    def __init__(self, states: Sequence[RobotState], control_dt: float = 0.02):
        if not states:
            raise ValueError("ReplayRobot needs at least one state")
        self.states = list(states)
        self.control_dt = control_dt
        self.written: list[np.ndarray] = []
        self._i = 0

    @property
    def timestamp(self) -> float:
        return self._i * self.control_dt

    def reset(self) -> RobotState:
        self._i = 0
        self.written = []
        return self.states[0]

    def read_state(self) -> RobotState:
        if self._i >= len(self.states):
            raise IndexError("ReplayRobot ran out of recorded states")
        s = self.states[self._i]
        if self._i == len(self.states) - 1 and not s.done:  # the recording ends here: end the episode
            s = RobotState(**{**s.__dict__, "truncated": True})
        return s

    def write_targets(self, joint_targets: np.ndarray) -> None:
        self.written.append(np.asarray(joint_targets, dtype=np.float64).copy())
        self._i += 1


# ----------------------------------------------------------------------------------------
# real robot
# ----------------------------------------------------------------------------------------


class UnitreeBridge(RobotInterface):
    """Real Unitree G1 (29 DoF) over ``unitree_sdk2py`` (DDS) -- a documented stub.

    Needs the optional extra ``pip install -e .[robot]`` (PyPI package ``unitree-sdk2``,
    imported as ``unitree_sdk2py``; it pulls ``cyclonedds``). Without it the constructor
    raises ``ImportError`` naming the extra. With it, it still raises ``RuntimeError``:
    nothing here has been run on hardware, so the message path below is a specification to
    implement and test on a hanging robot, not working code.

    Message mapping (``unitree_hg`` IDL, the G1's low-level interface):

    - **commands** ``rt/lowcmd`` (``unitree_hg.msg.dds_.LowCmd_``, 35 motor slots, the first
      29 used): slot ``j`` = ``JOINT_NAMES[j]`` (Unitree's G1 motor order is the same:
      0-5 left leg hip pitch/roll/yaw, knee, ankle pitch/roll, 6-11 right leg, 12-14 waist
      yaw/roll/pitch, 15-21 left arm shoulder pitch/roll/yaw, elbow, wrist roll/pitch/yaw,
      22-28 right arm); ``motor_cmd[j].mode = 1`` (enable), ``q`` = the runner's target,
      ``dq = 0``, ``tau = 0``, ``kp = g1_constants.KP[j]``, ``kd = g1_constants.KD[j]``;
      ``mode_pr = 0`` (pitch/roll ankle mode), ``mode_machine`` copied from ``rt/lowstate``;
      ``crc = unitree_sdk2py.utils.crc.CRC().Crc(cmd)``. The 50 Hz policy target is
      re-published by a 500 Hz thread (the motor drivers run the PD law
      ``tau = kp (q* - q) - kd dq`` themselves at their own rate), so a missed policy step
      holds the last target, exactly like the simulator's zero-order hold.
    - **state** ``rt/lowstate`` (``LowState_``, 500 Hz): ``motor_state[j].q`` / ``.dq`` ->
      ``joint_pos`` / ``joint_vel``; ``imu_state.quaternion`` (w x y z) and
      ``imu_state.gyroscope`` (pelvis IMU) -> ``base_quat`` / ``base_ang_vel``. A read whose
      ``tick`` did not advance since the last control step is ``fresh=False`` (the runner
      masks it).
    - **policy token** (154-d, ``robodreamer.envs.mdp.observations.policy_observation``): the
      reference command comes from the motion clip at the current frame; the anchor term needs
      the torso orientation = pelvis IMU orientation composed with the waist joints' forward
      kinematics (``robodreamer.envs.kinematics``), and the reference anchor orientation
      re-expressed with the robot's initial heading (yaw-aligned at the first frame); the last
      action is the raw action the runner sent, recovered as ``(q* - default) / action_scale``.
      The teacher's 440-d token needs privileged state (body positions, linear velocity)
      that the robot does not measure: deploy the student.
    - **safety** (to implement before any motion): damping mode on start, soft joint limits
      (``g1_constants.SOFT_JOINT_LIMIT_FACTOR``), a torque / tilt watchdog that sets
      ``terminated`` and sends ``kp = 0``, ``kd`` damping.

    The paper's deployment sends the targets over LCM to a 500 Hz low-level controller; on
    the G1 the SDK's DDS topics play that role, so no LCM dependency is added.
    """

    def __init__(self, network_interface: str = "eth0", domain_id: int = 0):
        try:
            import unitree_sdk2py  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                f"UnitreeBridge needs the Unitree SDK: pip install -e .[{SDK_EXTRA}] (PyPI package 'unitree-sdk2', "
                "module 'unitree_sdk2py')"
            ) from exc
        raise RuntimeError(
            "UnitreeBridge is a stub: the rt/lowcmd / rt/lowstate mapping is documented in its docstring but was "
            f"never run on hardware (interface {network_interface!r}, domain {domain_id}); implement and test it on "
            "a hanging robot first"
        )

    # The abstract methods exist so the class documents the full interface; the constructor
    # never returns, so none of them can run.
    def reset(self) -> RobotState:  # pragma: no cover
        raise RuntimeError("UnitreeBridge is a stub")

    def read_state(self) -> RobotState:  # pragma: no cover
        raise RuntimeError("UnitreeBridge is a stub")

    def write_targets(self, joint_targets: np.ndarray) -> None:  # pragma: no cover
        raise RuntimeError("UnitreeBridge is a stub")

    @property
    def timestamp(self) -> float:  # pragma: no cover
        raise RuntimeError("UnitreeBridge is a stub")
