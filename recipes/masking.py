"""Recipe: Masking / consistency ablation: masked vs unmasked distillation, without consistency, proprio-only masks.

    python recipes/masking.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/masking/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment masking`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("masking"))
