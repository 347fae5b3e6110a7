#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment in .venv with the exact versions of
# constraints.txt. Idempotent: it reinstalls only when pyproject.toml or constraints.txt change.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.torchrl_ahl-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  # torch first, from the pinned wheel, so nothing pulls in a different build
  .venv/bin/python -m pip install --quiet -c constraints.txt torch torchvision
  .venv/bin/python -m pip install --quiet -c constraints.txt -e ".[recipes,test]"
  echo "$want" > "$stamp"
fi
