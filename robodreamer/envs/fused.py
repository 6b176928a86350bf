"""Fused post-physics terms of :class:`~robodreamer.envs.G1TrackingEnv`: one C++ loop per step
part instead of hundreds of small tensor ops.

The pure-PyTorch functions in :mod:`robodreamer.envs.mdp` are the definition of the task (one
function per observation, reward, termination and metric term, readable on a screen). On the
CPU the env calls them on (64, 14, 3)-sized tensors, where each op costs ~5-7 us of dispatch,
and the ~900 top-level ops of a 64-env step cost about as much as the physics. With this
module a step takes ~425 (``docs/experiment_log.md``, "2026-12-21, commit d68ec6f"). It computes the same
quantities in ``csrc/post_physics.cpp``:

- :meth:`FusedTerms.read_robot`: body kinematics by MuJoCo's own ``mj_kinematics`` /
  ``mj_comPos`` / ``mj_comVel`` in a C loop over the worlds (no Python per world), and the
  :class:`~robodreamer.envs.mdp.state.RobotState` tensors;
- :meth:`FusedTerms.score`: the 9 reward terms and their weighted sum, the 3 termination terms
  and the 8 tracking metrics against the reference frame;
- :meth:`FusedTerms.observe`: the 154-d policy and 286-d privileged observations (noise-free).

The kernel is the env's C++ extension (``robodreamer.envs.kernel``: sources, build, op
namespace), which also holds the physics step of :class:`~robodreamer.envs.physics.MujocoBatch`.
Before the env uses its terms, this module checks them once per process against the pure-PyTorch
terms on random robot and reference states, and its body kinematics against the Python ones;
if the build or that check fails, or ``ROBODREAMER_FUSED_ENV=0``, :func:`fused_available` is
False and the env uses the PyTorch terms (``G1TrackingConfig.fused_terms``).
``tests/test_fused_terms.py`` and ``tests/test_env_reference.py`` hold both paths to the same
values.

The C++ needs no MuJoCo header or link: it receives the addresses of the MuJoCo functions
(``robodreamer.envs.kernel.MUJOCO_FUNCTIONS``) and of the scratch ``MjData``'s buffers.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.envs.kernel import mujoco_function_addresses, require_env_ops
from robodreamer.envs.mdp.rewards import REWARD_TERM_NAMES
from robodreamer.envs.mdp.state import RobotState
from robodreamer.utils.native import LazyOps

#: RobotState fields in the kernel's order (read_robot's outputs, observe's robot input).
ROBOT_FIELDS = (
    "joint_pos",
    "joint_vel",
    "body_pos_w",
    "body_quat_w",
    "body_lin_vel_w",
    "body_ang_vel_w",
    "root_ang_vel_b",
    "root_lin_vel_b",
)
#: Reference-frame fields in the kernel's order (a MotionFrames' attributes).
FRAME_FIELDS = ("joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")


class ReferenceRows(NamedTuple):
    """Reference frames the kernel reads in place: ``tables`` (a MotionFrames of T frames, e.g.
    a motion library's :meth:`~robodreamer.motion.MotionLibrary.all_frames`) and per world its
    clip and frame, so that world k reads row ``starts[clip_ids[k]] + clamp(frame_ids[k], 0,
    lengths[clip_ids[k]] - 1)``: the row ``MotionLibrary.get_frames`` would gather, without the
    gather. ``starts`` and ``lengths`` (C,): each clip's first row and frame count."""

    tables: object
    clip_ids: torch.Tensor
    frame_ids: torch.Tensor
    starts: torch.Tensor
    lengths: torch.Tensor


#: The reward terms the kernel computes, in its order: ``RewardConfig.weights()``'s, the env's
#: ``"reward_terms"`` columns (``csrc/post_physics.cpp`` writes them in this order).
REWARD_TERMS = REWARD_TERM_NAMES


def fused_available() -> bool:
    """True if the C++ post-physics kernel is built and passed its check (builds and checks it
    on first call)."""
    return _TERMS.get() is not None


def fused_status() -> str:
    """'ok' or the reason the fused kernel is not used."""
    return _TERMS.status()


class FusedTerms:
    """The env's post-physics terms through the fused kernel, for one model (the reward and
    termination configs are arguments of :meth:`score`, read at every call).

    Args:
        model: the compiled G1 MjModel (nominal: body poses and origin velocities do not depend
            on the randomised torso com, ``robodreamer.envs.kinematics``).
        step_dt: control period (s), the reward sum's dt.
        imu_offset: (3,) pelvis IMU site position in the pelvis frame (m).
        default_joint_pos: (29,) rad. soft_limits: (29, 2) rad.

    Raises:
        RuntimeError: the kernel is unavailable (check :func:`fused_available` first).
    """

    def __init__(self, model, step_dt: float, imu_offset, default_joint_pos, soft_limits):
        ops = _TERMS.get()
        if ops is None:
            raise RuntimeError(f"fused env kernel unavailable: {_TERMS.error}")
        if model.nq != 7 + C.NUM_JOINTS or model.nv != 6 + C.NUM_JOINTS or model.nbody != C.NUM_BODIES + 1:
            raise ValueError(
                f"FusedTerms needs the G1 model (nq 36, nv 35, 31 bodies), got nq {model.nq}, "
                f"nv {model.nv}, nbody {model.nbody}"
            )
        if np.any(model.body_rootid[1:] != 1):
            raise ValueError("FusedTerms needs every robot body to hang from body 1 (the pelvis)")
        self._ops = ops
        self.model = model
        self.data = mujoco.MjData(model)  # scratch: its buffers' addresses are fixed for its lifetime
        d = self.data
        fns = mujoco_function_addresses()
        self._fns = [fns["mj_kinematics"], fns["mj_comPos"], fns["mj_comVel"]]
        self._bufs = [a.ctypes.data for a in (d.qpos, d.qvel, d.xpos, d.xquat, d.cvel, d.subtree_com)]
        #: (3,) float32 pelvis IMU offset (m), also what the native physics step takes to read kinematics
        self.imu_offset = torch.as_tensor(imu_offset, dtype=torch.float32).contiguous()
        self._q0 = torch.as_tensor(default_joint_pos, dtype=torch.float32).contiguous()
        self._limits = torch.as_tensor(soft_limits, dtype=torch.float32).contiguous()
        self._tracked = torch.tensor(C.TRACKED_BODY_IDS, dtype=torch.long)
        self._ee = torch.tensor(C.END_EFFECTOR_TRACKED_INDICES, dtype=torch.long)
        self.step_dt = float(step_dt)
        self.term_names = REWARD_TERMS  # the columns of score's terms
        self._param_key = None
        self._identity_rows: dict[int, tuple] = {}  # N -> the ReferenceRows indices of N gathered frames

    def _params(self, r, t) -> tuple[torch.Tensor, torch.Tensor]:
        """The kernel's parameters of reward config ``r`` and termination config ``t``, read at every
        call (a training curriculum edits them between iterations), rebuilt only when they change."""
        scale = self.step_dt if r.scale_by_dt else 1.0
        weights = r.weights()
        reward = (
            r.body_pos_sigma,
            r.body_ori_sigma,
            r.body_lin_vel_sigma,
            r.body_ang_vel_sigma,
            r.anchor_pos_sigma,
            r.anchor_ori_sigma,
            *(scale * w for w in weights.values()),
        )
        term = (
            t.anchor_height_threshold,
            t.anchor_xy_threshold or 0.0,
            t.anchor_gravity_threshold,
            t.end_effector_height_threshold,
            float(t.enabled),
            float(t.end_effector),
        )
        key = (reward, term, tuple(weights))
        if key != self._param_key:
            if tuple(weights) != REWARD_TERMS:
                raise ValueError(
                    f"the fused env kernel computes the reward terms {REWARD_TERMS}; this RewardConfig "
                    f"weighs {tuple(weights)}: use G1TrackingConfig(fused_terms=False)"
                )
            self._reward_tensor = torch.tensor(reward, dtype=torch.float64)
            self._term_tensor = torch.tensor(term, dtype=torch.float64)
            self._param_key = key
        return self._reward_tensor, self._term_tensor

    def read_robot(self, qpos: np.ndarray, qvel: np.ndarray) -> RobotState:
        """RobotState of worlds with states (qpos (n, 36), qvel (n, 35), float64)."""
        out = self._ops.read_robot(
            self._fns,
            self.model._address,
            self.data._address,
            self._bufs,
            torch.from_numpy(np.ascontiguousarray(qpos, dtype=np.float64)),
            torch.from_numpy(np.ascontiguousarray(qvel, dtype=np.float64)),
            self.imu_offset,
        )
        return self.robot_state(out)

    @staticmethod
    def robot_state(tensors) -> RobotState:
        """RobotState from the eight tensors of ``read_robot`` / the native physics step (ROBOT_FIELDS order)."""
        return RobotState(**dict(zip(ROBOT_FIELDS, tensors)))

    def score(
        self,
        robot: RobotState,
        frames,
        action: torch.Tensor,
        last_action: torch.Tensor,
        contact_count: torch.Tensor,
        rewards,
        terminations,
    ):
        """Rewards, terminations and metrics against reference ``frames``: N gathered frames (a
        MotionFrames) or a :class:`ReferenceRows` (the env's: the library's tables, read in place).

        Args:
            robot, frames: N worlds' states. action, last_action: (N, 29) raw actions.
            contact_count: (N,) bodies in undesired contact. rewards: a
            :class:`~robodreamer.envs.mdp.rewards.RewardConfig`; terminations: a
            :class:`~robodreamer.envs.mdp.terminations.TerminationConfig`.

        Returns:
            terms (N, 9) in ``RewardConfig.weights()`` order, reward (N,), fails (N, 3) bool in
            ``TERMINATION_TERMS`` order, metrics (N, 8) in ``METRIC_NAMES`` order.
        """
        reward_params, term_params = self._params(rewards, terminations)
        return self._ops.score(
            [getattr(robot, f) for f in FRAME_FIELDS],
            *self._reference(frames),
            action,
            last_action,
            self._limits,
            contact_count,
            reward_params,
            term_params,
            self._tracked,
            self._ee,
            C.ANCHOR_BODY_ID,
        )

    def observe(self, robot: RobotState, frames, last_action: torch.Tensor, encoder_bias: torch.Tensor):
        """Noise-free policy (N, 154) and privileged (N, 286) observations against ``frames`` (as in :meth:`score`)."""
        return self._ops.observe(
            [getattr(robot, f) for f in ROBOT_FIELDS],
            *self._reference(frames),
            last_action,
            self._q0,
            encoder_bias,
            self._tracked,
            C.ANCHOR_BODY_ID,
        )

    def _reference(self, frames) -> tuple:
        """The kernel's reference arguments (tables, clip_ids, frame_ids, starts, lengths) of a
        :class:`ReferenceRows` or of N gathered frames (a MotionFrames: world k reads row k)."""
        if isinstance(frames, ReferenceRows):
            return (
                [getattr(frames.tables, f) for f in FRAME_FIELDS],
                frames.clip_ids,
                frames.frame_ids,
                frames.starts,
                frames.lengths,
            )
        n = frames.joint_pos.shape[0]
        if n not in self._identity_rows:
            self._identity_rows[n] = (
                torch.zeros(n, dtype=torch.long),
                torch.arange(n),
                torch.zeros(1, dtype=torch.long),
                torch.tensor([n]),
            )
        return ([getattr(frames, f) for f in FRAME_FIELDS], *self._identity_rows[n])


# ------------------------------------------------------------------ the check before first use
def _random_states(n: int, g: torch.Generator):
    """Random reference states of the G1 and robot states that deviate from them by a per-world
    amount from none to far off (unit quaternions), so every termination branch both fires and
    does not; for the load-time check and the tests."""
    from robodreamer.motion.library import MotionFrames

    def unit(q):
        return q / q.norm(dim=-1, keepdim=True)

    def rnd(*shape, s=1.0):
        return torch.randn(*shape, generator=g) * s

    frames = MotionFrames(
        joint_pos=rnd(n, 29),
        joint_vel=rnd(n, 29, s=3.0),
        body_pos_w=rnd(n, 30, 3, s=0.5),
        body_quat_w=unit(rnd(n, 30, 4)),
        body_lin_vel_w=rnd(n, 30, 3),
        body_ang_vel_w=rnd(n, 30, 3, s=2.0),
    )
    off = torch.rand(n, generator=g) ** 2  # per-world deviation scale in [0, 1)
    dev = lambda x, s: x + off.view(-1, *([1] * (x.dim() - 1))) * rnd(*x.shape, s=s)  # noqa: E731
    robot = RobotState(
        joint_pos=dev(frames.joint_pos, 1.0),
        joint_vel=dev(frames.joint_vel, 3.0),
        body_pos_w=dev(frames.body_pos_w, 0.8),
        body_quat_w=unit(dev(frames.body_quat_w, 1.0)),
        body_lin_vel_w=dev(frames.body_lin_vel_w, 1.0),
        body_ang_vel_w=dev(frames.body_ang_vel_w, 2.0),
        root_ang_vel_b=rnd(n, 3),
        root_lin_vel_b=rnd(n, 3),
    )
    return robot, frames


def compare_with_torch_terms(
    terms: FusedTerms, cfg_rewards, cfg_terms, step_dt, robot, frames, action, last_action, contacts, encoder_bias
) -> dict[str, float]:
    """Largest absolute difference per output between the fused kernel and the PyTorch terms
    (name -> max |fused - torch|; terminations: the number of differing flags)."""
    from robodreamer.envs.mdp import observations as obs_terms
    from robodreamer.envs.mdp.metrics import METRIC_NAMES, tracking_metrics
    from robodreamer.envs.mdp.rewards import compute_rewards, total_reward
    from robodreamer.envs.mdp.state import make_reference
    from robodreamer.envs.mdp.terminations import compute_terminations

    ref = make_reference(frames, robot.anchor_pos_w, robot.anchor_quat_w)
    t_terms = compute_rewards(cfg_rewards, robot, ref, action, last_action, terms._limits, contacts)
    t_reward = total_reward(cfg_rewards, t_terms, step_dt)
    t_fails = compute_terminations(cfg_terms, robot, ref)
    t_metrics = tracking_metrics(robot, ref)
    anchor_ori = obs_terms.motion_anchor_ori_b(robot, ref)
    t_pol = obs_terms.policy_observation(robot, ref, last_action, terms._q0, encoder_bias, anchor_ori)
    t_priv = obs_terms.privileged_observation(robot, ref, last_action, terms._q0, anchor_ori)
    f_terms, f_reward, f_fails, f_metrics = terms.score(
        robot, frames, action, last_action, contacts, cfg_rewards, cfg_terms
    )
    f_pol, f_priv = terms.observe(robot, frames, last_action, encoder_bias)
    diff = lambda a, b: float((a - b).abs().max()) if a.numel() else 0.0  # noqa: E731
    out = {f"reward_term/{k}": diff(f_terms[:, i], t_terms[k]) for i, k in enumerate(terms.term_names)}
    out["reward"] = diff(f_reward, t_reward)
    out.update({f"metric/{k}": diff(f_metrics[:, i], t_metrics[k]) for i, k in enumerate(METRIC_NAMES)})
    out["fails"] = float((f_fails != torch.stack(list(t_fails.values()), -1)).sum())
    out["policy"] = diff(f_pol, t_pol)
    out["privileged"] = diff(f_priv, t_priv)
    return out


def _self_test() -> None:
    """The kernel's terms against the PyTorch terms on random states and its body kinematics
    against the Python ones on random joint states; a miscompiled kernel is never used. Runs
    inside :data:`_TERMS`'s first ``get``, whose thread it hands the ops under test."""
    from robodreamer.assets import G1ModelConfig, load_g1_model, soft_joint_limits
    from robodreamer.envs.kinematics import BodyKinematics
    from robodreamer.envs.mdp.rewards import RewardConfig
    from robodreamer.envs.mdp.terminations import TerminationConfig

    model = load_g1_model(G1ModelConfig(visuals=False))
    terms = FusedTerms(
        model, 0.02, np.array([0.04, -0.01, 0.2]), np.asarray(C.DEFAULT_JOINT_POS), soft_joint_limits(model)
    )
    g = torch.Generator().manual_seed(0)
    n = 7
    robot, frames = _random_states(n, g)
    action, last_action = torch.randn(n, 29, generator=g), torch.randn(n, 29, generator=g)
    contacts = torch.randint(0, 4, (n,), generator=g)
    bias = torch.randn(n, 29, generator=g) * 0.01
    worst = compare_with_torch_terms(
        terms,
        RewardConfig(),
        TerminationConfig(anchor_xy_threshold=0.5),
        0.02,
        robot,
        frames,
        action,
        last_action,
        contacts,
        bias,
    )
    bad = {k: v for k, v in worst.items() if v > (0 if k == "fails" else 1e-4)}
    if bad:
        raise RuntimeError(f"fused env kernel failed its self-test: {bad}")
    qpos = np.concatenate(
        [
            np.random.default_rng(0).normal(size=(n, 3)),
            np.asarray(frames.body_quat_w[:, 0], float),
            np.random.default_rng(1).normal(size=(n, 29)) * 0.3,
        ],
        axis=1,
    )
    qvel = np.random.default_rng(2).normal(size=(n, 35))
    fused = terms.read_robot(qpos, qvel)
    xpos, xquat, lin, ang = BodyKinematics(model).forward(qpos, qvel)
    for a, b in (
        (fused.body_pos_w, xpos),
        (fused.body_quat_w, xquat),
        (fused.body_lin_vel_w, lin),
        (fused.body_ang_vel_w, ang),
    ):
        if not torch.allclose(a, b, atol=1e-5, rtol=1e-5):
            raise RuntimeError("fused env kernel failed its kinematics self-test")


#: the kernel's op namespace once its terms passed :func:`_self_test` (``ROBODREAMER_FUSED_ENV=0``: never)
_TERMS = LazyOps(
    require_env_ops,
    "ROBODREAMER_FUSED_ENV",
    "fused env kernel unavailable; the env uses the PyTorch terms (slower)",
    check=_self_test,
)
