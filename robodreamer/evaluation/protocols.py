"""Evaluation of trained (or hand-built) policies on the G1 tracking env under a protocol.

Protocols so far: ``clean`` (no masking) and ``mask`` (random trailing masking at test time,
``ContinuousMasking`` with c = ``mask_prob``, m <= ``mask_len``). The env runs the
evaluation preset: every episode starts at frame 0, no pushes, no reset perturbation,
startup domain randomisation kept, actor observation noise on (mjlab's evaluate script).

Policy kinds:
- ``"student"``: a 154-d TemporalPolicy on the (noisy) policy window;
- ``"teacher"``: a 440-d TemporalPolicy on the clean teacher window (under ``mask`` the
  same masking is applied to its window, fed as [M] tokens it never trained with);
- ``"pd_replay"``, ``"zero"``: the hand-built baselines of ``robodreamer.modules.baseline_policies``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import Compose, TransformedEnv

from robodreamer import keys
from robodreamer.evaluation.rollout import EpisodeStats, evaluate_policy

PROTOCOLS = ("clean", "mask")


@dataclass
class EvalConfig:
    clip: str = "arm_wave"
    num_envs: int = 32
    seed: int = 1234
    mask_prob: float = 0.5
    mask_len: int = 5
    episode_s: float = 10.0
    observation_noise: bool = True


def make_eval_env(cfg: EvalConfig, kind: str, protocol: str, history: int):
    """The transformed evaluation env for a policy ``kind`` under ``protocol``."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.envs.transforms import ContinuousMasking, HistoryWindow

    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    env_cfg = G1TrackingConfig.evaluation(num_envs=cfg.num_envs, seed=cfg.seed)
    env_cfg.observation_noise = cfg.observation_noise
    env_cfg.terminations.episode_length_s = cfg.episode_s
    base = G1TrackingEnv(env_cfg, cfg.clip)
    if kind == "teacher":
        window, valid, mask = keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID, keys.TEACHER_WINDOW_MASK
        src = keys.TEACHER_OBS
    else:
        window, valid, mask = keys.POLICY_WINDOW, keys.POLICY_WINDOW_VALID, keys.POLICY_WINDOW_MASK
        src = keys.POLICY_OBS
    transforms = [HistoryWindow(src, window, history)]
    transforms.append(ContinuousMasking(window, mask, max_prob=cfg.mask_prob, max_len=min(cfg.mask_len, history),
                                        enabled=protocol == "mask", seed=cfg.seed, valid_key=valid))
    return TransformedEnv(base, Compose(*transforms)), (window, valid, mask)


def policy_module_for(kind: str, policy, in_keys):
    """A deterministic TorchRL policy (td -> td with ``"action"``)."""
    from robodreamer.modules import make_policy_module
    from robodreamer.modules.baseline_policies import PDReplayPolicy, ZeroPolicy

    if kind == "pd_replay":
        return PDReplayPolicy()
    if kind == "zero":
        return ZeroPolicy()
    return make_policy_module(policy, in_keys=list(in_keys))


@torch.no_grad()
def evaluate(kind: str, policy, protocol: str, cfg: EvalConfig, history: int = 35) -> EpisodeStats:
    """One episode per env of ``policy`` (a TemporalPolicy, or None for the baselines)."""
    env, in_keys = make_eval_env(cfg, kind, protocol, history)
    module = policy_module_for(kind, policy, in_keys)
    if policy is not None:
        policy.eval()
    try:
        return evaluate_policy(env, module)
    finally:
        env.close()
