"""Environments and TorchRL transforms.

- :class:`G1TrackingEnv` / :class:`G1TrackingConfig`: the batched G1 motion-tracking task.
- ``robodreamer.envs.transforms``: history windows, continuous masking, observation noise,
  sensor blackouts, the state estimate of a state-estimation student — usable on any TorchRL env with a vector observation.
- ``robodreamer.envs.mdp``: the observation, reward, termination, metric and event terms.
"""

from robodreamer.envs.g1_tracking import (
    ENV_METRICS,
    G1TrackingConfig,
    G1TrackingEnv,
    metric_columns,
    policy_noise_scale,
    reward_term_columns,
)
from robodreamer.envs.mdp.rewards import REWARD_TERM_NAMES

__all__ = [
    "ENV_METRICS",
    "G1TrackingConfig",
    "G1TrackingEnv",
    "REWARD_TERM_NAMES",
    "metric_columns",
    "policy_noise_scale",
    "reward_term_columns",
]
