#!/usr/bin/env bash
# Stable-Baselines3 SAC next to delayrl, same machine, one torch thread each, run at the
# same time (one per core). Needs the full torch wheel: a separate .venv-sb3/.
#   deploy/experiments/sb3_speed.sh [STEPS]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-4000}
deploy/bootstrap.sh
if [ ! -x .venv-sb3/bin/python ]; then
  python3 -m venv .venv-sb3
  .venv-sb3/bin/python -m pip install -q --disable-pip-version-check \
    torch==2.13.0 "stable-baselines3==2.*" "mujoco==3.17.0" "gymnasium[mujoco]==1.4.0"
fi
cargo build --release -q -p delayrl-learner
.venv-sb3/bin/python deploy/experiments/sb3_speed.py "$steps" 1000 &
target/release/delayrl-learner train --in-process --no-progress --run-dir runs/speed-delayrl \
  --set env.id=HalfCheetah-v4 --set method=vanilla --set total_steps=$((steps + 1000)) \
  --set warmup_steps=1000 --set eval_every=$((steps + 1000)) --set eval_episodes=1 \
  --set torch_threads=1 | tail -1
wait
