"""Training curves of several runs side by side at equal env steps: the table a learning claim needs.

A claim that one training set-up learns better than another is a comparison at equal env steps
(not wall clock) against a control run in the same conditions. ``robodreamer curves CONTROL RUN
...`` reads each run's ``metrics.jsonl`` (written by every training stage) and prints a Markdown
table: one row per bin of ``bin_env_steps``, one cell per run, each cell the means of the chosen
columns over the iterations whose env-step count falls in the bin.

- :func:`load_curve`: the logged rows of a run folder (or a ``metrics.jsonl``), oldest first;
- :func:`binned_means`: one column's mean per env-step bin;
- :func:`curves_table`: the Markdown table of several runs.
"""

from __future__ import annotations

import math
from pathlib import Path

from robodreamer.training.logger import read_rows

#: the columns the table shows by default: training episode length (steps), training E_mpkpe (m),
#: and the periodic clean evaluation's success rate and E_mpkpe (mm)
DEFAULT_COLUMNS = ("episode_length", "metrics/mpkpe", "eval/success_rate", "eval/mpkpe_mm")


def load_curve(run: str | Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` (``run`` is the run folder or the file itself) that
    carry an ``env_steps`` count, oldest first; torn lines are skipped. A missing file, or one
    without env-step counts, is a one-line error."""
    path = Path(run)
    if path.is_dir():
        path = path / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"no training log at {path} (a run folder holds metrics.jsonl)")
    rows, _ = read_rows(path, max_step=2**62)
    rows = [r for r in rows if isinstance(r.get("env_steps"), (int, float))]
    if not rows:
        raise ValueError(f"{path} has no rows with an env_steps count: not a training log of this library")
    return sorted(rows, key=lambda r: r["env_steps"])


def binned_means(rows: list[dict], column: str, bin_env_steps: float) -> dict[int, float]:
    """Bin index b -> the mean of ``column`` over the rows whose ``env_steps`` lies in
    (b * bin_env_steps, (b + 1) * bin_env_steps]; rows without a finite value are left out."""
    if not bin_env_steps > 0:
        raise ValueError(f"bin_env_steps must be > 0, got {bin_env_steps}")
    sums: dict[int, list[float]] = {}
    for row in rows:
        value = row.get(column)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            continue
        b = max(0, math.ceil(row["env_steps"] / bin_env_steps) - 1)
        sums.setdefault(b, []).append(float(value))
    return {b: sum(v) / len(v) for b, v in sorted(sums.items())}


def _steps(x: float) -> str:
    """An env-step count as the table writes it: 500000 -> "0.5M", 500 -> "500"."""
    return f"{x / 1e6:g}M" if x >= 1e5 else f"{x:g}"


def _fmt(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"


def curves_table(
    runs: dict[str, list[dict]], columns: tuple[str, ...] | None = None, bin_env_steps: float = 500_000
) -> str:
    """Markdown table of ``runs`` (name -> :func:`load_curve` rows, the control first): one row
    per env-step bin that any run reached, one cell per run holding the bin means of ``columns``
    joined by " / " ("-": no value in that bin). ``columns=None``: those of ``DEFAULT_COLUMNS``
    that some run logged (a run without periodic evaluation has no ``eval/*``); a column given
    that no run logged is an error naming the columns there are."""
    if not runs:
        raise ValueError("no runs to compare")
    logged = set().union(*(row.keys() for rows in runs.values() for row in rows))
    if columns is None:
        columns = tuple(c for c in DEFAULT_COLUMNS if c in logged)
    unknown = [c for c in columns if c not in logged]
    if unknown:
        numeric = sorted(c for c in logged if c not in ("step", "env_steps"))
        raise ValueError(f"no run logged the column(s) {unknown}; columns there are: {numeric}")
    means = {name: [binned_means(rows, c, bin_env_steps) for c in columns] for name, rows in runs.items()}
    bins = sorted(set().union(*(m.keys() for per_run in means.values() for m in per_run)))
    lines = [
        f"Means per {_steps(bin_env_steps)} env steps (each row: the bin that ends there); each cell: "
        f"{' / '.join(columns)}.",
        "",
        "| env steps | " + " | ".join(runs) + " |",
        "|---|" + "---|" * len(runs),
    ]
    for b in bins:
        cells = [" / ".join(_fmt(m.get(b)) for m in per_run) for per_run in means.values()]
        lines.append(f"| {_steps((b + 1) * bin_env_steps)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
