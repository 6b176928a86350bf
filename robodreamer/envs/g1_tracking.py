"""G1 whole-body motion tracking as a batched TorchRL ``EnvBase`` (BeyondMimic's task on MuJoCo).

One env instance holds N MuJoCo worlds (batch size ``(num_envs,)``). Per control step
(50 Hz, 4 physics substeps at 200 Hz):

1. raw actions a (N, 29) -> PD targets q* = q_default + scale·a − encoder_bias, held
   (with an optional per-episode actuation delay) over the substeps;
2. physics for all worlds at once (``robodreamer.envs.physics.MujocoBatch``, C MuJoCo on a
   thread pool, or ``robodreamer.envs.physics_warp.WarpBatch``, MuJoCo Warp on a GPU);
3. rewards, terminations and tracking metrics against the reference frame k;
4. the motion clock advances to k+1 (a clip that ends is resampled, as in mjlab);
5. observations against frame k+1.

Output keys (see ``robodreamer.keys``): ``"policy"`` (N,154), ``"privileged"`` (N,286),
``"teacher_obs"`` (N,440, optional), ``"reward"`` (N,1), ``"done"``/``"terminated"``/
``"truncated"`` (N,1), ``"reward_terms"`` (N,9): the unweighted reward terms, columns
``REWARD_TERM_NAMES``, and ``"metrics"`` (N,12): the per-step metrics, columns
``ENV_METRICS``. :func:`metric_columns` and :func:`reward_term_columns` name the columns:
``metric_columns(td["next"])["mpkpe"]`` is the (N,1) E_mpkpe of the step. (One tensor per
table rather than one key per column: TorchRL's step, reset-merge and collector code cost
per leaf, ``docs/experiment_log.md``, "2026-12-22, commit 29db147".)

A world whose simulation diverges (NaN/inf, exploding velocities, MuJoCo's bad-qacc
warning) is re-initialised on the spot, its episode is truncated and its ``diverged``
metric is 1 for that step; the run never crashes. The metric ``fail_<term>`` is 1 on the
step where that termination term ended the episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from robodreamer import keys
from robodreamer.assets import G1ModelConfig, load_g1_model, soft_joint_limits
from robodreamer.assets import g1_constants as C
from robodreamer.envs.fused import FusedTerms, ReferenceRows, fused_available
from robodreamer.envs.kinematics import BodyKinematics
from robodreamer.envs.mdp import events as ev
from robodreamer.envs.mdp import observations as obs_terms
from robodreamer.envs.mdp.metrics import METRIC_NAMES, tracking_metrics
from robodreamer.envs.mdp.rewards import REWARD_TERM_NAMES, RewardConfig, compute_rewards, total_reward
from robodreamer.envs.mdp.sampling import AdaptiveStartSampler, SamplingConfig
from robodreamer.envs.mdp.state import RobotState, make_reference
from robodreamer.envs.mdp.terminations import TERMINATION_TERMS, TerminationConfig, compute_terminations
from robodreamer.envs.physics import MujocoBatch, WorldParams, restitution_to_dampratio
from robodreamer.utils.quat import quat_apply_inverse, quat_mul
from robodreamer.utils.threads import with_cfg_torch_threads

#: The columns of the env's ``"metrics"`` output: the tracking metrics, ``diverged`` and, per
#: failure term, ``fail_<term>`` (1 on the step where that term ended the episode).
ENV_METRICS = (*METRIC_NAMES, "diverged", *(f"fail_{t}" for t in TERMINATION_TERMS))


def metric_columns(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """The env's metrics of ``td`` (an env output, e.g. ``batch["next"]``) by name: views of
    shape (..., 1) into ``td["metrics"]`` (..., 12), in ``ENV_METRICS`` order."""
    return _columns(td, keys.METRICS, ENV_METRICS)


def reward_term_columns(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """The env's unweighted reward terms of ``td`` by name: views of shape (..., 1) into
    ``td["reward_terms"]`` (..., 9), in ``REWARD_TERM_NAMES`` order."""
    return _columns(td, keys.REWARD_TERMS, REWARD_TERM_NAMES)


def _columns(td: TensorDictBase, key: str, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    table = td.get(key, None)
    if table is None:
        raise KeyError(
            f"{key!r} is not in this TensorDict (keys: {sorted(td.keys())}); pass an env output such as batch['next']"
        )
    if not isinstance(table, torch.Tensor) or table.shape[-1] != len(names):
        raise ValueError(
            f"{key!r} must be a tensor with {len(names)} columns ({', '.join(names)}); got "
            f"{type(table).__name__} of shape {tuple(getattr(table, 'shape', ()))}"
        )
    return dict(zip(names, table.split(1, dim=-1)))


#: Values of ``G1TrackingConfig.physics_backend``.
PHYSICS_BACKENDS = ("mujoco", "warp")


def make_physics(cfg: G1TrackingConfig, model):
    """The batched physics backend ``cfg.physics_backend`` selects, for ``cfg.num_envs`` worlds."""
    threshold = cfg.rewards.undesired_contact_threshold
    if cfg.physics_backend == "warp":
        from robodreamer.envs.physics_warp import WarpBatch

        return WarpBatch(model, cfg.num_envs, cfg.num_threads, threshold, device=cfg.warp_device)
    return MujocoBatch(model, cfg.num_envs, cfg.num_threads, threshold, native=None if cfg.native_physics else False)


@dataclass
class G1TrackingConfig:
    """Everything that defines the tracking task. Defaults run on a 2-core CPU.

    Attributes:
        num_envs: number of simulated worlds N.
        seed: seed of every random draw (RSI, noise, randomisation, pushes).
        decimation: physics substeps per control step (control dt = decimation × timestep).
        num_threads: physics threads (None = all cores).
        torch_threads: torch intra-op threads while the env steps and resets (restored after;
            None = whatever the caller set). 1 by default: the post-physics tensors are far below
            torch's parallel grain, and a second OpenMP team's spin-waiting workers take the
            cores the physics threads need (docs/experiment_log.md, "2026-12-21, commit b857e99").
        observation_noise: add the actor's uniform noise (docs/task_spec.md §3) to ``"policy"``;
            ``"teacher_obs"`` and ``"privileged"`` stay clean.
        emit_teacher_obs: also output ``"teacher_obs"`` = clean policy obs ++ privileged obs
            (++ the reference preview with ``reference_preview``).
        reference_preview: policy-step offsets k >= 1 of the reference frames the teacher token
            previews: for each k, the reference torso position of frame t + k (the clip's last
            frame at most) in the robot torso's frame, R_Aᵀ(p̂_A(t+k) − p_A), 3 values in m
            (:func:`robodreamer.envs.mdp.observations.motion_anchor_pos_preview_b`), appended to
            ``"teacher_obs"``. Empty (the default): the task's 440-d teacher token.
        physics_backend: ``"mujoco"`` (C MuJoCo on CPU threads, the default; see ``native_physics``) or
            ``"warp"`` (MuJoCo Warp, ``robodreamer.envs.physics_warp``; ``pip install
            'robodreamer[warp]'``). Observations, rewards and terminations are the same code.
        warp_device: the Warp device of the ``"warp"`` backend (``"cpu"``, ``"cuda"``, ``"cuda:1"``).
        fused_terms: compute body kinematics, observations, rewards, terminations and metrics
            with the fused C++ kernel (``robodreamer.envs.fused``: the same values as the PyTorch
            terms of ``robodreamer.envs.mdp``, to float32 rounding, in a fraction of the time).
            When the kernel cannot be built (no C++ compiler) the env warns once and uses the
            PyTorch terms; False, or an env or motion library off the CPU, always uses them.
        native_physics: step the ``"mujoco"`` backend's worlds with the kernel's C++
            ``step_worlds`` op and, with ``fused_terms``, read their kinematics in the same
            threaded pass: bit-identical states to ``mujoco.rollout``, ~1.1x the env's rate at
            64 worlds (``docs/experiment_log.md``, "2026-12-21, commit 19d9468"). False, or no kernel, steps
            through ``mujoco.rollout``.
    """

    num_envs: int = 64
    seed: int = 0
    device: str = "cpu"
    decimation: int = 4
    num_threads: int | None = None
    torch_threads: int | None = 1
    model: G1ModelConfig = field(default_factory=G1ModelConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    terminations: TerminationConfig = field(default_factory=TerminationConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    events: ev.EventsConfig = field(default_factory=ev.EventsConfig)
    observation_noise: bool = False
    emit_teacher_obs: bool = True
    physics_backend: str = "mujoco"
    warp_device: str = "cpu"
    fused_terms: bool = True
    native_physics: bool = True
    reference_preview: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.reference_preview = obs_terms.check_reference_preview(
            self.reference_preview, "G1TrackingConfig.reference_preview"
        )
        if self.physics_backend not in PHYSICS_BACKENDS:
            raise ValueError(
                f"G1TrackingConfig.physics_backend must be one of {PHYSICS_BACKENDS}, got {self.physics_backend!r}"
            )
        if self.num_envs < 1:
            raise ValueError(f"G1TrackingConfig.num_envs must be >= 1, got {self.num_envs}")
        if self.decimation < 1:
            raise ValueError(f"G1TrackingConfig.decimation must be >= 1, got {self.decimation}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(
                f"G1TrackingConfig.torch_threads must be >= 1 (or None: the caller's count), got {self.torch_threads}"
            )
        if self.terminations.episode_length_s <= 0:
            raise ValueError("G1TrackingConfig.terminations.episode_length_s must be > 0")

    @property
    def teacher_obs_dim(self) -> int:
        """Size of the ``"teacher_obs"`` token: 440, plus 3 per reference preview offset."""
        return obs_terms.teacher_obs_dim(self.reference_preview)

    @property
    def step_dt(self) -> float:
        """Control period (s)."""
        return self.model.timestep * self.decimation

    @property
    def max_episode_steps(self) -> int:
        return int(np.ceil(self.terminations.episode_length_s / self.step_dt - 1e-9))

    @classmethod
    def evaluation(cls, **overrides) -> G1TrackingConfig:
        """Evaluation preset: start at frame 0, no pushes, no reset perturbation."""
        cfg = cls(**overrides)
        cfg.sampling = SamplingConfig(mode="start")
        cfg.events.push.enabled = False
        cfg.events.reset_noise.enabled = False
        return cfg


#: Uniform actor-noise half-widths per policy-observation term (docs/task_spec.md §3).
POLICY_NOISE = {"motion_anchor_ori_b": 0.05, "base_ang_vel": 0.2, "joint_pos": 0.01, "joint_vel": 0.5}


def policy_noise_scale() -> torch.Tensor:
    """(154,) half-width of the uniform noise on each policy-observation dim."""
    parts = [torch.full((dim,), POLICY_NOISE.get(name, 0.0)) for name, dim in obs_terms.POLICY_OBS_TERMS]
    return torch.cat(parts)


def _as_library(motion):
    """``motion`` itself when it has the library interface, else ``MotionLibrary(motion)``
    (which resolves clips, files, folders, built-in names and lists of them)."""
    if hasattr(motion, "get_frames") and hasattr(motion, "lengths"):
        return motion
    from robodreamer.motion import MotionLibrary

    return MotionLibrary(motion)


class G1TrackingEnv(EnvBase):
    """Batched Unitree G1 motion-tracking env. See the module docstring for the step order.

    Args:
        config: :class:`G1TrackingConfig`.
        motion: a ``MotionLibrary``, a ``MotionClip``, a built-in clip name (see
            ``robodreamer.motion.BUILTIN_CLIPS``), a motion file or folder, or a list of clips.
    """

    batch_locked = True

    def __init__(self, config: G1TrackingConfig | None = None, motion="arm_wave"):
        cfg = config or G1TrackingConfig()
        self.cfg = cfg
        N = cfg.num_envs
        super().__init__(device=cfg.device, batch_size=torch.Size([N]))
        self.motion = _as_library(motion)
        self.model = load_g1_model(replace(cfg.model, visuals=False))
        self.physics = make_physics(cfg, self.model)
        self.kinematics = BodyKinematics(self.model)
        self._imu_offset = torch.tensor(self.model.site_pos[self.model.site("imu_in_pelvis").id], dtype=torch.float32)
        self.sampler = AdaptiveStartSampler.for_library(cfg.sampling, self.motion, fps=1.0 / cfg.step_dt)
        self._rng = torch.Generator().manual_seed(cfg.seed)

        f32 = torch.float32
        self.default_joint_pos = torch.tensor(C.DEFAULT_JOINT_POS, dtype=f32)
        self.action_scale = torch.tensor(C.ACTION_SCALE, dtype=f32)
        self._default_np, self._action_scale_np = self.default_joint_pos.numpy(), self.action_scale.numpy()
        self._substeps = np.arange(cfg.decimation)[None, :]  # (1, decimation), for _pd_targets
        self._rows = np.arange(N)
        self.soft_limits = torch.tensor(soft_joint_limits(self.model), dtype=f32)
        self.noise_scale = policy_noise_scale()
        #: the fused post-physics kernel, or None: the PyTorch terms (``cfg.fused_terms``)
        self.fused = None
        self._frame_tables = None  # the motion library's frames, which the fused kernel reads in place
        on_cpu = (
            torch.device(cfg.device).type == "cpu" and torch.device(getattr(self.motion, "device", "cpu")).type == "cpu"
        )
        if cfg.fused_terms and on_cpu and fused_available():
            self.fused = FusedTerms(self.model, cfg.step_dt, self._imu_offset, self.default_joint_pos, self.soft_limits)
            # (_reference_rows; a library-like object without the tables hands the kernel gathered frames)
            self._frame_tables = self.motion.all_frames() if hasattr(self.motion, "all_frames") else None
        self._term_names = tuple(cfg.rewards.weights())  # the columns of _score's terms and of "reward_terms"
        if self._term_names != REWARD_TERM_NAMES:  # the fused kernel computes these, and reward_term_columns names them
            raise RuntimeError(f"RewardConfig.weights() names {self._term_names}, expected {REWARD_TERM_NAMES}")

        # per-env state
        self.clip_ids = torch.zeros(N, dtype=torch.long)
        self.frames = torch.zeros(N, dtype=torch.long)
        self.episode_steps = torch.zeros(N, dtype=torch.long)
        self._first_time_out_pending = cfg.terminations.random_first_time_out
        self.last_action = torch.zeros(N, C.NUM_JOINTS, dtype=f32)
        # PD targets of the last steps, newest first (index 0 = previous step), for actuation
        # delays of up to max_substeps (longer than one control step included)
        lag_steps = max(1, -(-cfg.events.action_delay.max_substeps // cfg.decimation))
        self.target_history = torch.zeros(N, lag_steps, C.NUM_JOINTS, dtype=f32)
        self.delay = torch.zeros(N, dtype=torch.long)
        self.push_timer = torch.zeros(N, dtype=torch.long)
        self.encoder_bias = torch.zeros(N, C.NUM_JOINTS, dtype=f32)
        self.num_diverged = 0  # total count over the env's lifetime
        self._robot: RobotState | None = None
        self._dirty = torch.zeros(N, dtype=torch.bool)  # worlds rewritten since the last state read
        self._sample_world_params()
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        N = self.cfg.num_envs
        B = self.batch_size
        obs = {
            keys.POLICY_OBS: Unbounded(shape=(N, obs_terms.POLICY_OBS_DIM), dtype=torch.float32),
            keys.PRIVILEGED_OBS: Unbounded(shape=(N, obs_terms.PRIVILEGED_OBS_DIM), dtype=torch.float32),
            keys.METRICS: Unbounded(shape=(N, len(ENV_METRICS)), dtype=torch.float32),
            keys.REWARD_TERMS: Unbounded(shape=(N, len(REWARD_TERM_NAMES)), dtype=torch.float32),
        }
        if self.cfg.emit_teacher_obs:
            obs[keys.TEACHER_OBS] = Unbounded(shape=(N, self.cfg.teacher_obs_dim), dtype=torch.float32)
        self.observation_spec = Composite(obs, shape=B)
        # raw actions are not clipped (clip_actions = None in mjlab)
        self.action_spec = Unbounded(shape=(N, C.NUM_JOINTS), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(N, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Bounded(low=0, high=1, shape=(N, 1), dtype=torch.bool),
            terminated=Bounded(low=0, high=1, shape=(N, 1), dtype=torch.bool),
            truncated=Bounded(low=0, high=1, shape=(N, 1), dtype=torch.bool),
            shape=B,
        )

    # ------------------------------------------------------------------ randomisation
    def _sample_world_params(self) -> None:
        N, g = self.cfg.num_envs, self._rng
        dr = self.cfg.events.domain_randomization
        if not dr.enabled:
            self.physics.set_params(None)
            self.encoder_bias.zero_()
            return
        friction = ev._uniform(dr.foot_friction, (N,), g)
        restitution = ev._uniform(dr.restitution, (N,), g)
        com = torch.stack(
            (
                ev._uniform(dr.torso_com_x, (N,), g),
                ev._uniform(dr.torso_com_yz, (N,), g),
                ev._uniform(dr.torso_com_yz, (N,), g),
            ),
            dim=-1,
        )
        self.encoder_bias = ev._uniform(dr.encoder_bias, (N, C.NUM_JOINTS), g).float()
        self.physics.set_params(
            WorldParams(
                foot_friction=friction.double().numpy(),
                restitution_dampratio=restitution_to_dampratio(restitution.double().numpy()),
                torso_com_offset=com.double().numpy(),
            )
        )

    def set_domain_randomization(self, enabled: bool) -> None:
        """Switch the start-up randomisation on or off from now on: draws new world parameters
        (friction, torso COM, encoder bias) for every env, or restores the nominal model. The
        episodes in progress continue in the new worlds from their next step (a training
        curriculum switches between iterations)."""
        self.cfg.events.domain_randomization.enabled = bool(enabled)
        self._sample_world_params()

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self.cfg.seed = int(seed)
        self._rng = torch.Generator().manual_seed(int(seed))
        self._sample_world_params()

    # ------------------------------------------------------------------ state
    def _read_robot(self, ids: torch.Tensor | None = None) -> RobotState:
        """Robot state of envs ``ids`` (default all) from the simulator's (qpos, qvel) through
        batched forward kinematics. Reading all envs clears the edited-state marks."""
        if ids is None:
            self._dirty.zero_()
            qpos_np, qvel_np = self.physics.qpos, self.physics.qvel
        else:
            self._dirty[ids] = False
            qpos_np, qvel_np = self.physics.qpos[ids.numpy()], self.physics.qvel[ids.numpy()]
        if self.fused is not None:
            return self.fused.read_robot(qpos_np, qvel_np)
        xpos, xquat, lin, ang = self.kinematics.forward(qpos_np, qvel_np)
        qpos = torch.from_numpy(qpos_np).to(torch.float32)
        qvel = torch.from_numpy(qvel_np).to(torch.float32)
        w_b = qvel[:, 3:6]
        # velocimeter on the pelvis IMU site: origin velocity in the pelvis frame + ω × offset
        v_b = quat_apply_inverse(xquat[:, 0], lin[:, 0]) + torch.cross(w_b, self._imu_offset.expand_as(w_b), dim=-1)
        return RobotState(
            joint_pos=qpos[:, 7:],
            joint_vel=qvel[:, 6:],
            body_pos_w=xpos,
            body_quat_w=xquat,
            body_lin_vel_w=lin,
            body_ang_vel_w=ang,
            root_ang_vel_b=w_b,
            root_lin_vel_b=v_b,
        )

    def _reference(self, robot: RobotState, ids: torch.Tensor | None = None):
        """Reference at the current frames of envs ``ids`` (default all); ``robot`` holds exactly those rows."""
        sel = slice(None) if ids is None else ids
        frames = self.motion.get_frames(self.clip_ids[sel], self.frames[sel])
        return make_reference(frames, robot.anchor_pos_w, robot.anchor_quat_w)

    def _initialise(self, ids: torch.Tensor) -> None:
        """Reference state initialisation of envs ``ids`` (clip + start frame sampled)."""
        n = ids.numel()
        if n == 0:
            return
        g = self.cfg.events
        clips = self.sampler.sample_clips(n, self._rng)  # library weights, failure-weighted in adaptive mode
        starts = self.sampler.sample(clips, self._rng)
        self.clip_ids[ids] = clips
        self.frames[ids] = starts
        root_pos, root_quat, lin, ang, qj, joint_vel = self._start_state(clips, starts)
        rn = g.reset_noise
        if rn.enabled:
            dp, dq = ev.sample_root_pose_noise(rn, n, self._rng)
            root_pos += dp
            root_quat = quat_mul(dq, root_quat)
            dv, dw = ev.sample_root_velocity(rn.lin_vel_xy, rn.lin_vel_z, rn.ang_vel_xy, rn.ang_vel_z, n, self._rng)
            lin += dv
            ang += dw
        if rn.enabled or rn.joint_noise_in_play:
            qj += ev._uniform((-rn.joint_pos, rn.joint_pos), (n, C.NUM_JOINTS), self._rng)
            qj = torch.maximum(torch.minimum(qj, self.soft_limits[:, 1]), self.soft_limits[:, 0])
        qpos = torch.cat((root_pos, root_quat, qj), dim=-1)
        qvel = torch.cat((lin, quat_apply_inverse(root_quat, ang), joint_vel), dim=-1)
        self.physics.set_state(ids.numpy(), qpos.double().numpy(), qvel.double().numpy())
        self._dirty[ids] = True
        ad = g.action_delay
        self.delay[ids] = torch.randint(ad.min_substeps, ad.max_substeps + 1, (n,), generator=self._rng)
        self.target_history[ids] = qj[:, None]
        if g.push.enabled:
            self.push_timer[ids] = ev.sample_push_interval(g.push, n, self._rng, self.cfg.step_dt)

    def _start_state(self, clips: torch.Tensor, starts: torch.Tensor):
        """The reference root position (n, 3), quaternion (n, 4), linear and angular velocity
        (n, 3) (world frame) and joint positions / velocities (n, 29) at frames ``starts`` of
        ``clips``, as new tensors (RSI perturbs them in place). With the library's tables at hand
        only the root rows are gathered (``motion.get_frames``'s rows, without its 30-body
        copies)."""
        if self._frame_tables is None:
            fr = self.motion.get_frames(clips, starts)
            return (
                fr.body_pos_w[:, 0].clone(),
                fr.body_quat_w[:, 0].clone(),
                fr.body_lin_vel_w[:, 0].clone(),
                fr.body_ang_vel_w[:, 0].clone(),
                fr.joint_pos.clone(),
                fr.joint_vel,
            )
        t, rows = self._frame_tables, self.motion.frame_rows(clips, starts)
        return (
            t.body_pos_w[rows, 0],
            t.body_quat_w[rows, 0],
            t.body_lin_vel_w[rows, 0],
            t.body_ang_vel_w[rows, 0],
            t.joint_pos[rows],
            t.joint_vel[rows],
        )

    # ------------------------------------------------------------------ TorchRL API
    @torch.no_grad()  # nothing here needs gradients; skipping autograd bookkeeping saves ~15 % of the non-physics time
    @with_cfg_torch_threads
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        N = self.cfg.num_envs
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(N)
        else:
            mask = torch.ones(N, dtype=torch.bool)
        ids = mask.nonzero().squeeze(-1)
        self._initialise(ids)
        self.episode_steps[ids] = 0
        if self._first_time_out_pending:  # spread the first time-outs over the episode length
            self.episode_steps[ids] = torch.randint(0, self.cfg.max_episode_steps, (ids.numel(),), generator=self._rng)
            self._first_time_out_pending = False
        self.last_action[ids] = 0.0
        self.frames[ids] = self._advance(ids)
        if self._robot is None or ids.numel() == N:
            self._robot = self._read_robot()
            out = self._observe(self._robot)
        else:
            # only the reset rows are read; TorchRL keeps the other rows of the previous output
            rows = self._read_robot(ids)
            self._robot.set_rows(ids, rows)
            obs = self._observe(rows, ids)
            ids_np = ids.numpy()
            full = {}
            for k, v in obs.items():  # numpy zeros and row writes on the CPU: ~1 us per op against torch's ~4
                if v.device.type != "cpu" or v.dtype != torch.float32:
                    full[k] = v.new_zeros((N,) + v.shape[1:]).index_copy_(0, ids.to(v.device), v)
                    continue
                buf = np.zeros((N,) + tuple(v.shape[1:]), dtype=np.float32)
                buf[ids_np] = v.numpy()
                full[k] = torch.from_numpy(buf)
            out = TensorDict(full, batch_size=[N])
        # metrics and reward terms are 0 after a reset
        out.set(keys.METRICS, torch.from_numpy(np.zeros((N, len(ENV_METRICS)), dtype=np.float32)))
        out.set(keys.REWARD_TERMS, torch.from_numpy(np.zeros((N, len(self._term_names)), dtype=np.float32)))
        for key in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
            out.set(key, torch.from_numpy(np.zeros((N, 1), dtype=bool)))
        return out

    def _advance(self, ids: torch.Tensor | None = None) -> torch.Tensor:
        """Next frame index of envs ``ids`` (default all); clips that run out are resampled (mjlab wrap)."""
        if ids is None:  # every env, each step: numpy while no clip ends
            nxt = self.frames.numpy() + 1
            if not (nxt >= self.motion.lengths.numpy()[self.clip_ids.numpy()]).any():
                return torch.from_numpy(nxt)
        sel = slice(None) if ids is None else ids
        nxt = self.frames[sel] + 1
        ended = nxt >= self.motion.lengths[self.clip_ids[sel]]
        if ended.any():
            wrap = ended.nonzero().squeeze(-1) if ids is None else ids[ended]
            self._initialise(wrap)
            nxt[ended] = self.frames[wrap] + 1
            # a 1-frame clip cannot advance; clamp so frames stay valid
            nxt = torch.minimum(nxt, self.motion.lengths[self.clip_ids[sel]] - 1)
        return nxt

    @property
    def prev_target(self) -> torch.Tensor:
        """(N, 29) the PD targets of the previous control step (after a reset: the reset pose)."""
        return self.target_history[:, 0]

    def _pd_targets(self, action: np.ndarray | torch.Tensor) -> np.ndarray:
        """(N, decimation, 29) float64 PD targets per substep from the (N, 29) actions, applying
        the per-env delay.

        With a delay of d substeps, substep s of this step uses the target commanded
        ceil((d - s) / decimation) steps ago (0 = this step's): the command the actuator
        sees at time t is the newest one issued at or before t - d x timestep. numpy on the
        env's tensors (the same float32 roundings as torch's ops; ~1 us per op against ~2-10).
        """
        if isinstance(action, torch.Tensor):
            action = action.detach().to("cpu", torch.float32).numpy()
        target = self._default_np + self._action_scale_np * action - self.encoder_bias.numpy()
        dec = self.cfg.decimation
        lag = self.target_history.shape[1]
        steps_back = np.minimum((np.maximum(self.delay.numpy()[:, None] - self._substeps, 0) + dec - 1) // dec, lag)
        stack = np.concatenate((target[:, None], self.target_history.numpy()), axis=1)  # (N, 1 + lag, 29)
        targets = stack[self._rows[:, None], steps_back]  # (N, dec, 29)
        self.target_history = torch.from_numpy(stack[:, :lag].copy())
        return targets.astype(np.float64)

    @torch.no_grad()
    @with_cfg_torch_threads
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The per-env bookkeeping (actions, PD targets, flags, counters) runs in numpy on the env's
        # tensors: on (N,)-sized arrays a numpy op costs ~1 us against torch's ~2-10 (docs/env_design.md,
        # "2026-12-22, commit 964ff5a"); elementwise float32 ops round alike in both, so the values are torch's.
        N = self.cfg.num_envs
        action = tensordict.get(keys.ACTION).detach().to("cpu", torch.float32).reshape(N, C.NUM_JOINTS).numpy()
        finite = np.isfinite(action).all(-1)
        bad_action = ~finite
        action = np.where(finite[:, None], action, np.float32(0.0))  # a new array: never the caller's
        self._apply_pushes()  # kicks land on the coming physics step
        # the native stepper returns the new states' kinematics from the same threaded pass
        imu = self.fused.imu_offset if self.fused is not None else None
        stepped = self.physics.step(self._pd_targets(action), self.cfg.decimation, imu_offset=imu)
        if stepped is not None:
            self._dirty.zero_()  # every world's state was just read

        diverged = self.physics.diverged | bad_action
        div_ids = torch.from_numpy(np.flatnonzero(diverged))
        if div_ids.numel():
            self.num_diverged += int(div_ids.numel())
            self._initialise(div_ids)
        if stepped is None:
            robot = self._read_robot()
        else:
            robot = self.fused.robot_state(stepped)
            if div_ids.numel():  # re-initialised after the step: their rows are read anew
                robot.set_rows(div_ids, self._read_robot(div_ids))
        contacts = torch.from_numpy(self.physics.contact_count.copy())
        action = torch.from_numpy(action)
        terms, reward, fails, metrics = self._score(robot, action, contacts)
        fails = fails.numpy()
        terminated = fails.any(-1) & ~diverged
        # ENV_METRICS order: the tracking metrics, diverged, then which failure term ended the
        # episode (several may fire at once)
        metrics = np.concatenate(
            (metrics.numpy(), diverged[:, None], fails & terminated[:, None]), axis=1, dtype=np.float32
        )
        reward = np.where(diverged, np.float32(0.0), reward.numpy())

        episode_steps = self.episode_steps.numpy()
        episode_steps += 1
        truncated = (episode_steps >= self.cfg.max_episode_steps) | diverged
        truncated &= ~terminated

        # adaptive sampling statistics: failures (not time-outs) at their current frame
        if terminated.any():
            fail_ids = torch.from_numpy(np.flatnonzero(terminated))
            self.sampler.record_failures(self.clip_ids[fail_ids], self.frames[fail_ids])
        self.sampler.update()

        self.last_action = action
        self.frames = self._advance()
        dirty = np.flatnonzero(self._dirty.numpy())
        if dirty.size:  # worlds re-initialised by a clip wrap or a divergence
            dirty = torch.from_numpy(dirty)
            robot.set_rows(dirty, self._read_robot(dirty))
        self._robot = robot

        out = self._observe(robot)
        out.set(keys.REWARD, torch.from_numpy(reward[:, None]))
        out.set(keys.TERMINATED, torch.from_numpy(terminated[:, None]))
        out.set(keys.TRUNCATED, torch.from_numpy(truncated[:, None]))
        out.set(keys.DONE, torch.from_numpy((terminated | truncated)[:, None]))
        out.set(keys.METRICS, torch.from_numpy(metrics))
        out.set(keys.REWARD_TERMS, terms)
        return out

    def _score(self, robot: RobotState, action: torch.Tensor, contacts: torch.Tensor):
        """Reward terms (N, len(cfg.rewards.weights())) in that order, reward (N,), failure
        flags (N, 3) bool in ``TERMINATION_TERMS`` order and tracking metrics (N, 8) in
        ``METRIC_NAMES`` order of ``robot`` against the current frames: the fused kernel or the
        PyTorch terms."""
        if self.fused is None:
            ref = self._reference(robot)
            terms = compute_rewards(self.cfg.rewards, robot, ref, action, self.last_action, self.soft_limits, contacts)
            reward = total_reward(self.cfg.rewards, terms, self.cfg.step_dt)
            fails = torch.stack(list(compute_terminations(self.cfg.terminations, robot, ref).values()), -1)
            metrics = tracking_metrics(robot, ref)
            return (
                torch.stack([terms[k] for k in self._term_names], 1),
                reward,
                fails,
                torch.stack([metrics[k] for k in METRIC_NAMES], 1),
            )
        return self.fused.score(
            robot, self._reference_rows(), action, self.last_action, contacts, self.cfg.rewards, self.cfg.terminations
        )

    def _reference_rows(self, ids: torch.Tensor | None = None):
        """The current frames of envs ``ids`` (default all) for the fused kernel, which reads them
        from the library's tables in place (the rows ``motion.get_frames`` would gather)."""
        sel = slice(None) if ids is None else ids
        if self._frame_tables is None:
            return self.motion.get_frames(self.clip_ids[sel], self.frames[sel])
        return ReferenceRows(
            self._frame_tables, self.clip_ids[sel], self.frames[sel], self.motion.starts, self.motion.lengths
        )

    def _apply_pushes(self) -> None:
        p = self.cfg.events.push
        if not p.enabled:
            return
        self.push_timer -= 1
        ids = (self.push_timer <= 0).nonzero().squeeze(-1)
        if ids.numel() == 0:
            return
        n = ids.numel()
        dv, dw = ev.sample_root_velocity(p.lin_vel_xy, p.lin_vel_z, p.ang_vel_xy, p.ang_vel_z, n, self._rng)
        ids_np = ids.numpy()
        quat = torch.from_numpy(self.physics.qpos[ids_np, 3:7]).float()
        self.physics.qvel[ids_np, 0:3] += dv.double().numpy()
        self.physics.qvel[ids_np, 3:6] += quat_apply_inverse(quat, dw).double().numpy()
        self.push_timer[ids] = ev.sample_push_interval(p, n, self._rng, self.cfg.step_dt)

    def _observe(self, robot: RobotState, ids: torch.Tensor | None = None) -> TensorDict:
        """Observations of envs ``ids`` (default all); ``robot`` holds exactly those rows."""
        sel = slice(None) if ids is None else ids
        N = robot.joint_pos.shape[0]
        last_action = self.last_action[sel]
        if self.fused is not None:
            clean, priv = self.fused.observe(robot, self._reference_rows(ids), last_action, self.encoder_bias[sel])
        else:
            ref = self._reference(robot, ids)
            anchor_ori = obs_terms.motion_anchor_ori_b(robot, ref)  # in both groups: computed once
            clean = obs_terms.policy_observation(
                robot, ref, last_action, self.default_joint_pos, self.encoder_bias[sel], anchor_ori
            )
            priv = obs_terms.privileged_observation(robot, ref, last_action, self.default_joint_pos, anchor_ori)
        policy = clean
        if self.cfg.observation_noise:
            u = torch.rand(clean.shape, generator=self._rng) * 2.0 - 1.0
            policy = clean + u * self.noise_scale
        out = TensorDict({keys.POLICY_OBS: policy, keys.PRIVILEGED_OBS: priv}, batch_size=[N])
        if self.cfg.emit_teacher_obs:
            parts = (clean, priv)
            if self.cfg.reference_preview:
                parts += (self._reference_preview(robot, sel),)
            out.set(keys.TEACHER_OBS, torch.cat(parts, dim=-1))
        return out

    def _reference_preview(self, robot: RobotState, sel) -> torch.Tensor:
        """The teacher token's preview of envs ``sel`` (``robot`` holds exactly those rows): the reference
        torso of frames t + k (``cfg.reference_preview``; the clip's last frame at most) in the robot
        torso's frame, (n, 3K) m. Read in place from the library's frames (one column, no gather of
        every field)."""
        offsets = torch.as_tensor(self.cfg.reference_preview, dtype=torch.long)
        clips = self.clip_ids[sel].long()[:, None].expand(-1, offsets.numel())
        rows = self.motion.frame_rows(clips, self.frames[sel].long()[:, None] + offsets)
        future = self.motion.all_frames().body_pos_w[rows, C.ANCHOR_BODY_ID].to(torch.float32)  # (n, K, 3)
        return obs_terms.motion_anchor_pos_preview_b(robot, future)

    # ------------------------------------------------------------------ helpers for tests / tools
    def robot_state(self) -> RobotState:
        """The robot state read after the last reset/step."""
        if self._robot is None:
            raise RuntimeError("call reset() first")
        return self._robot

    def reference_state(self):
        """The reference (current frames) relative to the current robot anchor."""
        return self._reference(self.robot_state())

    def set_robot_to_reference(self, ids: torch.Tensor | None = None) -> None:
        """Write the reference state of the current frames exactly into the simulator (no noise)."""
        N = self.cfg.num_envs
        ids = torch.arange(N) if ids is None else ids
        fr = self.motion.get_frames(self.clip_ids[ids], self.frames[ids])
        quat = fr.body_quat_w[:, 0]
        qpos = torch.cat((fr.body_pos_w[:, 0], quat, fr.joint_pos), dim=-1)
        qvel = torch.cat(
            (fr.body_lin_vel_w[:, 0], quat_apply_inverse(quat, fr.body_ang_vel_w[:, 0]), fr.joint_vel), dim=-1
        )
        self.physics.set_state(ids.numpy(), qpos.double().numpy(), qvel.double().numpy())
        self._robot = self._read_robot()

    def mark_state_edited(self) -> None:
        """Call after editing ``env.physics.qpos``/``qvel`` by hand so the cached state is re-read."""
        self._robot = self._read_robot()

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Stop the physics threads."""
        if "physics" in self.__dict__:
            self.physics.close()
        super().close(raise_if_closed=raise_if_closed)
