"""Recipe: Tracking error vs history length h in {20, 25, 30, 35, 40, 45}.

    python recipes/history.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/history/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment history`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("history"))
