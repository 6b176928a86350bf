"""Recipe: stage II, DAgger distillation of a student under continuous masking.

    python recipes/distill.py --teacher runs/teacher/teacher.pt [--preset cpu] [--no-masking]

Equivalent to ``robodreamer distill``.
"""

import argparse

from robodreamer.training.config import preset
from robodreamer.training.student import distill_student

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--teacher", required=True)
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper", "smoke"])
    ap.add_argument("--run-dir", default="runs/student")
    ap.add_argument("--no-masking", action="store_true")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    cfg = preset("student", args.preset, masking=not args.no_masking)
    # Edit here, e.g.: cfg.mask_prob = 0.3; cfg.mask_len = 3; cfg.backbone = "transformer"
    print(distill_student(cfg, args.teacher, args.run_dir, resume=args.resume))
