"""Command-line helpers for motion files: ``convert-motion`` and ``inspect-motion``.

:func:`add_commands` registers both on an ``argparse`` sub-parser collection; each
sub-parser sets ``func`` to a handler ``handler(args) -> int`` (exit code: 0 ok, 2 bad
input). ``python -m robodreamer.motion`` runs them stand-alone (plus ``filter-table``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from robodreamer.motion.builtin import BUILTIN_CLIPS, builtin_clip
from robodreamer.motion.clip import MotionClip, MotionFormatError
from robodreamer.motion.filter import motion_filter
from robodreamer.motion.io import load_motion, save_motion


def add_commands(subparsers: "argparse._SubParsersAction") -> None:
    """Add ``convert-motion`` and ``inspect-motion`` to ``subparsers``."""
    conv = subparsers.add_parser(
        "convert-motion",
        help="convert a LAFAN1 CSV or a motion npz to the canonical 50 Hz mjlab npz",
        description="Read IN (.csv LAFAN1 layout, or .npz mjlab / qpos layout), resample to 50 Hz, "
        "regenerate body poses and velocities by forward kinematics where needed, write OUT (.npz).",
    )
    conv.add_argument("input", metavar="IN", help="input motion file (.csv or .npz)")
    conv.add_argument("output", metavar="OUT", help="output .npz path")
    conv.add_argument("--input-fps", type=float, default=None, help="frame rate of IN (CSV default 30)")
    conv.add_argument("--name", default=None, help="clip name (default: the input file stem)")
    conv.set_defaults(func=convert_motion)

    insp = subparsers.add_parser(
        "inspect-motion",
        help="print a summary and the stability-filter result of a motion file or built-in clip",
    )
    insp.add_argument(
        "motion", metavar="FILE_OR_BUILTIN_NAME", help=f"motion file, or one of {', '.join(BUILTIN_CLIPS)}"
    )
    insp.add_argument("--input-fps", type=float, default=None, help="frame rate of the file (CSV default 30)")
    insp.set_defaults(func=inspect_motion)


def convert_motion(args: argparse.Namespace) -> int:
    """Handler of ``convert-motion``."""
    try:
        clip = load_motion(args.input, input_fps=args.input_fps, name=args.name)
        out = save_motion(clip, args.output)
    except MotionFormatError as exc:
        print(f"convert-motion: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {out}: '{clip.name}', {clip.num_frames} frames at {clip.fps:g} Hz "
        f"({clip.duration:.2f} s), {len(clip.joint_names)} joints, {len(clip.body_names)} bodies"
    )
    return 0


def _resolve(spec: str, input_fps: float | None) -> MotionClip:
    if not Path(spec).exists() and spec in BUILTIN_CLIPS:
        return builtin_clip(spec)
    return load_motion(spec, input_fps=input_fps)


def inspect_motion(args: argparse.Namespace) -> int:
    """Handler of ``inspect-motion``."""
    try:
        clip = _resolve(args.motion, getattr(args, "input_fps", None))
    except MotionFormatError as exc:
        print(f"inspect-motion: {exc}", file=sys.stderr)
        return 2
    print(describe_clip(clip))
    return 0


def describe_clip(clip: MotionClip) -> str:
    """Multi-line text summary of a clip (rates, ranges, travel, filter result)."""
    root = clip.body_pos_w[:, 0].astype(np.float64)
    travel = float(np.linalg.norm(root[-1, :2] - root[0, :2]))
    path = float(np.linalg.norm(np.diff(root[:, :2], axis=0), axis=1).sum())
    report = motion_filter(clip)
    lines = [
        f"motion: {clip.name}",
        f"fps: {clip.fps:g}   frames: {clip.num_frames}   duration: {clip.duration:.2f} s",
        f"root travel xy: {travel:.3f} m (start to end), path length {path:.3f} m",
        f"root height: {root[:, 2].min():.3f} .. {root[:, 2].max():.3f} m",
        "joint ranges (rad):",
    ]
    lo, hi = clip.joint_pos.min(axis=0), clip.joint_pos.max(axis=0)
    width = max(len(n) for n in clip.joint_names)
    for name, a, b in zip(clip.joint_names, lo, hi):
        lines.append(f"  {name:<{width}}  {a:+.3f} .. {b:+.3f}")
    lines.append(
        f"motion filter (eps_stab {report.eps_stab:g} m): {'keep' if report.keep else 'reject'} ({report.reason}); "
        f"{100 * report.stable_fraction:.1f} % stable frames, longest unstable run {report.longest_unstable_run}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m robodreamer.motion {convert-motion,inspect-motion,filter-table}``."""
    parser = argparse.ArgumentParser(prog="python -m robodreamer.motion", description="motion file tools")
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    table = sub.add_parser("filter-table", help="markdown table of the stability filter on files or built-ins")
    table.add_argument("files", nargs="*", help="motion files (default: all built-in clips)")
    table.set_defaults(func=_filter_table)
    args = parser.parse_args(argv)
    return int(args.func(args))


def _filter_table(args: argparse.Namespace) -> int:
    from robodreamer.motion.filter import filter_table

    try:
        clips = [load_motion(f) for f in args.files] if args.files else [builtin_clip(n) for n in BUILTIN_CLIPS]
    except MotionFormatError as exc:
        print(f"filter-table: {exc}", file=sys.stderr)
        return 2
    print(filter_table(clips))
    return 0
