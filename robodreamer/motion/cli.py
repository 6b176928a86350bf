"""Command-line helpers for motion files: ``convert-motion`` and ``inspect-motion``.

:func:`add_commands` registers both on an ``argparse`` sub-parser collection; each
sub-parser sets ``func`` to a handler ``handler(args) -> int`` (exit code: 0 ok, 2 bad
input; a dataset conversion with failed files returns 1 after converting the rest).
``python -m robodreamer.motion`` runs them stand-alone (plus ``filter-table``).

``convert-motion IN OUT``: IN one file and OUT a ``.npz`` converts one file; IN a folder,
a glob or a comma list (or OUT a folder) converts a whole dataset in parallel into the
folder OUT and writes ``OUT/motions.json`` (:mod:`robodreamer.motion.dataset`).
``inspect-motion`` on a folder or an index file prints the index as a table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from robodreamer.motion.builtin import BUILTIN_CLIPS, builtin_clip
from robodreamer.motion.clip import MotionClip, MotionFormatError
from robodreamer.motion.filter import motion_filter
from robodreamer.motion.io import LAYOUTS, QUAT_ORDERS, load_motion, save_motion


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``convert-motion`` and ``inspect-motion`` to ``subparsers``."""
    conv = subparsers.add_parser(
        "convert-motion",
        help="convert motion files (LAFAN1 CSV, GMR pickle, mjlab / full-qpos npz; one file or a dataset) "
        "to canonical 50 Hz mjlab npz",
        description="Read IN (.csv LAFAN1 layout, .pkl GMR layout, .npz mjlab / full-qpos layout), resample to "
        "50 Hz, regenerate body poses and velocities by forward kinematics where needed, write OUT (.npz). "
        "IN may also be a folder (recursive), a glob (quote it) or a comma list: then OUT is a folder, the files "
        "are converted in parallel, up-to-date outputs are skipped, and OUT/motions.json indexes the clips.",
    )
    conv.add_argument("input", metavar="IN", help="motion file, folder, glob or comma list")
    conv.add_argument("output", metavar="OUT", help="output .npz path (one file) or output folder (a dataset)")
    conv.add_argument("--input-fps", type=float, default=None, help="frame rate of IN (CSV default 30)")
    conv.add_argument("--name", default=None, help="clip name (one file only; default: the input file stem)")
    _add_format_options(conv)
    conv.add_argument("--workers", type=int, default=None, help="dataset: worker processes (default: all cores)")
    conv.add_argument("--force", action="store_true", help="dataset: convert even up-to-date outputs")
    conv.add_argument("--no-progress", action="store_true", help="dataset: no progress bar")
    conv.set_defaults(func=convert_motion)

    insp = subparsers.add_parser(
        "inspect-motion",
        help="print a summary and the stability-filter result of a motion file or built-in clip, "
        "or the index table of a dataset folder / motions.json",
    )
    insp.add_argument(
        "motion",
        metavar="FILE_OR_BUILTIN_NAME",
        help=f"motion file, folder, index file, or one of {', '.join(BUILTIN_CLIPS)}",
    )
    insp.add_argument("--input-fps", type=float, default=None, help="frame rate of the file (CSV default 30)")
    _add_format_options(insp)
    insp.set_defaults(func=inspect_motion)


def _add_format_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--layout",
        default="auto",
        help=f"npz layout: {', '.join(LAYOUTS)} or qpos:KEY (the (T, 36) array under KEY); default: detect",
    )
    p.add_argument(
        "--quat-order",
        default="auto",
        choices=QUAT_ORDERS,
        help="root quaternion order in the file (default: the format's own; detected for full-qpos npz)",
    )


def _format_kwargs(args: argparse.Namespace) -> dict:
    return {
        "input_fps": getattr(args, "input_fps", None),
        "layout": getattr(args, "layout", "auto"),
        "quat_order": getattr(args, "quat_order", "auto"),
    }


def convert_motion(args: argparse.Namespace) -> int:
    """Handler of ``convert-motion``."""
    from robodreamer.motion.dataset import is_glob

    single = (
        Path(args.input).is_file()
        and "," not in args.input
        and not is_glob(args.input)
        and Path(args.output).suffix.lower() == ".npz"
    )
    if not single:
        return _convert_dataset(args)
    try:
        clip = load_motion(args.input, name=args.name, **_format_kwargs(args))
        out = save_motion(clip, args.output)
    except MotionFormatError as exc:
        print(f"convert-motion: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {out}: '{clip.name}', {clip.num_frames} frames at {clip.fps:g} Hz "
        f"({clip.duration:.2f} s), {len(clip.joint_names)} joints, {len(clip.body_names)} bodies"
    )
    return 0


def _convert_dataset(args: argparse.Namespace) -> int:
    from robodreamer.motion.dataset import convert_dataset

    if Path(args.output).suffix.lower() == ".npz":
        print(
            f"convert-motion: {args.input} names several files; OUT must be a folder, got {args.output}",
            file=sys.stderr,
        )
        return 2
    if args.name:
        print(
            "convert-motion: --name applies to one file only (dataset clips are named by their paths)", file=sys.stderr
        )
        return 2
    try:
        report = convert_dataset(
            args.input,
            args.output,
            workers=args.workers,
            force=args.force,
            progress=not args.no_progress,
            **_format_kwargs(args),
        )
    except MotionFormatError as exc:
        print(f"convert-motion: {exc}", file=sys.stderr)
        return 2
    print(report.summary())
    return 1 if report.failed else 0


def _resolve(spec: str, args: argparse.Namespace | None = None) -> MotionClip:
    if not Path(spec).exists() and spec in BUILTIN_CLIPS:
        return builtin_clip(spec)
    return load_motion(spec, **(_format_kwargs(args) if args is not None else {}))


def inspect_motion(args: argparse.Namespace) -> int:
    """Handler of ``inspect-motion``."""
    from robodreamer.motion.dataset import index_entries_of_folder, index_table, read_index

    path = Path(args.motion)
    try:
        if path.is_dir():
            print(index_table(index_entries_of_folder(path)))
            return 0
        if path.is_file() and path.suffix.lower() == ".json":
            data = read_index(path)
            print(index_table(data["clips"] + [{"name": Path(f["source"]).stem, **f} for f in data.get("failed", [])]))
            return 0
        clip = _resolve(args.motion, args)
    except MotionFormatError as exc:
        print(f"inspect-motion: {exc}", file=sys.stderr)
        return 2
    print(describe_clip(clip))
    return 0


def describe_clip(clip: MotionClip) -> str:
    """Multi-line text summary of a clip (rates, ranges, travel, filter result, the
    interpenetration it asks of the G1's collision set)."""
    from robodreamer.motion.contacts import reference_penetration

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
    lines.append(reference_penetration(clip).summary())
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
