"""The main job: teacher -> masked and unmasked student (side by side) -> evaluation -> report.

``run_main_job(run_dir)`` writes::

    run_dir/teacher/            latest.pt, teacher.pt, metrics.{jsonl,csv}
    run_dir/student_masked/     latest.pt, student.pt, metrics.*     (c = 0.5, m <= 5)
    run_dir/student_unmasked/   the same student size, distilled without masking
    run_dir/summary.json        per policy and row (MAIN_JOB_ROWS): success_rate, episode_length,
                                mpkpe_mm, mpjpe, vel, yaw_vel; wall_clock_s per phase;
                                env_steps_per_s (collection) and the same-run env benchmark
    run_dir/report.md           a verdict (did the teacher learn to track?), the tables,
                                and learning_curves.png

With ``resume=True`` finished phases are skipped and an interrupted one continues from its
``latest.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import torch

from robodreamer.evaluation.protocols import EvalConfig, evaluate
from robodreamer.training.config import StudentConfig, TeacherConfig, preset
from robodreamer.training.policies import load_student, load_teacher, make_student_policy
from robodreamer.training.student import distill_student
from robodreamer.training.teacher import train_teacher

#: the main job's evaluation rows, label -> (episode starts, protocol) (the full set of protocols:
#: robodreamer evaluate, docs/evaluation.md). "clean" and "mask" start on the clip's first frame as it
#: is ("exact" starts); "field" and "field+mask" start as mjlab's evaluation does (the reset pose,
#: velocity and +-0.1 rad joint perturbation on: ``EvalConfig.starts``), where a robot really starts
MAIN_JOB_ROWS = {
    "clean": ("exact", "clean"),
    "mask": ("exact", "mask"),
    "field": ("field", "clean"),
    "field+mask": ("field", "mask"),
}


def main_job_rows(labels=None) -> dict[str, tuple[str, str]]:
    """The evaluation rows ``label -> (starts, protocol)`` of the labels ``robodreamer main --rows``
    takes (None: ``MAIN_JOB_ROWS``). A label is a protocol (``clean``, ``mask``, ``push``,
    ``blackout``, ``sim2sim``, ``chunk:3``, ``refine``; robodreamer evaluate's syntax) started on the
    clip's first frame, or ``field+PROTOCOL`` (``field`` alone: ``field+clean``) started as mjlab's
    evaluation does. ``clean`` must be among them: the verdict reads the teacher's clean row."""
    from robodreamer.evaluation.protocols import parse_protocol

    if labels is None:
        return dict(MAIN_JOB_ROWS)
    rows = {}
    for label in labels:
        label = str(label).strip()
        if label == "field":
            starts, protocol = "field", "clean"
        elif label.startswith("field+"):
            starts, protocol = "field", label[len("field+") :]
        else:
            starts, protocol = "exact", label
        try:
            parse_protocol(protocol)
        except ValueError as exc:
            raise ValueError(f"main job row {label!r} (PROTOCOL or field+PROTOCOL): {exc}") from None
        if label in rows:
            raise ValueError(f"main job row {label!r} is given twice")
        rows[label] = (starts, protocol)
    _check_rows_have_clean(rows)
    return rows


def _check_rows_have_clean(rows: dict) -> None:
    if "clean" not in rows:
        raise ValueError(f"the main job's rows must include 'clean' (the verdict reads it), got {list(rows)}")


#: episodes per evaluation row of the main job: at 256 a success rate of 1.00 has a 95 % CI lower
#: bound of ~0.99, at 32 of ~0.89 (mjlab's evaluation runs 1024)
MAIN_JOB_EPISODES = 256

POLICIES = ("untrained", "pd_replay", "teacher", "student_masked", "student_unmasked")
PHASES = ("teacher", "student_masked", "student_unmasked")
STUDENTS = (("student_masked", True), ("student_unmasked", False))  # (phase, masking)
# below this clean success rate the teacher is reported as not tracking: the students
# distilled from it then inherit a falling teacher
TEACHER_SUCCESS_THRESHOLD = 0.5
# above this clean E_mpkpe (mm) a teacher that survives is reported as not tracking either: it
# stays up while drifting from the reference (a `walk` teacher of the CPU preset survived every
# episode at 1.3 m, standing while the clip walked 3 m away; docs/motion.md); the tracking
# teachers of the main job read 15-18 mm, the falling policies ~125 mm
TEACHER_MPKPE_THRESHOLD_MM = 100.0
# above this horizontal torso error at the clip's end (m, ``end_xy_error_m`` of the clean
# evaluation) a teacher that survives drifts too: on a locomotion clip the error grows with
# the distance walked, so a teacher can keep E_mpkpe near the threshold while ending far off
TEACHER_END_DRIFT_THRESHOLD_M = 0.3
#: the three verdicts on the teacher (``summary["verdict"]["label"]``)
VERDICTS = ("falls", "survives but drifts", "tracks")


def _phase(summary: dict, name: str, fn) -> dict:
    """Run one training phase and record its wall-clock (start-up included)."""
    t0 = time.time()
    out = fn()
    summary["wall_clock_s"][name] = time.time() - t0
    return out


def threads_per_student(num_students: int) -> int:
    """Torch and physics threads of each of ``num_students`` students side by side: the cores split evenly."""
    return max(1, (os.cpu_count() or 2) // num_students)


def distill_in_parallel(
    students: dict, teacher_path: str | Path, run_dir: str | Path, resume: bool = False, threads: int | None = None
) -> dict:
    """Distil ``{name: StudentConfig}`` from ``teacher_path`` side by side, one process each
    (``robodreamer.training.student_worker``) with ``threads`` torch and physics threads
    (default: :func:`threads_per_student`), into ``run_dir/<name>``. On 2 cores two 1-thread
    students make 1.40x the DAgger iterations of one after the other at 2 threads
    (docs/experiment_log.md, "2026-12-15, commit 8898ff2"). Returns ``{name: (stage summary, wall-clock s)}``; a
    student whose process fails raises a RuntimeError naming it (its traceback is printed
    above; ``resume=True`` continues from its ``latest.pt``)."""
    import subprocess
    import sys

    run_dir = Path(run_dir)
    threads = threads or threads_per_student(len(students))
    procs, outs, t0 = {}, {}, time.time()
    try:
        for name, cfg in students.items():
            out_dir = run_dir / name
            out_dir.mkdir(parents=True, exist_ok=True)
            spec, outs[name] = out_dir / "worker_spec.json", out_dir / "worker_result.json"
            outs[name].unlink(missing_ok=True)
            spec.write_text(
                json.dumps(
                    {
                        "config": dataclasses.asdict(cfg),
                        "teacher": str(teacher_path),
                        "run_dir": str(out_dir),
                        "resume": resume,
                        "name": name,
                        "threads": threads,
                    },
                    indent=1,
                )
            )
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "robodreamer.training.student_worker", str(spec), str(outs[name])]
            )
        codes, walls = {}, {}
        while len(codes) < len(procs):  # each student's wall clock, start-up included
            for name, proc in procs.items():
                if name not in codes and proc.poll() is not None:
                    codes[name], walls[name] = proc.returncode, time.time() - t0
            time.sleep(0.1)
    except BaseException:  # Ctrl-C or a failed start: stop every student (each keeps its latest.pt)
        for proc in procs.values():
            proc.terminate()
        for proc in procs.values():
            proc.wait()
        raise
    failed = [f"{name} (exit code {code})" for name, code in codes.items() if code != 0 or not outs[name].is_file()]
    if failed:
        raise RuntimeError(
            f"student training failed in its worker process: {', '.join(failed)}; its traceback is printed "
            "above (resume continues a student from its latest.pt)"
        )
    results = {}
    for name, path in outs.items():
        results[name] = (json.loads(path.read_text())["summary"], walls[name])
        path.unlink()
        (path.parent / "worker_spec.json").unlink()
    return results


def run_main_job(
    run_dir: str | Path,
    teacher_cfg: TeacherConfig | None = None,
    student_cfg: StudentConfig | None = None,
    eval_cfg: EvalConfig | None = None,
    resume: bool = False,
    parallel_students: bool | None = None,
    rows: dict[str, tuple[str, str]] | None = None,
) -> dict:
    """Teacher, then the masked and the unmasked student, then the evaluation (module docstring).
    ``parallel_students``: train the two students side by side in two processes (None: when
    the machine has >= 2 cores; each then gets half the cores for its ``max_minutes``).
    ``rows``: the evaluation rows, ``label -> (starts, protocol)`` (``main_job_rows``; None:
    ``MAIN_JOB_ROWS``)."""
    rows = dict(MAIN_JOB_ROWS) if rows is None else rows
    _check_rows_have_clean(rows)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    tcfg = teacher_cfg or preset("teacher", "cpu")
    scfg = student_cfg or preset("student", "cpu", clip=tcfg.clip)
    ecfg = eval_cfg or main_job_eval_config(tcfg, scfg)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if resume and summary_path.is_file() else {}
    summary.setdefault("wall_clock_s", {})
    summary["config"] = {
        "teacher": dataclasses.asdict(tcfg),
        "student": dataclasses.asdict(scfg),
        "eval": dataclasses.asdict(ecfg),
        "rows": {label: list(row) for label, row in rows.items()},
    }
    t_job = time.time()

    def save():  # atomically: a run killed while writing keeps the previous summary
        tmp = summary_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, summary_path)

    teacher_path = run_dir / "teacher" / "teacher.pt"
    if not (resume and teacher_path.is_file()):
        print(f"== phase 1/4: teacher ({tcfg.backbone}, history {tcfg.history}, {tcfg.num_envs} envs) ==")
        summary["teacher_training"] = _phase(
            summary, "teacher", lambda: train_teacher(tcfg, run_dir / "teacher", resume=resume)
        )
        save()
    students = {
        name: dataclasses.replace(scfg, masking=masking)
        for name, masking in STUDENTS
        if not (resume and (run_dir / name / "student.pt").is_file())
    }
    for name, cfg in students.items():
        print(
            f"== phase {2 if cfg.masking else 3}/4: {name} ({cfg.backbone}, masking "
            f"{f'c={cfg.mask_prob:.2f} m<={cfg.mask_len}' if cfg.masking else 'off'}) =="
        )
    if parallel_students is None:
        parallel_students = (os.cpu_count() or 1) >= 2
    if parallel_students and len(students) > 1:  # a single student (one left after a resume) trains in this process
        threads = threads_per_student(len(students))
        print(f"   the {len(students)} students train side by side, {threads} thread(s) each", flush=True)
        for name, (out, wall) in distill_in_parallel(students, teacher_path, run_dir, resume, threads).items():
            summary[f"{name}_training"], summary["wall_clock_s"][name] = out, wall
        save()
    else:
        for name, cfg in students.items():
            summary[f"{name}_training"] = _phase(
                summary,
                name,
                lambda cfg=cfg, name=name: distill_student(cfg, teacher_path, run_dir / name, resume=resume, name=name),
            )
            save()

    print("== phase 4/4: evaluation ==")
    t0 = time.time()
    teacher, tc = load_teacher(teacher_path)
    torch.manual_seed(0)
    untrained = make_student_policy(scfg).eval()
    policies = {
        "untrained": ("student", untrained, scfg.history),
        "pd_replay": ("pd_replay", None, scfg.history),
        "teacher": ("teacher", teacher, tc.history),
        "student_masked": ("student", load_student(run_dir / "student_masked" / "student.pt")[0], scfg.history),
        "student_unmasked": ("student", load_student(run_dir / "student_unmasked" / "student.pt")[0], scfg.history),
    }
    results = _evaluate_policies(policies, ecfg, rows)
    summary["results"] = results
    summary.update(results)  # top-level entry per policy, as the interface asks
    # one row per clip: the pooled results for a one-clip spec, each clip on its own otherwise
    from robodreamer.motion.library import expand_clip_items

    clips = expand_clip_items([ecfg.clip])
    if len(clips) == 1:
        summary["per_clip"] = {clips[0][0]: results}
    else:
        summary["per_clip"] = {}
        for label, spec in clips:
            print(f"  -- clip {label} --")
            summary["per_clip"][label] = _evaluate_policies(policies, dataclasses.replace(ecfg, clip=spec), rows)
    summary["wall_clock_s"]["evaluation"] = time.time() - t0
    verdict = teacher_verdict(summary)

    from robodreamer.benchmarks.env_bench import measure_env

    rates, env, _ = measure_env(tcfg.num_envs, 100, tcfg.clip, 2)
    env.close()
    summary["env_benchmark_steps_per_s"] = float(sorted(rates)[len(rates) // 2])
    summary["env_steps_per_s"] = {
        k: summary.get(f"{k}_training", {}).get("env_steps_per_s_collection")
        for k in ("teacher", "student_masked", "student_unmasked")
    }
    summary["wall_clock_s"]["total_this_call"] = time.time() - t_job
    save()
    write_report(run_dir, summary)
    if verdict is not None:
        print("== verdict ==")
        print(verdict_line(summary))
    return summary


def main_job_eval_config(teacher_cfg: TeacherConfig, student_cfg: StudentConfig, episodes: int = MAIN_JOB_EPISODES):
    """The main job's evaluation: the teacher's clips, the students' mask parameters, ``episodes``
    per row (``MAIN_JOB_ROWS`` sets the starts of each row)."""
    return EvalConfig(
        clip=teacher_cfg.clip, mask_prob=student_cfg.mask_prob, mask_len=student_cfg.mask_len, num_envs=episodes
    )


def _evaluate_policies(policies: dict, ecfg: EvalConfig, rows: dict[str, tuple[str, str]] = MAIN_JOB_ROWS) -> dict:
    """``{policy: {row: report}}`` of every ``(kind, policy, history)`` of ``policies`` in each
    of ``rows`` (``ecfg`` with that row's starts) on ``ecfg``'s clips, one line printed per row."""
    results = {}
    for name, (kind, pol, hist) in policies.items():
        results[name] = {}
        for label, (starts, protocol) in rows.items():
            row_cfg = dataclasses.replace(ecfg, starts=starts)
            r = results[name][label] = evaluate(kind, pol, protocol, row_cfg, history=hist).to_report()
            print(
                f"  {name:17s} {label:10s} success {r['success_rate']:.2f}  length {r['episode_length']:6.1f}  "
                f"E_mpkpe {r['mpkpe_mm']:7.1f} mm  E_mpjpe {r['mpjpe']:6.1f}  E_vel {r['vel']:.3f}  E_yaw-vel {r['yaw_vel']:.3f}"
            )
    return results


def _full_episode_steps(summary: dict) -> int:
    """Control steps of a full evaluation episode (``eval.episode_s`` / control dt; 500 at 10 s)."""
    from robodreamer.envs import G1TrackingConfig

    cfg = G1TrackingConfig()
    cfg.terminations.episode_length_s = float(summary.get("config", {}).get("eval", {}).get("episode_s", 10.0))
    return cfg.max_episode_steps


def teacher_verdict(
    summary: dict,
    threshold: float = TEACHER_SUCCESS_THRESHOLD,
    mpkpe_threshold_mm: float = TEACHER_MPKPE_THRESHOLD_MM,
    drift_threshold_m: float = TEACHER_END_DRIFT_THRESHOLD_M,
) -> dict | None:
    """``summary["verdict"]``: does the teacher track? Its ``label`` (one of ``VERDICTS``):
    "falls" below a clean success rate of ``threshold``; else "survives but drifts" when its
    clean E_mpkpe is above ``mpkpe_threshold_mm`` or its torso ends the clip more than
    ``drift_threshold_m`` off the reference horizontally (``end_xy_error_m``, where measured);
    else "tracks".

    Returns (and stores) ``{"label", "teacher_tracks", "teacher_clean_success", "threshold",
    "teacher_clean_mpkpe_mm", "mpkpe_threshold_mm", "teacher_end_xy_error_m",
    "drift_threshold_m"}``, or None (nothing stored) when the summary holds no clean teacher
    result.
    """
    clean = summary.get("results", {}).get("teacher", {}).get("clean")
    if clean is None:
        return None
    success, mpkpe = float(clean["success_rate"]), float(clean["mpkpe_mm"])
    drift = clean.get("end_xy_error_m")
    drift = None if drift is None or not math.isfinite(float(drift)) else float(drift)
    if success < threshold:
        label = "falls"
    elif mpkpe > mpkpe_threshold_mm or (drift is not None and drift > drift_threshold_m):
        label = "survives but drifts"
    else:
        label = "tracks"
    verdict = {
        "label": label,
        "teacher_tracks": label == "tracks",
        "teacher_clean_success": success,
        "threshold": float(threshold),
        "teacher_clean_mpkpe_mm": mpkpe,
        "mpkpe_threshold_mm": float(mpkpe_threshold_mm),
        "teacher_end_xy_error_m": drift,
        "drift_threshold_m": float(drift_threshold_m),
    }
    summary["verdict"] = verdict
    return verdict


def verdict_line(summary: dict) -> str:
    """The verdict in plain words (one line): the teacher "tracks", "survives but drifts" or
    "falls"; (re)computes ``summary["verdict"]``."""
    verdict = teacher_verdict(summary)
    if verdict is None:
        return "No clean teacher evaluation: no verdict on whether the teacher tracks."
    clean = summary["results"]["teacher"]["clean"]
    drift = verdict["teacher_end_xy_error_m"]
    at_end = "" if drift is None else f", torso {drift:.2f} m off the reference at the clip's end"
    if verdict["label"] == "tracks":
        return f"The teacher tracks: clean success {clean['success_rate']:.2f}, E_mpkpe {clean['mpkpe_mm']:.1f} mm{at_end}."
    if verdict["label"] == "survives but drifts":
        return (
            f"WARNING: the teacher survives but drifts: clean success rate {clean['success_rate']:.2f}, "
            f"but E_mpkpe {clean['mpkpe_mm']:.1f} mm (threshold {verdict['mpkpe_threshold_mm']:.0f} mm){at_end} "
            f"(threshold {verdict['drift_threshold_m']:.2f} m): it stays up while drifting from the reference (on "
            "a locomotion clip, typically standing or stepping while the clip walks away). The student results "
            "inherit a teacher that does not track and should not be read as the method's."
        )
    return (
        f"WARNING: the teacher falls: clean success rate {clean['success_rate']:.2f} "
        f"(threshold {verdict['threshold']:.2f}), clean episode length {clean['episode_length']:.1f} of "
        f"{_full_episode_steps(summary)} steps. The student results inherit a falling teacher and should "
        "not be read as the method's."
    )


def _with_ci(value: float, ci) -> str:
    return f"{value:.1f} ± {ci:.1f}" if ci is not None else f"{value:.1f}"


def masking_sentence(masked: dict, unmasked: dict) -> str:
    """The masked vs unmasked student under test-time masking, with the direction in words
    (lower / higher), the 95 % CI half-widths when kept, and both success rates."""
    a, b = float(masked["mpkpe_mm"]), float(unmasked["mpkpe_mm"])
    ci_a, ci_b = masked.get("mpkpe_mm_ci"), unmasked.get("mpkpe_mm_ci")
    if a == b:
        change = "the same with and without masking training"
    else:
        direction = "lower" if a < b else "higher"
        amount = f"{100 * abs(a - b) / b:.1f} % " if b > 0 else ""
        change = f"{amount}{direction} with masking training than without"
    note = " (± 95 % CI half-width over episodes)" if ci_a is not None or ci_b is not None else ""
    return (
        f"Under test-time masking, E_mpkpe is {_with_ci(a, ci_a)} mm for the masked student and "
        f"{_with_ci(b, ci_b)} mm for the unmasked student{note}: {change}. Success rate under mask: "
        f"masked student {float(masked['success_rate']):.2f}, unmasked student {float(unmasked['success_rate']):.2f}."
    )


def write_report(run_dir: Path, summary: dict, plots: bool = True) -> None:
    """``report.md`` (verdict, tables) and, with ``plots``, ``learning_curves.png``; sets
    ``summary["verdict"]``."""
    run_dir = Path(run_dir)
    lines = ["# RoboDreamer main job", "", f"Clip: `{summary['config']['teacher']['clip']}`.", ""]
    if teacher_verdict(summary) is not None:
        lines += [verdict_line(summary), ""]
    episodes = summary.get("config", {}).get("eval", {}).get("num_envs")
    lines += [
        f"Episodes per row: {episodes}. Rows: a protocol alone (`clean`, `mask`, ...) starts on the clip's first "
        "frame as it is; `field` and `field+PROTOCOL` start as mjlab's evaluation does (the reset pose, velocity "
        "and joint perturbation on); `mask` hides trailing observations at random. E_mpkpe ± its 95 % CI "
        "half-width over episodes.",
        "",
        "| policy | row | success | episode length | E_mpkpe (mm) | E_mpjpe (rad x 1000) | E_vel (m/s) | "
        "E_yaw-vel (rad/s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in POLICIES:
        for protocol, r in summary["results"].get(name, {}).items():
            ci = r.get("success_rate_ci")
            success = f"{r['success_rate']:.2f}" + ("" if ci is None else f" ± {ci:.2f}")
            lines.append(
                f"| {name} | {protocol} | {success} | {r['episode_length']:.1f} | "
                f"{_with_ci(r['mpkpe_mm'], r.get('mpkpe_mm_ci'))} | {r['mpjpe']:.1f} | {r['vel']:.3f} | "
                f"{r['yaw_vel']:.3f} |"
            )
    per_clip = summary.get("per_clip") or {}
    if per_clip:
        lines += [
            "",
            "Per clip (teacher clean; masked student under masking; end drift: the torso's horizontal error at "
            "the clip's end over the episodes that got there alive; lag / lateral: the torso's mean error along "
            "the reference's travel, > 0 behind, and across it, while the reference moves):",
            "",
            "| clip | teacher success | teacher E_mpkpe (mm) | teacher root-relative (mm) | teacher end drift (m) | "
            "teacher lag / lateral (m) | masked student success (mask) | masked student E_mpkpe (mm, mask) | "
            "unmasked student E_mpkpe (mm, mask) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for label, rows in per_clip.items():
            t = rows.get("teacher", {}).get("clean", {})
            m = rows.get("student_masked", {}).get("mask", {})
            u = rows.get("student_unmasked", {}).get("mask", {})
            drift = t.get("end_xy_error_m", float("nan"))
            lines.append(
                f"| {label} | {t.get('success_rate', float('nan')):.2f} | {t.get('mpkpe_mm', float('nan')):.1f} | "
                f"{t.get('r_mpkpe_mm', float('nan')):.1f} | {drift:.2f} | "
                f"{t.get('lag_m', float('nan')):.2f} / {t.get('lateral_m', float('nan')):.2f} | "
                f"{m.get('success_rate', float('nan')):.2f} | "
                f"{m.get('mpkpe_mm', float('nan')):.1f} | {u.get('mpkpe_mm', float('nan')):.1f} |"
            )
    res = summary["results"]
    masked, unmasked = res.get("student_masked", {}).get("mask"), res.get("student_unmasked", {}).get("mask")
    if masked is not None and unmasked is not None:
        lines += ["", masking_sentence(masked, unmasked)]
    trained = [(k, summary[f"{k}_training"]) for k in PHASES if isinstance(summary.get(f"{k}_training"), dict)]
    if trained:
        lines += ["", "| stage | iterations | env steps | minutes | update precision |", "|---|---|---|---|---|"]
        lines += [
            f"| {k} | {t.get('iterations', 0)} | {t.get('env_steps', 0)} | {t.get('wall_clock_s', 0.0) / 60:.1f} | "
            f"{t.get('update_precision', 'float32')} |"
            for k, t in trained
        ]
    lines += ["", "| phase | wall-clock (s) |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in summary["wall_clock_s"].items()]
    lines += ["", "| stage | env steps/s during collection |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in summary["env_steps_per_s"].items() if v]
    lines += [
        f"| env benchmark (random actions, same machine, same job) | {summary['env_benchmark_steps_per_s']:.0f} |",
        "",
    ]
    if plots:
        try:
            _plot_curves(run_dir)
            lines.append("![learning curves](learning_curves.png)")
        except Exception as exc:  # matplotlib missing or headless issues must not lose the report
            lines.append(f"(learning curves not plotted: {exc})")
    (run_dir / "report.md").write_text("\n".join(lines) + "\n")


def _read_metrics(path: Path) -> list[dict]:
    """The rows of a ``metrics.jsonl``; blank, torn (e.g. a half-written last line) or
    non-object lines are skipped."""
    rows = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def _millions(x: float, _pos=None) -> str:
    """Tick label of an env-step count: 500000 -> "0.5M", 0 -> "0"."""
    return "0" if x == 0 else f"{x / 1e6:.3g}M"


# (title, metrics key, scale applied to the values, log y axis)
CURVE_PANELS = (
    ("episode length (steps)", "episode_length", 1.0, False),
    ("reward per step", "reward", 1.0, False),
    ("E_mpkpe (mm)", "metrics/mpkpe", 1000.0, False),  # metrics.jsonl holds metres
    ("learning rate", "lr", 1.0, True),
    ("KL (collecting || updated)", "kl", 1.0, True),
    ("teacher eval success rate", "eval/success_rate", 1.0, False),
)


def _plot_curves(run_dir: Path) -> dict[str, list[str]]:
    """``learning_curves.png``: 2 x 3 panels over env steps (millions), one line per phase
    that logged the panel's key. Returns ``{panel title: phases plotted}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    run_dir = Path(run_dir)
    data = {
        p: _read_metrics(run_dir / p / "metrics.jsonl") for p in PHASES if (run_dir / p / "metrics.jsonl").is_file()
    }
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    plotted: dict[str, list[str]] = {}
    for ax, (title, key, factor, log) in zip(axes.flat, CURVE_PANELS):
        plotted[title] = []
        for phase, rows in data.items():
            pts = []
            for r in rows:
                x, y = r.get("env_steps", r.get("step")), r.get(key)
                if not isinstance(x, (int, float)) or not isinstance(y, (int, float)) or not math.isfinite(y):
                    continue
                if log and y <= 0:
                    continue
                pts.append((x, factor * y))
            if not pts:
                continue
            style = {"marker": "o", "markersize": 4} if key == "eval/success_rate" else {}
            # a log axis rarely has a tick at the settled value: the legend states the last one
            label = f"{phase} (last {pts[-1][1]:.2g})" if log else phase
            ax.plot(*zip(*pts), label=label, **style)
            plotted[title].append(phase)
        ax.set_title(title)
        ax.set_xlabel("env steps (M)")
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
        ax.xaxis.set_major_formatter(FuncFormatter(_millions))
        ax.grid(alpha=0.3)
        if log and plotted[title]:
            ax.set_yscale("log")
        if key == "eval/success_rate":
            if plotted[title]:
                ax.set_ylim(-0.05, 1.05)
            else:
                ax.text(0.5, 0.5, "no periodic evaluation", ha="center", va="center", transform=ax.transAxes)
        if plotted[title]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(run_dir / "learning_curves.png", dpi=90)
    plt.close(fig)
    return plotted
