"""The teacher's drift-termination curriculum: the threshold it sets, exactly at its switch points."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from robodreamer.envs.mdp.terminations import TerminationConfig
from robodreamer.training.config import TeacherConfig, drift_stages
from robodreamer.training.curricula import DriftTerminationCurriculum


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
