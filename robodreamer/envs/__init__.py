"""Environments and TorchRL transforms.

- :class:`G1TrackingEnv` / :class:`G1TrackingConfig`: the batched G1 motion-tracking task.
- ``robodreamer.envs.transforms``: history windows, continuous masking, observation noise,
  sensor blackouts — usable on any TorchRL env with a vector observation.
- ``robodreamer.envs.mdp``: the observation, reward, termination, metric and event terms.
"""

from robodreamer.envs.g1_tracking import G1TrackingConfig, G1TrackingEnv, policy_noise_scale

__all__ = ["G1TrackingConfig", "G1TrackingEnv", "policy_noise_scale"]
