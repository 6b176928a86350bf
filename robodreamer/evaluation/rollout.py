"""Roll a policy for one episode per env and aggregate the tracking metrics.

Each of the N envs runs exactly one episode (from its reset until its first done or the
time-out). Metrics are averaged over the steps the episode is alive, then over episodes
(mjlab's evaluation convention); success = reached the time-out without a failure.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from robodreamer import keys
from robodreamer.envs.mdp.metrics import METRIC_NAMES


@dataclass
class EpisodeStats:
    """Aggregated results of one evaluation (SI units; see ``to_report`` for paper units)."""

    num_episodes: int
    success_rate: float
    episode_length: float  # mean control steps
    metrics: dict[str, float]  # per-step metric means (m, rad, m/s, rad/s)
    metrics_std: dict[str, float]  # std over episodes
    return_mean: float

    def to_report(self) -> dict[str, float]:
        """Flat dict in the paper's units: mpkpe_mm, mpjpe (rad x 1000), vel (m/s), yaw_vel (rad/s)."""
        m = self.metrics
        return {
            "success_rate": self.success_rate,
            "episode_length": self.episode_length,
            "mpkpe_mm": 1000.0 * m["mpkpe"],
            "r_mpkpe_mm": 1000.0 * m["r_mpkpe"],
            "mpjpe": 1000.0 * m["mpjpe"],
            "vel": m["vel"],
            "yaw_vel": m["yaw_vel"],
            "return": self.return_mean,
        }

    def as_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def evaluate_policy(env, policy, max_steps: int | None = None, progress: bool = False) -> EpisodeStats:
    """Run ``policy`` on ``env`` (batch (N,)) until every env has finished one episode.

    Args:
        env: a TorchRL env (possibly transformed) whose outputs carry ``("metrics", name)``.
        policy: callable td -> td writing ``"action"``.
        max_steps: cap on control steps (default: the env's episode length).
    """
    base = env.base_env if hasattr(env, "base_env") else env
    n = base.cfg.num_envs
    max_steps = max_steps or base.cfg.max_episode_steps
    td = env.reset()
    alive = torch.ones(n, dtype=torch.bool)
    length = torch.zeros(n)
    success = torch.zeros(n, dtype=torch.bool)
    ret = torch.zeros(n)
    sums = {k: torch.zeros(n) for k in METRIC_NAMES}
    for t in range(max_steps):
        td = policy(td)
        td, td_root = env.step_and_maybe_reset(td)
        nxt = td.get("next")
        a = alive.float()
        for k in METRIC_NAMES:
            sums[k] += a * nxt.get((keys.METRICS, k)).reshape(n)
        ret += a * nxt.get(keys.REWARD).reshape(n)
        length += a
        term = nxt.get(keys.TERMINATED).reshape(n)
        done = nxt.get(keys.DONE).reshape(n)
        success |= alive & done & ~term & (length >= base.cfg.max_episode_steps)
        alive &= ~done
        if progress and t % 50 == 0:
            print(f"  step {t:4d}/{max_steps}: {int(alive.sum())}/{n} episodes running")
        if not alive.any():
            break
        td = td_root
    success |= alive & (length >= base.cfg.max_episode_steps)
    per_ep = {k: sums[k] / length.clamp_min(1) for k in METRIC_NAMES}
    return EpisodeStats(
        num_episodes=n,
        success_rate=float(success.float().mean()),
        episode_length=float(length.mean()),
        metrics={k: float(v.mean()) for k, v in per_ep.items()},
        metrics_std={k: float(v.std()) if n > 1 else 0.0 for k, v in per_ep.items()},
        return_mean=float(ret.mean()),
    )
