#!/usr/bin/env bash
# The learner on a GPU: what it must do there, checked and timed on the host it runs on.
#   deploy/experiments/gpu_check.sh [CUDA_DEVICE] [TRAIN_STEPS]
# Needs a CUDA GPU and network access to PyPI (the bootstrap installs the CUDA torch
# wheels, ~2.7 GB). Prints, in order:
#   1. update_profile on the GPU (f32 and bf16) next to the CPU's in the same run;
#   2. the losses of the first 100 updates on the GPU against the CPU's (same seed,
#      same batches), largest relative difference per loss, f32 and bf16;
#   3. the CUDA unit test (CPU vs CUDA updates; a GPU checkpoint loading on the CPU);
#   4. a short HalfCheetah-v4 training run on the GPU: env steps/s while learning
#      (compare: LeanRL SAC ≈ 725 steps/s on an H100, CleanRL ≈ 127).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
dev=${1:-cuda:0}
steps=${2:-20000}
deploy/bootstrap.sh --cuda
cargo build --release -q -p delayrl-learner --bin delayrl-learner --example update_profile --example device_compare
echo "== 1. update profile: CPU, then $dev"
target/release/examples/update_profile --device cpu
target/release/examples/update_profile --device "$dev"
echo "== 2. first 100 updates, CPU vs $dev"
for p in f32 bf16; do
  target/release/examples/device_compare --device "$dev" --precision "$p" --updates 100
  target/release/examples/device_compare --device "$dev" --precision "$p" --updates 100 --method encoding-detached
done
echo "== 3. CUDA unit test"
cargo test --release -q -p delayrl-learner --lib -- --ignored cuda_updates_match_the_cpu
echo "== 4. training on $dev"
run=runs/gpu-check-$(date +%s)
target/release/delayrl-learner train --in-process --no-progress --run-dir "$run" \
  --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
  --set agent.device="$dev" --set run.total_steps="$steps" --set run.warmup_steps=5000 \
  --set run.eval_every="$steps" --set run.eval_episodes=2 | tail -3
grep -E '^(device|precision|torch_threads)' "$run/config.toml"
