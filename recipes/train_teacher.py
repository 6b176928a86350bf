"""Recipe: stage I, the PPO + consistency teacher. Copy this file and edit the config.

    python recipes/train_teacher.py [--preset cpu|paper|smoke] [--run-dir runs/teacher] [--resume]

Equivalent to ``robodreamer train-teacher``.
"""

import argparse

from robodreamer.training.config import preset
from robodreamer.training.teacher import train_teacher

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper", "smoke"])
    ap.add_argument("--run-dir", default="runs/teacher")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    cfg = preset("teacher", args.preset)
    # Edit here, e.g.: cfg.backbone = "gru"; cfg.history = 20; cfg.ppo.lambda_cons = 0.0
    print(train_teacher(cfg, args.run_dir, resume=args.resume))
