"""Whole motion datasets: expand a folder / glob / list, convert in parallel, the index file.

:func:`convert_dataset` converts every motion file of a folder (recursively), a glob or a
list to canonical 50 Hz npz files under one output folder, over a pool of worker
processes with a progress bar, skipping outputs that are up to date. A file that fails
never stops the rest: its error goes into the report. It writes ``motions.json``::

    {"format": "robodreamer-motions", "version": 1, "fps": 50.0,
     "clips": [{"name", "file" (relative to the index), "source", "frames", "duration_s",
                "weight", "filter": {"keep", "reason", "stable_fraction", "longest_unstable_run"},
                "options": {...}, "warnings": [...]}, ...],
     "failed": [{"source", "error"}, ...]}

:class:`~robodreamer.motion.library.MotionLibrary` loads such an index (with its per-clip
``weight``), a folder, a glob or a list.
"""

from __future__ import annotations

import glob
import json
import multiprocessing
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from robodreamer.motion.clip import CANONICAL_FPS, MotionFormatError

INDEX_NAME = "motions.json"
INDEX_FORMAT = "robodreamer-motions"
#: file extensions read as motions (kept in step with robodreamer.motion.io.MOTION_EXTENSIONS)
MOTION_FILE_EXTENSIONS = (".npz", ".csv", ".pkl", ".pickle")
_GLOB_CHARS = "*?["


def is_glob(spec: str) -> bool:
    """True when ``spec`` contains a glob wildcard (``*``, ``?``, ``[``)."""
    return any(c in spec for c in _GLOB_CHARS)


def motion_files(folder: str | Path) -> list[Path]:
    """Every motion file under ``folder`` (recursively), sorted by relative path; the
    ``*.partial.npz`` files of an interrupted conversion are left out."""
    folder = Path(folder)
    return sorted(
        (
            p
            for p in folder.rglob("*")
            if p.is_file() and p.suffix.lower() in MOTION_FILE_EXTENSIONS and not p.name.endswith(".partial.npz")
        ),
        key=lambda p: p.relative_to(folder).as_posix(),
    )


def expand_inputs(spec: str | Path | list) -> list[tuple[Path, str]]:
    """``(file, clip name)`` pairs of a file, folder (recursive), glob, comma list or list.

    Names are paths relative to the folder (or to the glob's fixed prefix) without the
    extension, so ``subject1/walk1.csv`` is ``subject1/walk1``; a single file's name is its stem.

    Raises:
        MotionFormatError: nothing matches, or a listed file does not exist.
    """
    if isinstance(spec, (list, tuple)):
        return [pair for item in spec for pair in expand_inputs(item)]
    text = str(spec)
    path = Path(text)
    if path.is_dir():
        files = motion_files(path)
        if not files:
            raise MotionFormatError(f"{path}: folder holds no motion files ({', '.join(MOTION_FILE_EXTENSIONS)})")
        return [(f, f.relative_to(path).with_suffix("").as_posix()) for f in files]
    if path.is_file():
        return [(path, path.stem)]
    if is_glob(text):
        matches = sorted(Path(m) for m in glob.glob(text, recursive=True))
        files = [m for m in matches if m.is_file() and m.suffix.lower() in MOTION_FILE_EXTENSIONS]
        if not files:
            raise MotionFormatError(f"{text}: the glob matches no motion files ({', '.join(MOTION_FILE_EXTENSIONS)})")
        root = _glob_root(text)
        return [(f, _relative_name(f, root)) for f in files]
    if "," in text:
        return [pair for item in text.split(",") if item.strip() for pair in expand_inputs(item.strip())]
    raise MotionFormatError(f"{text}: no such motion file, folder or glob")


def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    fixed = []
    for part in parts:
        if is_glob(part):
            break
        fixed.append(part)
    return Path(*fixed) if fixed else Path(".")


def _relative_name(f: Path, root: Path) -> str:
    try:
        return f.relative_to(root).with_suffix("").as_posix()
    except ValueError:
        return f.stem


@dataclass
class ConvertResult:
    """What happened to one input file (``status``: converted | skipped | failed)."""

    source: str
    name: str
    status: str
    file: str | None = None  # output, relative to the output folder
    frames: int | None = None
    duration_s: float | None = None
    filter: dict | None = None
    options: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0

    def index_entry(self) -> dict:
        return {
            "name": self.name,
            "file": self.file,
            "source": self.source,
            "frames": self.frames,
            "duration_s": self.duration_s,
            "weight": 1.0,
            "filter": self.filter,
            "options": self.options,
            "warnings": self.warnings,
        }


@dataclass
class DatasetReport:
    """Result of :func:`convert_dataset`: every input's :class:`ConvertResult`, the index path, wall time."""

    results: list[ConvertResult]
    index_path: Path
    wall_s: float
    workers: int

    @property
    def failed(self) -> list[ConvertResult]:
        return [r for r in self.results if r.status == "failed"]

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)

    def summary(self) -> str:
        """One count line plus a markdown table of the failed files and why."""
        n = len(self.results)
        converted = self.count("converted")
        rate = f" ({converted / self.wall_s:.2f} converted clips/s)" if converted and self.wall_s > 0 else ""
        lines = [
            f"{n} motion files: {converted} converted, {self.count('skipped')} up to date, "
            f"{len(self.failed)} failed; {self.wall_s:.1f} s with {self.workers} "
            f"worker{'s' if self.workers > 1 else ''}{rate}; index: {self.index_path}"
        ]
        rejected = [r for r in self.results if r.status != "failed" and r.filter and not r.filter["keep"]]
        if rejected:
            lines.append(
                f"{len(rejected)} converted clips are rejected by the motion filter: "
                + ", ".join(f"{r.name} ({r.filter['reason']})" for r in rejected[:10])
                + (" ..." if len(rejected) > 10 else "")
            )
        if self.failed:
            lines += ["", "| failed file | error |", "|---|---|"]
            lines += [f"| {r.source} | {(r.error or '').replace('|', '/')} |" for r in self.failed]
        return "\n".join(lines)


def _filter_summary(clip) -> dict:
    from robodreamer.motion.filter import motion_filter

    rep = motion_filter(clip)
    return {
        "keep": bool(rep.keep),
        "reason": rep.reason,
        "stable_fraction": round(float(rep.stable_fraction), 4),
        "longest_unstable_run": int(rep.longest_unstable_run),
    }


def _convert_job(job: dict) -> ConvertResult:
    """Convert one file (runs in a worker process). Never raises: errors go into the result."""
    from robodreamer.motion.io import load_motion, save_motion

    t0 = time.perf_counter()
    res = ConvertResult(
        source=job["source"], name=job["name"], status="failed", file=job["file"], options=job["options"]
    )
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            clip = load_motion(job["source"], name=job["name"], **job["options"])
            out = Path(job["out_dir"]) / job["file"]
            tmp = out.with_name(out.stem + ".partial.npz")
            save_motion(clip, tmp)
            os.replace(tmp, out)  # no half-written output survives a crash
        res.warnings = [str(w.message) for w in caught]
        res.frames, res.duration_s = clip.num_frames, round(clip.duration, 4)
        res.filter = _filter_summary(clip)
        res.status = "converted"
    except MotionFormatError as exc:
        res.error = str(exc)
    except Exception as exc:  # a bad file never stops the rest; the error is reported
        res.error = f"{job['source']}: {type(exc).__name__}: {exc}"
    res.seconds = time.perf_counter() - t0
    return res


def read_index(path: str | Path) -> dict:
    """The parsed ``motions.json`` (checked: format tag, a ``clips`` list with name/file)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise MotionFormatError(f"{path}: not a readable motion index: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != INDEX_FORMAT or not isinstance(data.get("clips"), list):
        raise MotionFormatError(
            f"{path}: not a motion index (expected a JSON object with format '{INDEX_FORMAT}' "
            "and a 'clips' list, as convert-motion writes)"
        )
    for i, e in enumerate(data["clips"]):
        if not isinstance(e, dict) or not isinstance(e.get("name"), str) or not isinstance(e.get("file"), str):
            raise MotionFormatError(f"{path}: clip entry {i} needs a 'name' and a 'file' string, got {e!r}")
        w = e.get("weight", 1.0)
        if not isinstance(w, (int, float)) or w < 0:
            raise MotionFormatError(f"{path}: clip '{e['name']}' has weight {w!r}; weights must be numbers >= 0")
    return data


def _up_to_date(job: dict, old: dict | None, out_dir: Path) -> bool:
    out = out_dir / job["file"]
    if old is None or not out.is_file() or old.get("options") != job["options"] or old.get("file") != job["file"]:
        return False
    return out.stat().st_mtime >= Path(job["source"]).stat().st_mtime


def convert_dataset(
    inputs,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    input_fps: float | None = None,
    layout: str = "auto",
    quat_order: str = "auto",
    force: bool = False,
    progress: bool = True,
) -> DatasetReport:
    """Convert a folder / glob / comma list / list of motion files into ``out_dir``.

    Args:
        inputs: see :func:`expand_inputs`.
        out_dir: output folder; clip ``a/b`` is written to ``out_dir/a/b.npz``, the index to
            ``out_dir/motions.json``.
        workers: worker processes (default: the number of CPU cores; 1 = in this process).
        input_fps, layout, quat_order: passed to :func:`~robodreamer.motion.io.load_motion`.
        force: convert even outputs that are up to date (newer than their source, converted
            with the same options, listed in the existing index).
        progress: show a tqdm progress bar (stderr).

    Returns:
        A :class:`DatasetReport`; the index lists the converted and up-to-date clips.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    index_path = out_dir / INDEX_NAME
    old_entries = {}
    if index_path.is_file() and not force:
        try:
            old_entries = {e["source"]: e for e in read_index(index_path)["clips"] if "source" in e}
        except MotionFormatError:
            old_entries = {}
    options = {"input_fps": input_fps, "layout": layout, "quat_order": quat_order}
    jobs, results, seen = [], [], {}
    pairs = expand_inputs(inputs)
    for src, name in pairs:
        rel = name + ".npz"
        job = {"source": str(src), "name": name, "file": rel, "out_dir": str(out_dir), "options": options}
        if rel in seen:
            results.append(
                ConvertResult(
                    str(src),
                    name,
                    "failed",
                    options=options,
                    error=f"{src}: output {rel} collides with that of {seen[rel]}; rename one",
                )
            )
            continue
        seen[rel] = str(src)
        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        old = old_entries.get(str(src))
        if not force and _up_to_date(job, old, out_dir):
            results.append(
                ConvertResult(
                    str(src),
                    name,
                    "skipped",
                    file=rel,
                    frames=old.get("frames"),
                    duration_s=old.get("duration_s"),
                    filter=old.get("filter"),
                    options=options,
                    warnings=old.get("warnings", []),
                )
            )
        else:
            jobs.append(job)
    workers = max(1, min(int(workers or os.cpu_count() or 1), max(1, len(jobs))))
    results += _run_jobs(jobs, workers, progress)
    order = {str(src): i for i, (src, _) in enumerate(pairs)}
    results.sort(key=lambda r: order.get(r.source, len(order)))
    write_index(index_path, results)
    return DatasetReport(results, index_path, time.perf_counter() - t0, workers)


def _run_jobs(jobs: list[dict], workers: int, progress: bool) -> list[ConvertResult]:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="convert-motion", unit="clip", disable=not progress or not jobs)
    out = []
    try:
        if workers == 1:
            for job in jobs:
                out.append(_convert_job(job))
                bar.update(1)
            return out
        # fork: the workers inherit the imported modules (no re-import of torch per worker)
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(_convert_job, job): job for job in jobs}
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    out.append(fut.result())
                except Exception as exc:  # the worker process itself died (e.g. out of memory)
                    out.append(
                        ConvertResult(
                            job["source"],
                            job["name"],
                            "failed",
                            options=job["options"],
                            error=f"{job['source']}: worker failed: {type(exc).__name__}: {exc}",
                        )
                    )
                bar.update(1)
        return out
    finally:
        bar.close()


def write_index(path: str | Path, results: list[ConvertResult]) -> Path:
    """Write ``motions.json`` for ``results`` (clips: converted + skipped; failed listed apart)."""
    path = Path(path)
    data = {
        "format": INDEX_FORMAT,
        "version": 1,
        "fps": CANONICAL_FPS,
        "clips": [r.index_entry() for r in results if r.status != "failed"],
        "failed": [{"source": r.source, "error": r.error} for r in results if r.status == "failed"],
    }
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)
    return path


def index_entries_of_folder(folder: str | Path) -> list[dict]:
    """Index-like entries of a folder: from its ``motions.json`` when present, else by loading
    every motion file and running the motion filter (nothing is written)."""
    from robodreamer.motion.io import load_motion

    folder = Path(folder)
    if (folder / INDEX_NAME).is_file():
        data = read_index(folder / INDEX_NAME)
        return data["clips"] + [
            {"name": Path(f["source"]).stem, "source": f["source"], "error": f["error"]} for f in data.get("failed", [])
        ]
    entries = []
    for src, name in expand_inputs(folder):
        try:
            clip = load_motion(src, name=name)
            entries.append(
                {
                    "name": name,
                    "file": str(src.relative_to(folder)),
                    "source": str(src),
                    "frames": clip.num_frames,
                    "duration_s": round(clip.duration, 4),
                    "weight": 1.0,
                    "filter": _filter_summary(clip),
                }
            )
        except MotionFormatError as exc:
            entries.append({"name": name, "source": str(src), "error": str(exc)})
    return entries


def index_table(entries: list[dict]) -> str:
    """Markdown table of index entries: name, frames, duration, filter verdict, weight, source."""
    lines = [
        "| clip | frames | duration (s) | filter | reason | stable frames | weight | source |",
        "|---|---|---|---|---|---|---|---|",
    ]
    total = 0.0
    for e in entries:
        if e.get("error"):
            lines.append(f"| {e['name']} | – | – | failed | {e['error'].replace('|', '/')} | – | – | {e['source']} |")
            continue
        f = e.get("filter") or {}
        verdict = "keep" if f.get("keep") else ("reject" if f else "–")
        stable = f"{100 * f['stable_fraction']:.1f} %" if "stable_fraction" in f else "–"
        total += e.get("duration_s") or 0.0
        lines.append(
            f"| {e['name']} | {e.get('frames', '–')} | {e.get('duration_s', 0.0):.2f} | {verdict} | "
            f"{f.get('reason', '–')} | {stable} | {e.get('weight', 1.0):g} | {e.get('source', '')} |"
        )
    kept = sum(1 for e in entries if (e.get("filter") or {}).get("keep"))
    failed = sum(1 for e in entries if e.get("error"))
    lines.append(
        f"\n{len(entries) - failed} clips, {total / 60:.1f} min in all; the motion filter keeps {kept}"
        + (f"; {failed} file{'s' if failed > 1 else ''} failed to convert" if failed else "")
    )
    return "\n".join(lines)


def report_dict(report: DatasetReport) -> dict:
    """The report as plain data (for JSON)."""
    return {
        "results": [asdict(r) for r in report.results],
        "index": str(report.index_path),
        "wall_s": report.wall_s,
        "workers": report.workers,
    }
