#!/usr/bin/env bash
# Quick start, command 2: set up a venv with the test extras, check format and lint (ruff), run the test suite.
# -rs lists every skipped test with its reason; ROBODREAMER_REQUIRE_ALL_TESTS=1 (set by .ci/run)
# turns a skip into a failure (tests/conftest.py).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup_venv.sh "${VENV_DIR:-.venv}" test
# the formatter and the linter on the whole tree (pyproject.toml [tool.ruff]); a finding fails
ruff format --check .
ruff check .
set +e
python -m pytest -q -rs "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi
exit "$rc"
