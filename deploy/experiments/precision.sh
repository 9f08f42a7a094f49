#!/usr/bin/env bash
# bf16 against f32 on the CPU learner: HalfCheetah-v4, fixed delay 4, augmented-mlp,
# seeds 0 and 1, one torch thread per run, two runs at a time, into runs/precision/
# (runs whose folder holds a `done` file are skipped: the script resumes a queue).
#   deploy/experiments/precision.sh [STEPS] [JOBS]
# Then: .venv/bin/python deploy/experiments/precision_report.py runs/precision
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-100000}
jobs=${2:-2}
deploy/bootstrap.sh
cargo build --release -q -p delayrl-learner --bin delayrl-learner
bin=${DELAYRL_BIN:-target/release/delayrl-learner}
mkdir -p runs/precision
run() {
  local precision=$1 seed=$2
  local dir="runs/precision/$precision-s$seed"
  [ -f "$dir/done" ] && return 0
  "$bin" train --in-process --no-progress --run-dir "$dir" \
    --set env.id=HalfCheetah-v4 --set env.delay.kind=fixed --set env.delay.max=4 \
    --set agent.method=augmented-mlp --set run.seed="$seed" --set run.total_steps="$steps" \
    --set agent.precision="$precision" --set run.torch_threads=1 > "$dir.log" 2>&1 && touch "$dir/done"
}
for item in "bf16 0" "f32 0" "bf16 1" "f32 1"; do
  while [ "$(jobs -rp | wc -l)" -ge "$jobs" ]; do sleep 5; done
  # shellcheck disable=SC2086
  run $item &
done
wait
