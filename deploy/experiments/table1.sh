#!/usr/bin/env bash
# Paper Table 1 on HalfCheetah-v4: methods x fixed delays x seeds, two runs at a time
# (runs whose folder holds a `done` file are skipped, so the script resumes a queue)
# (one torch thread each), into runs/table1/. Usage:
#   deploy/experiments/table1.sh [STEPS] [JOBS]
# Each run (one process, reproducible): delayrl-learner train --in-process --set env.id=HalfCheetah-v4 --set env.delay.max=D
#           --set agent.method=M --set run.seed=S --set run.total_steps=STEPS --run-dir runs/table1/M-dD-sS
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-100000}
jobs=${2:-2}
deploy/bootstrap.sh
cargo build --release -q -p delayrl-learner
bin=target/release/delayrl-learner
mkdir -p runs/table1
queue=()
for seed in 0 1; do
  for spec in "vanilla 0" "vanilla 4" "reconciled-critic 4" "augmented-mlp 4"; do
    queue+=("$spec $seed")
  done
done
for seed in 0 1; do
  for spec in "reconciled-critic 0" "augmented-mlp 0"; do
    queue+=("$spec $seed")
  done
done
for seed in 0 1; do
  queue+=("encoding-detached 4 $seed")
done
run() {
  local method=$1 delay=$2 seed=$3
  local dir="runs/table1/$method-d$delay-s$seed"
  [ -f "$dir/done" ] && return 0
  "$bin" train --in-process --no-progress --run-dir "$dir" \
    --set env.id=HalfCheetah-v4 --set env.delay.kind=fixed --set env.delay.max="$delay" \
    --set agent.method="$method" --set run.seed="$seed" --set run.total_steps="$steps" \
    --set run.torch_threads=1 > "$dir.log" 2>&1 && touch "$dir/done"
}
for item in "${queue[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$jobs" ]; do sleep 5; done
  # shellcheck disable=SC2086
  run $item &
done
wait
