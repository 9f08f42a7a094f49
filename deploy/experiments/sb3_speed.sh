#!/usr/bin/env bash
# Stable-Baselines3 SAC next to delayrl, same machine, one torch thread each, run at the
# same time (one per core): SB3 beside delayrl in f32, then SB3 beside delayrl in bf16.
# Same env (HalfCheetah-v4, no delay, `vanilla`), network [256, 256], batch 256, lr 1e-3,
# one update per env step, 1000 warm-up steps. Needs the full torch wheel: .venv-sb3/.
#   deploy/experiments/sb3_speed.sh [SB3_STEPS] [DELAYRL_STEPS]
# Prints one JSON line for SB3 and one summary line for delayrl per pair; the rate to
# compare is env steps/s after the warm-up ("after the warm-up" in delayrl's line).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-4000}
ours=${2:-12000}
deploy/bootstrap.sh
if [ ! -x .venv-sb3/bin/python ]; then
  python3 -m venv .venv-sb3
  .venv-sb3/bin/python -m pip install -q --disable-pip-version-check \
    torch==2.13.0 "stable-baselines3==2.*" "mujoco==3.17.0" "gymnasium[mujoco]==1.4.0"
fi
cargo build --release -q -p delayrl-learner
for precision in f32 bf16; do
  echo "== SB3 beside delayrl precision=$precision"
  .venv-sb3/bin/python deploy/experiments/sb3_speed.py "$steps" 1000 &
  target/release/delayrl-learner train --in-process --no-progress --run-dir "runs/speed-delayrl-$precision" \
    --set env.id=HalfCheetah-v4 --set agent.method=vanilla --set run.total_steps="$ours" \
    --set run.warmup_steps=1000 --set run.eval_every="$ours" --set run.eval_episodes=1 \
    --set run.torch_threads=1 --set agent.precision="$precision" | grep "^trained"
  wait
done
