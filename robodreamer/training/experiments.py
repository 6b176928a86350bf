"""The paper's comparisons as experiments: variants of the two-stage training, one table each.

An :class:`Experiment` is a list of :class:`Variant` (student and, optionally, teacher
config overrides) plus the protocols to evaluate them under. :func:`run_experiment`
trains what is missing (resumable: a finished ``teacher.pt`` / ``student.pt`` is reused),
evaluates every variant on every clip, and writes ``results.json``, ``table.md`` and plots
into the experiment's folder::

    OUT/<clip label>/teacher[_<variant>]/teacher.pt   (clip label: clip_spec_label of the clip spec)
    OUT/<clip label>/<variant>/student.pt
    OUT/results.json, OUT/table.md, OUT/*.png

Scales (``preset``):

- ``cpu``: one teacher per clip (the CPU teacher preset, or an existing checkpoint given
  with ``teachers={clip: path}``) shared by all variants; each student 40 DAgger
  iterations (64 envs x 24 steps, about 2 min on a quiet 2-core CPU); 24 evaluation
  episodes per variant, protocol and clip. Experiments that vary the teacher (backbones
  with ``teacher_per_variant``) share the Mamba teacher at this scale and say so.
- ``paper``: the paper's budgets (4096 envs; teacher and student presets "paper"), one
  teacher per variant where the variant changes the teacher, 4096 evaluation episodes.
- ``smoke``: seconds, for tests.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from robodreamer.evaluation.protocols import EvalConfig, evaluate, parse_protocol
from robodreamer.evaluation.rollout import EpisodeStats
from robodreamer.motion.library import clip_spec_label
from robodreamer.training.config import apply_overrides, preset


@dataclass
class Variant:
    """One row of an experiment's table."""

    name: str
    student: dict = field(default_factory=dict)  # StudentConfig overrides
    teacher: dict = field(default_factory=dict)  # TeacherConfig overrides (paper scale / teacher_per_variant)
    note: str = ""


@dataclass
class Experiment:
    name: str
    paper_ref: str  # the paper's table / figure
    variants: list[Variant]
    protocols: tuple[str, ...]
    teacher_per_variant: bool = False  # at paper scale each variant trains its own teacher
    description: str = ""


def _backbones() -> list[Variant]:
    return [Variant(b, {"backbone": b}, {"backbone": b}) for b in ("mlp", "transformer", "gru", "lstm", "mamba")]


EXPERIMENTS: dict[str, Experiment] = {
    "backbones": Experiment(
        "backbones",
        "Tables 'MLP/Transformer/Mamba' and 'O(1) backbones' (GRU, LSTM); chunking on MLP/Transformer",
        _backbones(),
        ("clean", "mask", "blackout", "chunk:2", "chunk:3"),
        teacher_per_variant=True,
        description="Identical two-stage training (masked DAgger + consistency) with each backbone at about equal "
        "parameter count; latency and FLOPs per forward.",
    ),
    "masking": Experiment(
        "masking",
        "Ablation 'masking / consistency' (masked predictive distillation drives the gain)",
        [
            Variant("masked", {}),
            Variant("unmasked", {"masking": False}),
            Variant("masked_no_consistency", {"lambda_cons": 0.0}),
            Variant("masked_proprio_scope", {"mask_scope": "proprio"}),
        ],
        ("clean", "mask", "blackout", "refine"),
        description="Student trained with / without masking, without the consistency loss, and hiding only the "
        "sensed terms (the reference command stays visible).",
    ),
    "chunking": Experiment(
        "chunking",
        "Table 'chunk size' (K = 1..5, with/without consistency, k sampled in [1,3], [1,4], [1,5])",
        [Variant(f"k1-{m}", {"mask_len": m}) for m in (3, 4, 5)]
        + [Variant(f"k1-{m}_no_consistency", {"mask_len": m, "lambda_cons": 0.0}) for m in (3, 5)],
        ("chunk:1", "chunk:2", "chunk:3", "chunk:4", "chunk:5"),
        description="Explicit action chunking of students trained with trailing masks m ~ U{1..m_max}.",
    ),
    "history": Experiment(
        "history",
        "Figure 'history length h'",
        [Variant(f"h{h}", {"history": h}) for h in (20, 25, 30, 35, 40, 45)],
        ("clean", "mask"),
        description="Student history length h (the teacher keeps its own).",
    ),
    "mask_prob": Experiment(
        "mask_prob",
        "Figure 'max mask probability c'",
        [Variant(f"c{c}", {"mask_prob": c}) for c in (0.3, 0.4, 0.5, 0.6)],
        ("clean", "mask"),
        description="Maximum per-batch masking probability c of the student's training.",
    ),
    "layers": Experiment(
        "layers",
        "Figure 'Mamba layers'",
        [Variant(f"layers{n}", {"layers": n}, {"layers": n}) for n in (1, 2, 3, 4)],
        ("clean", "mask"),
        teacher_per_variant=True,
        description="Number of Mamba layers.",
    ),
    "chunking_baselines": Experiment(
        "chunking_baselines",
        "Action chunking on the MLP and Transformer baselines",
        [Variant(b, {"backbone": b, "mask_len": 3}, {"backbone": b}) for b in ("mlp", "transformer", "mamba")],
        ("chunk:1", "chunk:2", "chunk:3"),
        teacher_per_variant=True,
        description="Students trained with k in [1,3], evaluated with chunk sizes 1-3.",
    ),
}

SCALES = {
    "cpu": {
        "teacher_preset": "cpu",
        "student_preset": "cpu",
        "student": {"iterations": 40, "max_minutes": None, "beta_iterations": 20, "save_every": 20},
        "teacher": {},
        "episodes": 24,
        "episode_s": 10.0,
        "teacher_per_variant": False,
    },
    "paper": {
        "teacher_preset": "paper",
        "student_preset": "paper",
        "student": {},
        "teacher": {},
        "episodes": 4096,
        "episode_s": 10.0,
        "teacher_per_variant": True,
    },
    "smoke": {
        "teacher_preset": "smoke",
        "student_preset": "smoke",
        "student": {"iterations": 1},
        "teacher": {"iterations": 1},
        "episodes": 2,
        "episode_s": 0.3,
        "teacher_per_variant": False,
    },
}


def student_config(variant: Variant, scale: str, clip: str, extra: list[str] = ()):
    s = SCALES[scale]
    cfg = preset("student", s["student_preset"], clip=clip, **s["student"])
    for k, v in variant.student.items():
        if not hasattr(cfg, k):
            raise ValueError(f"variant {variant.name!r}: unknown student field {k!r}")
        setattr(cfg, k, v)
    cfg.wandb = "disabled" if scale == "smoke" else cfg.wandb
    return apply_overrides(cfg, list(extra))


def teacher_config(variant: Variant | None, scale: str, clip: str, extra: list[str] = ()):
    s = SCALES[scale]
    cfg = preset("teacher", s["teacher_preset"], clip=clip, **s["teacher"])
    for k, v in (variant.teacher if variant else {}).items():
        setattr(cfg, k, v)
    cfg.wandb = "disabled" if scale == "smoke" else cfg.wandb
    return apply_overrides(cfg, list(extra))


def latency_ms(policy: torch.nn.Module, obs_dim: int, window: int, repeats: int = 50) -> float:
    """Median batch-1 forward time (ms) of a windowed policy, in this process."""
    x, v = torch.randn(1, window, obs_dim), torch.ones(1, window, dtype=torch.bool)
    m = torch.zeros(1, window, dtype=torch.bool)
    times = []
    with torch.no_grad():
        for i in range(repeats + 5):
            t0 = time.perf_counter()
            policy(x, v, m)
            if i >= 5:
                times.append(time.perf_counter() - t0)
    return 1000.0 * sorted(times)[len(times) // 2]


def run_experiment(
    name: str,
    out_dir: str | Path,
    clips: list[str],
    scale: str = "cpu",
    teachers: dict[str, str] | None = None,
    variants: list[str] | None = None,
    set_student: list[str] = (),
    set_teacher: list[str] = (),
    episodes: int | None = None,
    train_only: bool = False,
) -> dict:
    """Train and evaluate experiment ``name`` (see EXPERIMENTS) on ``clips``; write its table."""
    from robodreamer.benchmarks.policy_bench import policy_macs
    from robodreamer.training.policies import load_student, load_teacher
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose from {sorted(EXPERIMENTS)}")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; choose from {sorted(SCALES)}")
    exp = EXPERIMENTS[name]
    chosen = [v for v in exp.variants if variants is None or v.name in variants]
    if variants is not None and len(chosen) != len(variants):
        raise ValueError(f"unknown variants {sorted(set(variants) - {v.name for v in exp.variants})} for {name!r}")
    for p in exp.protocols:
        parse_protocol(p)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    per_variant_teacher = exp.teacher_per_variant and SCALES[scale]["teacher_per_variant"]
    teachers = dict(teachers or {})
    t_start = time.perf_counter()
    timing: dict[str, float] = {}

    def teacher_for(clip: str, variant: Variant) -> Path:
        key = f"teacher_{variant.name}" if per_variant_teacher and variant.teacher else "teacher"
        if key == "teacher" and clip in teachers:
            return Path(teachers[clip])
        path = out / clip_spec_label(clip) / key / "teacher.pt"
        if not path.is_file():
            tcfg = teacher_config(variant if key != "teacher" else None, scale, clip, set_teacher)
            print(f"== [{name}] teacher for clip '{clip}' ({key}: {tcfg.backbone}, h={tcfg.history}) ==", flush=True)
            t0 = time.perf_counter()
            train_teacher(tcfg, path.parent, resume=(path.parent / "latest.pt").is_file())
            timing[f"{clip}/{key}"] = time.perf_counter() - t0
        return path

    students: dict[tuple[str, str], Path] = {}
    for clip in clips:
        for v in chosen:
            tpath = teacher_for(clip, v)
            path = out / clip_spec_label(clip) / v.name / "student.pt"
            if not path.is_file():
                scfg = student_config(v, scale, clip, set_student)
                print(
                    f"== [{name}] student '{v.name}' on '{clip}' ({scfg.backbone}, h={scfg.history}, "
                    f"masking={scfg.masking}, m<={scfg.mask_len}, λ_cons={scfg.lambda_cons}) ==",
                    flush=True,
                )
                t0 = time.perf_counter()
                distill_student(scfg, tpath, path.parent, resume=(path.parent / "latest.pt").is_file())
                timing[f"{clip}/{v.name}"] = time.perf_counter() - t0
            students[(clip, v.name)] = path
    if train_only:
        return {"trained": {f"{c}/{n}": str(p) for (c, n), p in students.items()}}

    ecfg = EvalConfig(num_envs=episodes or SCALES[scale]["episodes"], episode_s=SCALES[scale]["episode_s"])
    results: dict = {}
    info: dict = {}
    t_eval = time.perf_counter()

    def load(clip: str, v: Variant):
        if v.name == "teacher":
            return ("teacher", *load_teacher(teacher_for(clip, chosen[-1])))
        return ("student", *load_student(students[(clip, v.name)]))

    for v in chosen + [Variant("teacher")]:
        loaded = {clip: load(clip, v) for clip in clips}  # (kind, policy, cfg), once per clip
        kind, pol, cfg = loaded[clips[0]]
        info[v.name] = {
            "kind": kind,
            "backbone": cfg.backbone,
            "history": cfg.history,
            "params": sum(p.numel() for p in pol.parameters()),
            "mflops_per_forward": 2 * policy_macs(pol, cfg.history) / 1e6,
            "latency_ms_b1": latency_ms(pol, pol.obs_dim, cfg.history),
        }
        results[v.name] = {}
        for proto in exp.protocols:
            label = parse_protocol(proto).label
            stats, per_clip = [], {}
            for clip in clips:
                kind, pol, cfg = loaded[clip]
                if label.startswith("chunk:") and parse_protocol(label).chunk > cfg.history:
                    continue
                c = dataclasses.replace(ecfg, clip=clip, mask_len=min(ecfg.mask_len, cfg.history))
                s = evaluate(kind, pol, label, c, history=cfg.history)
                stats.append(s)
                per_clip[clip] = s.to_report()
                r = per_clip[clip]
                print(
                    f"[{name} eval {time.perf_counter() - t_eval:5.0f}s] {v.name:>24s} {label:>9s} {clip:>10s}: "
                    f"E_mpkpe {r['mpkpe_mm']:6.1f} ± {r['mpkpe_mm_ci']:4.1f} mm  length {r['episode_length']:5.1f}",
                    flush=True,
                )
            if stats:
                results[v.name][label] = {"overall": EpisodeStats.pool(stats).to_report(), "per_clip": per_clip}
    summary = {
        "experiment": name,
        "paper_ref": exp.paper_ref,
        "description": exp.description,
        "scale": scale,
        "clips": clips,
        "protocols": [parse_protocol(p).label for p in exp.protocols],
        "shared_teacher": not per_variant_teacher,
        "teachers": {c: str(teacher_for(c, chosen[-1])) for c in clips},
        "eval": dataclasses.asdict(ecfg),
        "policies": info,
        "results": results,
        "training_s": timing,
        "evaluation_s": time.perf_counter() - t_eval,
        "wall_clock_s": time.perf_counter() - t_start,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    (out / "table.md").write_text(experiment_table(summary))
    _plots(summary, out)
    print(f"[{name}] wrote {out / 'table.md'} and {out / 'results.json'}")
    return summary


def experiment_table(summary: dict) -> str:
    """Markdown: one row per variant; E_mpkpe ± CI (mm) and episode length per protocol."""
    protos = summary["protocols"]
    head = (
        ["variant", "params", "latency b1 (ms)", "MFLOPs"]
        + [f"{p} E_mpkpe (mm)" for p in protos]
        + [f"{p} length" for p in protos]
    )
    lines = [
        f"### {summary['experiment']} ({summary['scale']} scale; clips {', '.join(summary['clips'])})",
        "",
        summary["description"] + (" All variants share one teacher per clip." if summary["shared_teacher"] else ""),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for name, by_proto in summary["results"].items():
        inf = summary["policies"].get(name, {})
        row = [
            name,
            f"{inf.get('params', 0) / 1e6:.2f}M",
            f"{inf.get('latency_ms_b1', float('nan')):.2f}",
            f"{inf.get('mflops_per_forward', float('nan')):.1f}",
        ]
        for key in ("mpkpe_mm", "episode_length"):
            for p in protos:
                r = by_proto.get(p, {}).get("overall")
                row.append("–" if r is None else f"{r[key]:.1f} ± {r[key + '_ci']:.1f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _plots(summary: dict, out: Path) -> None:
    from robodreamer.evaluation import plots as P

    res = summary["results"]
    try:  # matplotlib is an optional extra
        if any(p.startswith("chunk:") for p in summary["protocols"]):
            P.plot_chunk_curve(res, out / "chunking_mpkpe.png")
        bars = [p for p in summary["protocols"] if not p.startswith("chunk:")]
        if bars:
            P.plot_protocol_bars(
                res,
                out / "bars_mpkpe.png",
                protocols=bars,
                title=f"{summary['experiment']}: E_mpkpe per variant and protocol",
            )
    except ImportError:
        pass
