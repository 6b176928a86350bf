"""Training configurations: one dataclass per stage, whose defaults are the CPU preset.

``TeacherConfig`` (stage I: PPO + consistency) and ``StudentConfig`` (stage II: DAgger
distillation under masking) share ``StageConfig``. The class defaults are the ``cpu`` preset
(it learns on a 2-core CPU); ``preset(kind, name)`` applies a named preset on top of them:

- ``cpu``: the defaults (the main job on a built-in clip);
- ``cpu-real``: real retargeted human motion (a 1-hour main job; budgets in env steps);
- ``cpu-multi``: one policy for all built-in clips (a 2-hour main job);
- ``paper``: the paper's hyper-parameters at its scale (4096 envs);
- ``smoke``: the paper's hyper-parameters at a size that runs in seconds (tests).

Every field is documented once, by the string under it (``docs/config.md`` is rendered from
these by ``robodreamer.training.config_reference``; a test keeps it current). Every field can
be overridden from the command line (``--set key=value``, ``--set ppo.lr=3e-4``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


@dataclass
class PPOConfig:
    """The teacher's PPO + consistency update (``robodreamer.objectives.ppo``)."""

    epochs: int = 2
    """passes over each iteration's batch (the paper: 5; 2 gave 27.5 against 38.1 mm for 3 at 650 iterations, at 0.72x
    the update time)"""
    minibatches: int = 4
    """minibatches per epoch"""
    lr: float = 3e-4
    """initial actor learning rate, adapted by the KL rule"""
    desired_kl: float = 0.02
    """target KL divergence (nats) of the KL-adaptive learning rate"""
    max_grad_norm: float = 1.0
    """gradient-norm clip"""
    gamma: float = 0.99
    """discount per 20-ms policy step"""
    lmbda: float = 0.95
    """GAE lambda"""
    clip_epsilon: float = 0.2
    """PPO ratio clip (and the value clip)"""
    entropy_coeff: float = 0.005
    """entropy bonus weight (BeyondMimic's 0.005; the paper: 0.01)"""
    critic_coeff: float = 1.0
    """value-loss weight"""
    lambda_cons: float = 1.0
    """weight of the next-observation consistency loss"""
    kl_adapt: str = "iteration"
    """when the rate adapts: "iteration": once per iteration on the exact KL over the whole batch after the update;
    "minibatch": rsl_rl's rule, before every optimiser step on that minibatch's KL"""
    critic_lr: float | None = 1e-3
    """a fixed learning rate for the critic in its own Adam group (None: it shares the actor's adapted rate; the KL rule
    throttled the critic with the actor)"""
    normalizer_warmup: bool = True
    """the first batch only fills the observation normalisers (no update on raw inputs)"""
    update_precision: str = "float32"
    """the update's matmuls: "float32" | "bfloat16" (bf16 autocast in the token projection, backbone and critic body;
    heads, log-probabilities and losses in fp32; robodreamer.modules.precision) | "auto" (bf16 where the CPU has
    native bf16 matmuls, AVX512-BF16 or AMX; else fp32)"""

    def __post_init__(self) -> None:
        _check_update_precision(self.update_precision, "ppo.update_precision")
        if self.kl_adapt not in ("iteration", "minibatch"):
            raise ValueError(f"ppo.kl_adapt must be 'iteration' or 'minibatch', got {self.kl_adapt!r}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"ppo.epochs and ppo.minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
        if self.lr <= 0 or (self.critic_lr is not None and self.critic_lr <= 0):
            raise ValueError(f"ppo.lr and ppo.critic_lr must be > 0, got {self.lr}, {self.critic_lr}")


def _check_reward_overrides(rewards: dict) -> None:
    from robodreamer.envs.mdp.rewards import RewardConfig

    if not isinstance(rewards, dict):
        raise ValueError(f"TeacherConfig.rewards must be a dict of RewardConfig field -> number, got {rewards!r}")
    names = [f.name for f in dataclasses.fields(RewardConfig) if f.name != "scale_by_dt"]
    for name, value in rewards.items():
        if name not in names:
            raise ValueError(f"TeacherConfig.rewards: unknown reward field {name!r}; the fields: {names}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"TeacherConfig.rewards[{name!r}] must be a finite number, got {value!r}")
        if name.endswith("_sigma") and not value > 0:
            raise ValueError(f"TeacherConfig.rewards[{name!r}] is a kernel width and must be > 0, got {value}")


def _check_update_precision(value: str, name: str) -> None:
    from robodreamer.modules.precision import PRECISION_CHOICES

    if value not in PRECISION_CHOICES:
        raise ValueError(f"{name} must be one of {PRECISION_CHOICES}, got {value!r}")


@dataclass
class StageConfig:
    """What both training stages share: the clip, the backbone and its window, the env batch,
    the task's training starts and terminations, the budget, and how the stage collects."""

    clip: str = "arm_wave"
    """built-in clip name, motion file, folder, glob, motions.json index or comma list (several clips: one policy)"""
    backbone: str = "mamba"
    """the policy's temporal backbone: mamba | mlp | transformer | gru | lstm"""
    layers: int | None = None
    """backbone depth (None: Mamba / Transformer 2, GRU / LSTM 1, MLP 4 hidden layers)"""
    d_model: int | None = None
    """token width of the backbone (None: the role's default, teacher 256 / student 128)"""
    history: int = 35
    """window length h, in 20-ms policy steps"""
    num_envs: int = 64
    """parallel envs (worlds)"""
    steps_per_env: int = 24
    """env steps per env and iteration (an iteration collects num_envs x steps_per_env env steps)"""
    seed: int = 0
    """seed of the env, the policy initialisation and the samplers"""
    save_every: int = 25
    """iterations between checkpoints (latest.pt)"""
    wandb: str = "auto"
    """logging to wandb: "auto" (offline if wandb is installed), "disabled", "offline" or "online"."""
    domain_randomization: bool = True
    """start-up randomisation of friction, masses, CoM, joint offsets (TeacherConfig.dr_start schedules it)"""
    pushes: bool = False
    """mjlab's push event in training (1-3 s apart); off on CPU"""
    reset_noise: bool = False
    """perturb the reference state written at reset (pose, velocity, joints); off on CPU"""
    end_effector_termination: bool = True
    """end an episode when a hand / foot height is off by > 0.25 m"""
    anchor_xy_termination: float | None = None
    """m; training only: end an episode when the torso drifts this far from the clip horizontally (None: the task's
    height-only check)"""
    start_sampling: str = "adaptive"
    """reset phase: "adaptive" (failure-weighted bins) | "uniform" | "start" (frame 0)"""
    first_frame_prob: float = 0.0
    """training only: share of the resets on the clip's first frame, where evaluation starts (0: the sampler alone)"""
    random_first_time_out: bool = False
    """each env's first episode times out after a random 1..max steps, so surviving envs do not all reset at once"""
    action_delay_substeps: tuple[int, int] = (0, 0)
    """per-episode actuation delay range in 5-ms physics substeps ((4, 6): 20-30 ms)"""
    num_threads: int | None = None
    """physics threads of the env (None: all cores)"""
    collect_threads: int | None = 1
    """torch intra-op threads while collecting (None: the process's count); 1 ran 1.10x / 0.95x as fast as 2 alone and
    2.6-6.2x beside another process (docs/experiment_log.md, "2026-12-21, commit b857e99")"""
    physics_backend: str = "mujoco"
    """the physics: "mujoco" (C, CPU) | "warp" (MuJoCo Warp; docs/scale_out.md)"""
    warp_device: str = "cpu"
    """the Warp device of physics_backend="warp" ("cuda", "cuda:1", "cpu")"""
    collector: str = "single"
    """collection: "single" (one process) | "multisync" / "multiasync" (TorchRL collectors, num_workers processes) |
    "ray" (docs/scale_out.md)"""
    num_workers: int = 1
    """collector processes; num_envs is split evenly between them"""
    ray_address: str | None = None
    """the Ray cluster of collector="ray" (None: $RAY_ADDRESS, else a local one)"""
    max_env_steps: int | None = None
    """env steps; the budget (None: iterations and max_minutes). When set, the curricula advance with env steps and
    max_minutes is only a guard"""
    policy_average: float = 0.0
    """the deployed policy: 0 the last iterate; d in (0, 1) an exponential moving average of the parameters (time
    constant 1 / (1 - d) iterations)"""


@dataclass
class TeacherConfig(StageConfig):
    """Stage I: the teacher sees clean policy + privileged tokens over ``history`` steps."""

    history: int = 4
    """window length h, in 20-ms policy steps (the paper: 35; the update of a 35-token d256 window costs ~20x that of 4
    tokens at d128 here)"""
    d_model: int | None = 128
    """token width of the backbone (the paper: 256)"""
    policy_average: float = 0.95
    """the deployed teacher: an average of the last ~20 iterates (0.62 mean evaluation success against 0.53 for the last
    iterate; docs/experiment_log.md, "2026-12-15, commit 47655a3")"""
    iterations: int = 1500
    """iteration cap"""
    max_minutes: float | None = 23.0
    """min; wall-clock budget (None: run all iterations); with max_env_steps only a guard"""
    init_log_std: float = math.log(0.5)
    """log of the initial action std (every action dim)"""
    init_action: str = "zero"
    """initial action mean: "zero" (PPO practice) or "gravity" (the static action that holds the default pose)"""
    reference_action: bool = False
    """the action mean as a residual on the reference's own action (a zero head output replays the clip through the PD
    controllers)"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """the PPO update (PPOConfig)"""
    easy_fraction: float = 0.75
    """curriculum: the first share of the budget trains with easy starts (no reset noise, no end-effector termination)"""
    dr_start: float = 0.7
    """curriculum: the first share of the budget trains in the nominal model, the rest with start-up randomisation (a
    nominal teacher learns 2x faster per env step)"""
    final_std: float | None = 0.3
    """curriculum: once final_std_start of the budget is spent the action std is set to this and learned on (None: the
    learned std throughout)"""
    final_std_start: float = 0.85
    """share of the budget at which final_std applies (std 0.3 read 0.94-1.00 success against 0.19-0.72 with the learned
    ~0.47)"""
    final_anchor_xy_termination: float | tuple[float, ...] | None = None
    """m; curriculum: once final_anchor_xy_start of the budget is spent the training drift termination tightens to this
    (None: anchor_xy_termination throughout); a tuple tightens in stages, one threshold per start ((0.25, 0.15))"""
    final_anchor_xy_start: float | tuple[float, ...] = 0.85
    """share of the budget at which final_anchor_xy_termination applies (a tuple, increasing, for staged thresholds)"""
    perturbation_full: float | None = None
    """curriculum: share of the budget at which the reset perturbation and the pushes (``reset_noise`` / ``pushes``)
    reach mjlab's ranges; from the end of the easy starts (``easy_fraction``) to there every range grows linearly from
    zero, and the pushes wait for the easy starts too (None: the full ranges when the easy starts end, pushes from the
    start). On arm_wave (0.4 -> 0.8, with pushes): from mjlab's starts 0.81 against 0.29, at 61.5 against 15.3 mm from
    the exact start (docs/training.md, "Training for mjlab's evaluation starts")"""
    eval_every: int = 100
    """iterations between cheap clean evaluations (frame-0 starts, every termination), logged as eval/* (0: off)"""
    eval_episodes: int = 16
    """episodes of each periodic evaluation"""
    rewards: dict[str, float] = field(default_factory=dict)
    """the training reward's weights and kernel widths that differ from the task's: RewardConfig field -> value
    ({"anchor_pos_sigma": 0.15}; robodreamer/envs/mdp/rewards.py; empty: the task's reward)"""
    reference_preview: tuple[int, ...] = ()
    """policy steps k: the teacher's token also holds the reference torso position of frame t + k in the robot torso's
    frame (3 values per k; G1TrackingConfig.reference_preview); its students' envs emit it for the teacher's labels
    (empty: the task's 440-d token)"""

    def __post_init__(self) -> None:
        _check_common(self)
        self.ppo.__post_init__()
        _check_reward_overrides(self.rewards)
        from robodreamer.envs.mdp.observations import check_reference_preview

        self.reference_preview = check_reference_preview(self.reference_preview, "TeacherConfig.reference_preview")
        if self.init_action not in ("zero", "gravity"):
            raise ValueError(f"TeacherConfig.init_action must be 'zero' or 'gravity', got {self.init_action!r}")
        _check_switch_fraction(self, "easy_fraction", "the easy-start curriculum", "easy_fraction 0 or 1: no switch")
        _check_switch_fraction(
            self,
            "dr_start",
            "the randomisation curriculum",
            "dr_start=0: randomised from the start, 1: the nominal model throughout",
        )
        _check_minibatches(self, self.ppo.minibatches, "ppo.minibatches")
        if self.final_std is not None and not 0.0 < self.final_std < 10.0:
            raise ValueError(
                f"TeacherConfig.final_std must be in (0, 10) (or None: the learned std), got {self.final_std}"
            )
        if not 0.0 <= self.final_std_start <= 1.0:
            raise ValueError(f"TeacherConfig.final_std_start must be in [0, 1], got {self.final_std_start}")
        _check_drift_stages(self)
        _check_perturbation_ramp(self)
        if self.eval_every < 0 or self.eval_episodes < 1:
            raise ValueError(
                f"TeacherConfig.eval_every must be >= 0 and eval_episodes >= 1, got {self.eval_every}, {self.eval_episodes}"
            )


@dataclass
class StudentConfig(StageConfig):
    """Stage II: the student sees noisy, masked 154-d policy tokens (160-d with ``state_estimate``); the frozen
    teacher labels."""

    history: int = 16
    """window length h, in 20-ms policy steps (the paper: 35; at 44 DAgger iterations 16 tracked 136 against 210 mm, at
    1.7x less update time)"""
    end_effector_termination: bool = False
    """end an episode when a hand / foot height is off by > 0.25 m (off: the CPU teacher never met those ends)"""
    policy_average: float = 0.9
    """the deployed student: an average of the last ~10 iterates"""
    iterations: int = 400
    """iteration cap"""
    max_env_steps: int | None = 230_400
    """env steps; the budget: 150 DAgger iterations of 64 x 24 (what the main job's two students, side by side on one
    core each, made in 7 wall-clock minutes on a 2-core CPU at commit 019c5ee); None: iterations and max_minutes"""
    max_minutes: float | None = 12.0
    """min; wall-clock budget (None: run all iterations); with max_env_steps only a guard"""
    masking: bool = True
    """random trailing masks on the student's window in training"""
    mask_prob: float = 0.5
    """c: probability that a window is masked"""
    mask_len: int = 5
    """m_max: the most trailing slots a mask hides, in policy steps"""
    mask_scope: str = "token"
    """what a mask hides: "token": a masked slot hides the whole token; "proprio": the command stays visible"""
    observation_noise: bool = True
    """the actor's uniform observation noise on the student's tokens"""
    state_estimate: bool = False
    """the student's token also holds a state estimate (160-d): the reference anchor position in the robot anchor frame
    and the pelvis linear velocity, with mjlab's noise (its state-estimation actor); off: the 154-d No-State-Estimation
    token, which cannot see the drift from a moving reference"""
    beta0: float = 1.0
    """DAgger: the probability of executing the teacher's action at the start (decays to 0)"""
    beta_iterations: int = 40
    """iterations over which beta decays linearly to 0"""
    epochs: int = 2
    """passes over each batch"""
    minibatches: int = 16
    """minibatches per epoch (16 of 96 windows: at 44 iterations clean success 0.78 against 0.31 for 4 of 384)"""
    lr: float = 1e-3
    """initial learning rate"""
    lr_final: float | None = 1e-4
    """the rate falls linearly from lr to this over the budget (None: lr throughout; at a constant rate the last iterate
    wanders)"""
    max_grad_norm: float = 1.0
    """gradient-norm clip"""
    lambda_cons: float = 1.0
    """weight of the next-observation consistency loss"""
    replay_batches: int = 1
    """DAgger aggregation: the update draws from the last this many batches (1: the newest only)"""
    update_precision: str = "float32"
    """the update's matmuls: "float32" | "bfloat16" | "auto" (as ppo.update_precision)"""

    def __post_init__(self) -> None:
        _check_common(self)
        _check_update_precision(self.update_precision, "StudentConfig.update_precision")
        if self.replay_batches < 1:
            raise ValueError(
                f"StudentConfig.replay_batches must be >= 1 (1: the newest batch only), got {self.replay_batches}"
            )
        if not self.lr > 0 or (self.lr_final is not None and not 0 <= self.lr_final <= self.lr):
            raise ValueError(
                f"StudentConfig needs lr > 0 and 0 <= lr_final <= lr (or lr_final None), got {self.lr}, {self.lr_final}"
            )
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(
                f"StudentConfig.epochs and minibatches must be >= 1, got {self.epochs}, {self.minibatches}"
            )
        _check_minibatches(self, self.minibatches, "minibatches")
        if not 0.0 <= self.mask_prob <= 1.0:
            raise ValueError(f"mask_prob (c) must be in [0, 1], got {self.mask_prob}")
        if not 1 <= self.mask_len <= self.history:
            raise ValueError(f"mask_len must be in [1, history={self.history}], got {self.mask_len}")
        if self.mask_scope not in ("token", "proprio"):
            raise ValueError(f"mask_scope must be 'token' or 'proprio', got {self.mask_scope!r}")
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"beta0 must be in [0, 1], got {self.beta0}")


COLLECTORS = ("single", "multisync", "multiasync", "ray")


def _check_switch_fraction(cfg, name: str, what: str, static_hint: str, value: float | None = None) -> None:
    """A curriculum's switch point ``cfg.<name>`` (or ``value``, one stage of it) must be in [0, 1].
    0 and 1 are static (the worker envs are built that way); a switch inside the budget changes
    the env of this process, which only the single collector has."""
    value = getattr(cfg, name) if value is None else value
    if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{type(cfg).__name__}.{name} must be in [0, 1], got {value}")
    if 0 < value < 1 and cfg.collector != "single":
        raise ValueError(
            f"{type(cfg).__name__}.{name} ({what}) switches the env in this process; "
            f"it needs collector='single', got {cfg.collector!r} (or {static_hint})"
        )


def _check_perturbation_ramp(cfg) -> None:
    """``perturbation_full``: None, or a share in (easy_fraction, 1] with something to ramp (``reset_noise`` or
    ``pushes``) and the single collector (the ramp changes the env of this process)."""
    full = cfg.perturbation_full
    if full is None:
        return
    name = type(cfg).__name__
    if not isinstance(full, (int, float)) or not cfg.easy_fraction < full <= 1.0:
        raise ValueError(
            f"{name}.perturbation_full must be in (easy_fraction, 1] = ({cfg.easy_fraction}, 1] (the ramp starts when "
            f"the easy starts end), got {full!r}"
        )
    if not (cfg.reset_noise or cfg.pushes):
        raise ValueError(
            f"{name}.perturbation_full ramps the reset perturbation and the pushes, but both are off: "
            "set reset_noise=True and / or pushes=True"
        )
    if cfg.collector != "single":
        raise ValueError(
            f"{name}.perturbation_full (the perturbation ramp) changes the env in this process; it needs "
            f"collector='single', got {cfg.collector!r} (or perturbation_full=None: the full ranges)"
        )


def drift_stages(cfg) -> tuple[tuple[float, float], ...]:
    """The drift-termination curriculum of a TeacherConfig as ``((start share, threshold m), ...)``,
    in the order they apply (empty: ``anchor_xy_termination`` throughout)."""
    if cfg.final_anchor_xy_termination is None:
        return ()
    thresholds, starts = cfg.final_anchor_xy_termination, cfg.final_anchor_xy_start
    if not isinstance(thresholds, tuple):
        thresholds, starts = (thresholds,), (starts,)
    return tuple(zip(starts, thresholds))


def _check_drift_stages(cfg) -> None:
    """``final_anchor_xy_termination`` / ``final_anchor_xy_start``: a threshold > 0 m and a start in
    [0, 1], or two tuples of equal length, starts strictly increasing (a JSON list reads as a tuple)."""
    name = type(cfg).__name__
    for field_name in ("final_anchor_xy_termination", "final_anchor_xy_start"):
        if isinstance(getattr(cfg, field_name), list):
            setattr(cfg, field_name, tuple(getattr(cfg, field_name)))
    thresholds, starts = cfg.final_anchor_xy_termination, cfg.final_anchor_xy_start
    if thresholds is None:
        starts = starts if isinstance(starts, tuple) else (starts,)
        if not all(isinstance(s, (int, float)) and 0.0 <= s <= 1.0 for s in starts):
            raise ValueError(f"{name}.final_anchor_xy_start must be in [0, 1], got {cfg.final_anchor_xy_start}")
        return
    if isinstance(thresholds, tuple) != isinstance(starts, tuple) or (
        isinstance(thresholds, tuple) and (len(thresholds) != len(starts) or not thresholds)
    ):
        raise ValueError(
            f"{name}.final_anchor_xy_termination and final_anchor_xy_start must both be numbers or both tuples of "
            f"the same length (one start per threshold), got {thresholds!r} and {starts!r}"
        )
    stages = drift_stages(cfg)
    for start, threshold in stages:
        if not isinstance(threshold, (int, float)) or not threshold > 0:
            raise ValueError(f"{name}.final_anchor_xy_termination must be > 0 m (or None: off), got {thresholds!r}")
        _check_switch_fraction(
            cfg,
            "final_anchor_xy_start",
            "the drift-termination curriculum",
            "final_anchor_xy_termination=None: anchor_xy_termination throughout",
            value=start,
        )
    if any(b[0] <= a[0] for a, b in zip(stages, stages[1:])):
        raise ValueError(f"{name}.final_anchor_xy_start must increase stage by stage, got {starts!r}")


def _check_minibatches(cfg, minibatches: int, name: str) -> None:
    """Each iteration's batch (:func:`env_steps_per_iteration` samples) must split into ``minibatches``."""
    samples = env_steps_per_iteration(cfg)
    if minibatches > samples:
        share = ", one worker's share with collector='multiasync'" if cfg.collector == "multiasync" else ""
        raise ValueError(
            f"{type(cfg).__name__}.{name}={minibatches} is more than the {samples} samples of an iteration "
            f"(num_envs={cfg.num_envs} x steps_per_env={cfg.steps_per_env}{share})"
        )


def env_steps_per_iteration(cfg) -> int:
    """Env steps one iteration trains on: ``num_envs x steps_per_env``, or one worker's share of
    them with ``collector="multiasync"`` (each batch is the rollout of whichever worker finished first)."""
    if cfg.collector == "multiasync":
        return envs_per_worker(cfg) * cfg.steps_per_env
    return cfg.num_envs * cfg.steps_per_env


def envs_per_worker(cfg) -> int:
    """Envs simulated by each collector worker: ``num_envs / num_workers`` (an error unless it divides)."""
    if cfg.collector not in COLLECTORS:
        raise ValueError(f"collector must be one of {COLLECTORS}, got {cfg.collector!r}")
    if cfg.num_workers < 1:
        raise ValueError(f"{type(cfg).__name__}.num_workers must be >= 1, got {cfg.num_workers}")
    if cfg.collector == "single":
        if cfg.num_workers != 1:
            raise ValueError(
                f"collector='single' runs one process; num_workers must be 1, got {cfg.num_workers} "
                "(use collector='multisync', 'multiasync' or 'ray')"
            )
        return cfg.num_envs
    if cfg.num_envs % cfg.num_workers:
        raise ValueError(
            f"num_envs={cfg.num_envs} is not divisible by num_workers={cfg.num_workers}: "
            "every collector worker simulates num_envs / num_workers envs"
        )
    return cfg.num_envs // cfg.num_workers


def _check_common(cfg) -> None:
    for name in ("history", "num_envs", "steps_per_env", "iterations"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{type(cfg).__name__}.{name} must be >= 1, got {getattr(cfg, name)}")
    envs_per_worker(cfg)
    if cfg.max_env_steps is not None and cfg.max_env_steps < env_steps_per_iteration(cfg):
        raise ValueError(
            f"{type(cfg).__name__}.max_env_steps={cfg.max_env_steps} is less than one iteration's "
            f"{env_steps_per_iteration(cfg)} env steps (num_envs x steps_per_env; multiasync: one worker's share), "
            "or None: no env-step budget"
        )
    if not 0.0 <= cfg.policy_average < 1.0:
        raise ValueError(
            f"{type(cfg).__name__}.policy_average must be in [0, 1) (0: the last iterate), got {cfg.policy_average}"
        )
    if not 0.0 <= cfg.first_frame_prob <= 1.0:
        raise ValueError(f"{type(cfg).__name__}.first_frame_prob must be in [0, 1], got {cfg.first_frame_prob}")
    if cfg.start_sampling not in ("adaptive", "uniform", "start"):
        raise ValueError(
            f"{type(cfg).__name__}.start_sampling must be 'adaptive', 'uniform' or 'start', got {cfg.start_sampling!r}"
        )
    if cfg.anchor_xy_termination is not None and not cfg.anchor_xy_termination > 0:
        raise ValueError(
            f"{type(cfg).__name__}.anchor_xy_termination must be > 0 m (or None: off), got {cfg.anchor_xy_termination}"
        )
    if cfg.collect_threads is not None and cfg.collect_threads < 1:
        raise ValueError(
            f"{type(cfg).__name__}.collect_threads must be >= 1 (or None: the process's count), got {cfg.collect_threads}"
        )
    if cfg.physics_backend not in ("mujoco", "warp"):
        raise ValueError(
            f"{type(cfg).__name__}.physics_backend must be 'mujoco' or 'warp', got {cfg.physics_backend!r}"
        )
    from robodreamer.modules.backbones import BACKBONES

    if cfg.backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {cfg.backbone!r}; choose one of {sorted(BACKBONES)}")
    if cfg.d_model is not None and not 4 <= cfg.d_model <= 4096:
        raise ValueError(
            f"{type(cfg).__name__}.d_model must be in [4, 4096] (or None for the default), got {cfg.d_model}"
        )
    if cfg.layers is not None and not 1 <= cfg.layers <= 16:
        raise ValueError(f"{type(cfg).__name__}.layers must be in [1, 16] (or None for the default), got {cfg.layers}")
    if cfg.wandb not in ("auto", "disabled", "offline", "online"):
        raise ValueError(f"wandb must be 'auto', 'disabled', 'offline' or 'online', got {cfg.wandb!r}")


#: the clip spec of the ``cpu-multi`` presets: every built-in clip (robodreamer.motion.BUILTIN_CLIPS)
MULTI_CLIP_SPEC = "stand,squat,arm_wave,step_in_place,walk,crouch,single_leg,turn_in_place"

#: the paper's hyper-parameters where the CPU defaults depart from them (``paper`` and ``smoke``)
PAPER_TEACHER = {
    "history": 35,
    "d_model": None,
    "pushes": True,
    "reset_noise": True,
    "max_minutes": None,
    "easy_fraction": 0.0,
    "dr_start": 0.0,
    "eval_every": 0,
    "policy_average": 0.0,
    "final_std": None,
    "ppo": {
        "epochs": 5,
        "lr": 1e-3,
        "desired_kl": 0.01,
        "entropy_coeff": 0.01,
        "critic_lr": None,
        "normalizer_warmup": False,
    },
}
PAPER_STUDENT = {
    "history": 35,
    "pushes": True,
    "reset_noise": True,
    "end_effector_termination": True,
    "max_minutes": None,
    "max_env_steps": None,
    "minibatches": 4,
    "lr_final": None,
    "policy_average": 0.0,
}

#: preset name -> the fields it changes from the class defaults (the ``cpu`` preset), per stage.
#: Why each value: the field's documentation; the measurements: docs/training.md and docs/experiment_log.md.
PRESETS = {
    "teacher": {
        "cpu": {},
        "paper": {**PAPER_TEACHER, "num_envs": 4096, "steps_per_env": 24, "iterations": 30000, "save_every": 500},
        "smoke": {**PAPER_TEACHER, "num_envs": 4, "steps_per_env": 8, "iterations": 2, "history": 8},
        # one teacher for all eight built-in clips: 96 of the 2-hour main job's minutes, the wall clock alone
        # (1500 iterations would end it after ~25 min), the 0.5-m drift end (docs/motion.md, "One policy for many clips")
        "cpu-multi": {
            "max_minutes": 96.0,
            "clip": MULTI_CLIP_SPEC,
            "anchor_xy_termination": 0.5,
            "iterations": 100_000,
            "eval_every": 300,
        },
        # real retargeted human motion (docs/training.md, "Real motion"): the residual action, the 0.5-m drift end
        # tightened to 0.25 m for the last 15 % of the budget (a 7.5M-step walk teacher continued 1M env steps at
        # 0.25 m: 112 against 173 mm, 0.14 against 0.22 m end drift), a fifth of the starts on the first frame (real
        # clips open with a gait initiation), an env-step budget, bf16 matmuls in the update where the CPU has them
        # (0.82x the update time, the same curve at equal env steps; docs/training.md, "The update in bf16")
        "cpu-real": {
            "ppo": {"update_precision": "auto"},
            "reference_action": True,
            "anchor_xy_termination": 0.5,
            "final_anchor_xy_termination": 0.25,
            "first_frame_prob": 0.2,
            "max_env_steps": 6_500_000,
            "iterations": 100_000,
            "max_minutes": 70.0,
        },
    },
    "student": {
        "cpu": {},
        "paper": {
            **PAPER_STUDENT,
            "num_envs": 4096,
            "steps_per_env": 24,
            "iterations": 10000,
            "save_every": 500,
            "epochs": 5,
        },
        "smoke": {**PAPER_STUDENT, "num_envs": 4, "steps_per_env": 8, "iterations": 2, "history": 10, "mask_len": 3},
        # the two students of the 2-hour main job, side by side: 16 min each
        "cpu-multi": {
            "max_minutes": 16.0,
            "max_env_steps": None,
            "clip": MULTI_CLIP_SPEC,
            "anchor_xy_termination": 0.5,
            "iterations": 100_000,
        },
        # the students of a real-motion teacher, side by side: ~270 DAgger iterations each, the teacher's drift end
        # and first-frame starts
        "cpu-real": {
            "anchor_xy_termination": 0.5,
            "first_frame_prob": 0.2,
            "max_env_steps": 410_000,
            "iterations": 100_000,
            "max_minutes": 15.0,
        },
    },
}


def backbone_kwargs(cfg) -> dict:
    """Constructor overrides for ``cfg.backbone`` from ``cfg.layers`` (empty: the default depth)."""
    if cfg.layers is None:
        return {}
    if cfg.backbone in ("mamba", "transformer"):
        return {"n_layers": cfg.layers}
    if cfg.backbone in ("gru", "lstm"):
        return {"num_layers": cfg.layers}
    return {"hidden": (512,) * cfg.layers}  # mlp


def preset(kind: str, name: str = "cpu", **overrides):
    """``kind`` in {"teacher", "student"}; ``name`` in PRESETS[kind]; ``overrides`` as fields."""
    cls = TeacherConfig if kind == "teacher" else StudentConfig
    if name not in PRESETS[kind]:
        raise ValueError(f"unknown {kind} preset {name!r}; choose one of {sorted(PRESETS[kind])}")
    values = _deep_merge({}, PRESETS[kind][name])
    for k, v in overrides.items():
        values[k] = _deep_merge(values.get(k, {}), v) if isinstance(v, dict) else v
    if "ppo" in values and isinstance(values["ppo"], dict):
        values["ppo"] = PPOConfig(**values["ppo"])
    return cls(**values)


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


_BOOL_WORDS = {"true": True, "yes": True, "on": True, "false": False, "no": False, "off": False}


def _override_value(key: str, current, value):
    """``value`` for the field ``key`` whose value is now ``current``: a bool field takes True / False
    (or true / false, yes / no, on / off), a number field a number; a word where a number or a
    switch belongs is a one-line ValueError instead of a string stored silently."""
    if isinstance(current, bool):
        if isinstance(value, str) and value.lower() in _BOOL_WORDS:
            return _BOOL_WORDS[value.lower()]
        if not isinstance(value, bool):
            raise ValueError(f"{key} is a switch: give True or False, got {value!r}")
    elif isinstance(current, (int, float)) and isinstance(value, str):
        raise ValueError(f"{key} is a number, got {value!r}")
    return value


def apply_overrides(cfg, assignments: list[str]):
    """Apply ``key=value`` strings (``ppo.lr=3e-4`` for nested fields); values parsed as Python literals."""
    import ast

    for item in assignments:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        target = cfg
        *path, last = key.split(".")
        for p in path:
            target = getattr(target, p)
        if not hasattr(target, last):
            raise ValueError(f"unknown config field {key!r}; fields: {[f.name for f in dataclasses.fields(target)]}")
        setattr(target, last, _override_value(key, getattr(target, last), value))
    post_init = getattr(cfg, "__post_init__", None)  # the stage configs validate themselves
    if post_init is not None:
        post_init()
    return cfg
