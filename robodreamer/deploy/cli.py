"""Command-line entry points for deployment: ``export`` and ``play``.

:func:`add_commands` registers both on an ``argparse`` sub-parser collection; each sub-parser
sets ``func`` to a handler ``handler(args) -> int`` (exit code: 0 ok, 2 bad input).

    robodreamer export CHECKPOINT [--format onnx|torchscript] [--mode windowed|recurrent] [--out PATH]
    robodreamer play POLICY [--mode plain|chunk:K|refine|recurrent] [--seconds S] [--episodes N]
                     [--total-seconds T] [--latency-ms L] [--jitter-ms J] [--dropout P] [--clip NAME] [--no-realtime]
                     [--json PATH] [--video PATH.gif|.mp4] [--viewer]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``export`` and ``play`` to ``subparsers``."""
    exp = subparsers.add_parser(
        "export",
        help="export a teacher / student checkpoint to ONNX or TorchScript (normaliser and [M] baked in)",
        description="Write CHECKPOINT's policy as one model file plus a JSON sidecar (PATH.json) with joint order, "
        "default pose, action scale, kp/kd, history, control rate and the input/output layout (also embedded).",
    )
    exp.add_argument("checkpoint", metavar="CHECKPOINT", help="teacher.pt / student.pt / latest.pt")
    exp.add_argument("--format", default="onnx", choices=["onnx", "torchscript"])
    exp.add_argument(
        "--mode",
        default="windowed",
        choices=["windowed", "recurrent"],
        help="windowed: (window, valid, mask) -> actions per position; recurrent (Mamba): one step + state",
    )
    exp.add_argument("--out", default=None, help="output file (default: CHECKPOINT's folder, <stem>.<mode>.onnx|.ts)")
    exp.add_argument("--verbose", action="store_true", help="show the exporter's output")
    exp.set_defaults(func=export_command)

    play = subparsers.add_parser(
        "play",
        help="run a policy (checkpoint, ONNX or TorchScript) at 50 Hz on the simulated G1; timing + tracking report",
        description="Run POLICY against the MuJoCo G1 (evaluation preset: start at frame 0, no pushes, start-up "
        "randomisation and observation noise on) with optional actuation latency, jitter and observation dropouts "
        "(a dropped observation becomes a masked [M] slot). Prints loop timing and tracking metrics.",
    )
    play.add_argument("policy", metavar="POLICY", help="checkpoint (.pt), exported .onnx, or TorchScript file")
    play.add_argument("--mode", default="plain", help="plain | chunk:K | refine | recurrent (Mamba)")
    play.add_argument("--seconds", type=float, default=10.0, help="episode length limit (s)")
    play.add_argument("--episodes", type=int, default=1)
    play.add_argument(
        "--total-seconds",
        type=float,
        default=None,
        help="start further episodes until this much control time has run (timing runs)",
    )
    play.add_argument("--latency-ms", type=float, default=0.0, help="actuation latency (real G1: 18-30 ms)")
    play.add_argument("--jitter-ms", type=float, default=0.0, help="uniform +- jitter on each command's latency")
    play.add_argument("--dropout", type=float, default=0.0, help="probability that an observation is lost")
    play.add_argument("--clip", default=None, help="motion (default: the policy's training clip)")
    play.add_argument("--seed", type=int, default=0)
    play.add_argument("--no-realtime", action="store_true", help="run as fast as possible instead of at 50 Hz")
    play.add_argument("--no-noise", action="store_true", help="no observation noise on the student's tokens")
    play.add_argument("--threads", type=int, default=1, help="inference threads")
    play.add_argument("--json", default=None, help="write the report here")
    play.add_argument("--video", default=None, help="record an offscreen video (.gif; .mp4 with imageio)")
    play.add_argument("--viewer", action="store_true", help="live mujoco viewer (needs a display)")
    play.set_defaults(func=play_command)


def _default_out(checkpoint: str, fmt: str, mode: str) -> Path:
    p = Path(checkpoint)
    return p.with_name(f"{p.stem}.{mode}.{'onnx' if fmt == 'onnx' else 'ts'}")


def export_command(args: argparse.Namespace) -> int:
    """Handler of ``export``."""
    from robodreamer.deploy.export import export_policy

    out = Path(args.out) if args.out else _default_out(args.checkpoint, args.format, args.mode)
    try:
        meta = export_policy(args.checkpoint, out, format=args.format, mode=args.mode, verbose=args.verbose)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {out} ({meta['format']}, {meta['mode']}): {meta['kind']} {meta['backbone']}, history {meta['history']}, "
        f"obs {meta['obs_dim']}, {meta['control_rate_hz']:g} Hz; metadata {out}.json"
    )
    return 0


def play_command(args: argparse.Namespace) -> int:
    """Handler of ``play``."""
    from robodreamer.deploy.interfaces import MujocoRobot
    from robodreamer.deploy.runner import Runner, format_report, load_backend, save_report

    try:
        backend = load_backend(args.policy, threads=args.threads)
        clip = args.clip or backend.metadata.get("clip") or "arm_wave"
        robot = MujocoRobot(
            clip,
            latency_ms=args.latency_ms,
            jitter_ms=args.jitter_ms,
            dropout=args.dropout,
            seed=args.seed,
            episode_s=args.seconds,
            observation_noise=not args.no_noise,
            viewer=args.viewer,
            video_path=args.video,
        )
    except (ValueError, FileNotFoundError, RuntimeError, ImportError) as exc:
        print(f"play: {exc}", file=sys.stderr)
        return 2
    try:
        runner = Runner(backend, robot, mode=args.mode, realtime=not args.no_realtime, threads=args.threads)
        report = runner.run(args.seconds, args.episodes, total_seconds=args.total_seconds)
    except ValueError as exc:
        print(f"play: {exc}", file=sys.stderr)
        return 2
    finally:
        robot.close()
    report["clip"] = clip
    print(format_report(report))
    if args.json:
        save_report(report, args.json)
        print(f"wrote {args.json}")
    if args.video:
        print(f"wrote {args.video}")
    return 0
