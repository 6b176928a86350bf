"""One student of the main job in its own process (``python -m robodreamer.training.student_worker SPEC OUT``).

The main job trains its masked and unmasked students side by side
(:func:`robodreamer.training.pipeline.distill_in_parallel`). Each runs here, in a fresh
interpreter started with ``subprocess`` rather than ``multiprocessing`` (so a caller's
script is never re-imported and needs no ``if __name__ == "__main__"`` guard).

``SPEC`` is a JSON file: ``{"config": asdict(StudentConfig), "teacher": path, "run_dir": path,
"resume": bool, "name": str, "threads": int}``; ``threads`` sets torch's intra-op threads and,
unless the config names them, the physics threads. ``OUT`` receives
``{"summary": <distill_student's stage summary>}``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys


def run(spec: dict) -> dict:
    import torch

    from robodreamer.training.checkpoint import config_from_dict
    from robodreamer.training.config import StudentConfig
    from robodreamer.training.student import distill_student

    threads = int(spec["threads"])
    torch.set_num_threads(threads)
    cfg = config_from_dict(StudentConfig, spec["config"], "the worker spec")
    if cfg.num_threads is None:
        cfg = dataclasses.replace(cfg, num_threads=threads)
    summary = distill_student(cfg, spec["teacher"], spec["run_dir"], resume=bool(spec["resume"]), name=spec["name"])
    return {"summary": summary}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m robodreamer.training.student_worker SPEC.json OUT.json", file=sys.stderr)
        return 2
    spec_path, out_path = argv
    with open(spec_path) as f:
        spec = json.load(f)
    result = run(spec)
    tmp = out_path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f)
    os.replace(tmp, out_path)
    return 0


if __name__ == "__main__":
    sys.stdout.reconfigure(line_buffering=True)  # progress lines as they come, also into a log file
    sys.exit(main())
