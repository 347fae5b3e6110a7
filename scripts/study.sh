#!/usr/bin/env bash
# The reproduction study of docs/results.md at CPU scale.
#
#   bash scripts/study.sh [q1|q2|q2_long|q3|export|report|all ...]     (default: all)
#
# AHL-Gaussian here is AdaptiveSupport with targets="outside" (see AHL_OUTSIDE below).
# q1: SAC on HalfCheetah-v5 and Hopper-v5, AHL-Gaussian and HL-Gauss started at [-1, 1],
#     [-10, 10] and [-1000, 1000], MSE and target-scaled (method 1); 5 seeds.
# q2: DQN on MinAtar Breakout and SpaceInvaders: MSE, C51, HL-Gauss [-10, 10], AHL-Gaussian,
#     target-scaled; 5 seeds, 20,000 frames.
# q2_long: q2 at 100,000 frames (5x), 3 seeds.
# q3: DQN on CartPole with training rewards multiplied by 1, 100 and 0.01 (env.reward_scale):
#     MSE, HL-Gauss [-10, 10], AHL-Gaussian, target-scaled; 5 seeds.
# export: copies every run's run.json and CSV scalars from study/ into docs/study/ (committed).
# report: makes the plots and tables of docs/ from docs/study/ (the committed logs) and writes
#     the tables into docs/results.md's report blocks.
#
# Every run is a resumable recipe run under study/<question>/: relaunching this script after a
# kill resumes the unfinished runs from their last checkpoint and skips the finished ones.
# STUDY_DRY_RUN=1 prints each run's command instead of running it.
# STUDY_JOBS (default 2) runs in parallel, one torch thread each. Q1_SEEDS, Q2_SEEDS,
# Q2_LONG_SEEDS, Q3_SEEDS (Hydra sweep lists such as 0,1,2) change a question's seeds without
# touching finished runs; Q1_ENVS (default Hopper-v5,HalfCheetah-v5) restricts Q1 to some tasks.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${STUDY_DRY_RUN:-}" ]; then
  # print each run's command instead of running it (tests/test_studies.py composes them all)
  PY="echo .venv/bin/python"
else
  bash scripts/setup.sh
  PY=.venv/bin/python
fi
export OMP_NUM_THREADS=1 RL_WARNINGS=${RL_WARNINGS:-False}
JOBS=${STUDY_JOBS:-2}
COMMON=(-m hydra/launcher=local "hydra.launcher.n_jobs=$JOBS" logger.progress=false)
# the study's SAC runs were trained with the policy's smallest std at tensordict's default 1e-4
# (the recipe's default; TorchRL's sota uses 0.1): pinned, so that a rerun or a resumed
# run trains what was measured
SAC_LB=sac.scale_lb=0.0001
# part one measured AdaptiveSupport with targets="outside" (its default then; the recipe's
# ahl_gauss is now the paper's targets="all"): pinned, so that a rerun runs what was measured
AHL_OUTSIDE="loss=ahl_gauss loss.support.targets=outside"

q1() {
  local budget=(
    env=mujoco "env.name=${Q1_ENVS:-Hopper-v5,HalfCheetah-v5}" "seed=${Q1_SEEDS:-0,1,2,3,4}"
    env.budget.cpu.total_frames=10000 env.budget.cpu.init_random_frames=2000
    env.budget.cpu.buffer_size=10000 env.budget.cpu.log_every=500
    env.budget.cpu.eval_every=2000 env.budget.cpu.checkpoint_every=5000
    logger.eval_episodes=2 "network.hidden=[128,128]" optim.batch_size=128
    optim.updates_per_batch=25 hydra.sweep.dir=study/q1
  )
  for half in 1 10 1000; do
    # shellcheck disable=SC2086  # AHL's two overrides
    $PY -m recipes.sac "${COMMON[@]}" "$SAC_LB" "${budget[@]}" $AHL_OUTSIDE \
      "loss.support.v_min=-$half" "loss.support.v_max=$half" "tag=_pm$half"
    $PY -m recipes.sac "${COMMON[@]}" "$SAC_LB" "${budget[@]}" loss=hl_gauss \
      "loss.support.v_min=-$half" "loss.support.v_max=$half" "tag=_pm$half"
  done
  $PY -m recipes.sac "${COMMON[@]}" "$SAC_LB" "${budget[@]}" "loss=mse,target_scaled"
}

minatar() {  # sweep dir, games, seeds, frames, epsilon decay frames, log, eval, checkpoint every
  local losses
  for losses in "loss=mse,c51,hl_gauss,target_scaled" "$AHL_OUTSIDE"; do
    # shellcheck disable=SC2086  # $losses: the loss sweep, or AHL's two overrides
    $PY -m recipes.dqn "${COMMON[@]}" env=minatar "env.name=$2" $losses "seed=$3" \
      "env.budget.cpu.total_frames=$4" env.budget.cpu.init_random_frames=2000 \
      "env.budget.cpu.eps_decay_frames=$5" "env.budget.cpu.buffer_size=$4" \
      "env.budget.cpu.log_every=$6" "env.budget.cpu.eval_every=$7" \
      "env.budget.cpu.checkpoint_every=$8" "hydra.sweep.dir=$1"
  done
}

q2() {
  minatar study/q2 Breakout,SpaceInvaders "${Q2_SEEDS:-0,1,2,3,4}" 20000 10000 1000 4000 5000
}

q2_long() {
  minatar study/q2_long SpaceInvaders,Breakout "${Q2_LONG_SEEDS:-0,1,2}" 100000 20000 2000 10000 \
    25000
}

q3() {
  local scale losses
  for scale in 1 100 0.01; do
    for losses in "loss=mse,hl_gauss,target_scaled" "$AHL_OUTSIDE"; do
      # shellcheck disable=SC2086  # $losses: the loss sweep, or AHL's two overrides
      $PY -m recipes.dqn "${COMMON[@]}" env=cartpole "env.reward_scale=$scale" "tag=_x$scale" \
        $losses "seed=${Q3_SEEDS:-0,1,2,3,4}" \
        env.budget.cpu.total_frames=12000 env.budget.cpu.eval_every=3000 \
        env.budget.cpu.checkpoint_every=6000 hydra.sweep.dir=study/q3
    done
  done
}

export_logs() {
  for q in q1 q2 q2_long q3; do
    [ -d "study/$q" ] || continue
    find "study/$q" -name run.json | while read -r info; do
      run=$(dirname "$info")
      dest="docs/study/${run#study/}"
      mkdir -p "$dest/logs"
      cp "$info" "$dest/"
      rm -rf "$dest/logs/scalars"
      cp -r "$run/logs/scalars" "$dest/logs/"
    done
  done
}

report() {
  $PY -m analysis.study_report docs/study --out docs --results docs/results.md
}

steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(q3 q2 q1 q2_long export report)
[ "${steps[*]}" = all ] && steps=(q3 q2 q1 q2_long export report)
for step in "${steps[@]}"; do
  case "$step" in
    q1|q2|q2_long|q3|report) "$step" ;;
    export) export_logs ;;
    *) echo "unknown step '$step': expected q1, q2, q2_long, q3, export, report or all" >&2; exit 2 ;;
  esac
done
