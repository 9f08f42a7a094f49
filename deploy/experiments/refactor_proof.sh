#!/usr/bin/env bash
# Behaviour proof of issue 10 (docs/results/refactor-proof/README.md): reruns the two
# one-process runs recorded in before/ and compares every column but the two
# wall-clock ones (wall_time, env_steps_per_s). Exit 0: byte-identical.
#   deploy/experiments/refactor_proof.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out="${1:-/tmp/delayrl-refactor-proof}"
before=docs/results/refactor-proof/before
bin=target/release/delayrl-learner
cargo build --release -q -p delayrl-learner --bin delayrl-learner
rm -rf "$out" && mkdir -p "$out"
"$bin" train --in-process --no-progress --config deploy/configs/quickstart.toml \
  --run-dir "$out/qs" > "$out/qs.log" 2>&1
"$bin" train --in-process --no-progress --run-dir "$out/hc" \
  --set env.id=HalfCheetah-v4 --set env.delay.kind=fixed --set env.delay.max=4 \
  --set agent.method=augmented-mlp --set run.total_steps=15000 --set run.seed=0 \
  > "$out/hc.log" 2>&1
status=0
for run in qs hc; do
  # Columns: all of metrics.csv's but 2 (wall_time) and 11 (env_steps_per_s).
  cols() { cut -d, -f1,3,4,5,6,7,8,9,10,12,13,14 "$1"; }
  if diff <(cols "$before/$run-metrics.csv") <(cols "$out/$run/metrics.csv") > "$out/$run.diff"; then
    echo "$run: identical ($(($(wc -l < "$out/$run/metrics.csv") - 1)) rows)"
  else
    echo "$run: DIFFERENT (see $out/$run.diff)"
    status=1
  fi
done
exit $status
