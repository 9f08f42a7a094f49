#!/usr/bin/env bash
# One actor process with a policy in the loop (training paused), for M = 1, 4, 16 envs,
# against the bare task step measured in the same run: `serve` with HalfCheetah-v4,
# fixed delay 4, augmented-mlp [256, 256], update_ratio = 0 and no warm-up (the actor
# acts with the policy from its first step), one `delayrl-actor --envs M` over shared
# memory for STEPS env steps each.
#   deploy/experiments/actor_speed.sh [STEPS] [BIN_DIR]
# BIN_DIR (default target/release) holds delayrl-learner, delayrl-actor, delayrl-env.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-48000}
bin=${2:-target/release}
if [ "$bin" = target/release ]; then
  cargo build --release -q -p delayrl-learner --bins && cargo build --release -q -p delayrl-actor --bin delayrl-actor
  cargo build --release -q -p delayrl-common --bin delayrl-env
fi
"$bin/delayrl-env" bench --env HalfCheetah-v4 --steps 20000 | grep -E "task step|bare"
for m in 1 4 16; do
  run_id="actorspeed-$m-$$"
  dir=$(mktemp -d)
  "$bin/delayrl-learner" serve --no-progress --listen 127.0.0.1:0 --run-id "$run_id" --run-dir "$dir" \
    --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
    --set run.warmup_steps=0 --set run.update_ratio=0 --set run.total_steps=100000000 \
    --set run.eval_every=100000000 > "$dir/serve.out" 2> "$dir/serve.err" &
  learner=$!
  until grep -q "listening on shm" "$dir/serve.out" 2>/dev/null; do sleep 0.2; done
  "$bin/delayrl-actor" --learner "shm://$run_id" --actor-id 1 --envs "$m" --max-steps "$steps" ${ACTOR_ARGS:-} > "$dir/actor.json" 2>/dev/null
  kill -TERM "$learner"; wait "$learner" || true
  python3 - "$m" "$dir/actor.json" <<'PY'
import json, sys
m, r = int(sys.argv[1]), json.load(open(sys.argv[2]))
rate = r['env_steps'] / r['stepping_seconds'] if 'stepping_seconds' in r else float('nan')
print(f"M = {m:2}: {rate:.0f} env steps/s stepping, {r['env_steps'] / r['seconds']:.0f} counting start-up (one actor process)")
PY
  rm -rf "$dir"
done
