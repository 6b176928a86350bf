#!/usr/bin/env bash
# Quick start, command 1: set up a venv and run the main job on the built-in default clip
# (teacher -> masked / unmasked students -> evaluation; about 30 minutes on a 2-core CPU).
# Extra arguments go to `robodreamer main` (e.g. --preset smoke for a one-minute check).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup_venv.sh .venv plots  # matplotlib: the job writes learning_curves.png
robodreamer main --run-dir runs/main "$@"
