#!/usr/bin/env bash
# The learner's threads (issue 34): one update at 1 and 2 (or more) learner threads,
# alternating in the same minutes, batch 256 (the paper's MLP setting) and 2048 (its
# 32 × 64 sequence rows), f32 and bf16; then in-process training, HalfCheetah-v4 fixed
# delay 4, augmented-mlp, at each thread count (env steps/s after the warm-up).
#   [SB3_STEPS=N] [DIST_STEPS=N] deploy/experiments/threads.sh [ROUNDS] [TRAIN_STEPS] [THREADS...]
# DIST_STEPS=N also times the distributed `train` (the learner's own process and one
# local actor process on the same cores) at each thread count, ROUNDS times alternating.
# PRECISION=bf16 trains in bf16 (default f32; the update profile measures both).
# Prints one line per measurement; docs/benchmarks.md records them with the machine.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
rounds=${1:-2}
train=${2:-0}
shift 2 || true
threads=("$@")
precision=${PRECISION:-f32}
[ ${#threads[@]} -gt 0 ] || threads=(1 2)
deploy/bootstrap.sh > /dev/null
cargo build --release -q -p delayrl-learner --bin delayrl-learner --example update_profile
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs) [$(grep -m1 flags /proc/cpuinfo | grep -o -w -E 'avx2|avx512f|avx512_bf16|amx_bf16' | sort -u | xargs)], $(nproc) cores"
for r in $(seq 1 "$rounds"); do
  for batch in 256 2048; do
    for t in "${threads[@]}"; do
      target/release/examples/update_profile --threads "$t" --batch "$batch" --updates $((51200 / batch)) \
        | grep '^{' | sed "s/^/round $r batch $batch threads $t: /"
    done
  done
done
if [ "$train" -gt 0 ]; then
  for t in "${threads[@]}"; do
    dir=runs/threads-train-$t
    target/release/delayrl-learner train --in-process --no-progress --overwrite --run-dir "$dir" \
      --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
      --set agent.precision="$precision" --set run.total_steps="$train" --set run.warmup_steps=1000 \
      --set run.eval_every="$train" --set run.eval_episodes=1 \
      --set run.learner_threads="$t" | grep '^trained' | sed "s/^/train $precision threads $t: /"
  done
fi
if [ -n "${DIST_STEPS:-}" ]; then
  for r in $(seq 1 "$rounds"); do
    for t in "${threads[@]}"; do
      dir=runs/threads-dist-$t
      target/release/delayrl-learner train --actors 1 --no-progress --overwrite --run-dir "$dir" \
        --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
        --set agent.precision="$precision" --set run.total_steps="$DIST_STEPS" --set run.warmup_steps=1000 \
        --set run.eval_every="$DIST_STEPS" --set run.eval_episodes=1 \
        --set run.learner_threads="$t" | grep '^trained' | sed "s/^/round $r distributed 1 actor, threads $t: /"
    done
  done
fi
# Against Stable-Baselines3 SAC given the same cores (SB3_STEPS=N; needs .venv-sb3/, see
# sb3_speed.sh): SB3 with torch.set_num_threads(T), then delayrl with T learner threads,
# one after the other, T the last thread count given. vanilla, no delay, as sb3_speed.sh.
if [ -n "${SB3_STEPS:-}" ] && [ -x .venv-sb3/bin/python ]; then
  t=${threads[-1]}
  echo "sb3 threads $t: $(.venv-sb3/bin/python deploy/experiments/sb3_speed.py "$SB3_STEPS" 1000 "$t")"
  target/release/delayrl-learner train --in-process --no-progress --overwrite --run-dir runs/threads-sb3-pair \
    --set env.id=HalfCheetah-v4 --set agent.method=vanilla --set agent.precision="$precision" \
    --set run.total_steps="$((SB3_STEPS * 3))" --set run.warmup_steps=1000 \
    --set run.eval_every="$((SB3_STEPS * 3))" --set run.eval_episodes=1 \
    --set run.learner_threads="$t" | grep '^trained' | sed "s/^/delayrl vanilla threads $t: /"
fi
