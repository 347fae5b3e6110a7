#!/usr/bin/env bash
# The test command: sets up the environment, lints, and runs the whole suite (regression runs
# included) on every core (pytest-xdist; TEST_WORKERS=0 runs it in this process, for -s or
# --pdb), one torch thread per worker so that the workers do not oversubscribe the cores. Extra
# arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
.venv/bin/python -m pytest -q -p no:cacheprovider --durations=25 -n "${TEST_WORKERS:-auto}" --dist worksteal "$@"
