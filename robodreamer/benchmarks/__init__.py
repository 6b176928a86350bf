"""Speed benchmarks: scripts that print numbers and ratios against a same-run baseline."""

import json


def loadavg(fields: int | None = 3) -> str:
    """The first ``fields`` entries of ``/proc/loadavg`` (all with None; "n/a" where absent)."""
    try:
        with open("/proc/loadavg") as f:
            parts = f.read().split()
    except OSError:
        return "n/a"
    return " ".join(parts[:fields] if fields else parts)


def write_record(rec: dict, json_path: str | None) -> dict:
    """Write a benchmark's record to ``json_path`` (when given) and return it."""
    if json_path:
        with open(json_path, "w") as f:
            json.dump(rec, f, indent=2)
        print(f"  wrote {json_path}")
    return rec
