"""The ``robodreamer`` command: one entry point, one subcommand per job.

robodreamer main [--run-dir D] [--preset cpu|paper|smoke] [--resume]  # teacher -> students -> evaluation
(every --clip / --clips takes a built-in name, a file, a folder, a glob, a motions.json or a comma list)
robodreamer train-teacher [--preset cpu|paper|smoke] [--set k=v ...]  # stage I: PPO + consistency
robodreamer distill --teacher T.pt [--preset ...] [--no-masking]       # stage II: DAgger under masking
robodreamer evaluate CKPT [CKPT ...] [--protocols clean mask ...] [--clips A B] [--out DIR]  # report + plots
robodreamer experiment NAME [--scale cpu|paper|smoke] [--clips A B] [--teacher CLIP=PATH]  # a paper table
robodreamer rollout [--clip NAME] [--policy pd_replay|zero] ...   # env rollout + tracking metrics
robodreamer convert-motion IN OUT [--input-fps F] [--layout L]     # CSV / GMR pkl / npz (file, folder, glob) -> canonical npz
robodreamer inspect-motion FILE_OR_BUILTIN_OR_FOLDER                # fps, ranges, motion filter (folder: index table)
robodreamer export CKPT [--format onnx|torchscript] [--mode windowed|recurrent] [--out PATH]  # deployable model
robodreamer convert-checkpoint OLD NEW --trust                     # an old checkpoint -> the safe format
robodreamer play POLICY [--mode plain|chunk:K|refine|recurrent] [--latency-ms L] [--dropout P]  # 50 Hz sim run
robodreamer benchmark env [--json PATH]                             # env vs physics ceiling
robodreamer benchmark policy [--json PATH] [--quick]                # backbone latency table
robodreamer benchmark collector [--workers 2] [--num-envs 64]      # single vs MultiSync / MultiAsync
robodreamer benchmark warp [--device cuda] [--widths 1024 4096]     # MuJoCo Warp vs C MuJoCo steps/s
robodreamer benchmark update [--preset cpu-real]                     # the training update, fp32 vs bf16
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _cmd_rollout(args: argparse.Namespace) -> int:
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.evaluation import evaluate_policy
    from robodreamer.modules.baseline_policies import PDReplayPolicy, ZeroPolicy
    from robodreamer.motion import DEFAULT_CLIP

    clip = args.clip or DEFAULT_CLIP
    policies = {"pd_replay": PDReplayPolicy, "zero": ZeroPolicy}
    names = list(policies) if args.policy == "all" else [args.policy]
    print(
        f"G1 tracking rollout: clip '{clip}', {args.num_envs} envs x 1 episode (<= {args.seconds:g} s), evaluation preset"
    )
    results = {}
    for name in names:
        cfg = G1TrackingConfig.evaluation(num_envs=args.num_envs, seed=args.seed)
        cfg.terminations.episode_length_s = args.seconds
        env = G1TrackingEnv(cfg, clip)
        t0 = time.perf_counter()
        stats = evaluate_policy(env, policies[name](), progress=args.verbose)
        wall = time.perf_counter() - t0
        env.close()
        rep = stats.to_report()
        rep["wall_clock_s"] = wall
        results[name] = rep
        print(
            f"  {name:10s} success {rep['success_rate']:.2f}  episode length {rep['episode_length']:6.1f} steps  "
            f"E_mpkpe {rep['mpkpe_mm']:7.1f} mm  E_mpjpe {rep['mpjpe']:6.1f}  E_vel {rep['vel']:.3f} m/s  "
            f"E_yaw-vel {rep['yaw_vel']:.3f} rad/s  ({wall:.1f} s)"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"clip": clip, "results": results}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from robodreamer.evaluation.protocols import EvalConfig, parse_protocol
    from robodreamer.evaluation.suite import load_entries, masking_event_traces, run_suite, write_report
    from robodreamer.motion import DEFAULT_CLIP

    if not args.checkpoints and not args.baselines:
        raise ValueError("give at least one checkpoint or --baselines")
    from robodreamer.motion.library import expand_clip_items

    protocols = [parse_protocol(p).label for p in args.protocols]  # fail fast on a typo
    entries = load_entries(args.checkpoints, args.names, args.baselines or [])
    clips = args.clips or [entries[0].clip or DEFAULT_CLIP]  # clip specs; the suite expands them
    first = expand_clip_items(clips)[0][1]  # fail fast on a bad spec; the masking-event figure's clip
    cfg = EvalConfig(
        clip=first,
        num_envs=args.episodes,
        seed=args.seed,
        episode_s=args.seconds,
        mask_prob=args.mask_prob,
        mask_len=args.mask_len,
        blackout_len=args.blackout_len,
        blackout_prob=args.blackout_prob,
        starts=args.starts,
    )
    if args.set:
        from robodreamer.training.config import apply_overrides

        apply_overrides(cfg, args.set)  # e.g. sim2sim.kp_scale=0.8: a variant of the perturbed simulator
    print(
        f"evaluate: {len(entries)} policies x {len(protocols)} protocols x {len(expand_clip_items(clips))} clips, "
        f"{cfg.num_envs} episodes each (<= {cfg.episode_s:g} s)"
    )
    suite = run_suite(entries, protocols, clips, cfg)
    if not args.no_event:
        suite["event"] = masking_event_traces(entries, first, cfg, start=args.event_start, length=args.event_len)
    paths = write_report(suite, args.out, plots=not args.no_plots)
    if args.video:
        from robodreamer.evaluation.video import render_rollout

        e = entries[0]
        paths["video"] = render_rollout(e.kind, e.policy, args.video_protocol, cfg, e.history, args.video)
    for k, v in paths.items():
        print(f"  {k:10s} {v}")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from robodreamer.training.experiments import run_experiment

    teachers = {}
    for item in args.teacher or []:
        clip, sep, path = item.partition("=")
        if not sep:
            raise ValueError(f"--teacher takes CLIP=PATH, got {item!r}")
        teachers[clip] = path
    clips = args.clips or ["arm_wave", "squat"]
    for spec in clips:  # fail fast on a bad clip spec (each item trains one policy)
        _check_clip_spec(spec)
    out = args.out or f"runs/experiments/{args.name}"
    run_experiment(
        args.name,
        out,
        clips,
        scale=args.scale,
        teachers=teachers,
        variants=args.variants,
        set_student=args.set_student or [],
        set_teacher=args.set_teacher or [],
        episodes=args.episodes,
        train_only=args.train_only,
        seeds=args.seeds,
    )
    return 0


#: the training presets of robodreamer.training.config.PRESETS (kept literal: the CLI's help must
#: not import torch; tests/test_cli.py holds the two equal)
PRESET_NAMES = ("cpu", "cpu-real", "cpu-multi", "paper", "smoke")
CLIP_HELP = (
    "built-in clip name, motion file, folder, glob (quoted), motions.json index or comma list of these; "
    "several clips train one policy (default: the built-in default clip)"
)


def _check_clip_spec(spec: str | None) -> None:
    """Raise one clear error now (not after minutes of start-up) when ``spec`` names no clips."""
    if spec:
        from robodreamer.motion.library import resolve_motion_spec

        resolve_motion_spec(spec)


def resolve_preset(preset_name: str | None, clip: str | None) -> str:
    """The preset a command runs: ``preset_name`` when given, else ``"cpu-real"`` for a clip spec
    that names motion files (real retargeted motion a user brings) and ``"cpu"`` for built-in
    clips (the default clip included)."""
    if preset_name is not None:
        return preset_name
    if not clip:
        return "cpu"
    from robodreamer.motion.builtin import BUILTIN_CLIPS

    items = [item.strip() for item in clip.split(",") if item.strip()]
    return "cpu" if items and all(item in BUILTIN_CLIPS for item in items) else "cpu-real"


def _picked_preset(args: argparse.Namespace) -> str:
    name = resolve_preset(args.preset, getattr(args, "clip", None))
    if args.preset is None:
        print(
            f"preset: {name} ({'motion files' if name == 'cpu-real' else 'built-in clips'}; --preset chooses another)"
        )
    return name


def _stage_config(kind: str, args: argparse.Namespace):
    from robodreamer.training.config import apply_overrides, preset

    extra = {}
    if getattr(args, "backbone", None):
        extra["backbone"] = args.backbone
    if getattr(args, "clip", None):
        _check_clip_spec(args.clip)
        extra["clip"] = args.clip
    cfg = preset(kind, _picked_preset(args), **extra)
    return apply_overrides(cfg, args.set or [])


def _cmd_train_teacher(args: argparse.Namespace) -> int:
    from robodreamer.training.teacher import train_teacher

    cfg = _stage_config("teacher", args)
    summary = train_teacher(cfg, args.run_dir, resume=args.resume)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_distill(args: argparse.Namespace) -> int:
    from robodreamer.training.student import distill_student

    cfg = _stage_config("student", args)
    if args.no_masking:
        cfg.masking = False
    summary = distill_student(cfg, args.teacher, args.run_dir, resume=args.resume)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_main(args: argparse.Namespace) -> int:
    from robodreamer.training.config import apply_overrides, preset
    from robodreamer.training.pipeline import main_job_eval_config, main_job_rows, run_main_job

    _check_clip_spec(args.clip)
    rows = main_job_rows(args.rows)  # checked before any training
    extra = {"clip": args.clip} if args.clip else {}
    seed = {"seed": args.seed} if args.seed is not None else {}
    name = _picked_preset(args)
    tcfg = apply_overrides(preset("teacher", name, **extra, **seed), args.set_teacher or [])
    scfg = apply_overrides(preset("student", name, clip=tcfg.clip, **seed), args.set_student or [])
    ecfg = main_job_eval_config(tcfg, scfg, episodes=args.episodes)
    if name == "smoke":
        ecfg.num_envs, ecfg.episode_s = min(args.episodes, 4), 1.0
    t0 = time.time()
    run_main_job(args.run_dir, tcfg, scfg, ecfg, resume=args.resume, rows=rows)
    print(f"main job finished in {time.time() - t0:.0f} s: {args.run_dir}/summary.json, {args.run_dir}/report.md")
    return 0


def _cmd_convert_checkpoint(args: argparse.Namespace) -> int:
    from robodreamer.training.checkpoint import convert_checkpoint

    if not args.trust:
        raise ValueError(
            f"converting loads {args.old} with weights_only=False, which runs any code it holds; "
            "pass --trust if you trust its author"
        )
    print(f"wrote {convert_checkpoint(args.old, args.new)} (loads with weights_only=True)")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    if args.what == "env":
        from robodreamer.benchmarks.env_bench import run

        run(
            num_envs=args.num_envs,
            steps=args.steps,
            repeats=args.repeats,
            motion=args.clip,
            json_path=args.json,
            scaling=tuple(args.scaling),
            collection_batches=args.collection_batches,
        )
    elif args.what == "collector":
        from robodreamer.benchmarks.collector_bench import run

        run(
            num_envs=args.num_envs,
            steps=args.batch_steps,
            workers=args.workers,
            repeats=args.repeats,
            clip=args.clip,
            json_path=args.json,
        )
    elif args.what == "warp":
        from robodreamer.benchmarks.warp_bench import run

        run(
            widths=tuple(args.widths),
            device=args.device,
            steps=args.batch_steps,
            cpu_widths=tuple(args.cpu_widths),
            json_path=args.json,
        )
    elif args.what == "update":
        from robodreamer.benchmarks.update_bench import run

        run(preset_name=args.preset, rounds=args.rounds, json_path=args.json)
    else:
        from robodreamer.benchmarks.policy_bench import run

        run(json_path=args.json, quick=args.quick)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robodreamer", description="RoboDreamer: robust humanoid motion tracking (TorchRL + MuJoCo)."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    presets = (
        "default: cpu for built-in clips, cpu-real for motion files; cpu (learns on a 2-core CPU), cpu-real "
        "(real retargeted human motion: walking, jogging; a "
        "one-hour main job), cpu-multi (one policy for all built-in clips, a 2-hour main job), "
        "paper (4096 envs, paper hyper-parameters), smoke (seconds, for tests)"
    )
    p = sub.add_parser("main", help="the whole pipeline on a built-in clip: teacher, students, evaluation, report")
    p.add_argument("--run-dir", default="runs/main")
    p.add_argument("--preset", default=None, choices=list(PRESET_NAMES), help=presets)
    p.add_argument("--clip", default=None, help=CLIP_HELP)
    p.add_argument("--resume", action="store_true", help="skip finished phases, continue an interrupted one")
    p.add_argument(
        "--seed", type=int, default=None, help="seed of the teacher and both students (default: the preset's, 0)"
    )
    p.add_argument("--set-teacher", nargs="*", metavar="KEY=VALUE", help="teacher config overrides, e.g. ppo.lr=3e-4")
    p.add_argument("--set-student", nargs="*", metavar="KEY=VALUE", help="student config overrides, e.g. mask_prob=0.3")
    p.add_argument(
        "--episodes",
        type=int,
        default=256,
        help="evaluation episodes per policy and row (default 256; the smoke preset: at most 4)",
    )
    p.add_argument(
        "--rows",
        nargs="+",
        default=None,
        metavar="ROW",
        help="evaluation rows: PROTOCOL from the clip's first frame or field+PROTOCOL from mjlab's starts "
        "(default: clean mask field field+mask; e.g. add push blackout sim2sim chunk:3 refine); clean is required",
    )
    p.set_defaults(func=_cmd_main)

    for name, kind, fn in (("train-teacher", "teacher", _cmd_train_teacher), ("distill", "student", _cmd_distill)):
        p = sub.add_parser(
            name,
            help=f"stage {'I: PPO + consistency teacher' if kind == 'teacher' else 'II: DAgger student under masking'}",
        )
        p.add_argument("--preset", default=None, choices=list(PRESET_NAMES), help=presets)
        p.add_argument("--run-dir", default=f"runs/{kind}")
        p.add_argument("--backbone", default=None, choices=["mamba", "mlp", "transformer", "gru", "lstm"])
        p.add_argument("--clip", default=None, help=CLIP_HELP)
        p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/latest.pt")
        p.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="config overrides (nested: ppo.lr=3e-4)")
        if kind == "student":
            p.add_argument("--teacher", required=True, help="teacher checkpoint (teacher.pt)")
            p.add_argument("--no-masking", action="store_true", help="distil without masking (the ablation)")
        p.set_defaults(func=fn)

    from robodreamer.evaluation.suite import DEFAULT_PROTOCOLS

    p = sub.add_parser(
        "evaluate", help="evaluate checkpoints under sensing/simulator protocols: JSON + markdown + plots"
    )
    p.add_argument("checkpoints", nargs="*", help="teacher.pt / student.pt / latest.pt files")
    p.add_argument("--names", nargs="*", default=None, help="display names, one per checkpoint (default: run folder)")
    p.add_argument(
        "--baselines",
        nargs="*",
        default=None,
        choices=["pd_replay", "zero", "windowed_pd_replay"],
        help="hand-built policies to add",
    )
    p.add_argument(
        "--protocols",
        nargs="+",
        default=list(DEFAULT_PROTOCOLS),
        help="clean | mask[:C[:M]] | blackout[:M[@S,..]] | chunk:K | refine | sim2sim | push",
    )
    p.add_argument(
        "--starts",
        default="exact",
        choices=["exact", "field"],
        help="episode starts: exact (the clip's first frame as it is) or field (mjlab's evaluation: the reset "
        "pose, velocity and joint perturbation on)",
    )
    p.add_argument(
        "--clips",
        nargs="*",
        default=None,
        help="clip specs (built-in names, files, folders, globs, motions.json, comma lists); every clip "
        "is reported on its own and pooled (default: the training clip spec)",
    )
    p.add_argument("--episodes", type=int, default=32, help="episodes per policy, protocol and clip")
    p.add_argument("--seconds", type=float, default=10.0, help="episode length (s)")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--mask-prob", type=float, default=0.5, help="mask protocol: c")
    p.add_argument("--mask-len", type=int, default=5, help="mask protocol: m_max")
    p.add_argument("--blackout-len", type=int, default=10, help="blackout protocol: m (control steps)")
    p.add_argument("--blackout-prob", type=float, default=0.02, help="blackout protocol: start probability per step")
    p.add_argument(
        "--set",
        nargs="*",
        default=None,
        metavar="KEY=VALUE",
        help="EvalConfig overrides, e.g. sim2sim.kp_scale=0.8 sim2sim.delay_substeps=(2,4) "
        "sim2sim.integrator=implicitfast observation_noise=False (docs/evaluation.md)",
    )
    p.add_argument("--event-start", type=int, default=50, help="masking-event figure: blackout start step")
    p.add_argument("--event-len", type=int, default=10, help="masking-event figure: blackout length (steps)")
    p.add_argument("--no-event", action="store_true", help="skip the masking-event figure")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--video", default=None, help="also render the first policy's rollout here (.gif, headless EGL)")
    p.add_argument("--video-protocol", default="clean")
    p.add_argument("--out", default="runs/eval", help="output folder")
    p.set_defaults(func=_cmd_evaluate)

    from robodreamer.training.experiments import EXPERIMENTS

    p = sub.add_parser(
        "experiment", help="train + evaluate one of the paper's comparisons, write its table (recipes/README.md)"
    )
    p.add_argument("name", choices=sorted(EXPERIMENTS))
    p.add_argument(
        "--scale",
        default="cpu",
        choices=["cpu", "paper", "smoke"],
        help="cpu: shared teacher per clip, students at the main job's budget, 2 seeds, 64 episodes; "
        "paper: the paper's budgets",
    )
    p.add_argument(
        "--clips",
        nargs="*",
        default=None,
        help="one training unit per item, each a clip spec (a folder / glob / comma list / motions.json "
        "trains one policy on all its clips); default: arm_wave squat",
    )
    p.add_argument("--teacher", nargs="*", metavar="CLIP=PATH", help="reuse a trained teacher for a clip")
    p.add_argument("--variants", nargs="*", default=None, help="only these rows")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per variant, protocol and clip")
    p.add_argument("--set-student", nargs="*", metavar="KEY=VALUE")
    p.add_argument("--set-teacher", nargs="*", metavar="KEY=VALUE")
    p.add_argument("--seeds", nargs="*", type=int, default=None, help="student seeds (default: the scale's)")
    p.add_argument("--train-only", action="store_true", help="train the missing checkpoints, skip evaluation")
    p.add_argument("--out", default=None, help="default: runs/experiments/NAME")
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser("rollout", help="roll a reference policy on a built-in clip and print tracking metrics")
    p.add_argument(
        "--clip", default=None, help="built-in clip name or motion file (default: the built-in default clip)"
    )
    p.add_argument("--policy", default="all", choices=["all", "pd_replay", "zero"])
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0, help="episode length (s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=_cmd_rollout)

    p = sub.add_parser("convert-checkpoint", help="rewrite a checkpoint of the old (pickled) format in the safe format")
    p.add_argument("old", metavar="OLD", help="checkpoint written before the safe format")
    p.add_argument("new", metavar="NEW", help="where to write the converted checkpoint")
    p.add_argument("--trust", action="store_true", help="required: OLD is loaded once with weights_only=False")
    p.set_defaults(func=_cmd_convert_checkpoint)

    # Each subpackage registers its own subcommands (motion: convert/inspect-motion, deploy:
    # export/play) so that `python -m robodreamer.motion` can reuse them; the two add_commands
    # share argparse's shape, not logic: their arguments and handlers differ.
    from robodreamer.deploy.cli import add_commands as add_deploy_commands
    from robodreamer.motion.cli import add_commands as add_motion_commands

    add_motion_commands(sub)
    add_deploy_commands(sub)

    p = sub.add_parser(
        "results", help="results files of main-job runs (docs/results/*.json) and the README tables rendered from them"
    )
    rsub = p.add_subparsers(dest="results_command", required=True)
    q = rsub.add_parser("add", help="write a results file from a run's summary.json")
    q.add_argument("summary", metavar="SUMMARY", help="a main job's summary.json")
    q.add_argument(
        "--name", required=True, help="the results file's name (docs/results/NAME.json) and its README block"
    )
    q.add_argument("--commit", required=True, help="the commit the run was made at")
    q.add_argument("--date", required=True, help="the run's date, YYYY-MM-DD")
    q.add_argument("--machine", default="2-core CPU", help="the machine, in words")
    q.add_argument("--command", dest="run_command", required=True, help="the command that made the run")
    q.add_argument("--note", default=None, help="how the run departs from the command's usual conditions (caption)")
    q.add_argument("--results-dir", default="docs/results")
    q.set_defaults(func=_cmd_results_add)
    q = rsub.add_parser("render", help="re-render the results blocks of Markdown files from the results files")
    q.add_argument("files", nargs="+", metavar="FILE.md")
    q.add_argument("--results-dir", default="docs/results")
    q.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file is out of date")
    q.set_defaults(func=_cmd_results_render)

    p = sub.add_parser(
        "curves", help="training curves of runs side by side at equal env steps (Markdown; the control run first)"
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders (or their metrics.jsonl), the control first")
    p.add_argument("--names", nargs="*", default=None, help="column names, one per run (default: the folder names)")
    p.add_argument("--bin", type=float, default=500_000, help="env steps per row (default 500000)")
    p.add_argument(
        "--columns",
        nargs="*",
        default=None,
        help="logged columns to show (default: those of episode_length metrics/mpkpe eval/success_rate "
        "eval/mpkpe_mm that the runs logged)",
    )
    p.set_defaults(func=_cmd_curves)

    p = sub.add_parser("benchmark", help="speed benchmarks (print numbers and ratios against a same-run baseline)")
    p.add_argument("what", choices=["env", "policy", "collector", "warp", "update"])
    p.add_argument("--json", default=None, help="write the records here")
    p.add_argument("--num-envs", type=int, default=64, help="env: number of worlds")
    p.add_argument("--steps", type=int, default=200, help="env: control steps per repeat")
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="env: paired rounds of env, ceiling and both collections (medians of the per-round ratios reported)",
    )
    p.add_argument("--clip", default=None, help="env: motion clip")
    p.add_argument(
        "--scaling",
        type=int,
        nargs="*",
        default=[16, 64, 256, 1024],
        help="env: widths of the per-N table (none: skip)",
    )
    p.add_argument(
        "--collection-batches", type=int, default=8, help="env: timed batches of each training collection (0: skip)"
    )
    p.add_argument("--quick", action="store_true", help="policy: small batches (smoke test)")
    p.add_argument("--preset", default="cpu-real", choices=list(PRESET_NAMES), help="update: the training preset timed")
    p.add_argument("--rounds", type=int, default=8, help="update: interleaved fp32 / bf16 rounds")
    p.add_argument("--workers", type=int, default=2, help="collector: worker processes (num-envs in all)")
    p.add_argument(
        "--batch-steps", type=int, default=24, help="collector: steps per env per batch; warp: control steps timed"
    )
    p.add_argument("--widths", type=int, nargs="+", default=[1024, 2048, 4096], help="warp: numbers of worlds")
    p.add_argument(
        "--cpu-widths", type=int, nargs="+", default=[64, 256, 1024, 4096], help="warp: C-backend widths (best kept)"
    )
    p.add_argument("--device", default="cuda", help="warp: Warp device (cpu for a small smoke run)")
    p.set_defaults(func=_cmd_benchmark)
    return parser


def _cmd_curves(args: argparse.Namespace) -> int:
    from robodreamer.training.curves import curves_table, load_curve

    names = args.names or [Path(r).name if Path(r).is_dir() else Path(r).parent.name for r in args.runs]
    if len(names) != len(args.runs):
        raise ValueError(f"--names gives {len(names)} names for {len(args.runs)} runs")
    if len(set(names)) != len(names):
        raise ValueError(f"the runs' names repeat ({names}): give distinct ones with --names")
    runs = {name: load_curve(run) for name, run in zip(names, args.runs)}
    print(curves_table(runs, tuple(args.columns) if args.columns else None, args.bin), end="")
    return 0


def _cmd_results_add(args: argparse.Namespace) -> int:
    from robodreamer.evaluation.results_tables import results_from_summary

    summary = json.loads(Path(args.summary).read_text())
    res = results_from_summary(
        summary, commit=args.commit, date=args.date, machine=args.machine, command=args.run_command
    )
    if args.note:
        res["note"] = args.note
    out = Path(args.results_dir) / f"{args.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def _cmd_results_render(args: argparse.Namespace) -> int:
    from robodreamer.evaluation.results_tables import blocks, update_markdown

    stale = []
    for name in args.files:
        path = Path(name)
        text = path.read_text()
        new = update_markdown(text, Path(args.results_dir))
        if new != text:
            stale.append(name)
            if not args.check:
                path.write_text(new)
        print(f"{name}: {len(blocks(text))} results block(s){' updated' if new != text and not args.check else ''}")
    if args.check and stale:
        print(f"out of date: {', '.join(stale)} (robodreamer results render {' '.join(stale)})", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:  # clear one-line errors for bad input
        print(f"robodreamer {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
