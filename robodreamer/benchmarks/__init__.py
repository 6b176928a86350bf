"""Speed benchmarks: scripts that print numbers and ratios against a same-run baseline."""

import json


def write_record(rec: dict, json_path: str | None) -> dict:
    """Write a benchmark's record to ``json_path`` (when given) and return it."""
    if json_path:
        with open(json_path, "w") as f:
            json.dump(rec, f, indent=2)
        print(f"  wrote {json_path}")
    return rec
