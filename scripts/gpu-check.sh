#!/usr/bin/env bash
# The GPU learner's check, for a machine with an NVIDIA GPU, its driver and the CUDA toolkit
# (nvcc on PATH: Candle's kernels are compiled when the `cuda` feature builds). It
#   1. builds `herd` with `--features cuda` into a target directory of its own (the CPU
#      build's stays as it is);
#   2. names the card (nvidia-smi);
#   3. runs `herd bench policy --device cuda:0` (the 64×64 actor-critic's act and train step
#      with the network on the GPU) and the same rows on that machine's CPU, for the ratio;
#   4. trains CartPole IMPALA and CartPole PPO with `learner.device = "cuda:0"` on short
#      budgets and prints their summaries, then the same IMPALA run on the CPU learner.
# Everything it prints also goes to $OUT/gpu-check.log (OUT defaults to ./gpu-check-out).
# Usage: scripts/gpu-check.sh            (about 10 minutes, most of it the build)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-gpu-check-out}
mkdir -p "$out"
exec > >(tee "$out/gpu-check.log") 2>&1
target=${CARGO_TARGET_DIR:-target/cuda}

echo "== card"
nvidia-smi --query-gpu=name,memory.total,driver_version,compute_cap --format=csv || echo "nvidia-smi: not found"
if command -v nvcc >/dev/null; then nvcc --version | tail -1; else echo "nvcc: not on PATH (the cuda build needs it)"; fi

echo "== build (--features cuda)"
time cargo build --release --locked --features cuda -p herd-cli --bin herd --target-dir "$target"
herd="$target/release/herd"

echo "== policy bench on cuda:0"
"$herd" bench policy --device cuda:0 --json | tee "$out/policy-cuda.json"
echo "== policy bench on the cpu (same machine)"
"$herd" bench policy --repeats 3 --json | head -n 11 | tee "$out/policy-cpu.json"

echo "== training on the GPU learner"
train() { # name preset device budget
  local name=$1 preset=$2 device=$3 budget=$4
  "$herd" train "$preset" --set learner.device="$device" --set total_env_steps="$budget" \
    --run-dir "$out/run-$name" --quiet || echo "$name: exit $?"
  cat "$out/run-$name/summary.json" 2>/dev/null && echo
}
train impala-cuda cartpole-impala cuda:0 800000
train ppo-cuda cartpole-ppo cuda:0 200000
train impala-cpu cartpole-impala cpu 800000
echo "== done: $out/gpu-check.log"
