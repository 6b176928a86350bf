"""The teacher's drift-termination and perturbation curricula: the threshold and the ranges they set,
exactly at their switch points."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from robodreamer.envs.mdp.terminations import TerminationConfig
from robodreamer.training.config import TeacherConfig, drift_stages
from robodreamer.training.curricula import (
    PERTURBATION_RANGES,
    DriftTerminationCurriculum,
    PerturbationCurriculum,
    perturbation_scale,
)


def _env():
    return SimpleNamespace(base_env=SimpleNamespace(cfg=SimpleNamespace(terminations=TerminationConfig())))


def test_drift_termination_tightens_exactly_at_its_switch_point():
    cfg = TeacherConfig(
        iterations=10,
        max_minutes=None,
        anchor_xy_termination=0.5,
        final_anchor_xy_termination=0.25,
        final_anchor_xy_start=0.5,
    )
    env = _env()
    cur = DriftTerminationCurriculum(cfg, env)
    seen = []
    for it in range(10):
        stats = cur.update(it, 0.0)
        seen.append(env.base_env.cfg.terminations.anchor_xy_threshold)
        assert stats == {"curriculum/drift_m": seen[-1]}
    assert seen == [0.5] * 5 + [0.25] * 5  # progress it / iterations reaches 0.5 at iteration 5


def test_drift_termination_tightens_in_stages_exactly_at_each_start():
    cfg = TeacherConfig(
        iterations=10,
        max_minutes=None,
        anchor_xy_termination=0.5,
        final_anchor_xy_termination=(0.25, 0.15),
        final_anchor_xy_start=(0.3, 0.8),
    )
    env = _env()
    cur = DriftTerminationCurriculum(cfg, env)
    seen = [(cur.update(it, 0.0), env.base_env.cfg.terminations.anchor_xy_threshold)[1] for it in range(10)]
    assert seen == [0.5] * 3 + [0.25] * 5 + [0.15] * 2
    resumed = DriftTerminationCurriculum(cfg, env)  # stateless: a resumed run sets the stage of its iteration
    assert resumed.update(5, 0.0) == {"curriculum/drift_m": 0.25}


def test_drift_stages_read_from_json_lists():
    # a run's config.json holds tuples as lists: they read back as the same stages
    cfg = TeacherConfig(final_anchor_xy_termination=[0.25, 0.15], final_anchor_xy_start=[0.7, 0.9])
    assert cfg.final_anchor_xy_termination == (0.25, 0.15) and cfg.final_anchor_xy_start == (0.7, 0.9)
    assert drift_stages(cfg) == ((0.7, 0.25), (0.9, 0.15))
    assert drift_stages(TeacherConfig(final_anchor_xy_termination=0.25)) == ((0.85, 0.25),)
    assert drift_stages(TeacherConfig()) == ()


def test_drift_termination_follows_env_steps_and_is_stateless_on_resume():
    # 64 envs x 24 steps = 1536 env steps per iteration; the switch at 0.8 of 15360 is iteration 8
    cfg = TeacherConfig(
        iterations=1000,
        max_env_steps=15360,
        anchor_xy_termination=None,
        final_anchor_xy_termination=0.3,
        final_anchor_xy_start=0.8,
    )
    env = _env()
    assert DriftTerminationCurriculum(cfg, env).update(7, 1e9)["curriculum/drift_m"] == 0.0  # off before: None
    assert env.base_env.cfg.terminations.anchor_xy_threshold is None
    resumed = DriftTerminationCurriculum(cfg, env)  # a resumed run: a new curriculum at the saved iteration
    assert resumed.update(8, 0.0) == {"curriculum/drift_m": 0.3}
    assert env.base_env.cfg.terminations.anchor_xy_threshold == 0.3


def test_drift_termination_off_without_a_final_threshold_or_env():
    cfg = TeacherConfig(anchor_xy_termination=0.5)
    env = _env()
    assert DriftTerminationCurriculum(cfg, env).update(10**6, 1e9) == {}
    assert env.base_env.cfg.terminations.anchor_xy_threshold is None  # untouched
    cfg = TeacherConfig(final_anchor_xy_termination=0.25)
    assert DriftTerminationCurriculum(cfg, SimpleNamespace(base_env=None)).update(10**6, 1e9) == {}


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"final_anchor_xy_termination": 0.0}, "final_anchor_xy_termination must be > 0"),
        ({"final_anchor_xy_termination": 0.25, "final_anchor_xy_start": 1.5}, "final_anchor_xy_start must be in"),
        ({"final_anchor_xy_start": -0.1}, "final_anchor_xy_start must be in"),
        ({"final_anchor_xy_termination": (0.25, 0.15), "final_anchor_xy_start": 0.8}, "both be numbers or both"),
        ({"final_anchor_xy_termination": (0.25, 0.15), "final_anchor_xy_start": (0.8,)}, "same length"),
        ({"final_anchor_xy_termination": (0.25, 0.15), "final_anchor_xy_start": (0.9, 0.8)}, "must increase"),
        ({"final_anchor_xy_termination": (0.25, -1.0), "final_anchor_xy_start": (0.7, 0.8)}, "must be > 0"),
        ({"final_anchor_xy_termination": (0.25, 0.15), "final_anchor_xy_start": (0.7, 1.2)}, "must be in"),
        (
            {
                "final_anchor_xy_termination": 0.25,
                "collector": "multisync",
                "num_workers": 2,
                "easy_fraction": 0.0,
                "dr_start": 0.0,
            },
            "needs collector='single'",
        ),
    ],
)
def test_drift_termination_config_is_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TeacherConfig(**kwargs)


def _ramp_cfg(**kwargs):
    values = dict(iterations=10, max_minutes=None, reset_noise=True, pushes=True, easy_fraction=0.2)
    return TeacherConfig(**{**values, "perturbation_full": 0.6, **kwargs})


def test_perturbation_ramp_scales_every_range_linearly_between_its_shares():
    from robodreamer.envs import G1TrackingConfig
    from robodreamer.envs.mdp.events import PushConfig, ResetNoiseConfig

    cfg = _ramp_cfg()
    env = SimpleNamespace(base_env=SimpleNamespace(cfg=G1TrackingConfig(num_envs=2)))
    events = env.base_env.cfg.events
    cur = PerturbationCurriculum(cfg, env)
    full = {"reset_noise": ResetNoiseConfig(), "push": PushConfig()}
    scales = []
    for it in range(10):  # progress it / 10: zero through the easy starts (0.2), full from 0.6
        stats = cur.update(it, 0.0)
        scales.append(stats["curriculum/perturbation"])
        for group, names in PERTURBATION_RANGES.items():
            for name in names:
                want = getattr(full[group], name) * scales[-1]
                assert getattr(getattr(events, group), name) == pytest.approx(want), (it, group, name)
    assert scales == pytest.approx([0, 0, 0, 0.25, 0.5, 0.75, 1, 1, 1, 1])
    assert events.reset_noise.joint_pos == pytest.approx(0.1) and events.push.lin_vel_xy == pytest.approx(0.5)
    resumed = PerturbationCurriculum(cfg, SimpleNamespace(base_env=SimpleNamespace(cfg=G1TrackingConfig(num_envs=2))))
    assert resumed.update(4, 0.0) == {"curriculum/perturbation": pytest.approx(0.5)}  # stateless on resume
    assert perturbation_scale(TeacherConfig(), 0.0) == 1.0  # no ramp: the configured ranges throughout
    assert PerturbationCurriculum(TeacherConfig(reset_noise=True), env).update(5, 0.0) == {}


def test_perturbation_ramp_reaches_the_env_resets():
    """At scale 0.5 the training env's resets perturb the joints by up to half of mjlab's 0.1 rad
    and not beyond, the root by up to half of its 5 cm."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.motion import MotionLibrary, builtin_clip

    env_cfg = G1TrackingConfig(num_envs=64, seed=3)
    env_cfg.sampling.mode = "start"
    env_cfg.events.reset_noise.enabled = True
    env = G1TrackingEnv(env_cfg, MotionLibrary(["arm_wave"]))
    try:
        cfg = _ramp_cfg()
        assert PerturbationCurriculum(cfg, env).update(4, 0.0) == {"curriculum/perturbation": pytest.approx(0.5)}
        env.reset()
        q, first = env.physics.qpos, builtin_clip("arm_wave").qpos()[0]
        dj = abs(q[:, 7:] - first[7:]).max()
        assert 0.045 < dj <= 0.05 + 1e-6, dj
        dxy = abs(q[:, :2] - first[:2]).max()
        assert 0.02 < dxy <= 0.025 + 1e-6, dxy
    finally:
        env.close()


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"perturbation_full": 0.2}, r"perturbation_full must be in \(easy_fraction, 1\]"),
        ({"perturbation_full": 1.5}, "perturbation_full must be in"),
        ({"reset_noise": False, "pushes": False}, "both are off"),
        ({"collector": "multisync", "num_workers": 2, "easy_fraction": 0.0, "dr_start": 0.0}, "needs collector"),
    ],
)
def test_perturbation_ramp_config_is_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _ramp_cfg(**kwargs)
