#!/usr/bin/env bash
# The main job: sets up the environment, trains SAC with the two-sided learned support on
# Pendulum-v1 (loss=two_sided, started at [-1, 1]: no value range chosen; the cpu preset, about
# 7 minutes on 2 cores), then writes the report (plots and table) of that run. Extra arguments
# are Hydra overrides of the training run (a later loss= wins). Relaunching resumes the run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RL_WARNINGS=False
.venv/bin/python -m recipes.sac loss=two_sided "$@"
.venv/bin/python -m analysis.report runs/sac --out runs/sac/report
