"""Results files -> Markdown tables: the values rendered, the blocks rewritten, the repo's blocks current."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robodreamer.evaluation.results_tables import blocks, render_table, results_from_summary, update_markdown

ROOT = Path(__file__).resolve().parents[1]


def _row(success, mpkpe, drift=float("nan"), drift_n=0):
    return {
        "num_episodes": 32,
        "success_rate": success,
        "success_rate_ci": 0.05,
        "episode_length": 500.0,
        "mpkpe_mm": mpkpe,
        "mpkpe_mm_ci": 2.25,
        "r_mpkpe_mm": mpkpe / 2,
        "end_xy_error_m": drift,
        "end_xy_episodes": drift_n,
        "mpjpe": 1.0,
    }


def _summary():
    rows = {"clean": _row(1.0, 19.24, 0.123, 32), "mask": _row(0.5, 40.0)}
    return {
        "results": {p: rows for p in ("teacher", "student_masked", "student_unmasked", "pd_replay")},
        "config": {"teacher": {"seed": 1, "clip": "/somewhere/walk.npz"}},
        "teacher_training": {"iterations": 10, "env_steps": 15360, "update_precision": "bfloat16"},
        "student_masked_training": {"iterations": 5, "env_steps": 640},
        "wall_clock_s": {"teacher": 60.0, "student_masked": 30.0, "student_unmasked": 30.0, "total_this_call": 93.0},
        "verdict": {"label": "tracks"},
    }


def test_results_file_keeps_the_figures_and_provenance():
    res = results_from_summary(
        _summary(), commit="abc1234", date="2026-12-24", machine="2-core CPU", command="robodreamer main"
    )
    assert (res["seed"], res["clip"], res["wall_clock_min"], res["verdict"]) == (1, "walk.npz", 1.6, "tracks")
    assert res["stages"]["teacher"] == {
        "iterations": 10,
        "env_steps": 15360,
        "minutes": 1.0,
        "update_precision": "bfloat16",
    }
    assert res["stages"]["student_masked"]["update_precision"] == "float32"  # a summary without it: fp32
    assert set(res["results"]) == {"teacher", "student_masked", "student_unmasked"}  # no baselines
    assert res["results"]["teacher"]["mask"]["end_xy_error_m"] is None  # NaN -> null: the file stays valid JSON
    json.dumps(res, allow_nan=False)


def test_table_rows_hold_the_values():
    res = results_from_summary(
        _summary(), commit="abc1234", date="2026-12-24", machine="2-core CPU", command="robodreamer main"
    )
    table = render_table(res).splitlines()
    assert table[0] == "Commit `abc1234`, 2026-12-24, 2-core CPU, seed 1, 1.6 min: `robodreamer main`; verdict: tracks"
    assert table[4] == "| teacher | clean | 1.00 ± 0.05 | 19.2 ± 2.2 | 9.6 | 0.12 | 32 |"
    assert table[5] == "| teacher | mask | 0.50 ± 0.05 | 40.0 ± 2.2 | 20.0 | - | 32 |"
    assert len(table) == 4 + 6


def test_a_multi_clip_run_gets_a_row_per_clip_and_the_pooled_row():
    summary = _summary()
    summary["per_clip"] = {
        "walk": {p: {"clean": _row(0.75, 230.04), "mask": _row(0.25, 486.3)} for p in ("teacher", "student_masked")},
        "stand": {p: {"clean": _row(1.0, 22.2), "mask": _row(1.0, 22.4)} for p in ("teacher", "student_masked")},
    }
    res = results_from_summary(summary, commit="abc1234", date="2026-12-24", machine="2-core CPU", command="c")
    table = render_table({**res, "note": "per-clip rows by robodreamer evaluate"}).splitlines()
    assert table[0].endswith("verdict: tracks (per-clip rows by robodreamer evaluate)")
    # the teacher clean, both students under masking; a policy a clip lacks is a dash; the pooled row last
    assert table[2] == "| clip | teacher, clean | masked student, mask | unmasked student, mask |"
    assert table[4:] == [
        "| `walk` | 0.75 / 230.0 ± 2.2 | 0.25 / 486.3 ± 2.2 | – |",
        "| `stand` | 1.00 / 22.2 ± 2.2 | 1.00 / 22.4 ± 2.2 | – |",
        "| all clips | 1.00 / 19.2 ± 2.2 | 0.50 / 40.0 ± 2.2 | 0.50 / 40.0 ± 2.2 |",
    ]
    # a single-clip run has the policy-by-protocol table instead
    summary["per_clip"] = {"walk": summary["per_clip"]["walk"]}
    single = render_table(results_from_summary(summary, commit="abc1234", date="2026-12-24", machine="m", command="c"))
    assert "| clip |" not in single and "| teacher | clean | 1.00 ± 0.05 | 19.2 ± 2.2 |" in single


@pytest.mark.parametrize("commit,date", [("main", "2026-12-24"), ("abc1234", "24.12.2026")])
def test_provenance_is_checked(commit, date):
    with pytest.raises(ValueError, match="commit|date"):
        results_from_summary(_summary(), commit=commit, date=date, machine="m", command="c")


def test_update_markdown_rewrites_only_the_blocks(tmp_path):
    res = results_from_summary(_summary(), commit="abc1234", date="2026-12-24", machine="2-core CPU", command="c")
    (tmp_path / "run.json").write_text(json.dumps(res))
    text = "intro\n<!-- results: run -->\nstale table\n<!-- /results -->\noutro\n"
    new = update_markdown(text, tmp_path)
    assert new == "intro\n<!-- results: run -->\n" + render_table(res) + "<!-- /results -->\noutro\n"
    assert update_markdown(new, tmp_path) == new and blocks(new) == ["run"]
    with pytest.raises(FileNotFoundError, match="missing"):
        update_markdown("<!-- results: missing -->\n<!-- /results -->", tmp_path)


def test_the_repos_results_blocks_are_current():
    files = [
        p
        for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "recipes" / "README.md"]
        if p.is_file() and blocks(p.read_text())
    ]
    assert ROOT / "README.md" in files, "the README's headline tables are rendered from docs/results"
    for path in files:
        text = path.read_text()
        assert update_markdown(text, ROOT / "docs" / "results") == text, (
            f"{path.name} is out of date: robodreamer results render {path.relative_to(ROOT)}"
        )


def test_results_add_writes_the_file_with_its_note(tmp_path, capsys):
    from robodreamer.cli import main

    (tmp_path / "summary.json").write_text(json.dumps(_summary()))
    argv = ["results", "add", str(tmp_path / "summary.json"), "--name", "run", "--commit", "abc1234"]
    argv += ["--date", "2026-12-25", "--command", "robodreamer main", "--results-dir", str(tmp_path)]
    assert main([*argv, "--note", "two jobs side by side"]) == 0
    res = json.loads((tmp_path / "run.json").read_text())
    assert res["note"] == "two jobs side by side" and res["commit"] == "abc1234"
    assert render_table(res).splitlines()[0].endswith("verdict: tracks (two jobs side by side)")
    assert main(argv) == 0 and "note" not in json.loads((tmp_path / "run.json").read_text())
