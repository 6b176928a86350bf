"""Run logging: a progress line on stdout, ``metrics.jsonl`` + ``metrics.csv`` always, wandb optionally.

wandb (the optional extra ``robodreamer[wandb]``) is used when installed: ``"auto"`` (the
default) means offline when wandb is importable and off otherwise, so no network is ever
needed; ``"online"`` (or ``WANDB_MODE=online``) syncs, ``"disabled"`` turns it off.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from pathlib import Path


def read_rows(path: Path, max_step: int) -> tuple[list[dict], int]:
    """The rows of ``path`` (a ``metrics.jsonl``; missing: none) with ``step <= max_step``, and
    how many lines were dropped (later steps, torn or non-row lines, blank lines)."""
    if not path.is_file():
        return [], 0
    rows, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            dropped += 1
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= max_step:
            rows.append(row)
        else:
            dropped += 1
    return rows, dropped


class RunLogger:
    """Append-only metric log of one training phase.

    Args:
        run_dir: folder for ``metrics.jsonl`` and ``metrics.csv``.
        name: phase name (used as the wandb run name and the progress prefix).
        wandb_mode: ``"auto"`` (default), ``"disabled"``, ``"offline"`` or ``"online"``.
        config: a dict stored with the wandb run.
        print_keys: the figures shown on the progress line, in order.
        start_step: the last iteration the run continues from (0: a fresh run). An existing
            ``metrics.jsonl`` keeps only its rows with ``step <= start_step``: the rows of
            iterations after the checkpoint a resumed run continues from (they are done again),
            a torn line (a run killed while writing it) and blank lines are dropped, and the file
            is rewritten (atomically) without them, so every iteration is logged exactly once.
    """

    def __init__(
        self,
        run_dir: str | Path,
        name: str,
        wandb_mode: str = "auto",
        config: dict | None = None,
        print_keys: tuple[str, ...] = (),
        total: int | None = None,
        start_step: int = 0,
        env_step_budget: int | None = None,
    ):
        self.dir = Path(run_dir)
        self.env_step_budget = env_step_budget  # printed as "env steps 1.20M/3.50M" (then no iteration total)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.print_keys = print_keys
        self.total = total
        path = self.dir / "metrics.jsonl"
        self._rows, self.dropped = read_rows(path, start_step)
        kept = "".join(json.dumps(r) + "\n" for r in self._rows)
        if path.is_file() and path.read_text() != kept:  # also a last row that lost its newline
            tmp = self.dir / "metrics.jsonl.tmp"
            tmp.write_text(kept)
            os.replace(tmp, path)
        self._jsonl = open(self.dir / "metrics.jsonl", "a")
        self._t0 = time.time()
        self._wandb = None
        if wandb_mode == "auto":
            import importlib.util

            wandb_mode = "offline" if importlib.util.find_spec("wandb") is not None else "disabled"
        mode = os.environ.get("WANDB_MODE", wandb_mode) if wandb_mode != "disabled" else "disabled"
        if mode != "disabled":
            try:
                import wandb
            except ImportError as exc:  # pragma: no cover - depends on the extra
                raise RuntimeError(
                    "wandb logging was requested but wandb is not installed: pip install 'robodreamer[wandb]'"
                ) from exc
            self._wandb = wandb.init(
                project=os.environ.get("WANDB_PROJECT", "robodreamer"),
                name=name,
                mode=mode,
                dir=str(self.dir),
                config=config or {},
                resume="allow",
            )

    def log(self, step: int, values: dict[str, float]) -> None:
        """Record one row (numbers only; non-finite values are kept as NaN)."""
        row = {"step": int(step), "wall_s": round(time.time() - self._t0, 3)}
        for k, v in values.items():
            try:
                row[k] = float(v)
            except (TypeError, ValueError):
                continue
        self._rows.append(row)
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()
        if self._wandb is not None:
            self._wandb.log(row, step=int(step))
        self._print(row)

    def _print(self, row: dict) -> None:
        if self.env_step_budget:
            done = row.get("env_steps", float("nan"))
            parts = [f"[{self.name}] it {row['step']}  env steps {done / 1e6:.2f}M/{self.env_step_budget / 1e6:.2f}M"]
        else:
            parts = [f"[{self.name}] it {row['step']}" + (f"/{self.total}" if self.total else "")]
        for k in self.print_keys:
            if k in row and not math.isnan(row[k]):
                v = row[k]
                parts.append(f"{k} {v:.3g}" if abs(v) < 1e4 else f"{k} {v:.0f}")
        parts.append(f"{row['wall_s']:.0f}s")
        print("  ".join(parts), file=sys.stdout, flush=True)

    @property
    def rows(self) -> list[dict]:
        return list(self._rows)

    def close(self) -> None:
        """Write ``metrics.csv`` (union of all columns) and close the sinks."""
        keys: list[str] = []
        for r in self._rows:
            keys += [k for k in r if k not in keys]
        with open(self.dir / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self._rows)
        self._jsonl.close()
        if self._wandb is not None:
            self._wandb.finish()
