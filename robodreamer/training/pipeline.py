"""The main job: teacher -> masked student -> unmasked student -> evaluation -> report.

``run_main_job(run_dir)`` writes::

    run_dir/teacher/            latest.pt, teacher.pt, metrics.{jsonl,csv}
    run_dir/student_masked/     latest.pt, student.pt, metrics.*     (c = 0.5, m <= 5)
    run_dir/student_unmasked/   the same student size, distilled without masking
    run_dir/summary.json        per policy and protocol: success_rate, episode_length,
                                mpkpe_mm, mpjpe, vel, yaw_vel; wall_clock_s per phase;
                                env_steps_per_s (collection) and the same-run env benchmark
    run_dir/report.md           the tables, and learning_curves.png

With ``resume=True`` finished phases are skipped and an interrupted one continues from its
``latest.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from robodreamer.evaluation.protocols import EvalConfig, evaluate

MAIN_JOB_PROTOCOLS = ("clean", "mask")  # the full set: robodreamer evaluate (docs/evaluation.md)
from robodreamer.training.config import StudentConfig, TeacherConfig, preset
from robodreamer.training.student import distill_student, load_student, make_student_policy
from robodreamer.training.teacher import load_teacher, train_teacher

POLICIES = ("untrained", "pd_replay", "teacher", "student_masked", "student_unmasked")


def _phase(summary: dict, name: str, fn) -> dict:
    """Run one training phase and record its wall-clock (start-up included)."""
    t0 = time.time()
    out = fn()
    summary["wall_clock_s"][name] = time.time() - t0
    return out


def run_main_job(run_dir: str | Path, teacher_cfg: TeacherConfig | None = None, student_cfg: StudentConfig | None = None,
                 eval_cfg: EvalConfig | None = None, resume: bool = False) -> dict:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    tcfg = teacher_cfg or preset("teacher", "cpu")
    scfg = student_cfg or preset("student", "cpu", clip=tcfg.clip)
    ecfg = eval_cfg or EvalConfig(clip=tcfg.clip, mask_prob=scfg.mask_prob, mask_len=scfg.mask_len)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if resume and summary_path.is_file() else {}
    summary.setdefault("wall_clock_s", {})
    summary["config"] = {"teacher": dataclasses.asdict(tcfg), "student": dataclasses.asdict(scfg), "eval": dataclasses.asdict(ecfg)}
    t_job = time.time()

    def save():
        summary_path.write_text(json.dumps(summary, indent=2))

    teacher_path = run_dir / "teacher" / "teacher.pt"
    if not (resume and teacher_path.is_file()):
        print(f"== phase 1/4: teacher ({tcfg.backbone}, history {tcfg.history}, {tcfg.num_envs} envs) ==")
        summary["teacher_training"] = _phase(summary, "teacher", lambda: train_teacher(tcfg, run_dir / "teacher", resume=resume))
        save()
    for name, masking in (("student_masked", True), ("student_unmasked", False)):
        path = run_dir / name / "student.pt"
        if resume and path.is_file():
            continue
        cfg = dataclasses.replace(scfg, masking=masking)
        print(f"== phase {2 if masking else 3}/4: {name} ({cfg.backbone}, masking {'c=%.2f m<=%d' % (cfg.mask_prob, cfg.mask_len) if masking else 'off'}) ==")
        summary[f"{name}_training"] = _phase(summary, name, lambda cfg=cfg, name=name: distill_student(cfg, teacher_path, run_dir / name, resume=resume))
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
    results = {}
    for name, (kind, pol, hist) in policies.items():
        results[name] = {}
        for protocol in MAIN_JOB_PROTOCOLS:
            stats = evaluate(kind, pol, protocol, ecfg, history=hist)
            results[name][protocol] = stats.to_report()
            r = results[name][protocol]
            print(f"  {name:17s} {protocol:5s} success {r['success_rate']:.2f}  length {r['episode_length']:6.1f}  "
                  f"E_mpkpe {r['mpkpe_mm']:7.1f} mm  E_mpjpe {r['mpjpe']:6.1f}  E_vel {r['vel']:.3f}  E_yaw-vel {r['yaw_vel']:.3f}")
    summary["results"] = results
    summary.update(results)  # top-level entry per policy, as the interface asks
    summary["wall_clock_s"]["evaluation"] = time.time() - t0

    from robodreamer.benchmarks.env_bench import measure_env

    rates, env, _ = measure_env(tcfg.num_envs, 100, tcfg.clip, 2)
    env.close()
    summary["env_benchmark_steps_per_s"] = float(sorted(rates)[len(rates) // 2])
    summary["env_steps_per_s"] = {k: summary.get(f"{k}_training", {}).get("env_steps_per_s_collection") for k in ("teacher", "student_masked", "student_unmasked")}
    summary["wall_clock_s"]["total_this_call"] = time.time() - t_job
    save()
    write_report(run_dir, summary)
    return summary


def write_report(run_dir: Path, summary: dict) -> None:
    """``report.md`` (tables) and ``learning_curves.png`` (reward / episode length / E_mpkpe)."""
    lines = ["# RoboDreamer main job", "", f"Clip: `{summary['config']['teacher']['clip']}`.", ""]
    lines += ["| policy | protocol | success | episode length | E_mpkpe (mm) | E_mpjpe (rad x 1000) | E_vel (m/s) | E_yaw-vel (rad/s) |",
              "|---|---|---|---|---|---|---|---|"]
    for name in POLICIES:
        for protocol, r in summary["results"].get(name, {}).items():
            lines.append(f"| {name} | {protocol} | {r['success_rate']:.2f} | {r['episode_length']:.1f} | {r['mpkpe_mm']:.1f} | "
                         f"{r['mpjpe']:.1f} | {r['vel']:.3f} | {r['yaw_vel']:.3f} |")
    res = summary["results"]
    if "student_masked" in res and "student_unmasked" in res:
        a, b = res["student_masked"]["mask"]["mpkpe_mm"], res["student_unmasked"]["mask"]["mpkpe_mm"]
        lines += ["", f"Under test-time masking, masking training changes E_mpkpe from {b:.1f} mm (unmasked student) "
                      f"to {a:.1f} mm (masked student): {100 * (b - a) / b:+.1f} % reduction."]
    lines += ["", "| phase | wall-clock (s) |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in summary["wall_clock_s"].items()]
    lines += ["", "| stage | env steps/s during collection |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in summary["env_steps_per_s"].items() if v]
    lines += [f"| env benchmark (random actions, same machine, same job) | {summary['env_benchmark_steps_per_s']:.0f} |", ""]
    try:
        _plot_curves(run_dir)
        lines.append("![learning curves](learning_curves.png)")
    except Exception as exc:  # matplotlib missing or headless issues must not lose the report
        lines.append(f"(learning curves not plotted: {exc})")
    (run_dir / "report.md").write_text("\n".join(lines) + "\n")


def _plot_curves(run_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phases = [p for p in ("teacher", "student_masked", "student_unmasked") if (run_dir / p / "metrics.jsonl").is_file()]
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for p in phases:
        rows = [json.loads(line) for line in (run_dir / p / "metrics.jsonl").read_text().splitlines() if line.strip()]
        x = [r.get("env_steps", r["step"]) for r in rows]
        for ax, key in zip(axes, ("reward", "episode_length", "metrics/mpkpe")):
            pts = [(xi, r[key]) for xi, r in zip(x, rows) if key in r]
            if pts:
                ax.plot(*zip(*pts), label=p)
    for ax, title in zip(axes, ("reward per step", "episode length (steps)", "E_mpkpe (m)")):
        ax.set_title(title)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(run_dir / "learning_curves.png", dpi=90)
    plt.close(fig)
