"""robodreamer.training.curves and `robodreamer curves`: bin means by hand."""

from __future__ import annotations

import json

import pytest

from robodreamer.cli import main
from robodreamer.training.curves import binned_means, curves_table, load_curve


def _write_run(folder, n_rows, eval_every=0, torn=False):
    folder.mkdir(parents=True)
    lines = []
    for i in range(1, n_rows + 1):  # 100 env steps per iteration, episode length = iteration number
        row = {"step": i, "env_steps": 100 * i, "episode_length": float(i), "metrics/mpkpe": 0.1}
        if eval_every and i % eval_every == 0:
            row["eval/success_rate"] = i / n_rows
        lines.append(json.dumps(row))
    text = "\n".join(lines) + "\n" + ('{"step": 99, "env_st' if torn else "")
    (folder / "metrics.jsonl").write_text(text)
    return folder


def test_bin_means_by_hand_and_the_table_of_two_runs(tmp_path, capsys):
    control = load_curve(_write_run(tmp_path / "control", 10, eval_every=5, torn=True))
    short = load_curve(_write_run(tmp_path / "short", 4))
    assert len(control) == 10  # the torn last line is skipped
    # env steps 100..500 -> bin 0 (mean of 1..5 = 3), 600..1000 -> bin 1 (mean of 6..10 = 8)
    assert binned_means(control, "episode_length", 500) == {0: 3.0, 1: 8.0}
    assert binned_means(control, "eval/success_rate", 500) == {0: 0.5, 1: 1.0}
    assert binned_means(short, "episode_length", 500) == {0: 2.5}
    table = curves_table({"control": control, "short": short}, ("episode_length", "eval/success_rate"), 500)
    lines = table.splitlines()
    assert lines[2] == "| env steps | control | short |"
    assert lines[4] == "| 500 | 3 / 0.5 | 2.5 / - |"
    assert lines[5] == "| 1000 | 8 / 1 | - / - |"
    assert main(["curves", str(tmp_path / "control"), str(tmp_path / "short"), "--bin", "500"]) == 0
    assert "| 500 | 3 / 0.1 / 0.5 | 2.5 / 0.1 / - |" in capsys.readouterr().out.splitlines()


def test_bad_runs_and_columns_are_one_line_errors(tmp_path, capsys):
    run = _write_run(tmp_path / "a", 3)
    with pytest.raises(ValueError, match="no run logged the column\\(s\\) \\['eval/nothing'\\]; columns there are"):
        curves_table({"a": load_curve(run)}, ("eval/nothing",))
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "metrics.jsonl").write_text('{"step": 1, "reward": 0.5}\n')
    with pytest.raises(ValueError, match="no rows with an env_steps count"):
        load_curve(tmp_path / "b")
    with pytest.raises(FileNotFoundError, match="no training log at"):
        load_curve(tmp_path / "missing")
    with pytest.raises(ValueError, match="bin_env_steps must be > 0"):
        binned_means(load_curve(run), "episode_length", 0)
    assert main(["curves", str(run), str(run)]) == 2
    assert "the runs' names repeat" in capsys.readouterr().err
