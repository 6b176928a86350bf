"""Recipe: the consistency loss on / off in both stages (its own teacher), under masking and chunking K = 2..5.

    python recipes/consistency.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

The `no_consistency` variant trains its own teacher at every scale (pass the shared teacher's
budget with --set-teacher, e.g. iterations=1417 max_minutes=None). Writes
runs/experiments/consistency/{table.md,results.json,*.png}. Same as `robodreamer experiment consistency`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("consistency"))
