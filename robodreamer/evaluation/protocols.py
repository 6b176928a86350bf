"""Evaluation protocols (docs/method.md §6): how the sensing or the simulator is degraded at test time.

A protocol is named by a string; ``parse_protocol`` turns it into a :class:`Protocol`:

=================  ======================================================================
``clean``          the policy's own window, nothing hidden (the actor noise stays on)
``mask``           random trailing masking (:class:`ContinuousMasking`): per episode
                   rho ~ U(0, c), each step an activated env hides its last m ~ U{1..m_max}
                   slots. ``mask:C`` or ``mask:C:M`` set c and m_max (default: EvalConfig)
``blackout``       the observation stream drops for m consecutive control steps
                   (:class:`SensorBlackout`); random starts with probability
                   ``blackout_prob`` per step, or scripted ones: ``blackout:M`` sets m,
                   ``blackout:M@S1,S2`` drops m steps starting at steps S1, S2 of each episode
``chunk:K``        explicit action chunking (K = 1..5): one forward every K steps, its K
                   actions executed without new observations (reduced sensing frequency)
``refine``         implicit refinement: mean of the predicted (a_{t-1}, a_t, a_{t+1})
``sim2sim``        clean sensing in a perturbed MuJoCo configuration (:class:`Sim2SimConfig`)
``push``           clean sensing, and mjlab's push event during the episode: every U(1, 3) s
                   the root velocity gets U(x, y ±0.5, z ±0.2 m/s; roll, pitch ±0.52, yaw
                   ±0.78 rad/s) added (:class:`~robodreamer.envs.mdp.events.PushConfig`)
=================  ======================================================================

The env runs the evaluation preset: every episode starts at frame 0, no pushes, startup
domain randomisation kept, actor observation noise on, and the starts ``EvalConfig.starts``
selects: ``"exact"`` (the clip's first frame as it is, no reset perturbation) or ``"field"``
(mjlab's evaluation: the reset pose, velocity and ±0.1 rad joint perturbation of
:class:`~robodreamer.envs.mdp.events.ResetNoiseConfig` on, as its evaluate script keeps them).

Policy kinds:
- ``"student"``: a 154-d TemporalPolicy on the (noisy) policy window (160-d with the state estimate,
  which the env then appends: :func:`reads_state_estimate`);
- ``"teacher"``: a 440-d TemporalPolicy on the clean teacher window (+3 per reference preview
  offset: :func:`reference_preview_of`; :func:`make_policy_eval_env` builds the env a policy reads; under ``mask`` /
  ``blackout`` the same hiding is applied to its window, fed as [M] tokens it never
  trained with);
- ``"pd_replay"``, ``"zero"``: the hand-built baselines of ``robodreamer.modules.baseline_policies``
  (they read the current observation directly, so masking cannot affect them);
- ``"windowed_pd_replay"``: PD replay read from the policy *window* with no notion of [M]
  (a masked last slot gives the default pose): the simplest policy that masking hurts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torchrl.envs import Compose, TransformedEnv

from robodreamer import keys
from robodreamer.evaluation.rollout import EpisodeStats, evaluate_policy
from robodreamer.utils.threads import torch_threads

PROTOCOLS = ("clean", "mask", "blackout", "chunk", "refine", "sim2sim", "push")
#: the episode starts of an evaluation (EvalConfig.starts)
STARTS = ("exact", "field")


@dataclass
class Sim2SimConfig:
    """The perturbed simulator of the ``sim2sim`` protocol (train in the default MuJoCo
    configuration, test in this one). Every field differs from training on purpose:

    Attributes:
        foot_friction: startup range of the foot sliding friction (training: U(0.3, 1.2)).
        integrator: MuJoCo integrator (training: ``implicitfast``).
        iterations / ls_iterations: Newton solver iterations (training: 10 / 20).
        kp_scale / kd_scale: every actuator's stiffness / damping multiplied (training: 1).
        mass_scale: every link's mass and inertia multiplied (training: 1).
        delay_substeps: actuation delay drawn per episode in [min, max] 5-ms physics
            substeps; (4, 6) = 20-30 ms, the real G1's 18-30 ms (training: none).
    """

    foot_friction: tuple[float, float] = (0.25, 0.5)
    integrator: str = "euler"
    iterations: int = 4
    ls_iterations: int = 8
    kp_scale: float = 0.9
    kd_scale: float = 1.2
    mass_scale: float = 1.1
    delay_substeps: tuple[int, int] = (4, 6)

    def apply(self, env_cfg) -> None:
        """Write the perturbation into a ``G1TrackingConfig`` (in place)."""
        from robodreamer.envs.mdp.events import ActionDelayConfig

        m = env_cfg.model
        m.integrator, m.iterations, m.ls_iterations = self.integrator, self.iterations, self.ls_iterations
        m.kp_scale, m.kd_scale, m.mass_scale = self.kp_scale, self.kd_scale, self.mass_scale
        m.__post_init__()
        env_cfg.events.domain_randomization.foot_friction = tuple(self.foot_friction)
        env_cfg.events.action_delay = ActionDelayConfig(*self.delay_substeps)


@dataclass
class EvalConfig:
    clip: str = "arm_wave"
    num_envs: int = 32  # = episodes per (policy, protocol, clip)
    seed: int = 1234
    mask_prob: float = 0.5  # c of the ``mask`` protocol
    mask_len: int = 5  # m_max of the ``mask`` protocol
    blackout_prob: float = 0.02  # per-step start probability of a random blackout (~1 per second)
    blackout_len: int = 10  # m of the ``blackout`` protocol (control steps: 200 ms)
    episode_s: float = 10.0
    observation_noise: bool = True
    sim2sim: Sim2SimConfig = field(default_factory=Sim2SimConfig)
    # "exact": every episode starts on the clip's first frame as it is; "field": mjlab's evaluation
    # starts (the reset pose / velocity / joint perturbation on)
    starts: str = "exact"
    # torch intra-op threads while evaluating (env and policy; None: the process's count): with
    # another process on the 2 cores a 32-episode evaluation ran 3.6-5x faster at 1 than at 2,
    # with the same values (docs/experiment_log.md, "2026-12-21, commit b857e99")
    torch_threads: int | None = 1

    def __post_init__(self) -> None:
        if self.starts not in STARTS:
            raise ValueError(f"EvalConfig.starts must be one of {STARTS}, got {self.starts!r}")
        if self.num_envs < 1:
            raise ValueError(f"EvalConfig.num_envs (episodes per row) must be >= 1, got {self.num_envs}")


@dataclass(frozen=True)
class Protocol:
    """A parsed protocol: ``name`` in PROTOCOLS plus its parameters (None = EvalConfig's)."""

    name: str
    chunk: int = 1
    mask_prob: float | None = None
    mask_len: int | None = None
    blackout_len: int | None = None
    blackout_schedule: tuple[int, ...] | None = None

    @property
    def label(self) -> str:
        if self.name == "chunk":
            return f"chunk:{self.chunk}"
        if self.name == "mask" and self.mask_prob is not None:
            return f"mask:{self.mask_prob:g}" + (f":{self.mask_len}" if self.mask_len is not None else "")
        if self.name == "blackout" and self.blackout_len is not None:
            s = f"blackout:{self.blackout_len}"
            return s + ("@" + ",".join(map(str, self.blackout_schedule)) if self.blackout_schedule else "")
        return self.name


def parse_protocol(spec: str | Protocol) -> Protocol:
    """``"clean" | "mask[:C[:M]]" | "blackout[:M[@S1,S2..]]" | "chunk:K" | "refine" | "sim2sim" | "push"``."""
    if isinstance(spec, Protocol):
        return spec
    name, _, arg = str(spec).strip().partition(":")
    if name not in PROTOCOLS:
        raise ValueError(
            f"unknown protocol {spec!r}; choose from clean, mask[:C[:M]], blackout[:M[@S,..]], "
            "chunk:K, refine, sim2sim, push"
        )
    try:
        if name == "chunk":
            if not arg:
                raise ValueError("chunk needs a size: chunk:K")
            k = int(arg)
            if not 1 <= k <= 16:
                raise ValueError(f"chunk size must be in [1, 16], got {k}")
            return Protocol("chunk", chunk=k)
        if name == "mask" and arg:
            parts = arg.split(":")
            c = float(parts[0])
            m = int(parts[1]) if len(parts) > 1 else None
            if not 0.0 <= c <= 1.0 or (m is not None and m < 1):
                raise ValueError("mask:C:M needs 0 <= C <= 1 and M >= 1")
            return Protocol("mask", mask_prob=c, mask_len=m)
        if name == "blackout" and arg:
            m_str, _, sched = arg.partition("@")
            m = int(m_str)
            if m < 1:
                raise ValueError("blackout length must be >= 1")
            starts = tuple(int(s) for s in sched.split(",")) if sched else None
            if starts and min(starts) < 0:
                raise ValueError("blackout start steps must be >= 0")
            return Protocol("blackout", blackout_len=m, blackout_schedule=starts)
    except ValueError as exc:
        raise ValueError(f"bad protocol {spec!r}: {exc}") from None
    if arg:
        raise ValueError(f"protocol {name!r} takes no argument, got {spec!r}")
    return Protocol(name)


def window_keys(kind: str):
    """(obs key, window key, valid key, mask key) of a policy kind."""
    if kind == "teacher":
        return keys.TEACHER_OBS, keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID, keys.TEACHER_WINDOW_MASK
    return keys.POLICY_OBS, keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK


def reads_state_estimate(kind: str, policy) -> bool:
    """Whether ``policy`` is a student whose token holds the state estimate (160-d:
    ``StudentConfig.state_estimate``)."""
    from robodreamer.envs.mdp.observations import POLICY_OBS_DIM, STATE_ESTIMATE_DIM

    return kind == "student" and getattr(policy, "obs_dim", None) == POLICY_OBS_DIM + STATE_ESTIMATE_DIM


def reference_preview_of(kind: str, policy) -> tuple[int, ...]:
    """The reference preview offsets a teacher's token holds (``TeacherConfig.reference_preview``;
    empty for every other policy)."""
    return tuple(getattr(policy, "reference_preview", ())) if kind == "teacher" else ()


def make_eval_env(
    cfg: EvalConfig,
    kind: str,
    protocol: str | Protocol,
    history: int,
    state_estimate: bool = False,
    reference_preview: tuple[int, ...] = (),
):
    """The transformed evaluation env for a policy ``kind`` under ``protocol``; ``state_estimate``:
    a student that reads the state estimate (:class:`~robodreamer.envs.transforms.StateEstimate`,
    with the actor noise when ``cfg.observation_noise``); ``reference_preview``: the preview offsets
    of a teacher's token (:func:`reference_preview_of`).

    Returns ``(env, (window_key, valid_key, mask_key))``.
    """
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.envs.transforms import ContinuousMasking, HistoryWindow, SensorBlackout, StateEstimate

    p = parse_protocol(protocol)
    env_cfg = G1TrackingConfig.evaluation(num_envs=cfg.num_envs, seed=cfg.seed)
    env_cfg.observation_noise = cfg.observation_noise
    env_cfg.terminations.episode_length_s = cfg.episode_s
    env_cfg.events.reset_noise.enabled = cfg.starts == "field"
    env_cfg.events.push.enabled = p.name == "push"
    if reference_preview and kind != "teacher":
        raise ValueError(f"only a teacher's token holds the reference preview, not a {kind!r} policy's")
    env_cfg.reference_preview = tuple(reference_preview)
    if p.name == "sim2sim":
        cfg.sim2sim.apply(env_cfg)
    base = G1TrackingEnv(env_cfg, cfg.clip)
    src, window, valid, mask = window_keys(kind)
    c = cfg.mask_prob if p.mask_prob is None else p.mask_prob
    m = cfg.mask_len if p.mask_len is None else p.mask_len
    if state_estimate and kind != "student":
        raise ValueError(f"only a student reads the state estimate, not a {kind!r} policy")
    transforms = [StateEstimate(noise=cfg.observation_noise, seed=cfg.seed)] if state_estimate else []
    transforms += [
        HistoryWindow(src, window, history),
        ContinuousMasking(
            window, mask, max_prob=c, max_len=min(m, history), enabled=p.name == "mask", seed=cfg.seed, valid_key=valid
        ),
    ]
    if p.name == "blackout":
        length = cfg.blackout_len if p.blackout_len is None else p.blackout_len
        scripted = p.blackout_schedule is not None
        transforms.append(
            SensorBlackout(
                window,
                mask,
                prob=0.0 if scripted else cfg.blackout_prob,
                length=length,
                seed=cfg.seed,
                schedule=list(p.blackout_schedule or ()),
            )
        )
    return TransformedEnv(base, Compose(*transforms)), (window, valid, mask)


def make_policy_eval_env(cfg: EvalConfig, kind: str, protocol: str | Protocol, history: int, policy):
    """:func:`make_eval_env` with the token ``policy`` reads: a student's state estimate
    (:func:`reads_state_estimate`), a teacher's reference preview (:func:`reference_preview_of`)."""
    return make_eval_env(
        cfg,
        kind,
        protocol,
        history,
        state_estimate=reads_state_estimate(kind, policy),
        reference_preview=reference_preview_of(kind, policy),
    )


def make_eval_policy(kind: str, policy, protocol: str | Protocol, in_keys):
    """A deterministic TorchRL policy (td -> td with ``"action"``) for ``protocol``."""
    from robodreamer.modules import make_policy_module
    from robodreamer.modules.baseline_policies import PDReplayPolicy, WindowedPDReplay, ZeroPolicy
    from robodreamer.modules.inference import ChunkedPolicy, RefinedPolicy

    p = parse_protocol(protocol)
    if kind == "pd_replay":
        return PDReplayPolicy()
    if kind == "zero":
        return ZeroPolicy()
    if kind == "windowed_pd_replay":
        policy = WindowedPDReplay()
    elif kind not in ("student", "teacher"):
        raise ValueError(
            f"unknown policy kind {kind!r}; choose from student, teacher, pd_replay, zero, windowed_pd_replay"
        )
    window, valid, mask = in_keys
    if p.name == "chunk" or kind == "windowed_pd_replay" and p.name != "refine":  # chunk:1 = plain
        return ChunkedPolicy(policy, chunk_size=p.chunk, window_key=window, valid_key=valid, mask_key=mask)
    if p.name == "refine":
        return RefinedPolicy(policy, window_key=window, valid_key=valid, mask_key=mask)
    return make_policy_module(policy, in_keys=list(in_keys))


@torch.no_grad()
def evaluate(
    kind: str, policy, protocol: str | Protocol, cfg: EvalConfig, history: int = 35, record_trace: tuple[str, ...] = ()
) -> EpisodeStats:
    """One episode per env of ``policy`` (a TemporalPolicy, or None for the baselines)."""
    if policy is not None:
        policy.eval()
        history = getattr(policy, "window", history) if kind in ("student", "teacher") else history
    env, in_keys = make_policy_eval_env(cfg, kind, protocol, history, policy)
    module = make_eval_policy(kind, policy, protocol, in_keys)
    try:
        with torch_threads(cfg.torch_threads):
            return evaluate_policy(env, module, record_trace=record_trace)
    finally:
        env.close()
