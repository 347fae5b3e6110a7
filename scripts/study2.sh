#!/usr/bin/env bash
# The second study of docs/results.md ("Part two"): does a learned support remove the range
# choice? Every support strategy against the ways the field picks a range today.
#
#   bash scripts/study2.sh [q1|q1_methods|q1_starts|q2|q3|q3_cartpole|q3_first|q3_pendulum|export|
#                           report|all ...]  (default: all, in the order of its line near the end)
#
# q1: SAC on Hopper-v5 and Walker2d-v5, 30,000 frames: the two-sided support started at
#     [-1, 1], [-10, 10] and [-1000, 1000]; MSE; HL-Gauss on [-10, 10] and [-100, 100] (the
#     tuned oracle is the grid's best cell per task).
# q1_methods: the same budget for the two-sided support placed on the first batch's targets
#     (initial=first_batch, tag _first), the grid's [-1000, 1000], DySEL and AHL-Gaussian from
#     [-1, 1], SimbaV2 reward scaling, BRC's return normalisation.
# q1_starts: AHL-Gaussian and DySEL from [-10, 10] and [-1000, 1000]; target-scaled and
#     running statistics.
# q3: reward scale, training rewards x0.01, x1, x100 (env.reward_scale), no retuning: DQN on
#     CartPole (with C51; q3_cartpole) and SAC on Pendulum (q3_pendulum), every method at its
#     default start.
# q3_first: the two-sided support on CartPole with initial=first_batch (placed on the first
#     batch's targets), at every scale.
# q2: DQN on MinAtar Breakout, SpaceInvaders and Asterix, 100,000 frames: two-sided, DySEL,
#     AHL-Gaussian, SimbaV2 and the first study's methods.
# export: copies every complete run's run.json and CSV scalars from study2/ into docs/study2/
#     (committed); unfinished runs stay out until they finish.
# report: the figures and tables of docs/ part two from docs/study2/, written into
#     docs/results.md's report blocks.
#
# Cells run in the order written here, each with all its seeds: the cells that answer a
# question's claim first (in Q1 the two-sided support from every start, then the fixed grid), each
# cell on every task of its question. Every run is a resumable recipe run under
# study2/<question>/: relaunching resumes the unfinished runs and skips the finished ones; in a
# fresh checkout the complete runs' committed logs (docs/study2) are copied back first, so the
# finished cells are not rerun.
# STUDY_DRY_RUN=1 prints each run's command instead of running it.
# STUDY_JOBS (default 2) runs in parallel, one torch thread each; SEEDS (default 0,1,2,3,4),
# Q1_ENVS (default Hopper-v5,Walker2d-v5), Q2_GAMES (Breakout,SpaceInvaders,Asterix) and
# PENDULUM_LOSSES, Hydra sweep lists, and PENDULUM_SCALES (default "1 100 0.01") narrow a launch
# without touching finished runs.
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
SEEDS=${SEEDS:-0,1,2,3,4}
COMMON=(-m hydra/launcher=local "hydra.launcher.n_jobs=$JOBS" logger.progress=false)
# the study's SAC runs were trained with the policy's smallest std at tensordict's default 1e-4
# (the recipe's default; TorchRL's sota uses 0.1): pinned, so that a rerun or a resumed
# run trains what was measured
SAC_LB=sac.scale_lb=0.0001

q1_run() {  # the Q1 budget for both tasks, then the cell's own overrides
  $PY -m recipes.sac "${COMMON[@]}" "$SAC_LB" env=mujoco "env.name=${Q1_ENVS:-Hopper-v5,Walker2d-v5}" \
    "seed=$SEEDS" collector.total_frames=30000 collector.init_random_frames=2000 \
    replay_buffer.size=30000 env.budget.cpu.log_every=500 env.budget.cpu.eval_every=5000 \
    env.budget.cpu.checkpoint_every=10000 logger.eval_episodes=5 "network.hidden=[128,128]" \
    optim.batch_size=128 optim.updates_per_batch=25 hydra.sweep.dir=study2/q1 "$@"
}

start() {  # a cell whose interval starts at [-$2, $2]
  q1_run "loss=$1" "loss.support.v_min=-$2" "loss.support.v_max=$2" "tag=_pm$2"
}

q1() {  # the claim's cells: the two-sided support from every start against the oracle's grid
  # and MSE
  start two_sided 1; start hl_gauss 100; start two_sided 1000; start two_sided 10
  start hl_gauss 10; q1_run loss=mse
}

q1_methods() {  # the two-sided support placed on the first batch (no start at all), the grid's
  # widest cell (part one: HL-Gauss on [-1000, 1000] never came near the best cell), the other
  # supports at their default start
  q1_run loss=two_sided loss.support.initial=first_batch tag=_first
  start hl_gauss 1000; start dysel 1; start ahl_gauss 1; q1_run loss=simba_v2
  q1_run loss=brc  # BRC's return normalisation, added on 2026-12-24
}

q1_starts() {  # the paper's support and DySEL from the wide starts; the heuristics
  start ahl_gauss 10; start ahl_gauss 1000; start dysel 10; start dysel 1000
  q1_run loss=target_scaled,running_stats
}

cartpole() {  # cartpole <scale> <tag> <overrides...>: one DQN CartPole cell, rewards x<scale>
  local scale=$1 tag=$2
  shift 2
  $PY -m recipes.dqn "${COMMON[@]}" env=cartpole "env.reward_scale=$scale" "tag=$tag" \
    "seed=$SEEDS" collector.total_frames=12000 env.budget.cpu.eval_every=3000 \
    env.budget.cpu.checkpoint_every=6000 logger.eval_episodes=5 hydra.sweep.dir=study2/q3 "$@"
}

q3_cartpole() {  # one method at a time, at every scale: the learned supports and SimbaV2 (new
  # in part two) first, then the fixed interval, the heuristics and the other baselines; BRC's
  # return normalisation last (added after the others had run)
  local loss scale
  for loss in two_sided dysel simba_v2 hl_gauss target_scaled mse c51 ahl_gauss running_stats brc; do
    for scale in 1 100 0.01; do
      cartpole "$scale" "_x$scale" "loss=$loss"
    done
  done
}

q3_first() {  # the two-sided support placed on the first batch's targets (no interval given),
  # at every scale; added after the x0.01 cell showed the cost of shrinking from [-1, 1]
  local scale
  for scale in 0.01 1 100; do
    cartpole "$scale" "_first_x$scale" loss=two_sided loss.support.initial=first_batch
  done
}

q3_pendulum() {  # PENDULUM_LOSSES (a Hydra sweep list) and PENDULUM_SCALES narrow a launch
  local scale
  for scale in ${PENDULUM_SCALES:-1 100 0.01}; do
    $PY -m recipes.sac "${COMMON[@]}" "$SAC_LB" env=pendulum "env.reward_scale=$scale" "tag=_x$scale" \
      "loss=${PENDULUM_LOSSES:-mse,hl_gauss,ahl_gauss,two_sided,dysel,target_scaled,simba_v2,running_stats,brc}" \
      "seed=$SEEDS" collector.total_frames=10000 "network.hidden=[128,128]" \
      optim.batch_size=128 env.budget.cpu.eval_every=2500 env.budget.cpu.checkpoint_every=5000 \
      logger.eval_episodes=5 hydra.sweep.dir=study2/q3
  done
}

q3() { q3_cartpole; q3_pendulum; }

q2() {
  $PY -m recipes.dqn "${COMMON[@]}" env=minatar "env.name=${Q2_GAMES:-Breakout,SpaceInvaders,Asterix}" \
    loss=two_sided,dysel,ahl_gauss,simba_v2,mse,c51,hl_gauss,target_scaled "seed=$SEEDS" \
    collector.total_frames=100000 collector.init_random_frames=2000 \
    env.budget.cpu.eps_decay_frames=20000 replay_buffer.size=100000 env.budget.cpu.log_every=2000 \
    env.budget.cpu.eval_every=10000 env.budget.cpu.checkpoint_every=25000 hydra.sweep.dir=study2/q2
}

export_logs() {  # the complete runs only: their last evaluation at collector.total_frames
  [ -d study2 ] || return 0
  find study2 -name run.json | sort | while read -r info; do
    run=$(dirname "$info")
    total=$($PY -c 'import json, sys; print(json.load(open(sys.argv[1]))["config"]["collector"]["total_frames"])' "$info")
    last=$(tail -n 1 "$run/logs/scalars/eval/return.csv" 2>/dev/null | cut -d, -f1 || true)
    [ "${last%.*}" = "$total" ] || continue
    dest="docs/study2/${run#study2/}"
    mkdir -p "$dest/logs"
    cp "$info" "$dest/"
    rm -rf "$dest/logs/scalars"
    cp -r "$run/logs/scalars" "$dest/logs/"
  done
  return 0  # the loop's last test decides its status otherwise
}

restore_logs() {  # a fresh checkout: the committed complete runs go back under study2/, where
  # the recipe reads their logs' last evaluation and skips them (they have no checkpoints)
  [ -d docs/study2 ] || return 0
  find docs/study2 -name run.json | sort | while read -r info; do
    run=study2/$(dirname "${info#docs/study2/}")
    [ -e "$run" ] && continue
    mkdir -p "$run/logs"
    cp "$info" "$run/"
    cp -r "$(dirname "$info")/logs/scalars" "$run/logs/"
  done
  return 0
}

report() {
  $PY -m analysis.study2_report docs/study2 --out docs --results docs/results.md
}

steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(all)
[ "${steps[*]}" = all ] && steps=(q1 q3_cartpole q3_first q1_methods q3_pendulum q1_starts q2 export report)
[ -n "${STUDY_DRY_RUN:-}" ] || restore_logs
for step in "${steps[@]}"; do
  case "$step" in
    q1|q1_methods|q1_starts|q2|q3|q3_cartpole|q3_first|q3_pendulum|report) "$step" ;;
    export) export_logs ;;
    *) echo "unknown step '$step': expected q1, q1_methods, q1_starts, q2, q3, q3_cartpole," \
         "q3_first, q3_pendulum, export, report or all" >&2
       exit 2 ;;
  esac
done
