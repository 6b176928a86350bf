"""The paper's comparisons as experiments: variants of the two-stage training, one table each.

An :class:`Experiment` is a list of :class:`Variant` (student and, optionally, teacher
config overrides) plus the protocols to evaluate them under. :func:`run_experiment`
trains what is missing (resumable: a finished ``teacher.pt`` / ``student.pt`` is reused),
evaluates every variant on every clip, and writes ``results.json``, ``table.md`` and plots
into the experiment's folder::

    OUT/<clip label>/teacher[_<variant>]/teacher.pt   (clip label: clip_spec_label of the clip spec)
    OUT/<clip label>/<variant>/seed<k>/{student.pt, variant.json}
    OUT/results.json, OUT/table.md, OUT/*.png

Scales (``preset``):

- ``cpu``: one teacher per clip (the CPU teacher preset, or an existing checkpoint given
  with ``teachers={clip: path}``) shared by all variants; each student at the main job's
  student budget (the ``cpu`` student preset: 230,400 env steps, 150 DAgger iterations),
  once per student seed (0 and 1); 64 evaluation episodes per variant, seed, protocol and
  clip. Experiments that vary the teacher (backbones with ``teacher_per_variant``) share the
  Mamba teacher at this scale and say so.
- ``paper``: the paper's budgets (4096 envs; teacher and student presets "paper"), one
  teacher per variant where the variant changes the teacher, 4096 evaluation episodes.
- ``smoke``: seconds, for tests.

Each experiment's claims (:class:`Claim`: the paper's, as comparisons of E_mpkpe between two
cells) are judged per seed by :func:`claim_verdicts` and written into ``results.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from robodreamer.evaluation.protocols import EvalConfig, evaluate, parse_protocol
from robodreamer.evaluation.results_tables import experiment_table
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


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims as comparisons of E_mpkpe: in every pair ``(a, b)`` the first
    operand should track better than the second by more than ``-margin_mm`` mm (``margin_mm`` > 0:
    "a costs at most margin_mm over b"). An operand is ``"variant@protocol"``. :func:`claim_verdicts`
    judges it over the student seeds."""

    name: str
    paper: str  # the paper's direction, in a few words
    pairs: tuple[tuple[str, str], ...]
    margin_mm: float = 0.0


@dataclass
class Experiment:
    name: str
    paper_ref: str  # the paper's table / figure
    variants: list[Variant]
    protocols: tuple[str, ...]
    teacher_per_variant: bool = False  # at paper scale each variant trains its own teacher
    description: str = ""
    claims: tuple[Claim, ...] = ()
    #: a variant with teacher overrides trains its own teacher at every scale, cpu included
    own_teacher_at_every_scale: bool = False


def _backbone_claims() -> tuple[Claim, ...]:
    return tuple(
        Claim(
            f"Mamba tracks better than {b} under masking, blackouts and chunking",
            "Mamba has the lowest error of the backbones",
            tuple((f"mamba@{p}", f"{b}@{p}") for p in ("mask", "blackout", "chunk:3")),
        )
        for b in ("mlp", "transformer", "gru", "lstm")
    )


def _consistency_claim(name: str, with_loss: str, without: str, k_max: int) -> Claim:
    """The consistency loss lowers the error of chunks K = 2..k_max (``with_loss`` against ``without``)."""
    return Claim(
        name,
        "with the loss the error is lower, more so as K grows",
        tuple((f"{with_loss}@chunk:{k}", f"{without}@chunk:{k}") for k in range(2, k_max + 1)),
    )


def _backbones() -> list[Variant]:
    return [Variant(b, {"backbone": b}, {"backbone": b}) for b in ("mlp", "transformer", "gru", "lstm", "mamba")]


EXPERIMENTS: dict[str, Experiment] = {
    "backbones": Experiment(
        "backbones",
        "Tables 'MLP/Transformer/Mamba' and 'O(1) backbones' (GRU, LSTM); chunking on MLP/Transformer",
        _backbones(),
        ("clean", "mask", "blackout", "chunk:2", "chunk:3"),
        teacher_per_variant=True,
        description="Identical two-stage training (masked DAgger + consistency); GRU and LSTM sized to the Mamba's "
        "parameters (±1 %), MLP and Transformer at the paper's fixed sizes (see params); latency and FLOPs per forward.",
        claims=_backbone_claims(),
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
        claims=(
            Claim(
                "masked training lowers the error under masking and blackouts",
                "masking drives a substantial part of the robustness gain",
                (("masked@mask", "unmasked@mask"), ("masked@blackout", "unmasked@blackout")),
            ),
            Claim(
                "masked training costs at most 5 mm on clean sensing",
                "masking costs little clean",
                (("masked@clean", "unmasked@clean"),),
                margin_mm=5.0,
            ),
            Claim(
                "the consistency loss lowers the error under masking and blackouts",
                "consistency complements masking",
                (("masked@mask", "masked_no_consistency@mask"), ("masked@blackout", "masked_no_consistency@blackout")),
            ),
            Claim(
                "refinement tracks at least as well as plain inference under masking training",
                "refinement is smoother and more stable",
                (("masked@refine", "masked@clean"),),
                margin_mm=2.0,
            ),
        ),
    ),
    "chunking": Experiment(
        "chunking",
        "Table 'chunk size' (K = 1..5, with/without consistency, k sampled in [1,3], [1,4], [1,5])",
        [Variant(f"k1-{m}", {"mask_len": m}) for m in (3, 4, 5)]
        + [Variant(f"k1-{m}_no_consistency", {"mask_len": m, "lambda_cons": 0.0}) for m in (3, 5)],
        ("chunk:1", "chunk:2", "chunk:3", "chunk:4", "chunk:5", "refine"),
        description="Explicit action chunking of students trained with trailing masks m ~ U{1..m_max}.",
        claims=(
            *(
                _consistency_claim(
                    f"the consistency loss lowers the chunked error (trained with k in [1,{m}])",
                    f"k1-{m}",
                    f"k1-{m}_no_consistency",
                    m,
                )
                for m in (5, 3)
            ),
            Claim(
                "refinement tracks better than a 3-step open-loop chunk",
                "refinement is smoother and more stable than a longer open-loop chunk",
                (("k1-5@refine", "k1-5@chunk:3"),),
            ),
        ),
    ),
    "consistency": Experiment(
        "consistency",
        "Table 'chunk size' (w/ and w/o consistency loss), with the loss off in both stages",
        [
            Variant("consistency", {}),
            Variant("no_consistency", {"lambda_cons": 0.0}, {"ppo.lambda_cons": 0.0}),
        ],
        ("clean", "mask", "chunk:2", "chunk:3", "chunk:4", "chunk:5"),
        own_teacher_at_every_scale=True,
        description="The next-observation consistency loss on or off in the teacher's PPO update and in the "
        "student's distillation; no_consistency trains its own teacher at the same budget.",
        claims=(
            _consistency_claim(
                "the consistency loss (both stages) lowers the chunked error", "consistency", "no_consistency", 5
            ),
            Claim(
                "the consistency loss (both stages) lowers the error under masking",
                "consistency complements masking",
                (("consistency@mask", "no_consistency@mask"),),
            ),
        ),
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

#: budgets per scale; ``seeds``: the student seeds (each distils its own student from the same teacher)
SCALES = {
    "cpu": {
        "teacher_preset": "cpu",
        "student_preset": "cpu",
        # the main job's student budget (the student preset's env steps); only the checkpoint interval differs
        "student": {"save_every": 50},
        "teacher": {},
        "episodes": 64,
        "episode_s": 10.0,
        "teacher_per_variant": False,
        "seeds": (0, 1),
    },
    "paper": {
        "teacher_preset": "paper",
        "student_preset": "paper",
        "student": {},
        "teacher": {},
        "episodes": 4096,
        "episode_s": 10.0,
        "teacher_per_variant": True,
        "seeds": (0, 1),
    },
    "smoke": {
        "teacher_preset": "smoke",
        "student_preset": "smoke",
        "student": {"iterations": 1},
        "teacher": {"iterations": 1},
        "episodes": 2,
        "episode_s": 0.3,
        "teacher_per_variant": False,
        "seeds": (0,),
    },
}


def student_config(variant: Variant, scale: str, clip: str, extra: list[str] = ()):
    s = SCALES[scale]
    cfg = preset("student", s["student_preset"], clip=clip, **s["student"])
    try:  # the variant's fields are checked and validated as --set assignments are (teacher_config too)
        apply_overrides(cfg, [f"{k}={v!r}" for k, v in variant.student.items()])
    except ValueError as e:
        raise ValueError(f"variant {variant.name!r}: {e}") from None
    cfg.wandb = "disabled" if scale == "smoke" else cfg.wandb
    return apply_overrides(cfg, list(extra))


def teacher_config(variant: Variant | None, scale: str, clip: str, extra: list[str] = ()):
    s = SCALES[scale]
    cfg = preset("teacher", s["teacher_preset"], clip=clip, **s["teacher"])
    apply_overrides(cfg, [f"{k}={v!r}" for k, v in (variant.teacher if variant else {}).items()])
    cfg.wandb = "disabled" if scale == "smoke" else cfg.wandb
    return apply_overrides(cfg, list(extra))


def latency_ms(policy: torch.nn.Module, obs_dim: int, window: int, repeats: int = 200, warmup: int = 50) -> float:
    """Median batch-1 forward time (ms) of a windowed policy, in this process, after ``warmup``
    untimed calls. A rough figure: rows of one architecture in one experiment read 0.22-0.51 ms
    (2026-12-24); ``robodreamer benchmark policy`` is the paired measurement."""
    x, v = torch.randn(1, window, obs_dim), torch.ones(1, window, dtype=torch.bool)
    m = torch.zeros(1, window, dtype=torch.bool)
    times = []
    with torch.no_grad():
        for i in range(repeats + warmup):
            t0 = time.perf_counter()
            policy(x, v, m)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    return 1000.0 * sorted(times)[len(times) // 2]


#: the file beside each experiment student that says what it was trained from (its config and teacher)
STUDENT_IDENTITY = "variant.json"


def _student_identity(cfg, teacher_path: Path) -> dict:
    """What makes two experiment students the same: the whole student config and the teacher file."""
    return {
        "student": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "teacher": str(teacher_path.resolve()),
    }


def _finished_student_like(root: Path, identity: dict) -> Path | None:
    """A finished ``student.pt`` under ``root/*/*/*/seed*/`` whose identity file equals ``identity``."""
    if not root.is_dir():
        return None
    for marker in sorted(root.glob(f"*/*/*/seed*/{STUDENT_IDENTITY}")):
        student = marker.parent / "student.pt"
        if student.is_file():
            try:
                known = json.loads(marker.read_text())
                if {k: known.get(k) for k in identity} == identity:
                    return student
            except (OSError, ValueError):
                continue
    return None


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
    seeds: list[int] | None = None,
) -> dict:
    """Train and evaluate experiment ``name`` (see EXPERIMENTS) on ``clips``; write its table.

    Every variant is distilled once per student seed (``seeds``, default the scale's) from the
    same teacher. A finished student with the same config and teacher elsewhere under
    ``out_dir``'s parent folder (another experiment's, e.g. backbones' ``mamba`` and masking's
    ``masked``) is reused instead of trained again."""
    from robodreamer.benchmarks.policy_bench import policy_macs
    from robodreamer.training.checkpoint import load_payload
    from robodreamer.training.policies import load_teacher, student_from_payload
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
    per_variant_teacher = exp.own_teacher_at_every_scale or (
        exp.teacher_per_variant and SCALES[scale]["teacher_per_variant"]
    )
    teachers = dict(teachers or {})
    t_start = time.perf_counter()
    timing: dict[str, float] = {}

    def teacher_key(variant: Variant) -> str:
        return f"teacher_{variant.name}" if per_variant_teacher and variant.teacher else "teacher"

    def teacher_for(clip: str, variant: Variant) -> Path:
        key = teacher_key(variant)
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

    seeds = tuple(SCALES[scale]["seeds"] if seeds is None else seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {list(seeds)}")
    students: dict[tuple[str, str, int], Path] = {}
    for clip in clips:
        for v in chosen:
            tpath = teacher_for(clip, v)
            for seed in seeds:
                scfg = student_config(v, scale, clip, [*set_student, f"seed={seed}"])
                path = out / clip_spec_label(clip) / v.name / f"seed{seed}" / "student.pt"
                identity = _student_identity(scfg, tpath)
                same = None if path.is_file() else _finished_student_like(out.parent, identity)
                if same is not None:
                    print(f"== [{name}] student '{v.name}' seed {seed} on '{clip}': reusing {same} (same config)")
                    path = same
                elif not path.is_file():
                    print(
                        f"== [{name}] student '{v.name}' seed {seed} on '{clip}' ({scfg.backbone}, h={scfg.history}, "
                        f"masking={scfg.masking}, m<={scfg.mask_len}, λ_cons={scfg.lambda_cons}) ==",
                        flush=True,
                    )
                    path.parent.mkdir(parents=True, exist_ok=True)
                    marker = path.parent / STUDENT_IDENTITY
                    marker.write_text(json.dumps(identity, indent=1))
                    t0 = time.perf_counter()
                    distill_student(scfg, tpath, path.parent, resume=(path.parent / "latest.pt").is_file())
                    marker.write_text(json.dumps({**identity, "training_s": time.perf_counter() - t0}, indent=1))
                students[(clip, v.name, seed)] = path
                # this student's training wall clock, whenever (and by whichever experiment) it was trained
                marker = path.parent / STUDENT_IDENTITY
                done = json.loads(marker.read_text()).get("training_s") if marker.is_file() else None
                if done is not None:
                    timing[f"{clip}/{v.name}/seed{seed}"] = done
    if train_only:
        return {"trained": {f"{c}/{n}/seed{k}": str(p) for (c, n, k), p in students.items()}}

    ecfg = EvalConfig(num_envs=episodes or SCALES[scale]["episodes"], episode_s=SCALES[scale]["episode_s"])
    results: dict = {}
    info: dict = {}
    t_eval = time.perf_counter()
    # every distinct teacher is a row: "teacher" (shared) and "teacher_<variant>" (a variant's own)
    teacher_rows = {teacher_key(v): v for v in reversed(chosen)}
    teacher_path = {key: {clip: teacher_for(clip, v) for clip in clips} for key, v in teacher_rows.items()}

    budget_spent: dict[str, dict] = {}  # clip/variant/seed -> the iterations and env steps it trained

    def load_student_row(clip: str, v: Variant, seed: int):
        """("student", policy, cfg) of one checkpoint, read once; notes the budget it trained."""
        path = students[(clip, v.name, seed)]
        payload = load_payload(path)
        budget_spent[f"{clip}/{v.name}/seed{seed}"] = {
            "iterations": int(payload["step"]),
            "env_steps": payload.get("extra", {}).get("env_steps"),
        }
        return ("student", *student_from_payload(payload, path))

    def rows():  # (row name, seed label, clip -> loaded (kind, policy, cfg))
        for v in chosen:
            for seed in seeds:
                yield v.name, str(seed), {c: load_student_row(c, v, seed) for c in clips}
        for key in sorted(teacher_path):
            loaded = {c: ("teacher", *load_teacher(teacher_path[key][c])) for c in clips}
            yield key, str(loaded[clips[0]][2].seed), loaded

    for row, seed, loaded in rows():
        kind, pol, cfg = loaded[clips[0]]
        if row not in info:
            info[row] = {
                "kind": kind,
                "backbone": cfg.backbone,
                "history": cfg.history,
                "params": sum(p.numel() for p in pol.parameters()),
                "mflops_per_forward": 2 * policy_macs(pol, cfg.history) / 1e6,
                "latency_ms_b1": latency_ms(pol, pol.obs_dim, cfg.history),
            }
        by_proto = results.setdefault(row, {})
        for proto in exp.protocols:
            label = parse_protocol(proto).label
            stats, per_clip = [], {}
            for clip in clips:
                kind, pol, cfg = loaded[clip]
                if label.startswith("chunk:") and parse_protocol(label).chunk > cfg.history:
                    continue
                c = dataclasses.replace(ecfg, clip=clip, mask_len=min(ecfg.mask_len, cfg.history))
                st = evaluate(kind, pol, label, c, history=cfg.history)
                stats.append(st)
                per_clip[clip] = r = st.to_report()
                print(
                    f"[{name} eval {time.perf_counter() - t_eval:5.0f}s] {row:>22s} s{seed} {label:>9s} {clip:>10s}: "
                    f"success {r['success_rate']:.2f}  E_mpkpe {r['mpkpe_mm']:6.1f} ± {r['mpkpe_mm_ci']:4.1f} mm",
                    flush=True,
                )
            if stats:
                cell = by_proto.setdefault(label, {"overall": None, "seeds": {}, "per_clip": {}, "_stats": []})
                cell["seeds"][seed] = EpisodeStats.pool(stats).to_report()
                cell["per_clip"][seed] = per_clip
                cell["_stats"] += stats
    for by_proto in results.values():
        for cell in by_proto.values():
            cell["overall"] = EpisodeStats.pool(cell.pop("_stats")).to_report()
    summary = {
        "experiment": name,
        "paper_ref": exp.paper_ref,
        "description": exp.description,
        "scale": scale,
        "clips": clips,
        "seeds": list(seeds),
        "protocols": [parse_protocol(p).label for p in exp.protocols],
        "shared_teacher": not per_variant_teacher,
        "teachers": {key: {c: str(p) for c, p in paths.items()} for key, paths in teacher_path.items()},
        "student_budget": _student_budget(student_config(chosen[0], scale, clips[0], set_student)),
        "eval": dataclasses.asdict(ecfg),
        "policies": info,
        "results": results,
        "claims": claim_verdicts(exp.claims, results),
        "training_s": timing,
        "trained": budget_spent,
        "evaluation_s": time.perf_counter() - t_eval,
        "wall_clock_s": time.perf_counter() - t_start,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    (out / "table.md").write_text(experiment_table(summary))
    _plots(summary, out)
    print(f"[{name}] wrote {out / 'table.md'} and {out / 'results.json'}")
    return summary


def _student_budget(cfg) -> dict:
    """The student budget an experiment's rows share (env steps, iteration cap, wall-clock guard)."""
    return {
        "max_env_steps": cfg.max_env_steps,
        "iterations": cfg.iterations,
        "max_minutes": cfg.max_minutes,
        "num_envs": cfg.num_envs,
        "steps_per_env": cfg.steps_per_env,
    }


def _cell(results: dict, operand: str) -> dict | None:
    """``results[variant][protocol]`` of a ``"variant@protocol"`` operand (None: not measured)."""
    variant, _, proto = operand.partition("@")
    return results.get(variant, {}).get(proto)


def claim_verdicts(claims: tuple[Claim, ...], results: dict) -> list[dict]:
    """The verdict of each claim whose operands were all measured.

    Per pair ``(a, b)`` and seed: ``d = E_mpkpe(a) - E_mpkpe(b) - margin_mm`` with the
    half-width ``w = sqrt(ci_a^2 + ci_b^2)`` of its 95 % interval. The pair "holds" when
    ``d + w < 0`` for every seed, "does not hold" when ``d - w > 0`` for every seed, and is
    "not resolved" otherwise (a seed's interval covers 0, or the seeds disagree). The claim
    "holds" when every pair holds, "does not hold" when none holds and one does not, is
    "partly" (k of n pairs hold) when some hold, and "not resolved" otherwise."""
    out = []
    for claim in claims:
        cells = [(_cell(results, a), _cell(results, b)) for a, b in claim.pairs]
        if any(ca is None or cb is None for ca, cb in cells):
            continue
        pairs = []
        for (a, b), (ca, cb) in zip(claim.pairs, cells):
            seeds = [k for k in ca["seeds"] if k in cb["seeds"]] or ["pooled"]
            per_seed = {}
            for k in seeds:
                ra, rb = (ca["overall"], cb["overall"]) if k == "pooled" else (ca["seeds"][k], cb["seeds"][k])
                d = ra["mpkpe_mm"] - rb["mpkpe_mm"]
                w = math.hypot(ra.get("mpkpe_mm_ci", 0.0), rb.get("mpkpe_mm_ci", 0.0))
                per_seed[k] = {"diff_mm": d, "ci_mm": w}
            tests = [(v["diff_mm"] - claim.margin_mm, v["ci_mm"]) for v in per_seed.values()]
            if all(d + w < 0 for d, w in tests):
                verdict = "holds"
            elif all(d - w > 0 for d, w in tests):
                verdict = "does not hold"
            else:
                verdict = "not resolved"
            pairs.append({"a": a, "b": b, "per_seed": per_seed, "verdict": verdict})
        held = sum(p["verdict"] == "holds" for p in pairs)
        if held == len(pairs):
            verdict = "holds"
        elif held:
            verdict = f"partly ({held} of {len(pairs)} comparisons hold)"
        elif any(p["verdict"] == "does not hold" for p in pairs):
            verdict = "does not hold"
        else:
            verdict = "not resolved"
        out.append(
            {
                "claim": claim.name,
                "paper": claim.paper,
                "margin_mm": claim.margin_mm,
                "pairs": pairs,
                "verdict": verdict,
            }
        )
    return out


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
