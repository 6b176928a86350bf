"""Training configurations (dataclasses) with a CPU default preset and the paper's preset.

``TeacherConfig`` (stage I: PPO + consistency) and ``StudentConfig`` (stage II: DAgger
distillation under masking). ``preset(name)`` returns a copy with a named preset applied:

- ``cpu`` (default): sized to learn on a 2-core CPU in about a quarter of an hour per stage;
- ``paper``: 4096 envs, 24 steps per env, the paper's hyper-parameters (GPU-cluster scale).

Every field can also be overridden from the command line (``--set key=value``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


@dataclass
class PPOConfig:
    epochs: int = 5
    minibatches: int = 4
    lr: float = 1e-3
    desired_kl: float = 0.01
    max_grad_norm: float = 1.0
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    critic_coeff: float = 1.0
    lambda_cons: float = 1.0
    # "iteration": adapt once per iteration on the exact KL over the whole batch after the update;
    # "minibatch": rsl_rl's rule, before every optimiser step on that minibatch's exact KL
    kl_adapt: str = "iteration"
    critic_lr: float | None = None  # a fixed rate for the critic in its own Adam group (None: it shares the actor's adapted rate)
    normalizer_warmup: bool = False  # the first batch only fills the observation normalisers (no update on raw inputs)

    def __post_init__(self) -> None:
        if self.kl_adapt not in ("iteration", "minibatch"):
            raise ValueError(f"ppo.kl_adapt must be 'iteration' or 'minibatch', got {self.kl_adapt!r}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"ppo.epochs and ppo.minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
        if self.lr <= 0 or (self.critic_lr is not None and self.critic_lr <= 0):
            raise ValueError(f"ppo.lr and ppo.critic_lr must be > 0, got {self.lr}, {self.critic_lr}")


@dataclass
class StageConfig:
    """What both training stages share (``TeacherConfig``, ``StudentConfig``): the clip, the
    backbone and its window, the env batch, run bookkeeping, and how the stage simulates and
    collects."""

    clip: str = "arm_wave"
    backbone: str = "mamba"
    layers: int | None = None  # backbone depth (None: Mamba/Transformer 2, GRU/LSTM 1, MLP 4 hidden layers)
    d_model: int | None = None  # token width of the backbone (None: the role's default, teacher 256 / student 128)
    history: int = 35
    num_envs: int = 64
    steps_per_env: int = 24
    seed: int = 0
    save_every: int = 25
    wandb: str = "auto"  # "auto" (offline if wandb is installed) | "disabled" | "offline" | "online"
    domain_randomization: bool = True
    pushes: bool = True
    reset_noise: bool = True  # perturb the reference state written at reset (tracking_spec §4.4)
    end_effector_termination: bool = True  # end an episode when a hand/foot height is off by > 0.25 m
    # training only: end an episode when the torso drifts this far (m) from the clip's horizontally
    # (None: the task's height-only check; evaluation always keeps the task's terminations)
    anchor_xy_termination: float | None = None
    start_sampling: str = "adaptive"  # reset phase: "adaptive" (failure-weighted bins) | "uniform" | "start"
    # training only: this share of the resets starts on the clip's first frame, where evaluation starts
    # (SamplingConfig.first_frame_prob; 0: the sampler alone)
    first_frame_prob: float = 0.0
    # each env's first training episode times out after a random 1..max steps, so that envs that
    # survive do not all time out (and reset) at once every episode (TerminationConfig)
    random_first_time_out: bool = False
    action_delay_substeps: tuple[int, int] = (0, 0)  # per-episode actuation delay range, 5-ms substeps ((4, 6): 20-30 ms)
    num_threads: int | None = None
    # torch intra-op threads while collecting (env, window transforms, the acting policy; None: the
    # process's count); the update keeps the process's count. 1: on 2 cores the teacher's / the
    # student's collection ran 1.10x / 0.95x as fast with 1 as with 2 on a quiet machine (medians of
    # 5 paired rounds) and 2.6-6.2x as fast with another training process beside it
    # (docs/experiment_log.md, "2026-12-21, commit b857e99")
    collect_threads: int | None = 1
    physics_backend: str = "mujoco"  # "mujoco" (C, CPU) | "warp" (MuJoCo Warp; docs/scale_out.md)
    warp_device: str = "cpu"  # the Warp device of physics_backend="warp" ("cuda", "cuda:1", "cpu")
    # collection (docs/scale_out.md): "single" (one process), "multisync" / "multiasync" (TorchRL
    # MultiSync/MultiAsyncCollector, num_workers processes on this machine) or "ray" (RayCollector
    # on the cluster at ray_address, else $RAY_ADDRESS, else a local one); num_envs is split evenly
    collector: str = "single"
    num_workers: int = 1
    ray_address: str | None = None
    # the budget in env steps (None: ``iterations`` and ``max_minutes``). When set, the stage stops
    # after this many env steps, its curricula and schedules advance with the env steps spent,
    # and ``max_minutes`` is only a guard that stops a run on a slow machine (it no longer drives
    # the curricula), so a faster or slower machine trains the same policy
    max_env_steps: int | None = None
    # the deployed policy: 0 the last iterate; d in (0, 1) an exponential moving average of the
    # policy's parameters, updated after every iteration with weight 1 - d on the new iterate
    # (time constant 1 / (1 - d) iterations), which the teacher's periodic evaluation scores
    # and teacher.pt / student.pt hold (the normaliser statistics are the last iterate's)
    policy_average: float = 0.0


@dataclass
class TeacherConfig(StageConfig):
    """Stage I. The teacher sees clean policy + privileged tokens over ``history`` steps."""

    iterations: int = 1500
    max_minutes: float | None = 14.0  # stop early at this wall-clock budget (None: run all iterations)
    init_log_std: float = math.log(0.5)
    # initial action mean: "zero" (PPO practice) or "gravity": the static action that holds the
    # default standing pose against gravity (robodreamer.assets.statics; with the soft actuators
    # a zero action lets the robot sink and fall within ~1.5 s)
    init_action: str = "zero"
    # the action mean as a residual on the reference's own action (q_ref - q_default) / action_scale,
    # read from the command in each window slot (TemporalPolicy.reference_action): a zero head
    # output replays the clip through the PD controllers, so PPO explores around the gait
    reference_action: bool = False
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # curriculum: the first ``easy_fraction`` of the budget (of max_minutes when set, else of
    # iterations) trains with easy starts: no reset noise and no end-effector termination; the
    # rest with the task as configured (reset_noise, end_effector_termination)
    easy_fraction: float = 0.0
    # curriculum: with domain_randomization, the first ``dr_start`` of the budget trains in the
    # nominal model and the rest with start-up randomisation (0: randomised from the start)
    dr_start: float = 0.0
    # curriculum: once ``final_std_start`` of the budget is spent, the action std (the PPO
    # exploration noise, every action dim) is set to ``final_std`` and learned on from there
    # (None: the learned std throughout); works with every collector (it travels with the weights)
    final_std: float | None = None
    final_std_start: float = 0.85
    # a cheap clean evaluation (frame-0 starts, every termination, eval_episodes episodes) every
    # eval_every iterations, logged as eval/success_rate, eval/episode_length, eval/mpkpe_mm (0: off)
    eval_every: int = 0
    eval_episodes: int = 16

    def __post_init__(self) -> None:
        _check_common(self)
        self.ppo.__post_init__()
        if self.init_action not in ("zero", "gravity"):
            raise ValueError(f"TeacherConfig.init_action must be 'zero' or 'gravity', got {self.init_action!r}")
        _check_switch_fraction(self, "easy_fraction", "the easy-start curriculum", "easy_fraction 0 or 1: no switch")
        _check_switch_fraction(self, "dr_start", "the randomisation curriculum",
                               "dr_start=0: randomised from the start, 1: the nominal model throughout")
        _check_minibatches(self, self.ppo.minibatches, "ppo.minibatches")
        if self.final_std is not None and not 0.0 < self.final_std < 10.0:
            raise ValueError(f"TeacherConfig.final_std must be in (0, 10) (or None: the learned std), got {self.final_std}")
        if not 0.0 <= self.final_std_start <= 1.0:
            raise ValueError(f"TeacherConfig.final_std_start must be in [0, 1], got {self.final_std_start}")
        if self.eval_every < 0 or self.eval_episodes < 1:
            raise ValueError(f"TeacherConfig.eval_every must be >= 0 and eval_episodes >= 1, got {self.eval_every}, {self.eval_episodes}")


@dataclass
class StudentConfig(StageConfig):
    """Stage II. The student sees noisy, masked 154-d policy tokens; the frozen teacher labels."""

    iterations: int = 400
    max_minutes: float | None = 6.0
    masking: bool = True
    mask_prob: float = 0.5  # c
    mask_len: int = 5  # m_max
    mask_scope: str = "token"  # "token": a masked slot hides the whole token; "proprio": the command stays visible
    observation_noise: bool = True
    beta0: float = 1.0  # DAgger: execute the teacher's action with probability beta (decays to 0)
    beta_iterations: int = 40
    epochs: int = 2
    minibatches: int = 4
    lr: float = 1e-3
    # the learning rate falls linearly from ``lr`` to ``lr_final`` over the budget (progress =
    # the larger of it / iterations and elapsed / max_minutes; None: ``lr`` throughout)
    lr_final: float | None = None
    max_grad_norm: float = 1.0
    lambda_cons: float = 1.0
    # DAgger's data aggregation: the update draws its epochs x minibatches steps (of the same
    # size as on one batch) from the last ``replay_batches`` batches (1: the newest batch only)
    replay_batches: int = 1

    def __post_init__(self) -> None:
        _check_common(self)
        if self.replay_batches < 1:
            raise ValueError(f"StudentConfig.replay_batches must be >= 1 (1: the newest batch only), got {self.replay_batches}")
        if not self.lr > 0 or (self.lr_final is not None and not 0 <= self.lr_final <= self.lr):
            raise ValueError(f"StudentConfig needs lr > 0 and 0 <= lr_final <= lr (or lr_final None), got {self.lr}, {self.lr_final}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"StudentConfig.epochs and minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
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


def _check_switch_fraction(cfg, name: str, what: str, static_hint: str) -> None:
    """A curriculum's switch point ``cfg.<name>`` must be in [0, 1]. 0 and 1 are static (the
    worker envs are built that way); a switch inside the budget changes the env of this
    process, which only the single collector has."""
    value = getattr(cfg, name)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{type(cfg).__name__}.{name} must be in [0, 1], got {value}")
    if 0 < value < 1 and cfg.collector != "single":
        raise ValueError(f"{type(cfg).__name__}.{name} ({what}) switches the env in this process; "
                         f"it needs collector='single', got {cfg.collector!r} (or {static_hint})")


def _check_minibatches(cfg, minibatches: int, name: str) -> None:
    """Each iteration's batch (num_envs x steps_per_env samples) must split into ``minibatches``."""
    samples = cfg.num_envs * cfg.steps_per_env
    if minibatches > samples:
        raise ValueError(f"{type(cfg).__name__}.{name}={minibatches} is more than the {samples} samples of an iteration "
                         f"(num_envs={cfg.num_envs} x steps_per_env={cfg.steps_per_env})")


def envs_per_worker(cfg) -> int:
    """Envs simulated by each collector worker: ``num_envs / num_workers`` (an error unless it divides)."""
    if cfg.collector not in COLLECTORS:
        raise ValueError(f"collector must be one of {COLLECTORS}, got {cfg.collector!r}")
    if cfg.num_workers < 1:
        raise ValueError(f"{type(cfg).__name__}.num_workers must be >= 1, got {cfg.num_workers}")
    if cfg.collector == "single":
        if cfg.num_workers != 1:
            raise ValueError(f"collector='single' runs one process; num_workers must be 1, got {cfg.num_workers} "
                             "(use collector='multisync', 'multiasync' or 'ray')")
        return cfg.num_envs
    if cfg.num_envs % cfg.num_workers:
        raise ValueError(f"num_envs={cfg.num_envs} is not divisible by num_workers={cfg.num_workers}: "
                         "every collector worker simulates num_envs / num_workers envs")
    return cfg.num_envs // cfg.num_workers


def _check_common(cfg) -> None:
    for name in ("history", "num_envs", "steps_per_env", "iterations"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{type(cfg).__name__}.{name} must be >= 1, got {getattr(cfg, name)}")
    envs_per_worker(cfg)
    if cfg.max_env_steps is not None and cfg.max_env_steps < cfg.num_envs * cfg.steps_per_env:
        raise ValueError(f"{type(cfg).__name__}.max_env_steps={cfg.max_env_steps} is less than one iteration's "
                         f"{cfg.num_envs * cfg.steps_per_env} env steps (num_envs x steps_per_env), or None: no env-step budget")
    if not 0.0 <= cfg.policy_average < 1.0:
        raise ValueError(f"{type(cfg).__name__}.policy_average must be in [0, 1) (0: the last iterate), got {cfg.policy_average}")
    if not 0.0 <= cfg.first_frame_prob <= 1.0:
        raise ValueError(f"{type(cfg).__name__}.first_frame_prob must be in [0, 1], got {cfg.first_frame_prob}")
    if cfg.start_sampling not in ("adaptive", "uniform", "start"):
        raise ValueError(f"{type(cfg).__name__}.start_sampling must be 'adaptive', 'uniform' or 'start', got {cfg.start_sampling!r}")
    if cfg.anchor_xy_termination is not None and not cfg.anchor_xy_termination > 0:
        raise ValueError(f"{type(cfg).__name__}.anchor_xy_termination must be > 0 m (or None: off), got {cfg.anchor_xy_termination}")
    if cfg.collect_threads is not None and cfg.collect_threads < 1:
        raise ValueError(f"{type(cfg).__name__}.collect_threads must be >= 1 (or None: the process's count), got {cfg.collect_threads}")
    if cfg.physics_backend not in ("mujoco", "warp"):
        raise ValueError(f"{type(cfg).__name__}.physics_backend must be 'mujoco' or 'warp', got {cfg.physics_backend!r}")
    from robodreamer.modules.backbones import BACKBONES

    if cfg.backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {cfg.backbone!r}; choose one of {sorted(BACKBONES)}")
    if cfg.d_model is not None and not 4 <= cfg.d_model <= 4096:
        raise ValueError(f"{type(cfg).__name__}.d_model must be in [4, 4096] (or None for the default), got {cfg.d_model}")
    if cfg.layers is not None and not 1 <= cfg.layers <= 16:
        raise ValueError(f"{type(cfg).__name__}.layers must be in [1, 16] (or None for the default), got {cfg.layers}")
    if cfg.wandb not in ("auto", "disabled", "offline", "online"):
        raise ValueError(f"wandb must be 'auto', 'disabled', 'offline' or 'online', got {cfg.wandb!r}")


#: the clip spec of the ``cpu-multi`` presets: every built-in clip (robodreamer.motion.BUILTIN_CLIPS)
MULTI_CLIP_SPEC = "stand,squat,arm_wave,step_in_place,walk,crouch,single_leg,turn_in_place"

PRESETS = {
    "teacher": {
        # CPU (docs/training.md, "The CPU preset"): a Mamba teacher with privileged information, a
        # short history and a narrower width (the PPO update of a 35-token d256 window costs ~20x
        # that of 4 tokens at d128 here), easy starts (no reset noise, no end-effector
        # termination) for the first 75 % of the budget, then the evaluation's terminations (starts
        # still without reset noise, every termination on: continuing a main-job teacher 100
        # iterations with the end-effector termination gave evaluation success 0.97 against 0.72
        # without it; docs/experiment_log.md, "2026-12-15, commit 92a6e04"); 2 epochs (at 650 iterations 27.5 mm against
        # 38.1 mm for 3, at 0.72x the update time, which keeps the update under half of the
        # teacher's time; "2026-12-20, commit b32b79a" and "2026-12-21, commit d805ff7"); the first batch only fills the normalisers;
        # the critic at a fixed rate; the KL rule on the whole batch with desired_kl 0.02; no
        # pushes; BeyondMimic's entropy weight; the nominal model for the first 70 % of the budget,
        # then start-up randomisation (a teacher trained in the nominal model learns 2x faster per
        # env step and became robust to the randomisation within 110 iterations of it); a periodic
        # 16-episode evaluation every 100 iterations (a successful one costs ~10 s); the deployed
        # teacher is the exponential average of the last ~20 iterates (policy_average=0.95: two
        # main-job teachers continued 150 iterations, evaluated every 25 on 32 episodes, read
        # 0.62 mean success for the average against 0.53 for the last iterate, with a narrower
        # spread; docs/experiment_log.md, "2026-12-15, commit 47655a3"); the action std set from its learned ~0.47 to 0.3
        # for the last 15 % of the budget (the same two teachers continued with std 0.3 read
        # 0.94-1.00 at every evaluation within 20-40 iterations, against 0.19-0.72 with the
        # learned std; "2026-12-15, commit 47655a3"); 23 of the main job's 35 minutes.
        "cpu": {"history": 4, "d_model": 128, "init_log_std": math.log(0.5), "pushes": False, "max_minutes": 23.0,
                "easy_fraction": 0.75, "reset_noise": False, "dr_start": 0.7, "eval_every": 100, "eval_episodes": 16,
                "policy_average": 0.95, "final_std": 0.3, "final_std_start": 0.85,
                "ppo": {"epochs": 2, "lr": 3e-4, "desired_kl": 0.02, "entropy_coeff": 0.005, "critic_lr": 1e-3,
                        "normalizer_warmup": True}},
        "paper": {"num_envs": 4096, "steps_per_env": 24, "iterations": 30000, "max_minutes": None, "save_every": 500,
                  "ppo": {"entropy_coeff": 0.01}},
        "smoke": {"num_envs": 4, "steps_per_env": 8, "iterations": 2, "history": 8, "max_minutes": None},
        # one teacher for all eight built-in clips (74 s of motion; docs/motion.md, "One policy for
        # many clips"): the CPU preset with the clip library and 96 of the main job's 2 hours
        # (filled in from "cpu" below, so the two cannot drift apart), and a training-only end to
        # episodes whose torso drifts > 0.5 m from the clip horizontally: with the task's
        # height-only check a single-clip walk teacher survived every episode 1.35 m behind the
        # clip (docs/motion.md, "A teacher that survives without tracking"); the budget is the
        # wall clock alone (the CPU preset's 1500 iterations take ~25 min here and would end the
        # teacher after a quarter of its 96 min) and the periodic evaluation every 300 iterations
        # (every 100 would cost ~10 % of the budget)
        "cpu-multi": {"max_minutes": 96.0, "clip": MULTI_CLIP_SPEC, "anchor_xy_termination": 0.5, "iterations": 100_000,
                      "eval_every": 300},
        # real retargeted human motion (walking, jogging; docs/training.md, "Real motion"): the CPU
        # preset with the action as a residual on the reference's own action, a training-only
        # end to episodes whose torso drifts > 0.5 m from the clip horizontally, a fifth of the
        # starts on the clip's first frame (where evaluation starts: real clips open with a gait
        # initiation from standing, which in-clip starts rarely rehearse), and a budget in env
        # steps (the curricula advance with them) with a wall-clock guard
        "cpu-real": {"reference_action": True, "anchor_xy_termination": 0.5, "first_frame_prob": 0.2,
                     "max_env_steps": 6_500_000, "iterations": 100_000, "max_minutes": 70.0},
    },
    "student": {
        # the teacher's training starts (no reset noise, no end-effector termination): the CPU
        # teacher never met the paper's starts, so under them its DAgger labels come from a
        # falling teacher (the main job's students lived ~50 steps in training with them)
        # history 16 instead of the paper's 35: at 44 DAgger iterations from the same teacher both
        # reached clean success 0.31 (136 vs 210 mm), and the update costs 1.7x less;
        # 16 minibatches of 96 instead of 4 of 384 (the same epochs, 1.06-1.24x the update time): the
        # student is short of optimiser steps, not of data: at 44 iterations clean success 0.78
        # instead of 0.31, 98.8 instead of 136.1 mm (docs/experiment_log.md, "2026-12-15, commit 92a6e04");
        # 7 minutes: the main job trains its two students side by side (one core each, 1.40x
        # the iterations of one after the other), ~110 DAgger iterations each here: a student
        # of the teacher of 2026-12-15, commit 47655a3 met every student target from 100 iterations on, and was a
        # draw at 60 ("2026-12-15, commit 47655a3", "2026-12-15, commit 8898ff2");
        # the learning rate falling linearly from 1e-3 to 1e-4 over the budget and the deployed
        # student the exponential average of the last ~10 iterates: at a constant rate the last
        # iterate wanders (four students of one teacher at 90 / 105 iterations: clean success
        # 0.88, 0.97 / 0.03, 0.88); with the decay and the average two students read clean
        # 1.00 / 0.97 and under masking 0.97 / 0.94 at 31-36 mm ("2026-12-15, commit 8898ff2")
        "cpu": {"history": 16, "pushes": False, "max_minutes": 7.0, "reset_noise": False, "end_effector_termination": False,
                "minibatches": 16, "lr_final": 1e-4, "policy_average": 0.9},
        "paper": {"num_envs": 4096, "steps_per_env": 24, "iterations": 10000, "max_minutes": None, "save_every": 500,
                  "epochs": 5},
        "smoke": {"num_envs": 4, "steps_per_env": 8, "iterations": 2, "history": 10, "max_minutes": None, "mask_len": 3},
        # the two students of the 2-hour main job, side by side: 16 min each
        "cpu-multi": {"max_minutes": 16.0, "clip": MULTI_CLIP_SPEC, "anchor_xy_termination": 0.5, "iterations": 100_000},
        # the students of a real-motion teacher, side by side: an env-step budget (~270 DAgger
        # iterations, ~8 min each here) with a wall-clock guard, the teacher's drift termination
        # and first-frame starts
        "cpu-real": {"anchor_xy_termination": 0.5, "first_frame_prob": 0.2, "max_env_steps": 410_000, "iterations": 100_000,
                     "max_minutes": 15.0},
    },
}
for _kind in ("teacher", "student"):
    for _name in ("cpu-multi", "cpu-real"):
        PRESETS[_kind][_name] = {**PRESETS[_kind]["cpu"], **PRESETS[_kind][_name]}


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
        setattr(target, last, value)
    post_init = getattr(cfg, "__post_init__", None)  # the stage configs validate themselves
    if post_init is not None:
        post_init()
    return cfg
