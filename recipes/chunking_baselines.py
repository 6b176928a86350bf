"""Recipe: Action chunking (K = 1..3) on the MLP and Transformer baselines next to Mamba.

    python recipes/chunking_baselines.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/chunking_baselines/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment chunking_baselines`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("chunking_baselines"))
