#!/usr/bin/env bash
# Create (or reuse) a virtual environment and install RoboDreamer into it.
#   usage: source scripts/setup_venv.sh [VENV_DIR] [EXTRAS]
# The CPU build of torch is installed FIRST and pinned: an unpinned torch pulls a multi-GB CUDA build.
set -euo pipefail
VENV_DIR="${1:-.venv}"
EXTRAS="${2:-}"
PYTHON="${PYTHON:-python3}"
if [ ! -x "$VENV_DIR/bin/python" ]; then
  "$PYTHON" -m venv "$VENV_DIR"
fi
# shellcheck disable=SC1091
. "$VENV_DIR/bin/activate"
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! python -c "import torch" >/dev/null 2>&1; then
  python -m pip install -q "torch==2.13.0"
fi
if [ -n "$EXTRAS" ]; then
  python -m pip install -q -e ".[$EXTRAS]"
else
  python -m pip install -q -e .
fi
python -c "import robodreamer, torch, torchrl, mujoco; print(f'robodreamer {robodreamer.__version__}: torch {torch.__version__}, torchrl {torchrl.__version__}, mujoco {mujoco.__version__}')"
