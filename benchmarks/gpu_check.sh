#!/usr/bin/env bash
# The engine on an accelerator, in one call of a few minutes: the step's throughput on
# settled piles of 6,000 and 100,000 rods (float32 and float64), and a 12-point batch of
# 1,000-rod depositions run as one program against its points one at a time.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR] [PART]   # OUT_DIR: $OUT, else benchmarks/results/gpu
#
# PART is "step", "batch" or "all" (the default). Compilation on a GPU is unmeasured
# here: if one call cannot hold both parts, run "step" and "batch" in two calls.
#
# Sizes can be cut for a try on a CPU: GPU_CHECK_N="300 1000" GPU_CHECK_STEPS=200
# GPU_CHECK_HORIZON=2000 (more than the 1,000-step chunk, which compiles and is not
# timed) GPU_CHECK_BATCH=sweeps/tiny.toml. Each part writes its own log, so a part cut
# short by a time limit leaves the parts before it.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-benchmarks/results/gpu}}"
part="${2:-all}"
mkdir -p "$out"
export PYTHONUNBUFFERED=1
n_list="${GPU_CHECK_N:-6000 100000}"
steps="${GPU_CHECK_STEPS:-500}"
horizon="${GPU_CHECK_HORIZON:-4000}"
batch="${GPU_CHECK_BATCH:-benchmarks/inputs/gpu_batch.toml}"
{
  date -u
  python -c "import jax, jaxlib; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__); print(jax.devices())"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
} 2>&1 | tee "$out/device.txt"
if [ "$part" = all ] || [ "$part" = step ]; then
  # shellcheck disable=SC2086
  python benchmarks/step.py --n $n_list --d 2 --dtype float32 float64 --steps "$steps" \
    --repeats 3 2>&1 | tee "$out/step.txt"
fi
if [ "$part" = all ] || [ "$part" = batch ]; then
  python benchmarks/sweep_batch.py --sweep "$batch" --steps "$horizon" --chunk 1000 2>&1 \
    | tee "$out/batch.txt"
fi
