"""docs/config.md is the render of the config dataclasses, and every field is documented."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from robodreamer.training import config
from robodreamer.training.config_reference import CLASSES, all_field_docs, field_docs, render

DOC = Path(__file__).resolve().parents[1] / "docs" / "config.md"


def test_docs_config_md_is_the_current_render():
    assert DOC.read_text() == render(), (
        "docs/config.md is out of date: python -m robodreamer.training.config_reference > docs/config.md"
    )


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_field_is_documented(cls):
    docs = all_field_docs(cls)
    assert set(docs) == {f.name for f in dataclasses.fields(cls)}
    assert [name for name, text in docs.items() if len(text) < 8] == []


def test_field_docs_reads_the_string_under_each_field_only():
    @dataclasses.dataclass
    class Example:
        a: int = 1
        """first"""
        b: int = 2
        c: float = 0.5
        """m; third"""

    assert field_docs(Example) == {"a": "first", "c": "m; third"}


def test_class_defaults_are_the_cpu_preset():
    for kind, cls in (("teacher", config.TeacherConfig), ("student", config.StudentConfig)):
        assert config.PRESETS[kind]["cpu"] == {}
        assert dataclasses.asdict(config.preset(kind, "cpu")) == dataclasses.asdict(cls())


def test_paper_preset_has_the_papers_numbers():
    teacher, student = config.preset("teacher", "paper"), config.preset("student", "paper")
    assert (teacher.num_envs, teacher.steps_per_env, teacher.history, teacher.ppo.epochs, teacher.ppo.lr) == (
        4096,
        24,
        35,
        5,
        1e-3,
    )
    assert (teacher.ppo.entropy_coeff, teacher.ppo.desired_kl, teacher.max_minutes, teacher.d_model) == (
        0.01,
        0.01,
        None,
        None,
    )
    assert (student.num_envs, student.history, student.epochs, student.mask_prob, student.mask_len) == (
        4096,
        35,
        5,
        0.5,
        5,
    )
