"""The teacher's curricula: what changes in the training env or the policy as the stage's
budget is spent (``robodreamer.training.stage.budget_progress``).

- :class:`EasyStartCurriculum`: easy starts for the first ``easy_fraction`` of the budget;
- :class:`RandomizationCurriculum`: the nominal model for the first ``dr_start``, then domain
  randomisation;
- :class:`ActionStdCurriculum`: the exploration std set to ``final_std`` at ``final_std_start``;
- :class:`DriftTerminationCurriculum`: the training drift termination tightened to
  ``final_anchor_xy_termination`` at ``final_anchor_xy_start`` (in stages where both are tuples);
- :class:`PerturbationCurriculum`: the reset perturbation and pushes grown from zero after the
  easy starts to mjlab's ranges at ``perturbation_full``;
- :func:`apply_static_curricula`: the env of a curriculum that never switches (``easy_fraction``
  / ``dr_start`` of 1), which multi-process collectors' workers build.
"""

from __future__ import annotations

import math

import torch

from robodreamer.training.config import TeacherConfig, drift_stages
from robodreamer.training.stage import budget_progress


def apply_static_curricula(cfg: TeacherConfig, env_cfg) -> None:
    """Give the training env config ``env_cfg`` the task of the curricula that never switch:
    ``easy_fraction`` >= 1 trains with easy starts for the whole budget (no reset noise, no
    end-effector termination), ``dr_start`` >= 1 in the nominal model. 0 is the configured task
    from the start; a switch inside the budget is the curricula's (single collector only)."""
    if cfg.dr_start >= 1.0:
        env_cfg.events.domain_randomization.enabled = False
    if cfg.easy_fraction >= 1.0:
        env_cfg.events.reset_noise.enabled = False
        env_cfg.terminations.end_effector = False


class EasyStartCurriculum:
    """Easy starts for the first ``cfg.easy_fraction`` of the budget, then the configured task.

    While easy, the training env writes the reference state at reset without perturbation and
    only the anchor height / orientation terms end an episode (docs/experiment_log.md, "2026-12-13, commit 03d1dd5": with the
    paper's starts an untrained policy falls before it learns anything). Afterwards the env
    runs ``cfg.reset_noise`` / ``cfg.end_effector_termination`` (the paper's task by default),
    so the final policy has met the terminations and starts that evaluation applies. Progress
    is the larger of ``it / iterations`` and ``elapsed / max_minutes``. ``env`` is the
    training env of this process (None with multi-process collectors: no curriculum).
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.easy = cfg, None
        self.base = getattr(env, "base_env", env)

    def progress(self, it: int, elapsed_s: float) -> float:
        return budget_progress(self.cfg, it, elapsed_s)

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the env's task for the coming iteration; returns ``{"curriculum/easy": 0 or 1}``."""
        if self.base is None or self.cfg.easy_fraction <= 0:
            return {}
        easy = self.progress(it, elapsed_s) < self.cfg.easy_fraction
        if easy != self.easy:
            env_cfg = self.base.cfg
            env_cfg.events.reset_noise.enabled = False if easy else self.cfg.reset_noise
            env_cfg.terminations.end_effector = False if easy else self.cfg.end_effector_termination
            if self.easy is not None:
                print(
                    f"[teacher] curriculum: easy starts end at iteration {it}; training on the configured task from now on"
                )
            self.easy = easy
        return {"curriculum/easy": float(easy)}


class RandomizationCurriculum:
    """The nominal model for the first ``cfg.dr_start`` of the budget, then start-up domain
    randomisation (when ``cfg.domain_randomization``): new world parameters for every env at
    the switch (``G1TrackingEnv.set_domain_randomization``). Progress as in
    :class:`EasyStartCurriculum`. ``dr_start`` 0 and 1 never switch: the env is built
    randomised / nominal (:func:`apply_static_curricula`). Measured in docs/training.md ("Which
    randomisation term holds the teacher back").
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.randomized = cfg, None
        self.base = getattr(env, "base_env", env)

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the env's worlds for the coming iteration; returns ``{"curriculum/dr": 0 or 1}``."""
        cfg = self.cfg
        if self.base is None or not 0 < cfg.dr_start < 1 or not cfg.domain_randomization:
            return {}
        on = budget_progress(cfg, it, elapsed_s) >= cfg.dr_start
        if on != self.randomized:
            self.base.set_domain_randomization(on)
            if on and self.randomized is not None:
                print(f"[teacher] curriculum: domain randomisation starts at iteration {it}")
            self.randomized = on
        return {"curriculum/dr": float(on)}


class ActionStdCurriculum:
    """The exploration std set to ``cfg.final_std`` once ``cfg.final_std_start`` of the budget
    is spent (progress as in :class:`EasyStartCurriculum`), once per run: every entry of the
    policy's ``log_std`` becomes ``log(final_std)``, and PPO learns it on from there.

    The CPU teacher's learned std stays near its initial 0.5 (0.47 after 530 iterations);
    setting it to 0.3 at the end of a main-job teacher took its clean evaluation from
    0.19-0.72 to 0.94-1.00 within 20-40 iterations (docs/experiment_log.md, "2026-12-15, commit 47655a3").
    ``applied`` is saved in ``latest.pt``, so a resumed run does not set it twice.
    """

    def __init__(self, cfg: TeacherConfig, policy, applied: bool = False):
        self.cfg, self.policy, self.applied = cfg, policy, applied

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the std if the switch point is reached; returns ``{"curriculum/final_std": 0 or 1}``."""
        cfg = self.cfg
        if cfg.final_std is None:
            return {}
        if not self.applied and budget_progress(cfg, it, elapsed_s) >= cfg.final_std_start:
            with torch.no_grad():
                self.policy.log_std.fill_(math.log(cfg.final_std))
            print(f"[teacher] curriculum: action std set to {cfg.final_std} at iteration {it}")
            self.applied = True
        return {"curriculum/final_std": float(self.applied)}


#: a threshold not set yet (None is a threshold: no drift termination)
_UNSET = object()


class DriftTerminationCurriculum:
    """The training drift termination (the torso's horizontal distance from the clip's, m)
    tightened from ``cfg.anchor_xy_termination`` to ``cfg.final_anchor_xy_termination`` once
    ``cfg.final_anchor_xy_start`` of the budget is spent (progress as in
    :class:`EasyStartCurriculum`). The loose end lets a young policy live long enough to learn
    the gait; the tight one then ends the episodes that lag the clip's travel. Stateless: the
    threshold follows from the progress, so a resumed run sets the same one. ``env`` is the
    training env of this process (None with multi-process collectors: no curriculum).
    ``stats``: what the last :meth:`update` returned (the threshold the coming batch runs with).
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.threshold, self.stats = cfg, _UNSET, {}
        self.base = getattr(env, "base_env", env)

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Set the env's drift threshold for the coming iteration; returns
        ``{"curriculum/drift_m": threshold}`` (0: no drift termination)."""
        cfg = self.cfg
        stages = drift_stages(cfg)
        if self.base is None or not stages:
            return self.stats
        progress = budget_progress(cfg, it, elapsed_s)
        threshold, tightened = cfg.anchor_xy_termination, False
        for start, stage_threshold in stages:
            if progress >= start:
                threshold, tightened = stage_threshold, True
        if threshold != self.threshold:
            self.base.cfg.terminations.anchor_xy_threshold = threshold
            if tightened and self.threshold is not _UNSET:
                print(f"[teacher] curriculum: drift termination tightened to {threshold} m at iteration {it}")
            self.threshold = threshold
        self.stats = {"curriculum/drift_m": float(threshold or 0.0)}
        return self.stats


#: the ranges the perturbation ramp scales, per event config (robodreamer/envs/mdp/events.py)
PERTURBATION_RANGES = {
    "reset_noise": (
        "pos_xy",
        "pos_z",
        "roll_pitch",
        "yaw",
        "lin_vel_xy",
        "lin_vel_z",
        "ang_vel_xy",
        "ang_vel_z",
        "joint_pos",
    ),
    "push": ("lin_vel_xy", "lin_vel_z", "ang_vel_xy", "ang_vel_z"),
}


def perturbation_scale(cfg: TeacherConfig, progress: float) -> float:
    """The share of mjlab's perturbation ranges at budget ``progress``: 0 until ``cfg.easy_fraction``,
    then linear to 1 at ``cfg.perturbation_full``, 1 after (1 throughout without a ramp)."""
    if cfg.perturbation_full is None:
        return 1.0
    ramp = (progress - cfg.easy_fraction) / (cfg.perturbation_full - cfg.easy_fraction)
    return min(max(ramp, 0.0), 1.0)


class PerturbationCurriculum:
    """The reset perturbation (pose, velocity and joint offsets written at reset) and the pushes'
    velocity kicks grown from zero when the easy starts end (``cfg.easy_fraction``) to the configured
    ranges (mjlab's by default) at ``cfg.perturbation_full`` (:func:`perturbation_scale`). Each range
    of :data:`PERTURBATION_RANGES` is the configured one times the scale. With the full ranges at once
    the teacher's training episodes fell from ~440 to ~100-160 steps and had not recovered 375
    iterations later (docs/training.md, "Training for mjlab's evaluation starts"); the ramp lets the
    gait meet small kicks first. Stateless: the scale follows from the progress, so a resumed run
    sets the same one. ``env`` is the training env of this process (None with multi-process
    collectors: no curriculum, and the config check refuses the ramp there). ``stats``: what the
    last :meth:`update` returned (the scale the coming batch runs with).
    """

    def __init__(self, cfg: TeacherConfig, env):
        self.cfg, self.scale, self.stats = cfg, None, {}
        self.base = getattr(env, "base_env", env)
        self.full = {}
        if self.base is not None and cfg.perturbation_full is not None:
            events = self.base.cfg.events
            self.full = {
                group: {name: getattr(getattr(events, group), name) for name in names}
                for group, names in PERTURBATION_RANGES.items()
            }

    def update(self, it: int, elapsed_s: float) -> dict[str, float]:
        """Scale the env's perturbation ranges for the coming iteration; returns
        ``{"curriculum/perturbation": scale}``."""
        if not self.full:
            return self.stats
        scale = perturbation_scale(self.cfg, budget_progress(self.cfg, it, elapsed_s))
        if scale != self.scale:
            events = self.base.cfg.events
            for group, ranges in self.full.items():
                for name, value in ranges.items():
                    setattr(getattr(events, group), name, value * scale)
            if scale == 1.0 and self.scale is not None:
                print(f"[teacher] curriculum: reset perturbation and pushes at their full ranges from iteration {it}")
            self.scale = scale
        self.stats = {"curriculum/perturbation": scale}
        return self.stats
