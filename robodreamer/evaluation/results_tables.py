"""Results files and the Markdown tables rendered from them.

A results file (``docs/results/<name>.json``) holds one main-job run: where it came from
(``commit``, ``date``, ``machine``, ``command``, ``seed``) and the figures of its ``summary.json``
that the tables show. :func:`results_from_summary` makes one from a run's ``summary.json``;
:func:`render_block` renders its table; :func:`update_markdown` rewrites every block
``<!-- results: NAME -->`` ... ``<!-- /results -->`` of a Markdown file from ``NAME.json``, so
the numbers in the README cannot drift from the runs. ``robodreamer results`` is the CLI
(``add`` a run, ``render`` the files; ``--check`` for CI).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

#: policy -> the label its rows carry, in table order
POLICIES = {"teacher": "teacher", "student_masked": "masked student", "student_unmasked": "unmasked student"}
#: the per-protocol figures a results file keeps
FIGURES = (
    "num_episodes",
    "success_rate",
    "success_rate_ci",
    "episode_length",
    "mpkpe_mm",
    "mpkpe_mm_ci",
    "r_mpkpe_mm",
    "end_xy_error_m",
    "end_xy_episodes",
)
PROVENANCE = ("commit", "date", "machine", "command", "seed")
BLOCK = re.compile(r"(<!-- results: (?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- /results -->)", re.DOTALL)


def _finite(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def _row_figures(row: dict) -> dict:
    """The kept figures of one report row (NaN -> None, so the file is valid JSON)."""
    return {k: _finite(row.get(k)) for k in FIGURES}


def _figures(protocols: dict) -> dict:
    """protocol -> the kept figures of one policy's rows."""
    return {proto: _row_figures(row) for proto, row in protocols.items()}


def _check_provenance(commit: str, date: str) -> None:
    if not re.fullmatch(r"[0-9a-f]{7,40}", commit):
        raise ValueError(f"commit must be a git hash (7-40 hex digits), got {commit!r}")
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", date):
        raise ValueError(f"date must be YYYY-MM-DD, got {date!r}")


def results_from_summary(summary: dict, *, commit: str, date: str, machine: str, command: str) -> dict:
    """The results file of one main job (or of one experiment, whose ``results.json`` has an
    ``experiment`` key) from its summary dict and its provenance."""
    _check_provenance(commit, date)
    if "experiment" in summary:
        return results_from_experiment(summary, commit=commit, date=date, machine=machine, command=command)
    missing = [p for p in POLICIES if p not in summary.get("results", {})]
    if missing:
        raise ValueError(f"summary has no results for {missing}: is it a main job's summary.json?")
    teacher_cfg = summary.get("config", {}).get("teacher", {})
    results = {p: _figures(summary["results"][p]) for p in POLICIES}
    per_clip = {
        clip: {p: _figures(rows[p]) for p in POLICIES if p in rows}
        for clip, rows in summary.get("per_clip", {}).items()
    }
    wall = summary.get("wall_clock_s", {})
    return {
        "commit": commit,
        "date": date,
        "machine": machine,
        "command": command,
        "seed": teacher_cfg.get("seed"),
        "clip": Path(str(teacher_cfg.get("clip", ""))).name,
        # the job's own wall clock (its students train side by side, so the stages' minutes overlap)
        "wall_clock_min": round(wall.get("total_this_call", sum(wall.values())) / 60.0, 1),
        "stages": {
            k: {
                "iterations": summary[f"{k}_training"]["iterations"],
                "env_steps": summary[f"{k}_training"]["env_steps"],
                "minutes": round(wall.get(k, 0.0) / 60.0, 1),
                # summaries before 2026-12-25 have no precision: their updates were fp32
                "update_precision": summary[f"{k}_training"].get("update_precision", "float32"),
            }
            for k in POLICIES
            if f"{k}_training" in summary
        },
        "verdict": summary.get("verdict", {}).get("label"),
        "results": results,
        "per_clip": per_clip,
    }


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _with_ci(x, ci, fmt: str) -> str:
    """``x ± ci`` in ``fmt``, or ``x`` alone without a CI."""
    return _num(x, fmt) if ci is None else f"{x:{fmt}} ± {ci:{fmt}}"


def results_from_experiment(summary: dict, *, commit: str, date: str, machine: str, command: str) -> dict:
    """The results file of one experiment (``robodreamer experiment``'s ``results.json``): its rows'
    figures per seed and pooled, its claims' verdicts, and its provenance."""
    _check_provenance(commit, date)
    keep = ("experiment", "paper_ref", "description", "scale", "clips", "seeds", "protocols", "shared_teacher")
    results = {
        row: {
            proto: {
                "overall": _row_figures(cell["overall"]),
                "seeds": {k: _row_figures(r) for k, r in cell["seeds"].items()},
            }
            for proto, cell in by_proto.items()
        }
        for row, by_proto in summary["results"].items()
    }
    return {
        "kind": "experiment",
        "commit": commit,
        "date": date,
        "machine": machine,
        "command": command,
        "seed": summary.get("seeds"),
        **{k: summary.get(k) for k in keep},
        "episodes": summary.get("eval", {}).get("num_envs"),
        "student_budget": summary.get("student_budget"),
        "wall_clock_min": round(summary.get("wall_clock_s", 0.0) / 60.0, 1),
        "training_min": round(sum(summary.get("training_s", {}).values()) / 60.0, 1),
        "evaluation_min": round(summary.get("evaluation_s", 0.0) / 60.0, 1),
        "policies": summary.get("policies", {}),
        "trained": summary.get("trained", {}),
        "results": results,
        "claims": summary.get("claims", []),
    }


def _success_error(r: dict | None) -> str:
    """``success / E_mpkpe ± CI`` of one cell, or a dash."""
    if r is None:
        return "–"
    return f"{_num(r.get('success_rate'), '.2f')} / {_with_ci(r.get('mpkpe_mm'), r.get('mpkpe_mm_ci'), '.1f')}"


def experiment_table(summary: dict) -> str:
    """Markdown of one experiment (its ``results.json`` or results file): a row per variant and
    seed with success / E_mpkpe (mm) ± 95 % CI per protocol, then the claims with their verdicts."""
    protos = summary["protocols"]
    seeds = summary.get("seeds") or []
    episodes = summary.get("episodes") or summary.get("eval", {}).get("num_envs")
    head = ["variant", "seed", "DAgger iterations", "params", "latency b1 (ms)", "MFLOPs", *protos]
    trained = summary.get("trained") or {}
    lines = [
        f"### {summary['experiment']} ({summary['scale']} scale; clips {', '.join(summary['clips'])}; "
        f"student seeds {', '.join(map(str, seeds))}; {episodes} episodes per cell)",
        "",
        summary["description"] + (" All variants share one teacher per clip." if summary["shared_teacher"] else ""),
        "Cells: success rate / E_mpkpe (mm) ± 95 % CI over episodes.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for name, by_proto in summary["results"].items():
        inf = summary["policies"].get(name, {})
        row_seeds = sorted({k for cell in by_proto.values() for k in cell.get("seeds", {})}) or ["-"]
        for k in row_seeds:
            its = [
                str(trained[f"{c}/{name}/seed{k}"]["iterations"])
                for c in summary["clips"]
                if f"{c}/{name}/seed{k}" in trained
            ]
            row = [
                name,
                k,
                " / ".join(its) or "-",
                f"{inf.get('params', 0) / 1e6:.2f}M",
                f"{inf.get('latency_ms_b1', float('nan')):.2f}",
                f"{inf.get('mflops_per_forward', float('nan')):.1f}",
            ]
            row += [_success_error(by_proto.get(p, {}).get("seeds", {}).get(k)) for p in protos]
            lines.append("| " + " | ".join(row) + " |")
    claims = summary.get("claims") or []
    if claims:
        lines += [
            "",
            "| claim | paper | Δ E_mpkpe (mm) per seed, ± 95 % CI | verdict |",
            "|---|---|---|---|",
        ]
        for c in claims:
            parts = []
            for pair in c["pairs"]:
                diffs = ", ".join(f"{v['diff_mm']:+.1f} ± {v['ci_mm']:.1f}" for v in pair["per_seed"].values())
                parts.append(f"{pair['a']} − {pair['b']}: {diffs}")
            claim = c["claim"] + (f" (margin {c['margin_mm']:g} mm)" if c.get("margin_mm") else "")
            lines.append(f"| {claim} | {c['paper']} | {'; '.join(parts)} | **{c['verdict']}** |")
    return "\n".join(lines) + "\n"


def render_table(res: dict) -> str:
    """The Markdown table (with its caption line) of one results file."""
    for key in PROVENANCE:
        if key not in res:
            raise ValueError(f"results file lacks {key!r}")
    if res.get("kind") == "experiment":
        # training: every row's recorded training wall clock, by whichever call trained it
        trained = f"training {res['training_min']} min" if res.get("training_min") else "checkpoints trained earlier"
        caption = (
            f"Commit `{res['commit']}`, {res['date']}, {res['machine']}; {trained}, evaluation "
            f"{res['evaluation_min']} min: `{res['command']}`"
        )
        return caption + "\n\n" + experiment_table(res)
    caption = (
        f"Commit `{res['commit']}`, {res['date']}, {res['machine']}, seed {res['seed']}, "
        f"{res['wall_clock_min']} min: `{res['command']}`"
    )
    if res.get("verdict"):
        caption += f"; verdict: {res['verdict']}"
    if res.get("note"):
        caption += f" ({res['note']})"
    if len(res.get("per_clip") or {}) > 1:  # one policy for many clips: a row per clip, the pooled row last
        return caption + "\n\n" + clip_table(res) + "\n"
    lines = [
        caption,
        "",
        "| policy | protocol | success | E_mpkpe (mm) | root-relative (mm) | end drift (m) | episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for policy, label in POLICIES.items():
        for proto, row in res["results"][policy].items():
            success = _with_ci(row["success_rate"], row["success_rate_ci"], ".2f")
            mpkpe = _with_ci(row["mpkpe_mm"], row["mpkpe_mm_ci"], ".1f")
            drift = _num(row["end_xy_error_m"], ".2f") if row.get("end_xy_episodes") else "-"
            lines.append(
                f"| {label} | {proto} | {success} | {mpkpe} | {_num(row['r_mpkpe_mm'], '.1f')} | {drift} | "
                f"{row['num_episodes']} |"
            )
    return "\n".join(lines) + "\n"


#: the per-clip table's columns: (policy, protocol) pairs, the main job's targets
CLIP_TABLE_COLUMNS = (("teacher", "clean"), ("student_masked", "mask"), ("student_unmasked", "mask"))


def clip_table(res: dict) -> str:
    """A row per clip of a multi-clip run: success / E_mpkpe (mm) ± 95 % CI of the teacher clean and
    of both students under masking; the last row pools the clips (the run's overall results)."""
    head = ["clip"] + [f"{POLICIES[p]}, {proto}" for p, proto in CLIP_TABLE_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = [*((f"`{clip}`", by_policy) for clip, by_policy in res["per_clip"].items()), ("all clips", res["results"])]
    for label, by_policy in rows:
        cells = [_success_error(by_policy.get(p, {}).get(proto)) for p, proto in CLIP_TABLE_COLUMNS]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    return "\n".join(lines)


def update_markdown(text: str, results_dir: Path) -> str:
    """``text`` with every results block re-rendered from ``results_dir / NAME.json``."""

    def fill(m: re.Match) -> str:
        path = Path(results_dir) / f"{m.group('name')}.json"
        if not path.is_file():
            raise FileNotFoundError(f"results block {m.group('name')!r} has no results file {path}")
        return m.group(1) + render_table(json.loads(path.read_text())) + m.group(4)

    return BLOCK.sub(fill, text)


def blocks(text: str) -> list[str]:
    """The names of the results blocks in ``text``, in order."""
    return [m.group("name") for m in BLOCK.finditer(text)]
