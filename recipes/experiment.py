"""Recipe runner shared by the per-table recipes: train + evaluate one experiment, write its table.

    python recipes/experiment.py NAME [--scale cpu|paper|smoke] [--clips arm_wave squat]
                                      [--teacher CLIP=teacher.pt ...] [--variants ...] [--out DIR]

Equivalent to ``robodreamer experiment NAME``; the experiments (their variants and protocols)
are defined in ``robodreamer/training/experiments.py``. See recipes/README.md.
"""

import sys

from robodreamer.cli import main


def run(name: str, argv: list[str] | None = None) -> int:
    return main(["experiment", name, *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main(["experiment", *sys.argv[1:]]))
