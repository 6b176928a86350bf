"""Roll a policy for one episode per env and aggregate the tracking metrics.

Each of the N envs runs exactly one episode (from its reset until its first done or the
time-out). Metrics are averaged over the steps the episode is alive, then over episodes
(mjlab's evaluation convention); success = reached the time-out without a failure.

Confidence intervals: every reported mean comes with a 95 % interval over episodes,
``mean ± t_{0.975, n-1} · std / sqrt(n)`` (Student t; episodes are independent draws of
the startup randomisation and noise). ``EpisodeStats.per_episode`` keeps the raw values so
reports from several runs can be pooled.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch

from robodreamer import keys
from robodreamer.envs.g1_tracking import metric_columns
from robodreamer.envs.mdp.metrics import METRIC_NAMES
from robodreamer.envs.mdp.terminations import TERMINATION_TERMS

#: the reference torso's horizontal speed (m/s) above which a step counts towards ``lag`` / ``lateral``
LAG_MIN_SPEED = 0.15

#: Report fields in the paper's units, from the SI per-episode values (name -> (metric, factor)).
PAPER_UNITS = {
    "mpkpe_mm": ("mpkpe", 1000.0),  # mm
    "r_mpkpe_mm": ("r_mpkpe", 1000.0),
    "mpjpe": ("mpjpe", 1000.0),  # rad x 1000 (the paper's "mm" on DoF rotations)
    "vel": ("vel", 1.0),  # m/s
    "yaw_vel": ("yaw_vel", 1.0),  # rad/s
}


def t_quantile_975(dof: int) -> float:
    """Two-sided 95 % Student-t quantile for ``dof`` degrees of freedom (table + normal tail)."""
    table = {
        1: 12.706,
        2: 4.303,
        3: 3.182,
        4: 2.776,
        5: 2.571,
        6: 2.447,
        7: 2.365,
        8: 2.306,
        9: 2.262,
        10: 2.228,
        12: 2.179,
        15: 2.131,
        20: 2.086,
        25: 2.060,
        30: 2.042,
        40: 2.021,
        60: 2.000,
        120: 1.980,
    }
    if dof < 1:
        return float("nan")
    best = max(k for k in table if k <= dof)
    return table[best] if dof <= 120 else 1.960


def mean_ci(values) -> tuple[float, float]:
    """``(mean, half-width of the 95 % CI)`` of a 1-D sequence (half-width 0 for one value)."""
    v = torch.as_tensor(values, dtype=torch.float64).flatten()
    if v.numel() == 0:
        return float("nan"), float("nan")
    if v.numel() == 1:
        return float(v[0]), 0.0
    return float(v.mean()), t_quantile_975(v.numel() - 1) * float(v.std()) / math.sqrt(v.numel())


@dataclass
class EpisodeStats:
    """Aggregated results of one evaluation (SI units; see ``to_report`` for paper units).

    ``per_episode`` holds one value per episode for every metric (SI, averaged over the
    episode's alive steps) and for ``episode_length`` (steps), ``success`` (0/1),
    ``return`` and ``smoothness`` (mean ‖a_t − a_{t−1}‖₂ over the episode, in raw action
    units), and, where the env reports it, ``ended_by_<term>`` (1 if that failure term ended
    the episode; several can fire on the same step), and ``end_xy_error`` (m): the horizontal
    distance of the robot's torso (the anchor) from the reference's when the reference reaches
    its clip's last frame, or at the time-out when the clip is longer than the episode (NaN for
    an episode that fell before either; the robot's last state before the clip ends, against
    the reference frame it was scored against). ``lag`` and ``lateral`` (m): the mean horizontal
    error of the torso along the reference torso's direction of travel (> 0: behind it) and the
    mean absolute error across it, over the alive steps where the reference torso moves faster
    than ``LAG_MIN_SPEED`` (NaN for an episode without such a step: a clip that stays in place; the report then has none).
    ``trace`` (when recorded) is ``{metric: (T, N) per-step values}`` with NaN
    after an episode ended.
    """

    num_episodes: int
    success_rate: float
    episode_length: float  # mean control steps
    metrics: dict[str, float]  # per-step metric means (m, rad, m/s, rad/s)
    metrics_std: dict[str, float]  # std over episodes
    return_mean: float
    per_episode: dict[str, list[float]] = field(default_factory=dict)
    trace: dict[str, list[list[float]]] | None = None

    def to_report(self) -> dict[str, float]:
        """Flat dict in the paper's units (mpkpe_mm, mpjpe = rad x 1000, vel m/s, yaw_vel
        rad/s) plus success_rate, episode_length, return, smoothness, and ``<name>_ci``: the
        half-width of each one's 95 % CI over episodes (when per-episode values are kept)."""
        m = self.metrics
        out = {
            "num_episodes": self.num_episodes,
            "success_rate": self.success_rate,
            "episode_length": self.episode_length,
            **{name: factor * m[metric] for name, (metric, factor) in PAPER_UNITS.items()},
            "return": self.return_mean,
        }
        pe = self.per_episode
        if pe:
            out["smoothness"] = mean_ci(pe["smoothness"])[0]
            for name, (metric, factor) in PAPER_UNITS.items():
                out[name + "_ci"] = factor * mean_ci(pe[metric])[1]
            for name, src in (
                ("success_rate", "success"),
                ("episode_length", "episode_length"),
                ("return", "return"),
                ("smoothness", "smoothness"),
            ):
                out[name + "_ci"] = mean_ci(pe[src])[1]
            for name in pe:
                if name.startswith("ended_by_"):  # share of episodes that this failure term ended
                    out[name] = mean_ci(pe[name])[0]
            if "end_xy_error" in pe:  # over the episodes that got to the clip's end alive
                reached = [v for v in pe["end_xy_error"] if math.isfinite(v)]
                out["end_xy_error_m"], out["end_xy_error_m_ci"] = (
                    mean_ci(reached) if reached else (float("nan"), float("nan"))
                )
                out["end_xy_episodes"] = len(reached)
            if any(math.isfinite(v) for v in pe.get("lag", ())):  # over the episodes whose reference moved
                for name in ("lag", "lateral"):
                    out[f"{name}_m"], out[f"{name}_m_ci"] = mean_ci([v for v in pe[name] if math.isfinite(v)])
        return out

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def pool(stats: list[EpisodeStats]) -> EpisodeStats:
        """One ``EpisodeStats`` over the episodes of several (e.g. one per clip)."""
        if not stats:
            raise ValueError("nothing to pool")
        if any(not s.per_episode for s in stats):
            raise ValueError("pooling needs per-episode values")
        pe = {k: [v for s in stats for v in s.per_episode[k]] for k in stats[0].per_episode}
        return stats_from_episodes(pe)


def stats_from_episodes(pe: dict[str, list[float]], trace=None) -> EpisodeStats:
    n = len(pe["episode_length"])
    std = lambda k: float(torch.tensor(pe[k], dtype=torch.float64).std()) if n > 1 else 0.0  # noqa: E731
    mean = lambda k: float(torch.tensor(pe[k], dtype=torch.float64).mean())  # noqa: E731
    return EpisodeStats(
        num_episodes=n,
        success_rate=mean("success"),
        episode_length=mean("episode_length"),
        metrics={k: mean(k) for k in METRIC_NAMES},
        metrics_std={k: std(k) for k in METRIC_NAMES},
        return_mean=mean("return"),
        per_episode=pe,
        trace=trace,
    )


@torch.no_grad()
def evaluate_policy(
    env, policy, max_steps: int | None = None, progress: bool = False, record_trace: tuple[str, ...] = ()
) -> EpisodeStats:
    """Run ``policy`` on ``env`` (batch (N,)) until every env has finished one episode.

    Args:
        env: a TorchRL env (possibly transformed) whose outputs carry ``"metrics"`` (N, 12),
            columns ``robodreamer.envs.ENV_METRICS`` (G1TrackingEnv's).
        policy: callable td -> td writing ``"action"``.
        max_steps: cap on control steps (default: the env's episode length).
        record_trace: metric names whose per-step values (T, N) to keep (NaN once an
            episode has ended), e.g. ``("mpkpe",)`` for error-over-time plots.
    """
    base = env.base_env if hasattr(env, "base_env") else env
    n = base.cfg.num_envs
    max_steps = max_steps or base.cfg.max_episode_steps
    for name in record_trace:
        if name not in METRIC_NAMES:
            raise ValueError(f"unknown metric {name!r} to trace; choose from {METRIC_NAMES}")
    td = env.reset()
    ended_by = {k: torch.zeros(n, dtype=torch.bool) for k in TERMINATION_TERMS}  # which failure term ended each episode
    alive = torch.ones(n, dtype=torch.bool)
    length = torch.zeros(n)
    success = torch.zeros(n, dtype=torch.bool)
    ret = torch.zeros(n)
    sums = {k: torch.zeros(n) for k in METRIC_NAMES}
    smooth_sum, smooth_count = torch.zeros(n), torch.zeros(n)
    prev_action = None
    trace = {k: [] for k in record_trace}
    # the torso's horizontal error at the clip's last frame (or at the time-out), G1TrackingEnv only
    end_xy = torch.full((n,), float("nan"))
    tracks_clip_end = hasattr(base, "reference_state") and hasattr(base, "frames") and hasattr(base, "motion")
    lag_sum, lateral_sum, moving_steps = torch.zeros(n), torch.zeros(n), torch.zeros(n)
    for t in range(max_steps):
        if tracks_clip_end:
            torso_err, ref_vel = _scored_torso_error(base)
            _record_end_xy_error(base, torso_err, alive & end_xy.isnan(), t == max_steps - 1, end_xy)
            lag, lateral, moving = _along_and_across_travel(torso_err, ref_vel)
            counted = (alive & moving).float()
            lag_sum += counted * lag
            lateral_sum += counted * lateral
            moving_steps += counted
        td = policy(td)
        action = td.get(keys.ACTION).reshape(n, -1).clone()
        if prev_action is not None:
            smooth_sum += alive.float() * (action - prev_action).norm(dim=-1)
            smooth_count += alive.float()
        prev_action = action
        td, td_root = env.step_and_maybe_reset(td)
        nxt = td.get("next")
        metrics = metric_columns(nxt)
        a = alive.float()
        for k in METRIC_NAMES:
            sums[k] += a * metrics[k].reshape(n)
        for k in record_trace:
            v = metrics[k].reshape(n).clone()
            v[~alive] = float("nan")
            trace[k].append(v.tolist())
        ret += a * nxt.get(keys.REWARD).reshape(n)
        length += a
        term = nxt.get(keys.TERMINATED).reshape(n)
        done = nxt.get(keys.DONE).reshape(n)
        success |= alive & done & ~term & (length >= base.cfg.max_episode_steps)
        for k in TERMINATION_TERMS:
            ended_by[k] |= alive & done & metrics[f"fail_{k}"].reshape(n).bool()
        alive &= ~done
        if progress and t % 50 == 0:
            print(f"  step {t:4d}/{max_steps}: {int(alive.sum())}/{n} episodes running")
        if not alive.any():
            break
        td = td_root
    success |= alive & (length >= base.cfg.max_episode_steps)
    pe = {k: (sums[k] / length.clamp_min(1)).tolist() for k in METRIC_NAMES}
    pe["episode_length"] = length.tolist()
    pe["success"] = success.float().tolist()
    pe["return"] = ret.tolist()
    pe["smoothness"] = (smooth_sum / smooth_count.clamp_min(1)).tolist()
    for k in TERMINATION_TERMS:
        pe[f"ended_by_{k}"] = ended_by[k].float().tolist()
    if tracks_clip_end:
        pe["end_xy_error"] = end_xy.tolist()
        moved = moving_steps > 0
        pe["lag"] = torch.where(moved, lag_sum / moving_steps.clamp_min(1), float("nan")).tolist()
        pe["lateral"] = torch.where(moved, lateral_sum / moving_steps.clamp_min(1), float("nan")).tolist()
    return stats_from_episodes(pe, trace=trace or None)


def _scored_torso_error(base) -> tuple[torch.Tensor, torch.Tensor]:
    """Per env (N, 2), float32: the robot torso's horizontal position minus the reference torso's (m),
    and the reference torso's horizontal velocity (m/s), in the frame the current state was scored
    against (the previous one; the env's observation looks one frame ahead). Two columns read in
    place from the library's frames, not a gather of every field."""
    from robodreamer.assets import g1_constants as C

    rows = base.motion.frame_rows(base.clip_ids.long(), (base.frames.long() - 1).clamp_min(0))
    frames = base.motion.all_frames()
    ref_xy = frames.body_pos_w[rows, C.ANCHOR_BODY_ID, :2].to(torch.float32)
    ref_vel = frames.body_lin_vel_w[rows, C.ANCHOR_BODY_ID, :2].to(torch.float32)
    return base.robot_state().anchor_pos_w[:, :2].to(torch.float32) - ref_xy, ref_vel


def _along_and_across_travel(
    err: torch.Tensor, ref_vel: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per env (N,), from :func:`_scored_torso_error`'s ``err`` and ``ref_vel`` (N, 2): the torso's
    error along the reference torso's direction of travel (m, > 0: behind), its absolute error
    across it (m), and whether the reference torso moves faster than ``LAG_MIN_SPEED``."""
    speed = ref_vel.norm(dim=-1)
    heading = ref_vel / speed.clamp_min(1e-6).unsqueeze(-1)
    lag = -(err * heading).sum(-1)
    lateral = (heading[:, 0] * err[:, 1] - heading[:, 1] * err[:, 0]).abs()
    return lag, lateral, speed > LAG_MIN_SPEED


def _record_end_xy_error(
    base, torso_err: torch.Tensor, pending: torch.Tensor, last_step: bool, out: torch.Tensor
) -> None:
    """Write into ``out`` the horizontal torso error (m; the norm of :func:`_scored_torso_error`'s
    ``torso_err``) of the ``pending`` envs whose clip ends with the coming step (its reference is at
    the last frame; every pending env on the ``last_step``)."""
    at_end = pending.clone() if last_step else pending & (base.frames == base.motion.lengths[base.clip_ids] - 1)
    out[at_end] = torso_err[at_end].norm(dim=-1)
