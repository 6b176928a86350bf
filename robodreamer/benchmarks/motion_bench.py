"""Motion dataset benchmarks: conversion speed and MotionLibrary load time / memory.

    python -m robodreamer.benchmarks.motion_bench convert [--clips 8] [--minutes 4] [--workers 1 2]
    python -m robodreamer.benchmarks.motion_bench library [--hours 1]

``convert``: LAFAN1-length CSVs (``--minutes`` long at 30 fps, built from the built-in
clips played one after another, every other one mirrored, the root carried on from the end
of the previous one) converted by :func:`convert_dataset` with each worker count; clips/s
and the split of one clip's time (read + resample + FK, motion filter, write).

``library``: a synthetic dataset of about ``--hours`` of motion (every built-in clip,
time-warped by factors 0.75..1.25 and mirrored left/right, as full-qpos npz sources),
converted with all cores, then loaded by ``MotionLibrary(index)`` in a fresh process:
load time, RSS before / after and its peak, bytes per frame.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.benchmarks import loadavg, write_record

# joints whose sign flips under a left/right mirror (rotation axes along x or z)
_FLIP = ("roll", "yaw")


def mirror_qpos(qpos: np.ndarray) -> np.ndarray:
    """Left/right mirror (about the world x-z plane) of a (T, 36) wxyz qpos trajectory.

    Root y -> -y; root quaternion (w, x, y, z) -> (w, -x, y, -z) (the rotation M R M with
    M = diag(1, -1, 1)); left and right joints swapped; roll and yaw joints negated.
    """
    q = np.asarray(qpos, dtype=np.float64).copy()
    out = q.copy()
    out[:, 1] = -q[:, 1]
    out[:, 4] = -q[:, 4]
    out[:, 6] = -q[:, 6]
    names = C.JOINT_NAMES
    for i, name in enumerate(names):
        other = name.replace("left_", "right_") if name.startswith("left_") else name.replace("right_", "left_")
        j = names.index(other)
        sign = -1.0 if any(f in name for f in _FLIP) else 1.0
        out[:, 7 + i] = sign * q[:, 7 + j]
    return out


def _rss_kb() -> tuple[int, int]:
    """(current VmRSS, peak VmHWM) of this process, kB."""
    vals = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":")
                vals[k] = int(v.split()[0])
    return vals.get("VmRSS", 0), vals.get("VmHWM", 0)


def lafan_like_csvs(out_dir: Path, clips: int, minutes: float, fps: float = 30.0) -> list[Path]:
    """``clips`` CSVs of ``minutes`` each in the LAFAN1 layout (see the module docstring)."""
    from robodreamer.motion import BUILTIN_CLIPS, builtin_clip
    from robodreamer.motion.convert import resample_qpos
    from robodreamer.motion.rotations import wxyz_to_xyzw

    out_dir.mkdir(parents=True, exist_ok=True)
    parts = [resample_qpos(builtin_clip(n).qpos(), 50.0, fps) for n in BUILTIN_CLIPS]
    paths = []
    for k in range(clips):
        rows, offset, i = [], np.zeros(2), k
        total = 0
        while total < minutes * 60 * fps:
            seg = parts[i % len(parts)]
            seg = mirror_qpos(seg) if (i // len(parts)) % 2 else seg.copy()
            seg[:, :2] += offset - seg[0, :2]
            offset = seg[-1, :2].copy()
            rows.append(seg)
            total += len(seg)
            i += 1
        q = np.concatenate(rows)[: int(minutes * 60 * fps)]
        q[:, 3:7] = wxyz_to_xyzw(q[:, 3:7])
        path = out_dir / f"lafan_like_{k:02d}.csv"
        np.savetxt(path, q, delimiter=",", fmt="%.9g")
        paths.append(path)
    return paths


def run_convert(
    clips: int = 8, minutes: float = 4.0, workers: tuple[int, ...] = (1, 2), json_path: str | None = None
) -> dict:
    from robodreamer.motion import load_motion, motion_filter, save_motion
    from robodreamer.motion.dataset import convert_dataset

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        srcs = lafan_like_csvs(tmp / "src", clips, minutes)
        rec = {
            "clips": clips,
            "minutes_per_clip": minutes,
            "frames_per_clip_30fps": int(minutes * 1800),
            "cpu_count": os.cpu_count(),
            "loadavg_before": loadavg(),
            "runs": [],
        }
        # one clip, timed by phase (warm: the FK model is built first)
        load_motion(srcs[0])
        t0 = time.perf_counter()
        clip = load_motion(srcs[0])
        t1 = time.perf_counter()
        motion_filter(clip)
        t2 = time.perf_counter()
        save_motion(clip, tmp / "one.npz")
        t3 = time.perf_counter()
        rec["one_clip_s"] = {
            "read_resample_fk": t1 - t0,
            "filter": t2 - t1,
            "write": t3 - t2,
            "frames_50hz": clip.num_frames,
        }
        for w in workers:
            rep = convert_dataset(tmp / "src", tmp / f"out{w}", workers=w, progress=False)
            assert not rep.failed, rep.summary()
            rec["runs"].append(
                {
                    "workers": w,
                    "wall_s": rep.wall_s,
                    "clips_per_s": clips / rep.wall_s,
                    "realtime_factor": clips * minutes * 60 / rep.wall_s,
                }
            )
            print(
                f"  workers {w}: {clips} clips of {minutes:g} min in {rep.wall_s:.1f} s = {clips / rep.wall_s:.2f} clips/s"
            )
        rec["loadavg_after"] = loadavg()
    print(json.dumps(rec, indent=2))
    return write_record(rec, json_path)


def synthetic_sources(out_dir: Path, hours: float) -> tuple[int, float]:
    """Full-qpos npz sources of about ``hours`` of motion; returns (files, seconds of motion)."""
    from robodreamer.motion import BUILTIN_CLIPS, builtin_clip

    out_dir.mkdir(parents=True, exist_ok=True)
    base = {n: builtin_clip(n).qpos() for n in BUILTIN_CLIPS}
    per_warp = sum(2 * (len(q) - 1) / 50.0 for q in base.values())  # original + mirror at factor 1
    warps = max(1, int(np.ceil(hours * 3600 / per_warp)))
    factors = np.linspace(0.75, 1.25, warps)
    files, seconds = 0, 0.0
    for k, r in enumerate(factors):
        for name, q in base.items():
            for mirrored in (False, True):
                # stored at 50 r fps: played r times as fast (time warp by 1 / r)
                np.savez(
                    out_dir / f"{name}_w{k:02d}{'_m' if mirrored else ''}.npz",
                    qpos=mirror_qpos(q) if mirrored else q,
                    fps=np.array(50.0 * r),
                )
                files += 1
                seconds += (len(q) - 1) / (50.0 * r)
    return files, seconds


_LOAD_SNIPPET = """
import json, sys, time
from robodreamer.benchmarks.motion_bench import _rss_kb
import torch, robodreamer.motion.library as L  # imports are not load time
rss0, _ = _rss_kb()
t0 = time.perf_counter()
lib = L.MotionLibrary(sys.argv[1])
dt = time.perf_counter() - t0
rss1, peak = _rss_kb()
print(json.dumps({"load_s": dt, "clips": lib.num_clips, "frames": lib.total_frames, "tensor_mb": lib.nbytes / 2**20,
                  "rss_before_mb": rss0 / 1024, "rss_after_mb": rss1 / 1024, "rss_peak_mb": peak / 1024}))
"""


def run_library(hours: float = 1.0, json_path: str | None = None, keep: str | None = None) -> dict:
    from robodreamer.motion.dataset import INDEX_NAME, convert_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(keep) if keep else Path(tmp)
        files, seconds = synthetic_sources(root / "src", hours)
        rep = convert_dataset(root / "src", root / "lib", progress=False)
        assert not rep.failed, rep.summary()
        rec = {
            "files": files,
            "motion_hours": seconds / 3600,
            "convert_wall_s": rep.wall_s,
            "convert_workers": rep.workers,
            "convert_clips_per_s": files / rep.wall_s,
            "loadavg": loadavg(),
        }
        for label, spec in (("index", root / "lib" / INDEX_NAME), ("folder", root / "lib")):
            out = subprocess.run(
                [sys.executable, "-c", _LOAD_SNIPPET, str(spec)],
                capture_output=True,
                text=True,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
                check=True,
            )
            rec[label] = json.loads(out.stdout.strip().splitlines()[-1])
            rec[label]["bytes_per_frame"] = rec[label]["tensor_mb"] * 2**20 / rec[label]["frames"]
    print(json.dumps(rec, indent=2))
    return write_record(rec, json_path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m robodreamer.benchmarks.motion_bench")
    sub = parser.add_subparsers(dest="what", required=True)
    c = sub.add_parser("convert")
    c.add_argument("--clips", type=int, default=8)
    c.add_argument("--minutes", type=float, default=4.0)
    c.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    c.add_argument("--json", default=None)
    lib = sub.add_parser("library")
    lib.add_argument("--hours", type=float, default=1.0)
    lib.add_argument("--json", default=None)
    lib.add_argument("--keep", default=None, help="build the dataset in this folder and keep it")
    args = parser.parse_args(argv)
    if args.what == "convert":
        run_convert(args.clips, args.minutes, tuple(args.workers), args.json)
    else:
        run_library(args.hours, args.json, args.keep)
    return 0


if __name__ == "__main__":
    sys.exit(main())
