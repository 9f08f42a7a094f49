#!/usr/bin/env bash
# Scaling of actor processes with a policy in the loop and training paused
# (docs/benchmarks.md): serve HalfCheetah-v4, fixed delay 4, augmented-mlp [256, 256],
# update_ratio = 0 and no warm-up (actors run the policy from the first step), then
# K = 1, 2 actor processes over shared memory, each for STEPS env steps.
# Usage: deploy/experiments/scaling.sh [STEPS] [MAX_ACTORS]
set -euo pipefail
cd "$(dirname "$0")/../.."
steps=${1:-20000}
max=${2:-2}
cargo build --release -q -p delayrl-learner --bins && cargo build --release -q -p delayrl-actor --bin delayrl-actor
bin=target/release
for k in $(seq 1 "$max"); do
  run_id="scale-$k-$$"
  dir=$(mktemp -d)
  "$bin/delayrl-learner" serve --no-progress --listen 127.0.0.1:0 --run-id "$run_id" --run-dir "$dir" \
    --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
    --set run.warmup_steps=0 --set run.update_ratio=0 --set run.total_steps=100000000 \
    --set run.eval_every=100000000 > "$dir/serve.out" 2> "$dir/serve.err" &
  learner=$!
  until grep -q "listening on shm" "$dir/serve.out" 2>/dev/null; do sleep 0.2; done
  pids=()
  for i in $(seq 1 "$k"); do
    "$bin/delayrl-actor" --learner "shm://$run_id" --actor-id "$i" --max-steps "$steps" > "$dir/actor-$i.json" 2>/dev/null &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  kill -TERM "$learner"; wait "$learner" || true
  python3 - "$k" "$dir" <<'PY'
import json, sys, glob
k, d = int(sys.argv[1]), sys.argv[2]
reports = [json.load(open(f)) for f in sorted(glob.glob(f"{d}/actor-*.json"))]
rates = [r["env_steps"] / r["seconds"] for r in reports]
print(f"{k} actor process(es): " + ", ".join(f"{x:.0f}" for x in rates) +
      f" env steps/s each, {sum(rates):.0f} in total")
PY
  rm -rf "$dir"
done
