#!/usr/bin/env bash
# Quick start, command 1: set up a venv and run the main job on the built-in default clip.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup_venv.sh .venv
mkdir -p runs
robodreamer rollout --json runs/quickstart_rollout.json "$@"
