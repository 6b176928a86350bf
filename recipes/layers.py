"""Recipe: Tracking error vs number of Mamba layers (1-4).

    python recipes/layers.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/layers/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment layers`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("layers"))
