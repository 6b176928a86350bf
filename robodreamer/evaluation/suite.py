"""The evaluation suite: policies x protocols x clips -> JSON + markdown report (+ plots).

``run_suite`` evaluates every policy under every protocol on every clip (one episode per
env, ``EvalConfig.num_envs`` episodes each), pools the clips into an "overall" row and
returns a plain dict that ``write_report`` turns into ``results.json`` and ``report.md``::

    {"config": {...}, "clips": [...], "protocols": [...],
     "results": {policy: {protocol: {"overall": report, "per_clip": {clip: report}}}},
     "event": {...}}   # optional, see masking_event_traces

A ``report`` is ``EpisodeStats.to_report()``: the paper's units (E_mpkpe mm, E_mpjpe
rad x 1000, E_vel m/s, E_yaw-vel rad/s), success rate, episode length (steps), action
smoothness, each with ``<name>_ci`` = half-width of its 95 % CI over episodes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from robodreamer.evaluation.protocols import EvalConfig, evaluate, parse_protocol
from robodreamer.evaluation.rollout import EpisodeStats

DEFAULT_PROTOCOLS = (
    "clean",
    "mask",
    "blackout",
    "chunk:1",
    "chunk:2",
    "chunk:3",
    "chunk:4",
    "chunk:5",
    "refine",
    "sim2sim",
)
BASELINES = ("pd_replay", "zero", "windowed_pd_replay")


@dataclass
class PolicyEntry:
    """One policy of a suite: its display ``name``, ``kind`` (student | teacher | a baseline)
    and the TemporalPolicy (None for baselines); ``history`` = its window length."""

    name: str
    kind: str
    policy: torch.nn.Module | None = None
    history: int = 35
    source: str = ""
    clip: str | None = None  # the clip it was trained on


def load_entries(
    checkpoints: list[str], names: list[str] | None = None, baselines: list[str] = ()
) -> list[PolicyEntry]:
    """PolicyEntries for checkpoint paths (names default to the run folder) and baselines."""
    from robodreamer.training.policies import load_policy

    if names and len(names) != len(checkpoints):
        raise ValueError(f"got {len(names)} names for {len(checkpoints)} checkpoints")
    entries = []
    for i, path in enumerate(checkpoints):
        policy, cfg, kind = load_policy(path)
        name = names[i] if names else Path(path).parent.name or Path(path).stem
        entries.append(PolicyEntry(name, kind, policy, cfg.history, str(path), cfg.clip))
    for b in baselines:
        if b not in BASELINES:
            raise ValueError(f"unknown baseline {b!r}; choose from {BASELINES}")
        entries.append(PolicyEntry(b, b, None, 10))
    seen = set()
    for e in entries:
        if e.name in seen:
            raise ValueError(f"two policies are named {e.name!r}; pass --names")
        seen.add(e.name)
    return entries


def run_suite(
    entries: list[PolicyEntry],
    protocols=DEFAULT_PROTOCOLS,
    clips: list[str] | None = None,
    cfg: EvalConfig | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate every entry under every protocol on every clip (see the module docstring).

    ``clips`` are clip specs (built-in names, files, folders, globs, index files, comma
    lists); each is expanded into its clips, which are evaluated one by one and pooled
    (``"overall"``). Per-clip reports are keyed by the clip's label (see
    :func:`~robodreamer.motion.library.expand_clip_items`); ``"clip_sources"`` maps labels to files.
    """
    from robodreamer.motion.library import expand_clip_items

    cfg = cfg or EvalConfig()
    items = expand_clip_items(list(clips or [cfg.clip]))
    sources = dict(items)
    clips = [label for label, _ in items]
    parsed = [parse_protocol(p) for p in protocols]
    results: dict = {}
    t0 = time.perf_counter()
    total, done = len(entries) * len(parsed) * len(clips), 0
    for e in entries:
        results[e.name] = {}
        for p in parsed:
            if p.name in ("chunk", "refine") and e.kind in ("pd_replay", "zero"):
                continue  # not windowed: the inference modes do not apply
            if p.name == "chunk" and p.chunk > e.history or p.name == "refine" and e.history < 3:
                continue
            per_clip, stats = {}, []
            for clip in clips:
                s = evaluate(e.kind, e.policy, p, dataclasses.replace(cfg, clip=sources[clip]), history=e.history)
                stats.append(s)
                per_clip[clip] = s.to_report()
                done += 1
                if progress:
                    r = per_clip[clip]
                    print(
                        f"[evaluate {done}/{total} {time.perf_counter() - t0:5.0f}s] {e.name:>18s} {p.label:>12s} "
                        f"{clip:>14s}: E_mpkpe {r['mpkpe_mm']:6.1f} ± {r['mpkpe_mm_ci']:4.1f} mm  "
                        f"length {r['episode_length']:5.1f}  success {r['success_rate']:.2f}",
                        flush=True,
                    )
            results[e.name][p.label] = {"overall": EpisodeStats.pool(stats).to_report(), "per_clip": per_clip}
    return {
        "config": dataclasses.asdict(cfg),
        "clips": clips,
        "clip_sources": sources,
        "protocols": [p.label for p in parsed],
        "policies": {e.name: {"kind": e.kind, "history": e.history, "source": e.source} for e in entries},
        "results": results,
        "wall_clock_s": time.perf_counter() - t0,
    }


@torch.no_grad()
def masking_event_traces(
    entries: list[PolicyEntry], clip: str, cfg: EvalConfig, start: int = 50, length: int = 10, metric: str = "mpkpe"
) -> dict:
    """Per-step tracking error around one abrupt blackout of ``length`` steps at step ``start``.

    Every policy runs twice from the same seeds: clean and with the scripted blackout
    ``blackout:length@start``. Returns ``{"start", "length", "metric", "dt",
    "traces": {name: {"clean": [T], "event": [T]}}}`` with the per-step mean over the
    episodes still alive (NaN once all ended), SI units.
    """
    out = {
        "start": start,
        "length": length,
        "metric": metric,
        "clip": clip,
        "dt": 0.02,
        "num_episodes": cfg.num_envs,
        "traces": {},
    }
    ecfg = dataclasses.replace(cfg, clip=clip)
    for e in entries:
        tr = {}
        for label, proto in (("clean", "clean"), ("event", f"blackout:{length}@{start}")):
            s = evaluate(e.kind, e.policy, proto, ecfg, history=e.history, record_trace=(metric,))
            v = torch.tensor(s.trace[metric], dtype=torch.float64)  # (T, N)
            alive = ~v.isnan()
            mean = torch.where(alive, v, 0).sum(1) / alive.sum(1).clamp_min(1)
            mean[alive.sum(1) == 0] = float("nan")
            tr[label] = mean.tolist()
            tr[label + "_alive"] = alive.sum(1).tolist()
        out["traces"][e.name] = tr
    return out


COLUMNS = (
    ("success_rate", "success", "{:.2f}"),
    ("episode_length", "length (steps)", "{:.1f}"),
    ("mpkpe_mm", "E_mpkpe (mm)", "{:.1f}"),
    ("mpjpe", "E_mpjpe (rad×1000)", "{:.1f}"),
    ("vel", "E_vel (m/s)", "{:.3f}"),
    ("yaw_vel", "E_yaw-vel (rad/s)", "{:.3f}"),
    ("smoothness", "smoothness", "{:.3f}"),
    ("end_xy_error_m", "end drift (m)", "{:.2f}"),
    ("lag_m", "lag (m)", "{:.3f}"),
)


def _cell(rep: dict, key: str, fmt: str) -> str:
    v = rep.get(key)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    ci = rep.get(key + "_ci")
    return fmt.format(v) + (f" ± {fmt.format(ci)}" if ci is not None and not math.isnan(ci) else "")


def markdown_table(results: dict, which: str = "overall", clip: str | None = None) -> str:
    """Rows policy x protocol; ``which="per_clip"`` with ``clip`` for one clip's table."""
    head = "| policy | protocol | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for name, by_proto in results.items():
        for proto, rec in by_proto.items():
            rep = rec["overall"] if which == "overall" else rec["per_clip"].get(clip)
            if rep is None:
                continue
            lines.append(f"| {name} | {proto} | " + " | ".join(_cell(rep, k, f) for k, _, f in COLUMNS) + " |")
    return "\n".join(lines)


#: above this many clips the report has one compact per-clip table instead of a section per clip
MAX_CLIP_SECTIONS = 8
PER_CLIP_COLUMNS = (
    ("success_rate", "success", "{:.2f}"),
    ("episode_length", "length (steps)", "{:.1f}"),
    ("mpkpe_mm", "E_mpkpe (mm)", "{:.1f}"),
)


def per_clip_table(results: dict, clips: list[str]) -> str:
    """Markdown table with one row per (clip, policy, protocol), clips in the given order:
    success rate, episode length and E_mpkpe with their 95 % CI half-widths."""
    head = "| clip | policy | protocol | " + " | ".join(c[1] for c in PER_CLIP_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(PER_CLIP_COLUMNS) + 3)]
    for clip in clips:
        for name, by_proto in results.items():
            for proto, rec in by_proto.items():
                rep = rec["per_clip"].get(clip)
                if rep is not None:
                    lines.append(
                        f"| {clip} | {name} | {proto} | "
                        + " | ".join(_cell(rep, k, f) for k, _, f in PER_CLIP_COLUMNS)
                        + " |"
                    )
    return "\n".join(lines)


def write_report(suite: dict, out_dir: str | Path, title: str = "RoboDreamer evaluation", plots: bool = True) -> dict:
    """Write ``results.json``, ``report.md`` and (with matplotlib) the plots; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "results.json", "markdown": out / "report.md"}
    with open(paths["json"], "w") as f:
        json.dump(suite, f, indent=1)
    cfg = suite["config"]
    md = [
        f"# {title}",
        "",
        f"{cfg['num_envs']} episodes per policy, protocol and clip, each up to {cfg['episode_s']:g} s from frame 0 "
        f"(evaluation preset: {_starts_text(cfg.get('starts', 'exact'))}, no pushes but in `push`, startup "
        f"randomisation and actor noise on). "
        f"Clips: {', '.join(suite['clips'])}. Mean ± half-width of the 95 % CI over episodes. "
        f"E_mpkpe/E_mpjpe/E_vel/E_yaw-vel are averaged over each episode's alive steps; smoothness = mean "
        f"‖a_t − a_(t−1)‖ (raw action units).",
        "",
        "Protocols: " + ", ".join(suite["protocols"]) + f" (mask: c = {cfg['mask_prob']}, m <= {cfg['mask_len']}; "
        f"blackout: {cfg['blackout_len']} steps, start probability {cfg['blackout_prob']} per step; sim2sim: "
        f"{_sim2sim_text(cfg['sim2sim'])}).",
        "",
        "## All clips",
        "",
        markdown_table(suite["results"]),
        "",
    ]
    if 1 < len(suite["clips"]) <= MAX_CLIP_SECTIONS:
        for clip in suite["clips"]:
            md += [f"## Clip `{clip}`", "", markdown_table(suite["results"], "per_clip", clip), ""]
    elif len(suite["clips"]) > MAX_CLIP_SECTIONS:
        md += [f"## Per clip ({len(suite['clips'])} clips)", "", per_clip_table(suite["results"], suite["clips"]), ""]
    if plots:
        from robodreamer.evaluation import plots as P

        figs = P.suite_plots(suite, out)
        paths.update(figs)
        if figs:
            md += ["## Plots", ""] + [f"![{k}]({Path(v).name})" for k, v in figs.items()] + [""]
    with open(paths["markdown"], "w") as f:
        f.write("\n".join(md))
    return paths


def _starts_text(starts: str) -> str:
    if starts == "field":
        return "field starts (mjlab's evaluation: reset pose, velocity and ±0.1 rad joint perturbation on)"
    return "exact starts (no reset perturbation)"


def _sim2sim_text(s: dict) -> str:
    return (
        f"foot friction U{tuple(s['foot_friction'])}, {s['integrator']} integrator, {s['iterations']}/"
        f"{s['ls_iterations']} solver iterations, kp x{s['kp_scale']}, kd x{s['kd_scale']}, link masses "
        f"x{s['mass_scale']}, action delay {5 * s['delay_substeps'][0]}-{5 * s['delay_substeps'][1]} ms"
    )
