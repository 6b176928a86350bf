"""Recipe: Tracking error vs max mask probability c in {0.3, 0.4, 0.5, 0.6}.

    python recipes/mask_prob.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/mask_prob/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment mask_prob`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("mask_prob"))
