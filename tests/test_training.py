"""Training loops: checkpoints, resume, config errors, and end-to-end smoke runs (CI-sized)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import apply_overrides, preset


def test_checkpoint_roundtrip_restores_modules_optimizer_and_rng(tmp_path):
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    cfg = preset("teacher", "smoke")
    path = save_checkpoint(
        tmp_path / "c.pt", modules={"net": net}, optimizer=opt, config=cfg, step=7, extra={"env_steps": 3}
    )
    expected_draw = torch.rand(3)
    net2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    payload = load_checkpoint(path, modules={"net": net2}, optimizer=opt2)
    assert payload["step"] == 7 and payload["extra"]["env_steps"] == 3 and payload["config"]["history"] == 8
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)
    assert torch.equal(opt.state_dict()["state"][0]["exp_avg"], opt2.state_dict()["state"][0]["exp_avg"])
    assert torch.equal(torch.rand(3), expected_draw)  # RNG restored to the saved state
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_config_presets_and_overrides_validate():
    cfg = preset("teacher", "paper")
    assert cfg.num_envs == 4096 and cfg.steps_per_env == 24 and cfg.ppo.epochs == 5
    cfg = apply_overrides(preset("teacher", "cpu"), ["ppo.lr=3e-4", "backbone='gru'"])
    assert cfg.ppo.lr == 3e-4 and cfg.backbone == "gru"
    with pytest.raises(ValueError, match="unknown config field"):
        apply_overrides(preset("student", "cpu"), ["nope=1"])
    with pytest.raises(ValueError, match="mask_len"):
        preset("student", "cpu", mask_len=99)
    with pytest.raises(ValueError, match="backbone"):
        preset("teacher", "cpu", backbone="rnn")
    with pytest.raises(ValueError, match="preset"):
        preset("teacher", "huge")
    assert preset("student", "cpu").minibatches == 16
    with pytest.raises(
        ValueError, match=r"minibatches=16 is more than the 8 samples of an iteration \(num_envs=4 x steps_per_env=2\)"
    ):
        preset("student", "cpu", num_envs=4, steps_per_env=2)
    with pytest.raises(ValueError, match=r"ppo.minibatches=4 is more than the 2 samples"):
        preset("teacher", "cpu", num_envs=1, steps_per_env=2)
    # multiasync trains on one worker's batch: 4 envs x 2 steps across 2 workers is 4 samples per iteration
    async_sizes = dict(num_envs=4, steps_per_env=2, collector="multiasync", num_workers=2, easy_fraction=0.0)
    with pytest.raises(ValueError, match=r"ppo.minibatches=8 is more than the 4 samples .*one worker's share"):
        preset("teacher", "cpu", **async_sizes, dr_start=0.0, ppo={"minibatches": 8})
    assert preset("teacher", "cpu", **async_sizes, dr_start=0.0, ppo={"minibatches": 4}).ppo.minibatches == 4
    with pytest.raises(ValueError, match="epochs and minibatches must be >= 1"):
        preset("student", "cpu", epochs=0)


@pytest.mark.slow
def test_teacher_resume_continues_and_student_and_main_job_run(tmp_path, monkeypatch):
    from robodreamer.evaluation.protocols import EvalConfig
    from robodreamer.training.pipeline import run_main_job
    from robodreamer.training.teacher import train_teacher

    run = tmp_path / "teacher"
    cfg = preset("teacher", "smoke", iterations=1)
    s1 = train_teacher(cfg, run)
    assert s1["iterations"] == 1
    first = torch.load(run / "latest.pt", weights_only=True)
    cfg2 = preset("teacher", "smoke", iterations=2)
    s2 = train_teacher(cfg2, run, resume=True)
    assert s2["iterations"] == 2 and s2["env_steps"] == 2 * cfg.num_envs * cfg.steps_per_env
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    second = torch.load(run / "latest.pt", weights_only=True)
    changed = [
        not torch.equal(first["modules"]["policy"][k], second["modules"]["policy"][k])
        for k in first["modules"]["policy"]
    ]
    assert any(changed)  # the resumed run trained further
    # ... from the saved state, not from a re-initialisation (which would count one batch and one
    # iteration's Adam steps): the normalisers and Adam's step counts went on from the checkpoint's.
    # The exact state at the resume point is compared in tests/test_resume_exact.py.
    frames = cfg.num_envs * cfg.steps_per_env
    assert int(first["modules"]["policy"]["obs_norm.count"]) == frames
    assert int(second["modules"]["policy"]["obs_norm.count"]) == 2 * frames
    per_iteration = cfg.ppo.epochs * cfg.ppo.minibatches
    assert {int(s["step"]) for s in first["optimizer"]["state"].values()} == {per_iteration}
    assert {int(s["step"]) for s in second["optimizer"]["state"].values()} == {2 * per_iteration}

    # killed between phases: the teacher finished, the first student had not started
    import robodreamer.training.pipeline as pipeline

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    main = tmp_path / "main"
    monkeypatch.setattr(pipeline, "distill_student", killed)
    with pytest.raises(KeyboardInterrupt):
        run_main_job(
            main,
            preset("teacher", "smoke"),
            preset("student", "smoke"),
            EvalConfig(num_envs=2, episode_s=0.4, mask_len=3),
            parallel_students=False,
        )
    monkeypatch.undo()
    teacher_bytes, teacher_log = (
        (main / "teacher" / "teacher.pt").read_bytes(),
        (main / "teacher" / "metrics.jsonl").read_text(),
    )
    assert json.loads((main / "summary.json").read_text())["teacher_training"]["iterations"] == 2
    summary = run_main_job(
        main,
        preset("teacher", "smoke"),
        preset("student", "smoke"),
        EvalConfig(num_envs=2, episode_s=0.4, mask_len=3),
        resume=True,
        parallel_students=True,
    )
    # the resumed job kept the finished teacher (not retrained) and its phase summary
    assert (main / "teacher" / "teacher.pt").read_bytes() == teacher_bytes
    assert (main / "teacher" / "metrics.jsonl").read_text() == teacher_log
    assert summary["teacher_training"]["iterations"] == 2 and summary["student_masked_training"]["iterations"] == 2
    for name in ("untrained", "pd_replay", "teacher", "student_masked", "student_unmasked"):
        assert set(summary[name]) == {"clean", "mask", "field", "field+mask"}
        for protocol in summary[name]:
            r = summary[name][protocol]
            assert set(r) >= {"success_rate", "episode_length", "mpkpe_mm", "mpjpe", "vel", "yaw_vel"}
            assert 0 < r["episode_length"] <= 20
    assert set(summary["wall_clock_s"]) >= {"teacher", "student_masked", "student_unmasked", "evaluation"}
    assert (main / "report.md").is_file() and (main / "summary.json").is_file()
    assert (
        "Episodes per row: 2. Rows: a protocol alone (`clean`, `mask`, ...) starts on the clip's first frame"
        in (main / "report.md").read_text()
    )
    saved = json.loads((main / "summary.json").read_text())
    assert saved["teacher"]["clean"]["mpkpe_mm"] == summary["teacher"]["clean"]["mpkpe_mm"]


@pytest.mark.slow
def test_students_side_by_side_equal_the_students_one_after_the_other(tmp_path):
    """The main job's parallel students (one process each) train exactly the students that
    distill_student trains in this process with the same threads; a failing one is named."""
    from robodreamer.training.pipeline import distill_in_parallel
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    train_teacher(preset("teacher", "smoke", iterations=1), tmp_path / "teacher")
    teacher = tmp_path / "teacher" / "teacher.pt"
    students = {
        "masked": preset("student", "smoke", num_threads=1),
        "unmasked": preset("student", "smoke", num_threads=1, masking=False),
    }
    out = distill_in_parallel(students, teacher, tmp_path / "parallel", threads=1)
    assert set(out) == {"masked", "unmasked"}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name, cfg in students.items():
            summary, wall = out[name]
            serial = distill_student(cfg, teacher, tmp_path / "serial" / name)
            assert (
                (summary["iterations"], summary["env_steps"])
                == (serial["iterations"], serial["env_steps"])
                == (cfg.iterations, cfg.iterations * cfg.num_envs * cfg.steps_per_env)
            )
            assert wall >= summary["wall_clock_s"] > 0
            rows = [
                [
                    json.loads(x)["loss_distill"]
                    for x in (tmp_path / run / name / "metrics.jsonl").read_text().splitlines()
                ]
                for run in ("parallel", "serial")
            ]
            assert rows[0] == rows[1] and len(rows[0]) == cfg.iterations
            side = torch.load(tmp_path / "parallel" / name / "student.pt", weights_only=True)["modules"]["policy"]
            one = torch.load(tmp_path / "serial" / name / "student.pt", weights_only=True)["modules"]["policy"]
            assert side.keys() == one.keys() and all(torch.equal(side[k], one[k]) for k in side)
    finally:
        torch.set_num_threads(threads)
    assert not (tmp_path / "parallel" / "masked" / "worker_result.json").exists()  # the hand-over files are removed
    with pytest.raises(RuntimeError, match=r"failed in its worker process: masked \(exit code 1\)"):
        distill_in_parallel({"masked": students["masked"]}, tmp_path / "missing.pt", tmp_path / "failed", threads=1)


def test_stage_configs_select_the_physics_backend():
    from robodreamer.training.config import StudentConfig, TeacherConfig
    from robodreamer.training.stage import make_env_config

    with pytest.raises(ValueError, match="physics_backend"):
        TeacherConfig(physics_backend="bullet")
    env_cfg = make_env_config(StudentConfig(physics_backend="warp", warp_device="cuda:1"), 8, 0)
    assert (env_cfg.physics_backend, env_cfg.warp_device) == ("warp", "cuda:1")
    assert make_env_config(TeacherConfig(), 8, 0).physics_backend == "mujoco"
    assert make_env_config(StudentConfig(random_first_time_out=True), 8, 0).terminations.random_first_time_out
    assert not make_env_config(
        StudentConfig(random_first_time_out=True), 8, 0, evaluation=True
    ).terminations.random_first_time_out
    assert not make_env_config(TeacherConfig(), 8, 0).terminations.random_first_time_out  # off by default
    # the drift termination is training-only: evaluation keeps the task's height-only check
    assert make_env_config(TeacherConfig(anchor_xy_termination=0.5), 8, 0).terminations.anchor_xy_threshold == 0.5
    assert (
        make_env_config(
            TeacherConfig(anchor_xy_termination=0.5), 8, 0, evaluation=True
        ).terminations.anchor_xy_threshold
        is None
    )
    assert make_env_config(TeacherConfig(), 8, 0).terminations.anchor_xy_threshold is None  # off by default
    with pytest.raises(ValueError, match="anchor_xy_termination must be > 0"):
        StudentConfig(anchor_xy_termination=-1.0)
    delayed = make_env_config(StudentConfig(action_delay_substeps=(4, 6)), 8, 0).events.action_delay
    assert (delayed.min_substeps, delayed.max_substeps) == (4, 6)
    with pytest.raises(ValueError, match="min_substeps"):
        make_env_config(StudentConfig(action_delay_substeps=(6, 4)), 8, 0)


# --------------------------------------------------------------------------------------
# main-job report: verdict, masking sentence, learning curves (no training: a fake run_dir)
# --------------------------------------------------------------------------------------
def _result(success, length, mpkpe, ci=None):
    r = {
        "success_rate": success,
        "episode_length": length,
        "mpkpe_mm": mpkpe,
        "mpjpe": 10.0,
        "vel": 0.1,
        "yaw_vel": 0.2,
    }
    if ci is not None:
        r["mpkpe_mm_ci"] = ci
    return r


def fake_summary(teacher_success, teacher_length=500.0, masked_mpkpe=60.0, unmasked_mpkpe=80.0, teacher_mpkpe=45.0):
    results = {
        "teacher": {
            "clean": _result(teacher_success, teacher_length, teacher_mpkpe),
            "mask": _result(teacher_success, teacher_length, teacher_mpkpe + 5.0),
        },
        "student_masked": {"clean": _result(0.8, 450.0, 55.0), "mask": _result(0.75, 430.0, masked_mpkpe, ci=4.2)},
        "student_unmasked": {"clean": _result(0.85, 460.0, 52.0), "mask": _result(0.6, 400.0, unmasked_mpkpe, ci=5.1)},
    }
    return {
        "config": {"teacher": {"clip": "arm_wave"}, "eval": {"episode_s": 10.0}},
        "results": results,
        "wall_clock_s": {"teacher": 100.0, "evaluation": 10.0},
        "env_steps_per_s": {"teacher": 2000.0, "student_masked": None, "student_unmasked": 1500.0},
        "env_benchmark_steps_per_s": 5000.0,
    }


def write_metrics(path, rows, torn_tail=None):
    path.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r) + "\n" for r in rows)
    (path / "metrics.jsonl").write_text(text + (torn_tail or ""))


def teacher_rows(n=4, with_eval=True):
    rows = []
    for i in range(1, n + 1):
        row = {
            "step": i,
            "env_steps": 250_000 * i,
            "episode_length": 10.0 * i,
            "reward": 0.1 * i,
            "metrics/mpkpe": 0.2 / i,
            "lr": 1e-3 / i,
            "kl": 0.01 * i,
        }
        if with_eval and i % 2 == 0:
            row["eval/success_rate"] = 0.25 * i
        rows.append(row)
    rows[0]["kl"] = float("nan")  # json writes NaN; it must be skipped, not crash the log axis
    return rows


def test_report_warns_when_the_teacher_did_not_learn(tmp_path):
    from robodreamer.training.pipeline import TEACHER_SUCCESS_THRESHOLD, write_report

    assert TEACHER_SUCCESS_THRESHOLD == 0.5
    summary = fake_summary(teacher_success=0.0, teacher_length=37.5)
    write_report(tmp_path, summary, plots=False)
    report = (tmp_path / "report.md").read_text()
    assert summary["verdict"] == {
        "label": "falls",
        "teacher_tracks": False,
        "teacher_clean_success": 0.0,
        "threshold": 0.5,
        "teacher_clean_mpkpe_mm": 45.0,
        "mpkpe_threshold_mm": 100.0,
        "teacher_end_xy_error_m": None,
        "drift_threshold_m": 0.3,
    }
    lines = report.splitlines()
    warning = next(line for line in lines if line.startswith("WARNING: the teacher falls"))
    assert lines.index(warning) < lines.index(
        next(line for line in lines if line.startswith("| policy"))
    )  # near the top
    assert "0.00" in warning and "0.50" in warning and "37.5 of 500 steps" in warning
    assert "inherit a falling teacher" in warning and "The teacher tracks" not in report
    # just below the threshold is still a failure; at the threshold it tracks
    summary = fake_summary(teacher_success=0.49)
    write_report(tmp_path, summary, plots=False)
    assert summary["verdict"]["teacher_tracks"] is False and "teacher falls" in (tmp_path / "report.md").read_text()
    summary = fake_summary(teacher_success=0.5)
    write_report(tmp_path, summary, plots=False)
    assert summary["verdict"]["teacher_tracks"] is True


def test_report_says_the_teacher_tracks(tmp_path):
    from robodreamer.training.pipeline import verdict_line, write_report

    summary = fake_summary(teacher_success=0.95)
    write_report(tmp_path, summary, plots=False)
    report = (tmp_path / "report.md").read_text()
    assert "The teacher tracks: clean success 0.95, E_mpkpe 45.0 mm." in report
    assert "WARNING" not in report and "falls" not in report
    assert summary["verdict"] == {
        "label": "tracks",
        "teacher_tracks": True,
        "teacher_clean_success": 0.95,
        "threshold": 0.5,
        "teacher_clean_mpkpe_mm": 45.0,
        "mpkpe_threshold_mm": 100.0,
        "teacher_end_xy_error_m": None,
        "drift_threshold_m": 0.3,
    }
    assert verdict_line(summary) == "The teacher tracks: clean success 0.95, E_mpkpe 45.0 mm."
    # the table is still there, with the values
    assert "| teacher | clean | 0.95 | 500.0 | 45.0 |" in report


def test_report_warns_when_the_teacher_survives_but_drifts(tmp_path):
    """A teacher that survives every episode far from the reference (a walk clip's teacher
    standing still at 1.3 m) is not tracking: the verdict reads E_mpkpe as well."""
    from robodreamer.training.pipeline import TEACHER_MPKPE_THRESHOLD_MM, write_report

    assert TEACHER_MPKPE_THRESHOLD_MM == 100.0
    summary = fake_summary(teacher_success=1.0, teacher_mpkpe=1300.0)
    write_report(tmp_path, summary, plots=False)
    report = (tmp_path / "report.md").read_text()
    assert summary["verdict"]["teacher_tracks"] is False
    warning = next(line for line in report.splitlines() if line.startswith("WARNING: the teacher survives but drifts"))
    assert "1.00" in warning and "1300.0 mm" in warning and "threshold 100 mm" in warning
    assert "The teacher tracks" not in report and "teacher falls" not in report
    # at the threshold it tracks; just above, it does not
    summary = fake_summary(teacher_success=1.0, teacher_mpkpe=100.0)
    write_report(tmp_path, summary, plots=False)
    assert summary["verdict"]["teacher_tracks"] is True
    summary = fake_summary(teacher_success=1.0, teacher_mpkpe=100.5)
    write_report(tmp_path, summary, plots=False)
    assert summary["verdict"]["teacher_tracks"] is False
    # a falling teacher keeps the falling warning, whatever its error
    summary = fake_summary(teacher_success=0.2, teacher_mpkpe=1300.0)
    write_report(tmp_path, summary, plots=False)
    assert "WARNING: the teacher falls" in (tmp_path / "report.md").read_text()
    assert summary["verdict"]["label"] == "falls"


def test_verdict_reads_the_torsos_drift_at_the_clips_end(tmp_path):
    """Success and E_mpkpe within their thresholds, but the torso ends the clip more than
    TEACHER_END_DRIFT_THRESHOLD_M off the reference: "survives but drifts"; at it: "tracks"."""
    from robodreamer.training.pipeline import TEACHER_END_DRIFT_THRESHOLD_M, VERDICTS, verdict_line

    assert TEACHER_END_DRIFT_THRESHOLD_M == 0.3 and VERDICTS == ("falls", "survives but drifts", "tracks")
    summary = fake_summary(teacher_success=0.97, teacher_mpkpe=60.0)
    summary["results"]["teacher"]["clean"]["end_xy_error_m"] = 0.31
    line = verdict_line(summary)
    assert summary["verdict"]["label"] == "survives but drifts" and summary["verdict"]["teacher_end_xy_error_m"] == 0.31
    assert (
        line.startswith("WARNING: the teacher survives but drifts")
        and "torso 0.31 m off the reference at the clip's end" in line
    )
    summary["results"]["teacher"]["clean"]["end_xy_error_m"] = 0.3
    assert verdict_line(summary) == (
        "The teacher tracks: clean success 0.97, E_mpkpe 60.0 mm, torso 0.30 m off the reference at the clip's end."
    )
    summary["results"]["teacher"]["clean"]["end_xy_error_m"] = float("nan")  # no episode got to the end
    assert verdict_line(summary) == "The teacher tracks: clean success 0.97, E_mpkpe 60.0 mm."


def test_report_masking_sentence_direction_ci_and_success(tmp_path):
    from robodreamer.training.pipeline import masking_sentence, write_report

    # masked student worse under mask: 85 vs 80 mm is 6.2 % higher
    summary = fake_summary(teacher_success=0.95, masked_mpkpe=85.0, unmasked_mpkpe=80.0)
    write_report(tmp_path, summary, plots=False)
    report = (tmp_path / "report.md").read_text()
    sentence = next(line for line in report.splitlines() if line.startswith("Under test-time masking"))
    assert "6.2 % higher" in sentence and "lower" not in sentence and "reduction" not in sentence
    assert "85.0 ± 4.2 mm" in sentence and "80.0 ± 5.1 mm" in sentence
    assert "masked student 0.75" in sentence and "unmasked student 0.60" in sentence
    # masked student better: 60 vs 80 mm is 25.0 % lower
    summary = fake_summary(teacher_success=0.95, masked_mpkpe=60.0, unmasked_mpkpe=80.0)
    write_report(tmp_path, summary, plots=False)
    sentence = next(
        line for line in (tmp_path / "report.md").read_text().splitlines() if line.startswith("Under test-time masking")
    )
    assert "25.0 % lower" in sentence and "higher" not in sentence
    # without per-episode values: no CI, no crash
    no_ci = masking_sentence(_result(0.5, 300.0, 70.0), _result(0.4, 250.0, 70.0))
    assert "±" not in no_ci and "70.0 mm" in no_ci and "the same with and without" in no_ci
    assert "masked student 0.50, unmasked student 0.40" in no_ci


def test_plot_curves_writes_a_png_and_survives_a_torn_line(tmp_path, monkeypatch):
    from robodreamer.training import pipeline
    from robodreamer.training.pipeline import _millions, _plot_curves, _read_metrics, write_report

    assert [_millions(x) for x in (0, 500_000, 1_000_000, 2_500_000, 12_000_000)] == ["0", "0.5M", "1M", "2.5M", "12M"]
    write_metrics(tmp_path / "teacher", teacher_rows(), torn_tail='{"step": 5, "env_steps": 1250000, "rew')
    student = [
        {"step": i, "env_steps": 100_000 * i, "episode_length": 20.0 * i, "reward": 0.2, "metrics/mpkpe": 0.1}
        for i in (1, 2, 3)
    ]
    write_metrics(tmp_path / "student_masked", student, torn_tail="\n   \n")
    rows = _read_metrics(tmp_path / "teacher" / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # the torn last line is skipped
    plotted = _plot_curves(tmp_path)
    png = (tmp_path / "learning_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    assert plotted == {
        "episode length (steps)": ["teacher", "student_masked"],
        "reward per step": ["teacher", "student_masked"],
        "E_mpkpe (mm)": ["teacher", "student_masked"],
        "learning rate": ["teacher"],
        "KL (collecting || updated)": ["teacher"],
        "teacher eval success rate": ["teacher"],
    }
    # write_report links the picture when plotting works, and keeps the report when it fails
    calls = []
    monkeypatch.setattr(pipeline, "_plot_curves", lambda run_dir: calls.append(run_dir))
    write_report(tmp_path, fake_summary(teacher_success=0.95))
    report = (tmp_path / "report.md").read_text()
    assert calls == [tmp_path] and "![learning curves](learning_curves.png)" in report and "not plotted" not in report

    def broken(run_dir):
        raise RuntimeError("no display")

    monkeypatch.setattr(pipeline, "_plot_curves", broken)
    write_report(tmp_path, fake_summary(teacher_success=0.95))
    report = (tmp_path / "report.md").read_text()
    assert "(learning curves not plotted: no display)" in report and "![learning curves]" not in report
    assert "The teacher tracks" in report


def test_plot_curves_without_periodic_evaluation(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from robodreamer.training.pipeline import _plot_curves

    write_metrics(tmp_path / "teacher", teacher_rows(with_eval=False))
    seen = {}
    real_savefig = plt.Figure.savefig

    def spy(fig, *args, **kw):  # look at the figure as it is saved
        for ax in fig.axes:
            seen[ax.get_title()] = ax
        return real_savefig(fig, *args, **kw)

    plt.Figure.savefig = spy
    try:
        plotted = _plot_curves(tmp_path)
    finally:
        plt.Figure.savefig = real_savefig
    assert plotted["teacher eval success rate"] == [] and plotted["learning rate"] == ["teacher"]
    eval_ax = seen["teacher eval success rate"]
    assert [t.get_text() for t in eval_ax.texts] == ["no periodic evaluation"]
    assert seen["learning rate"].get_yscale() == "log" and seen["KL (collecting || updated)"].get_yscale() == "log"
    assert all(ax.get_xlabel() == "env steps (M)" for ax in seen.values()) and len(seen) == 6
    # E_mpkpe in mm: metres x 1000 (0.2 m at the first row); KL's NaN row is dropped
    (line,) = seen["E_mpkpe (mm)"].get_lines()
    assert list(line.get_xdata()) == [250_000, 500_000, 750_000, 1_000_000]
    assert list(line.get_ydata()) == pytest.approx([200.0, 100.0, 200.0 / 3, 50.0])
    (kl_line,) = seen["KL (collecting || updated)"].get_lines()
    assert list(kl_line.get_xdata()) == [500_000, 750_000, 1_000_000]
    assert list(kl_line.get_ydata()) == pytest.approx([0.02, 0.03, 0.04])
    # the log panels' legends state the last value (a log axis rarely has a tick there)
    assert kl_line.get_label() == "teacher (last 0.04)"
    assert seen["E_mpkpe (mm)"].get_lines()[0].get_label() == "teacher"
    assert (tmp_path / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_stage_config_task_options_reach_the_training_env_but_not_evaluation():
    from robodreamer.training.stage import make_env_config

    cfg = preset(
        "teacher",
        "cpu",
        reset_noise=False,
        end_effector_termination=False,
        start_sampling="uniform",
        first_frame_prob=0.25,
    )
    env_cfg = make_env_config(cfg, 4, 0)
    assert not env_cfg.events.reset_noise.enabled and not env_cfg.terminations.end_effector
    assert env_cfg.sampling.mode == "uniform" and env_cfg.sampling.first_frame_prob == 0.25
    default = make_env_config(preset("teacher", "paper"), 4, 0)
    assert (
        default.events.reset_noise.enabled and default.terminations.end_effector and default.sampling.mode == "adaptive"
    )
    ev = make_env_config(cfg, 4, 0, evaluation=True)  # evaluation keeps frame-0 starts and every termination
    assert ev.sampling.mode == "start" and ev.terminations.end_effector and not ev.events.reset_noise.enabled
    assert ev.sampling.first_frame_prob == 0.0
    with pytest.raises(ValueError, match="first_frame_prob"):
        preset("teacher", "cpu", first_frame_prob=-0.1)
    with pytest.raises(ValueError, match="start_sampling"):
        preset("teacher", "cpu", start_sampling="random")
    with pytest.raises(ValueError, match="kl_adapt"):
        preset("teacher", "cpu", ppo={"kl_adapt": "epoch"})
    with pytest.raises(ValueError, match="easy_fraction"):
        preset("teacher", "cpu", easy_fraction=1.5)
    with pytest.raises(ValueError, match="collector='single'"):
        preset("teacher", "cpu", easy_fraction=0.5, collector="multisync", num_workers=2)
    with pytest.raises(ValueError, match="d_model"):
        preset("teacher", "cpu", d_model=2)


def test_easy_start_curriculum_switches_the_env_at_the_stated_progress():
    from types import SimpleNamespace

    from robodreamer.envs import G1TrackingConfig
    from robodreamer.training.curricula import EasyStartCurriculum

    env_cfg = G1TrackingConfig(num_envs=2)
    env = SimpleNamespace(base_env=SimpleNamespace(cfg=env_cfg))
    cfg = preset("teacher", "cpu", iterations=100, max_minutes=10.0, easy_fraction=0.6, reset_noise=True)
    cur = EasyStartCurriculum(cfg, env)
    assert cur.update(0, 0.0) == {"curriculum/easy": 1.0}
    assert not env_cfg.events.reset_noise.enabled and not env_cfg.terminations.end_effector
    assert cur.update(59, 100.0) == {"curriculum/easy": 1.0}  # 59 % of the iterations, 17 % of the minutes
    assert cur.update(60, 100.0) == {"curriculum/easy": 0.0}  # 60 % of the iterations
    assert env_cfg.events.reset_noise.enabled and env_cfg.terminations.end_effector
    # the wall-clock budget counts too: 6 of 10 minutes at iteration 10
    cur2 = EasyStartCurriculum(cfg, SimpleNamespace(base_env=SimpleNamespace(cfg=G1TrackingConfig(num_envs=2))))
    assert cur2.update(10, 359.0)["curriculum/easy"] == 1.0 and cur2.update(10, 360.0)["curriculum/easy"] == 0.0
    # after the easy phase the env runs the configured task (here: still no reset noise)
    cfg3 = preset("teacher", "cpu", iterations=10, max_minutes=None, easy_fraction=0.5, reset_noise=False)
    env3 = SimpleNamespace(base_env=SimpleNamespace(cfg=G1TrackingConfig(num_envs=2)))
    cur3 = EasyStartCurriculum(cfg3, env3)
    cur3.update(0, 0.0), cur3.update(5, 0.0)
    assert not env3.base_env.cfg.events.reset_noise.enabled and env3.base_env.cfg.terminations.end_effector
    assert EasyStartCurriculum(preset("teacher", "cpu", easy_fraction=0.0), env).update(0, 0.0) == {}


def test_randomization_curriculum_switches_the_worlds():
    """Nominal worlds before ``dr_start``, then every env gets drawn friction / COM / encoder
    bias (the models the physics steps change, not only a flag); no switch without DR."""
    import numpy as np

    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.training.curricula import RandomizationCurriculum

    env = G1TrackingEnv(G1TrackingConfig(num_envs=3, num_threads=1), "stand")
    physics = env.physics
    assert physics.params is not None  # the env starts randomised (DR on by default)
    cfg = preset("teacher", "cpu", iterations=100, max_minutes=None, dr_start=0.3)
    cur = RandomizationCurriculum(cfg, env)
    assert cur.update(0, 0.0) == {"curriculum/dr": 0.0}
    assert physics.params is None and all(m is physics.model for m in physics._models)
    assert float(env.encoder_bias.abs().max()) == 0.0
    assert cur.update(29, 0.0) == {"curriculum/dr": 0.0}
    assert cur.update(30, 0.0) == {"curriculum/dr": 1.0}
    friction = np.array([m.geom_friction[physics._foot_geoms[0], 0] for m in physics._models])
    nominal = physics.model.geom_friction[physics._foot_geoms[0], 0]
    assert np.all((friction >= 0.3) & (friction <= 1.2)) and not np.allclose(friction, nominal)
    com = np.array([m.body_ipos[physics._torso_body] for m in physics._models]) - physics._base_ipos
    assert np.all(np.abs(com[:, 0]) <= 0.025 + 1e-12) and np.abs(com).max() > 0
    assert 0 < float(env.encoder_bias.abs().max()) <= 0.01
    td = env.rollout(3, break_when_any_done=False)  # the switched worlds step
    assert torch.isfinite(td["next", "reward"]).all()
    env.close()
    assert RandomizationCurriculum(preset("teacher", "cpu", dr_start=0.0), env).update(0, 0.0) == {}
    # 1 is static (apply_static_curricula builds the nominal env): no switch even once the budget is spent
    assert RandomizationCurriculum(preset("teacher", "cpu", dr_start=1.0, iterations=10), env).update(10, 0.0) == {}
    no_dr = preset("teacher", "cpu", dr_start=0.5, domain_randomization=False)
    assert RandomizationCurriculum(no_dr, env).update(0, 0.0) == {}
    with pytest.raises(ValueError, match="dr_start"):
        preset("teacher", "cpu", dr_start=1.5)
    with pytest.raises(ValueError, match="dr_start"):
        preset("teacher", "cpu", dr_start=0.5, easy_fraction=0.0, collector="multisync", num_workers=2)


def test_static_curriculum_ends_build_the_worker_env():
    """easy_fraction=1 / dr_start=1 never switch, so they work with multi-process collectors:
    the env every worker builds has easy starts / the nominal model; 0 is the configured task."""
    from robodreamer.training.teacher import make_teacher_env_config

    multi = dict(collector="multisync", num_workers=2)
    cfg = preset("teacher", "cpu", easy_fraction=1.0, dr_start=1.0, **multi)
    env_cfg = make_teacher_env_config(cfg, 4, 0)
    assert not env_cfg.events.reset_noise.enabled and not env_cfg.terminations.end_effector
    assert not env_cfg.events.domain_randomization.enabled
    ev = make_teacher_env_config(cfg, 4, 0, evaluation=True)  # evaluation keeps its own starts and DR
    assert ev.events.domain_randomization.enabled and ev.terminations.end_effector
    cpu_task = make_teacher_env_config(preset("teacher", "cpu", easy_fraction=0.0, dr_start=0.0, **multi), 4, 0)
    assert not cpu_task.events.reset_noise.enabled and cpu_task.terminations.end_effector  # the CPU preset's task
    cfg0 = preset("teacher", "cpu", easy_fraction=0.0, dr_start=0.0, reset_noise=True, **multi)
    env_cfg0 = make_teacher_env_config(cfg0, 4, 0)
    assert env_cfg0.events.reset_noise.enabled and env_cfg0.terminations.end_effector
    assert env_cfg0.events.domain_randomization.enabled
    with pytest.raises(ValueError, match=r"easy_fraction 0 or 1: no switch"):
        preset("teacher", "cpu", **multi)  # the CPU preset switches to the end-effector termination at 75 %
    with pytest.raises(ValueError, match=r"dr_start=0: randomised from the start"):
        preset("teacher", "cpu", easy_fraction=0.0, **multi)  # and DR at 70 %


def test_teacher_optimizer_gives_the_critic_a_fixed_rate():
    from robodreamer.modules import make_critic, make_ppo_actor
    from robodreamer.objectives import TeacherLoss
    from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
    from robodreamer.training.teacher import make_teacher_optimizer

    cfg = preset("teacher", "smoke", d_model=16, ppo={"lr": 3e-4, "critic_lr": 1e-3})
    policy = make_teacher_policy(cfg)
    critic = make_critic(hidden=(8,))
    loss = TeacherLoss(make_ppo_actor(policy, in_keys=teacher_in_keys()), critic)
    optim, schedule = make_teacher_optimizer(loss, critic, cfg.ppo)
    actor_group, critic_group = optim.param_groups
    assert {id(p) for p in critic_group["params"]} == {id(p) for p in critic.parameters()}
    assert {id(p) for p in actor_group["params"]} == {id(p) for p in policy.parameters()}
    schedule.step(1.0)  # far above desired_kl: the actor's rate falls, the critic's stays
    assert actor_group["lr"] == pytest.approx(3e-4 / 1.5) and critic_group["lr"] == 1e-3
    cfg.ppo.critic_lr = None
    optim, schedule = make_teacher_optimizer(loss, critic, cfg.ppo)
    assert len(optim.param_groups) == 1
    schedule.step(1.0)
    assert optim.param_groups[0]["lr"] == pytest.approx(3e-4 / 1.5)


def test_make_adam_is_fused_on_cpu_and_steps_like_the_per_tensor_adam():
    from robodreamer.training.stage import make_adam

    torch.manual_seed(0)
    a, b = torch.nn.Linear(5, 3), torch.nn.Linear(5, 3)
    b.load_state_dict(a.state_dict())
    w0 = a.weight.detach().clone()
    fused = make_adam([{"params": a.parameters(), "lr": 1e-2}])
    loop = torch.optim.Adam(b.parameters(), lr=1e-2, foreach=False)
    assert fused.defaults["fused"] is True
    x = torch.randn(7, 5)
    for _ in range(3):
        for net, opt in ((a, fused), (b, loop)):
            opt.zero_grad()
            net(x).square().sum().backward()
            opt.step()
    assert not torch.allclose(a.weight, w0)  # it moved
    torch.testing.assert_close(a.weight, b.weight, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a.bias, b.bias, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_teacher_warmup_curriculum_and_periodic_evaluation_run(tmp_path):
    from robodreamer.training.policies import make_teacher_policy
    from robodreamer.training.teacher import train_teacher

    cfg = preset(
        "teacher",
        "smoke",
        iterations=3,
        d_model=16,
        easy_fraction=0.5,
        eval_every=2,
        eval_episodes=2,
        ppo={"normalizer_warmup": True, "critic_lr": 1e-3},
    )
    torch.manual_seed(cfg.seed)
    initial = make_teacher_policy(cfg).state_dict()
    cfg.iterations = 1
    train_teacher(cfg, tmp_path)
    after_warmup = torch.load(tmp_path / "latest.pt", weights_only=True)["modules"]["policy"]
    # the first batch only fed the normalisers: every parameter is still the initial one
    for name, value in initial.items():
        if name.startswith("obs_norm."):
            continue
        assert torch.equal(after_warmup[name], value), name
    assert int(after_warmup["obs_norm.count"]) == cfg.num_envs * cfg.steps_per_env
    cfg.iterations = 3
    train_teacher(cfg, tmp_path, resume=True)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert rows[0]["normalizer_warmup"] == 1.0 and "kl" not in rows[0] and "kl" in rows[1]
    # batch 1 at progress 0, batch 2 at 1/3 (< 0.5: still easy), batch 3 at 2/3
    assert [r["curriculum/easy"] for r in rows] == [1.0, 1.0, 0.0]
    assert "eval/success_rate" in rows[1] and "eval/success_rate" not in rows[2]
    assert 0.0 <= rows[1]["eval/success_rate"] <= 1.0 and rows[1]["eval/episode_length"] > 0
    assert 0.0 <= rows[1]["sampling/sampling_entropy"] <= 1.0 + 1e-6


def test_policy_average_is_the_exponential_average_of_the_iterates():
    from robodreamer.training.stage import PolicyAverage

    net = torch.nn.Linear(3, 2)
    net.register_buffer("stat", torch.zeros(2))
    with torch.no_grad():
        net.weight.fill_(1.0)
        net.bias.fill_(0.0)
    avg = PolicyAverage(net, decay=0.75)
    assert not any(q.requires_grad for q in avg.average.parameters())
    for value in (5.0, 9.0):
        with torch.no_grad():
            net.weight.fill_(value)
            net.stat.fill_(value)
        avg.update(net)
    # 0.75 * (0.75 * 1 + 0.25 * 5) + 0.25 * 9 = 3.75; buffers are the last iterate's
    assert torch.allclose(avg.average.weight, torch.full((2, 3), 3.75))
    assert torch.equal(avg.average.stat, torch.full((2,), 9.0))
    assert net.weight.requires_grad and net.weight.detach()[0, 0].item() == 9.0  # the policy itself is untouched
    avg.reset(net)
    assert torch.equal(avg.average.weight, net.weight)
    with pytest.raises(ValueError, match="decay must be in"):
        PolicyAverage(net, decay=1.0)
    for kind in ("teacher", "student"):
        with pytest.raises(ValueError, match="policy_average must be in"):
            preset(kind, "smoke", policy_average=1.0)


def test_teacher_with_policy_average_deploys_the_average_and_resumes_it(tmp_path):
    from robodreamer.training.teacher import train_teacher

    cfg = preset("teacher", "smoke", iterations=2, d_model=16, policy_average=0.5)
    train_teacher(cfg, tmp_path)
    latest = torch.load(tmp_path / "latest.pt", weights_only=True)["modules"]
    deployed = torch.load(tmp_path / "teacher.pt", weights_only=True)["modules"]["policy"]
    assert set(latest) == {"policy", "critic", "policy_average"}
    for name, value in deployed.items():
        assert torch.equal(value, latest["policy_average"][name]), name
    # the average lags the iterate: after two updates of a trained layer they differ
    assert not torch.equal(deployed["action_head.weight"], latest["policy"]["action_head.weight"])
    cfg.iterations = 3
    train_teacher(cfg, tmp_path, resume=True)
    again = torch.load(tmp_path / "latest.pt", weights_only=True)["modules"]
    # resumed: avg3 = 0.5 * avg2 + 0.5 * policy3 (the average was restored, not restarted)
    w = "action_head.weight"
    assert torch.allclose(
        again["policy_average"][w], 0.5 * latest["policy_average"][w] + 0.5 * again["policy"][w], atol=1e-7
    )

    # the student stage deploys its average the same way
    from robodreamer.training.student import distill_student

    student_dir = tmp_path / "student"
    distill_student(preset("student", "smoke", iterations=2, policy_average=0.5), tmp_path / "teacher.pt", student_dir)
    s_latest = torch.load(student_dir / "latest.pt", weights_only=True)["modules"]
    s_deployed = torch.load(student_dir / "student.pt", weights_only=True)["modules"]["policy"]
    assert set(s_latest) == {"policy", "policy_average"}
    for name, value in s_deployed.items():
        assert torch.equal(value, s_latest["policy_average"][name]), name
    assert not torch.equal(s_deployed["action_head.weight"], s_latest["policy"]["action_head.weight"])

    # the student's learning rate falls linearly over the budget: the 2 updates of a 2-iteration
    # run use lr at progress 0 and 1/2, and the optimiser's state holds the last one
    decayed = tmp_path / "student_lr"
    distill_student(preset("student", "smoke", iterations=2, lr=1e-3, lr_final=1e-4), tmp_path / "teacher.pt", decayed)
    rates = [json.loads(x)["lr"] for x in (decayed / "metrics.jsonl").read_text().splitlines()]
    assert rates == pytest.approx([1e-3, 5.5e-4], rel=1e-9)
    groups = torch.load(decayed / "latest.pt", weights_only=True)["optimizer"]["param_groups"]
    assert [g["lr"] for g in groups] == pytest.approx([5.5e-4] * len(groups), rel=1e-9)


def test_student_lr_falls_linearly_to_lr_final_over_the_budget():
    from robodreamer.training.student import student_lr

    cfg = preset("student", "smoke", iterations=10, lr=1e-3, lr_final=1e-4, max_minutes=None)
    assert [student_lr(cfg, it, 0.0) for it in (0, 5, 10, 20)] == pytest.approx([1e-3, 5.5e-4, 1e-4, 1e-4], rel=1e-9)
    timed = preset("student", "smoke", iterations=1000, lr=1e-3, lr_final=1e-4, max_minutes=2.0)
    assert student_lr(timed, 1, 60.0) == pytest.approx(5.5e-4, rel=1e-9)  # half the wall clock spent
    assert student_lr(preset("student", "smoke", lr=1e-3), 7, 1e6) == 1e-3  # lr_final None: constant
    assert preset("student", "cpu").lr_final == 1e-4 and preset("student", "cpu").policy_average == 0.9
    with pytest.raises(ValueError, match=r"0 <= lr_final <= lr"):
        preset("student", "smoke", lr=1e-3, lr_final=2e-3)


def test_action_std_curriculum_sets_the_std_once_at_the_switch(tmp_path):
    from robodreamer.training.curricula import ActionStdCurriculum
    from robodreamer.training.policies import make_teacher_policy
    from robodreamer.training.teacher import train_teacher

    cfg = preset("teacher", "smoke", iterations=4, d_model=16, final_std=0.3, final_std_start=0.5)
    policy = make_teacher_policy(cfg)
    start = policy.log_std.detach().clone()
    cur = ActionStdCurriculum(cfg, policy)
    assert cur.update(1, 0.0) == {"curriculum/final_std": 0.0} and torch.equal(policy.log_std, start)
    assert cur.update(2, 0.0) == {"curriculum/final_std": 1.0} and cur.applied
    assert torch.allclose(policy.log_std, torch.full_like(start, math.log(0.3)))
    with torch.no_grad():
        policy.log_std.add_(0.1)  # learning moves it on: a later call must not reset it
    cur.update(3, 0.0)
    assert torch.allclose(policy.log_std, torch.full_like(start, math.log(0.3) + 0.1))
    assert ActionStdCurriculum(preset("teacher", "smoke"), policy).update(4, 0.0) == {}  # final_std None: off
    with pytest.raises(ValueError, match="final_std must be in"):
        preset("teacher", "smoke", final_std=0.0)
    with pytest.raises(ValueError, match="final_std_start must be in"):
        preset("teacher", "smoke", final_std_start=1.5)

    # in training: set after iteration 1 of 2 (progress 1/2), saved as applied, not re-set on resume
    cfg = preset("teacher", "smoke", iterations=2, d_model=16, final_std=0.3, final_std_start=0.5)
    train_teacher(cfg, tmp_path)
    payload = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert payload["extra"]["final_std_applied"] is True
    log_std = payload["modules"]["policy"]["log_std"]
    assert float((log_std - math.log(0.3)).abs().max()) < 0.1  # one update of learning since the switch
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["curriculum/final_std"] for r in rows] == [1.0, 1.0]
    # a std far from 0.3 in the checkpoint: the resumed run learns on from it instead of re-setting it
    payload["modules"]["policy"]["log_std"] = torch.full_like(log_std, math.log(0.6))
    torch.save(payload, tmp_path / "latest.pt")
    cfg.iterations = 3
    train_teacher(cfg, tmp_path, resume=True)
    again = torch.load(tmp_path / "latest.pt", weights_only=True)["modules"]["policy"]["log_std"]
    assert float((again - math.log(0.6)).abs().max()) < 0.1


def test_student_with_replay_trains_on_the_last_batches(tmp_path):
    """``replay_batches=2``: the update draws from the newest batch, then from the last two
    (``replay_samples`` logged), with one batch's worth of samples per epoch; the default
    trains on the newest batch only."""
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    train_teacher(preset("teacher", "smoke", iterations=1), tmp_path / "teacher")
    cfg = preset("student", "smoke", iterations=3, replay_batches=2)
    n = cfg.num_envs * cfg.steps_per_env
    for name, c, expected in (
        ("replay", cfg, [n, 2 * n, 2 * n]),
        ("newest", preset("student", "smoke", iterations=3), [n] * 3),
    ):
        distill_student(c, tmp_path / "teacher" / "teacher.pt", tmp_path / name)
        rows = [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        assert [r["replay_samples"] for r in rows] == expected
        assert all(math.isfinite(r["loss_distill"]) for r in rows)
    with pytest.raises(ValueError, match="replay_batches must be >= 1"):
        preset("student", "smoke", replay_batches=0)


def test_env_step_budget_drives_the_curricula_and_stops_the_stage(tmp_path):
    """``max_env_steps``: progress is the env steps spent over the budget whatever the wall
    clock says (``max_minutes`` only guards), and the stage stops at the budget."""
    from robodreamer.training.stage import budget_progress
    from robodreamer.training.student import student_lr
    from robodreamer.training.teacher import train_teacher

    cfg = preset("teacher", "smoke", iterations=100, max_env_steps=320, max_minutes=1.0)  # 32 env steps per iteration
    assert cfg.num_envs * cfg.steps_per_env == 32
    # 5 iterations = 160 of 320 env steps: half, even with 10 of the guard's 1 min spent
    assert budget_progress(cfg, 5, 600.0) == pytest.approx(0.5)
    assert budget_progress(preset("teacher", "smoke", iterations=100, max_minutes=1.0), 5, 30.0) == pytest.approx(0.5)
    scfg = preset("student", "smoke", iterations=100, lr=1e-3, lr_final=1e-4, max_env_steps=320)
    assert student_lr(scfg, 5, 1e6) == pytest.approx(5.5e-4, rel=1e-9)
    with pytest.raises(ValueError, match="max_env_steps=16 is less than one iteration's 32"):
        preset("teacher", "smoke", max_env_steps=16)
    # multiasync trains each iteration on one worker's batch: 2 of 4 envs x 8 steps = 16 env steps
    acfg = preset("student", "smoke", iterations=100, max_env_steps=320, collector="multiasync", num_workers=2)
    assert budget_progress(acfg, 5, 0.0) == pytest.approx(80 / 320)
    assert budget_progress(dataclasses.replace(acfg, collector="multisync"), 5, 0.0) == pytest.approx(160 / 320)

    out = train_teacher(
        preset("teacher", "smoke", iterations=100, d_model=16, max_env_steps=96, max_minutes=None), tmp_path
    )
    assert (out["iterations"], out["env_steps"]) == (3, 96)
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [32, 64, 96]
    # resumed at its budget it collects nothing more
    out = train_teacher(
        preset("teacher", "smoke", iterations=100, d_model=16, max_env_steps=96, max_minutes=None),
        tmp_path,
        resume=True,
    )
    assert (out["iterations"], out["env_steps"]) == (3, 96)


def test_main_job_rows_run_each_protocol_from_its_starts(monkeypatch):
    """``clean`` / ``mask`` from the clip's exact first frame, ``field`` / ``field+mask`` from
    mjlab's evaluation starts, every row with the job's episodes; the report says so."""
    import robodreamer.training.pipeline as pipeline
    from robodreamer.evaluation.rollout import stats_from_episodes

    calls = []

    def fake_evaluate(kind, policy, protocol, cfg, history=35):
        calls.append((kind, protocol, cfg.starts, cfg.num_envs))
        from robodreamer.envs.mdp.metrics import METRIC_NAMES

        per_episode = {k: [0.0] for k in (*METRIC_NAMES, "return", "smoothness", "episode_length", "success")}
        return stats_from_episodes(per_episode)

    monkeypatch.setattr(pipeline, "evaluate", fake_evaluate)
    ecfg = pipeline.main_job_eval_config(preset("teacher", "cpu"), preset("student", "cpu"))
    assert ecfg.num_envs == pipeline.MAIN_JOB_EPISODES == 256 and ecfg.starts == "exact"
    results = pipeline._evaluate_policies({"teacher": ("teacher", None, 4)}, ecfg)
    assert calls == [
        ("teacher", "clean", "exact", 256),
        ("teacher", "mask", "exact", 256),
        ("teacher", "clean", "field", 256),
        ("teacher", "mask", "field", 256),
    ]
    assert list(results["teacher"]) == ["clean", "mask", "field", "field+mask"]
    assert ecfg.starts == "exact"  # each row ran on a copy


def test_main_job_rows_parse_protocols_and_their_starts(monkeypatch):
    import robodreamer.training.pipeline as pipeline
    from robodreamer.evaluation.rollout import stats_from_episodes

    assert pipeline.main_job_rows() == pipeline.MAIN_JOB_ROWS
    rows = pipeline.main_job_rows(["clean", "field", "push", "field+push", "chunk:3", "blackout:10", "refine"])
    assert rows == {
        "clean": ("exact", "clean"),
        "field": ("field", "clean"),
        "push": ("exact", "push"),
        "field+push": ("field", "push"),
        "chunk:3": ("exact", "chunk:3"),
        "blackout:10": ("exact", "blackout:10"),
        "refine": ("exact", "refine"),
    }
    calls = []

    def fake_evaluate(kind, policy, protocol, cfg, history=35):
        calls.append((protocol, cfg.starts))
        from robodreamer.envs.mdp.metrics import METRIC_NAMES

        return stats_from_episodes(
            {k: [0.0] for k in (*METRIC_NAMES, "return", "smoothness", "episode_length", "success")}
        )

    monkeypatch.setattr(pipeline, "evaluate", fake_evaluate)
    ecfg = pipeline.main_job_eval_config(preset("teacher", "cpu"), preset("student", "cpu"))
    results = pipeline._evaluate_policies({"teacher": ("teacher", None, 4)}, ecfg, rows)
    assert calls == [(protocol, starts) for starts, protocol in rows.values()]
    assert list(results["teacher"]) == list(rows)
    with pytest.raises(ValueError, match="must include 'clean'"):
        pipeline.main_job_rows(["mask", "push"])
    with pytest.raises(
        ValueError, match=r"main job row 'field\+wobble' \(PROTOCOL or field\+PROTOCOL\): unknown protocol"
    ):
        pipeline.main_job_rows(["clean", "field+wobble"])
    with pytest.raises(ValueError, match="chunk size must be in"):
        pipeline.main_job_rows(["clean", "chunk:99"])
    with pytest.raises(ValueError, match="given twice"):
        pipeline.main_job_rows(["clean", "push", "push"])


def test_main_cli_refuses_bad_rows_before_training(tmp_path, capsys):
    from robodreamer.cli import main

    assert main(["main", "--preset", "smoke", "--run-dir", str(tmp_path / "run"), "--rows", "push"]) == 2
    assert "robodreamer main: error: the main job's rows must include 'clean'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing trained


def test_teacher_reward_overrides_reach_its_envs_and_bad_ones_are_refused():
    from robodreamer.envs.mdp.rewards import RewardConfig
    from robodreamer.training.teacher import make_teacher_env_config

    cfg = apply_overrides(preset("teacher", "cpu"), ["rewards={'anchor_pos_sigma': 0.15, 'body_lin_vel_weight': 2}"])
    task = RewardConfig()
    for evaluation in (False, True):
        rewards = make_teacher_env_config(cfg, 2, 0, evaluation=evaluation).rewards
        assert rewards.anchor_pos_sigma == 0.15 and rewards.body_lin_vel_weight == 2.0
        assert rewards.body_pos_sigma == task.body_pos_sigma and rewards.anchor_pos_weight == task.anchor_pos_weight
    assert make_teacher_env_config(preset("teacher", "cpu"), 2, 0).rewards == task
    with pytest.raises(ValueError, match="unknown reward field 'anchor_sigma'"):
        preset("teacher", "cpu", rewards={"anchor_sigma": 0.1})
    with pytest.raises(ValueError, match="kernel width and must be > 0"):
        preset("teacher", "cpu", rewards={"anchor_pos_sigma": 0.0})
    with pytest.raises(ValueError, match="finite number"):
        preset("teacher", "cpu", rewards={"anchor_pos_weight": float("nan")})


def test_a_teacher_with_a_reference_preview_trains_labels_its_students_and_is_evaluated(tmp_path):
    from robodreamer.deploy.export import export_policy
    from robodreamer.evaluation.protocols import EvalConfig
    from robodreamer.training.pipeline import main_job_rows, run_main_job
    from robodreamer.training.policies import load_teacher

    teacher_cfg = preset("teacher", "smoke", reference_preview=(2, 5))
    summary = run_main_job(
        tmp_path,
        teacher_cfg,
        preset("student", "smoke"),
        EvalConfig(num_envs=2, episode_s=0.4, mask_len=3),
        parallel_students=False,
        rows=main_job_rows(["clean", "field+push"]),
    )
    assert list(summary["results"]["teacher"]) == ["clean", "field+push"]
    assert summary["config"]["rows"] == {"clean": ["exact", "clean"], "field+push": ["field", "push"]}
    assert "| teacher | field+push |" in (tmp_path / "report.md").read_text()
    teacher, cfg = load_teacher(tmp_path / "teacher" / "teacher.pt")
    assert cfg.reference_preview == (2, 5) and teacher.reference_preview == (2, 5) and teacher.obs_dim == 446
    assert summary["student_masked_training"]["iterations"] == 2
    for name in ("teacher", "student_masked"):
        assert 0 < summary[name]["clean"]["episode_length"] <= 20
    with pytest.raises(ValueError, match="previews the reference"):
        export_policy(tmp_path / "teacher" / "teacher.pt", tmp_path / "t.pt")
    with pytest.raises(ValueError, match="must be an int in"):
        preset("teacher", "smoke", reference_preview=(0,))
