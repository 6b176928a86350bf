"""Recipe: Explicit action chunking K = 1..5 for students trained with m_max in {3, 4, 5}, with and without consistency.

    python recipes/chunking.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/chunking/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment chunking`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("chunking"))
