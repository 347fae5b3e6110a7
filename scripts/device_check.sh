#!/usr/bin/env bash
# The GPU checks of issue 12, as one prepared command for a GPU machine of the device tool.
# Here first: `bash scripts/device_kit.sh` (the wheels its image lacks, into .whl/). Then, with
# the device tool (check its status first; a task may have no machine):
#   run(command="bash scripts/device_check.sh", carry=[".whl"], timeout_s=570)
# or one phase per call: `bash scripts/device_check.sh tests` (at most 4 minutes) and
# `bash scripts/device_check.sh throughput` (at most 5): together within one call's 10 minutes. Everything it prints is also written under
# $OUT (versions.txt, cuda_tests.log, throughput_cuda.md), which the tool brings back.
#
# The machine's image has its own PyTorch (2.11 when last read, Python 3.12), not this
# project's pin (2.14.1): versions.txt says which ran, and figures from it must name it.
set -uo pipefail
cd "$(dirname "$0")/.."
phase=${1:-all}
case "$phase" in all | tests | throughput) ;; *)
  echo "usage: $0 [all|tests|throughput] (got '$phase')" >&2
  exit 2
  ;;
esac
OUT=${OUT:-/tmp/device_check}
mkdir -p "$OUT"
if ! ls .whl/*.whl >/dev/null 2>&1; then
  echo "no wheels in .whl/: run scripts/device_kit.sh here first and carry .whl" >&2
  exit 2
fi
python3 -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH="/tmp/site:$PWD" PYTHONUNBUFFERED=1
python3 - <<'EOF' 2>&1 | tee "$OUT/versions.txt"
import torch, torchrl, tensordict
print("torch", torch.__version__, "torchrl", torchrl.__version__, "tensordict", tensordict.__version__)
print("cuda", torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else "-")
EOF
status=0
# BEGIN CUDA TESTS (tests/test_device_check.py checks that each of these ids exists)
cuda_tests=(
  "tests/test_recipes.py::test_cudagraph_update_matches_the_eager_update"
  "tests/test_recipes.py::test_the_readmes_gpu_recipe_compiles_and_captures_and_runs"
  "tests/test_recipes.py::test_a_gpu_run_evaluates_its_policy_in_a_cpu_environment"
  "tests/test_rewards.py::test_statistics_on_the_gpu_take_batches_stored_on_the_cpu"
  "tests/test_rewards.py::test_brc_statistics_on_the_gpu_take_batches_stored_on_the_cpu"
  "tests/test_recipe_throughput.py::test_the_gpu_line_times_every_mode_on_cuda"
)
# END CUDA TESTS
if [ "$phase" != throughput ]; then
  # -rs: a skip says why (no CUDA: the checks did not run)
  # (the CPU suite, torch.compile's included, is CI's: this is what only a GPU can run; four
  # workers, the CUDA graphs captured and compiled side by side on the one GPU)
  timeout 240 python3 -m pytest -q -p no:cacheprovider -rs -n 4 "${cuda_tests[@]}" 2>&1 \
    | tee "$OUT/cuda_tests.log" || status=1
fi
if [ "$phase" != tests ]; then
  # the README's GPU line, cut to SAC and four losses so that it fits one call: eager,
  # compiled and CUDA graphs, interleaved rounds
  timeout 300 python3 benchmarks/recipe_throughput.py --device cuda --algos sac \
    --losses mse,hl_gauss,ahl_gauss,two_sided --rounds 3 --frames 1000 --warmup 2 2>&1 \
    | tee "$OUT/throughput_cuda.md" || status=1
fi
exit $status
