"""Evaluation: episode rollouts with tracking metrics, protocols and reports."""

from robodreamer.evaluation.rollout import EpisodeStats, evaluate_policy

__all__ = ["EpisodeStats", "evaluate_policy"]
