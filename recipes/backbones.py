"""Recipe: Backbone comparison (MLP, Transformer, GRU, LSTM, Mamba) under identical two-stage training, with latency and FLOPs.

    python recipes/backbones.py [--scale cpu|paper|smoke] [--clips arm_wave squat] [--teacher CLIP=PATH ...]

Writes runs/experiments/backbones/{table.md,results.json,*.png}; recipes/README.md gives the
scale of the CPU default and the paper's numbers. Same as `robodreamer experiment backbones`.
"""

import sys

from experiment import run

if __name__ == "__main__":
    sys.exit(run("backbones"))
