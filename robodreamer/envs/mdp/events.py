"""Events: reference state initialisation (RSI) noise, domain randomisation, pushes, delay.

Ranges follow docs/method.md §1 (the paper's table) and docs/task_spec.md §4.4/4.6. Every sampler
takes an explicit ``torch.Generator`` so a seed reproduces a rollout.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch

from robodreamer.utils.quat import quat_from_half_angle_trig


def _uniform(lo_hi: tuple[float, float] | torch.Tensor, shape: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    lo, hi = (lo_hi[0], lo_hi[1]) if not isinstance(lo_hi, torch.Tensor) else (lo_hi[..., 0], lo_hi[..., 1])
    return lo + (hi - lo) * torch.rand(shape, generator=g)


@dataclass
class ResetNoiseConfig:
    """Perturbation of the reference state written at reset (play/eval: ``enabled=False``)."""

    enabled: bool = True
    pos_xy: float = 0.05  # m, half-width
    pos_z: float = 0.01
    roll_pitch: float = 0.1  # rad
    yaw: float = 0.2
    lin_vel_xy: float = 0.5  # m/s
    lin_vel_z: float = 0.2
    ang_vel_xy: float = 0.52  # rad/s
    ang_vel_z: float = 0.78
    joint_pos: float = 0.1  # rad; with enabled=False it applies only if joint_noise_in_play
    joint_noise_in_play: bool = False


@dataclass
class DomainRandomizationConfig:
    """Startup (once per env) randomisation. ``enabled=False`` keeps the nominal model."""

    enabled: bool = True
    #: MuJoCo has one sliding friction; the paper's static U[0.3, 1.6] / dynamic U[0.3, 1.2]
    #: become one foot friction drawn from the dynamic range (mjlab's choice).
    foot_friction: tuple[float, float] = (0.3, 1.2)
    #: restitution e, mapped to the damping ratio of every robot contact (physics.restitution_to_dampratio).
    #: Off by default, as in mjlab's MuJoCo port (docs/task_spec.md §4.6): PhysX's restitution acts on
    #: impacts only, while a MuJoCo damping ratio below 1 makes every resting contact springy. With
    #: the paper's (0, 0.5) a teacher trained in the nominal model kept 0.25 of its success under the
    #: other terms and 0.12 with this one added (docs/training.md, "Which randomisation term").
    restitution: tuple[float, float] = (0.0, 0.0)
    encoder_bias: tuple[float, float] = (-0.01, 0.01)  # rad, "default joint offset"
    torso_com_x: tuple[float, float] = (-0.025, 0.025)  # m
    torso_com_yz: tuple[float, float] = (-0.05, 0.05)


@dataclass
class PushConfig:
    """Root velocity kicks every U(interval) seconds (timer restarts on reset)."""

    enabled: bool = True
    interval_s: tuple[float, float] = (1.0, 3.0)
    lin_vel_xy: float = 0.5
    lin_vel_z: float = 0.2
    ang_vel_xy: float = 0.52
    ang_vel_z: float = 0.78


@dataclass
class ActionDelayConfig:
    """Actuation delay in physics substeps (5 ms each), drawn per episode in [min, max].

    The real G1 sees 18-30 ms, i.e. ``(4, 6)`` substeps. 0 = none (mjlab's default)."""

    min_substeps: int = 0
    max_substeps: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.min_substeps <= self.max_substeps:
            raise ValueError(
                f"ActionDelayConfig needs 0 <= min_substeps <= max_substeps, got {self.min_substeps}, {self.max_substeps}"
            )


@dataclass
class EventsConfig:
    reset_noise: ResetNoiseConfig = field(default_factory=ResetNoiseConfig)
    domain_randomization: DomainRandomizationConfig = field(default_factory=DomainRandomizationConfig)
    push: PushConfig = field(default_factory=PushConfig)
    action_delay: ActionDelayConfig = field(default_factory=ActionDelayConfig)


def _symmetric_rows(half_widths: tuple[float, ...], n: int, g: torch.Generator) -> torch.Tensor:
    """(k, n): row i ~ U(-a_i, a_i), for the k half-widths a_i.

    One draw of k·n numbers; the values are exactly those of k consecutive
    ``_uniform((-a_i, a_i), (n,), g)`` calls (the CPU generator fills a tensor in order, and the
    bounds are rounded to float32 as a scalar operand is), at one op instead of k."""
    lo, span = _row_bounds(tuple(half_widths))
    return lo + span * torch.rand((len(half_widths), n), generator=g)


@functools.lru_cache(maxsize=64)
def _row_bounds(half_widths: tuple[float, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """(k, 1) float32 lower bounds -a_i and spans 2 a_i (spans computed in float64, as Python does)."""
    a = torch.tensor(half_widths, dtype=torch.float64)
    return (-a).float()[:, None], (2.0 * a).float()[:, None]


def sample_root_pose_noise(cfg: ResetNoiseConfig, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Position offsets (n, 3) m and world-frame orientation perturbations (n, 4) wxyz.

    The quaternion is :func:`~robodreamer.utils.quat.quat_from_euler_xyz` of the drawn roll,
    pitch and yaw: the same cos / sin (torch's, row by row) and its products
    (:func:`~robodreamer.utils.quat.quat_from_half_angle_trig`), in numpy: ~1 us per op against
    torch's ~4 at RSI's few rows (the env re-initialises ~1.5 worlds per step under random
    actions, docs/experiment_log.md, "2026-12-23, commit cd5826e")."""
    u = _symmetric_rows((cfg.pos_xy, cfg.pos_xy, cfg.pos_z, cfg.roll_pitch, cfg.roll_pitch, cfg.yaw), n, g)
    half = [0.5 * u[i] for i in (3, 4, 5)]
    (cr, cp, cy), (sr, sp, sy) = [h.cos().numpy() for h in half], [h.sin().numpy() for h in half]
    return u[:3].T, torch.from_numpy(quat_from_half_angle_trig(cr, sr, cp, sp, cy, sy, np.stack))


def sample_root_velocity(
    lin_xy: float, lin_z: float, ang_xy: float, ang_z: float, n: int, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame linear (n, 3) and angular (n, 3) velocity perturbations."""
    u = _symmetric_rows((lin_xy, lin_xy, lin_z, ang_xy, ang_xy, ang_z), n, g)
    return u[:3].T, u[3:].T


def sample_push_interval(cfg: PushConfig, n: int, g: torch.Generator, step_dt: float) -> torch.Tensor:
    """Control steps until the next push (n,) long."""
    return (_uniform(cfg.interval_s, (n,), g) / step_dt).round().long().clamp_min(1)
