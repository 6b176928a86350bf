"""Recipe: the main job (teacher -> masked and unmasked students -> evaluation -> report).

    python recipes/main_job.py [--preset cpu|paper|smoke] [--run-dir runs/main] [--resume]

Equivalent to ``robodreamer main``; the run folder holds summary.json and report.md.
"""

import argparse

from robodreamer.training.config import preset
from robodreamer.training.pipeline import main_job_eval_config, run_main_job

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper", "smoke"])
    ap.add_argument("--run-dir", default="runs/main")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    teacher = preset("teacher", args.preset)
    student = preset("student", args.preset, clip=teacher.clip)
    run_main_job(args.run_dir, teacher, student, main_job_eval_config(teacher, student), resume=args.resume)
