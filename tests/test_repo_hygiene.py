"""The repo speaks for itself: no numbered work periods, no outside tracker, no path outside the repo.

Results are dated and committed ("2026-12-23, commit 3a424e3"), never by the number of a work
period or of a tracker's ticket, and no file points at a folder beside the checkout (a user who
clones the project has none). The words the rules look for are built from parts below, so that
this file passes its own rules and ``git grep`` finds nothing here either.
The one exception: ``tests/conftest.py`` names the development set of real clips beside the
checkout as the default of ``$ROBODREAMER_REAL_MOTION_DIR``.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WORD = "sess" + "ion"  # the word of a work period (ONNX Runtime's sessions are allowed)
OUTSIDE = ".." + "/shared"  # the folder beside the checkout
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".sh", ".cfg", ".yaml", ".yml", ".json", ".cpp", ".h", ".cu", ""}

#: (name, pattern, files allowed to match, lines allowed to match)
RULES = (
    (
        "work period",
        re.compile(rf"\b{WORD}\b", re.IGNORECASE),
        (),
        re.compile(rf"self\.{WORD}\b|Inference{WORD.title()}"),
    ),
    ("outside tracker", re.compile(r"\bissues? ?#?\d+", re.IGNORECASE), (), None),
    ("path outside the repo", re.compile(r"\.\./shared|\bshared/(docs|paper|data)\b"), ("tests/conftest.py",), None),
    (
        "document outside the repo",
        re.compile(
            "|".join(("tracking" + "_spec", "perf" + "_anchors", "torchrl" + "_notes", r"(?<![/\w(\[])method\.md"))
        ),
        (),
        None,
    ),
)


def tracked_files(suffixes: set[str] | None = TEXT_SUFFIXES) -> list[Path]:
    """The repo's tracked files (every file of the tree outside a git checkout) with one of
    ``suffixes`` (None: every file)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        names = [name for name in out.split("\0") if name]  # NUL-separated: names with spaces stay whole
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an unpacked sdist): walk the tree
        names = [
            str(p.relative_to(ROOT))
            for p in ROOT.rglob("*")
            if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts
        ]
    return [ROOT / n for n in names if (suffixes is None or Path(n).suffix in suffixes) and (ROOT / n).is_file()]


def violations(path: Path, text: str, rel: str) -> list[str]:
    """Lines of ``text`` (the file ``rel``) that break a rule, as ``rel:line: [rule] text``."""
    found = []
    for name, pattern, allowed_files, allowed_line in RULES:
        if rel in allowed_files:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if pattern.search(line) and not (allowed_line and allowed_line.search(line)):
                found.append(f"{rel}:{i}: [{name}] {line.strip()[:120]}")
    return found


def test_the_rules_catch_what_they_name():
    bad = f"x = 1  # measured in {WORD} 12\nsee {'issue'} 13\nread {OUTSIDE}/docs/x.md\nsee {'perf' + '_anchors'} §5\n"
    good = f"self.{WORD} = ort.Inference{WORD.title()}(path)\n# 2026-12-23, commit 3a424e3\nsee docs/method.md\n"
    assert [v.split("[")[1].split("]")[0] for v in violations(Path("x.py"), bad, "x.py")] == [
        "work period",
        "outside tracker",
        "path outside the repo",
        "document outside the repo",
    ]
    assert violations(Path("x.py"), good, "x.py") == []


def test_no_file_names_work_sessions_an_outside_tracker_or_a_path_outside_the_repo():
    files = tracked_files()
    assert len(files) > 50, f"found only {len(files)} files under {ROOT}"
    found = []
    for path in files:
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        found += violations(path, text, str(path.relative_to(ROOT)))
    if found:
        pytest.fail(f"{len(found)} line(s) break the repo's hygiene rules:\n" + "\n".join(found[:60]))


#: the largest file the repo may track (bytes): data comes from PyPI, is generated, or is read from outside
MAX_TRACKED_BYTES = 512 * 1024


def test_no_tracked_file_is_a_large_binary():
    """No checkpoint, wheel, video or dataset is committed: every tracked file stays under 512 KiB
    (the largest today, docs/experiment_log.md, is ~260 KiB)."""
    large = [
        f"{p.relative_to(ROOT)} ({p.stat().st_size / 1024:.0f} KiB)"
        for p in tracked_files(suffixes=None)
        if p.stat().st_size > MAX_TRACKED_BYTES
    ]
    assert not large, f"tracked files over {MAX_TRACKED_BYTES // 1024} KiB: {large}"


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lowercase, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_experiment_logs_decision_table_has_one_working_row_per_entry():
    """Every dated entry of docs/experiment_log.md has exactly one row in "Decisions at a glance",
    newest first, whose link lands on that entry's heading and whose label is its date and commit."""
    text = (ROOT / "docs" / "experiment_log.md").read_text()
    headings = re.findall(r"^## (\d{4}-\d{2}-\d{2}, commit ([0-9a-f]{7,40}):.*)$", text, re.MULTILINE)
    rows = re.findall(r"^\| \[(\d{4}-\d{2}-\d{2}), ([0-9a-f]{7,40})\]\(#([^)]+)\) \|", text, re.MULTILINE)
    assert headings and len(rows) == len(headings), "one row per entry in the decision table"
    assert [anchor for *_, anchor in rows] == [_anchor(h) for h, _ in reversed(headings)], "newest first, links land"
    assert [f"{d}, commit {c}" for d, c, _ in rows] == [h.split(":")[0] for h, _ in reversed(headings)]
