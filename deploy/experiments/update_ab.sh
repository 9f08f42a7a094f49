#!/usr/bin/env bash
# One SAC update, this checkout against an older commit, measured back to back in one
# run (this machine is noisy: only same-run ratios mean something). Builds the old
# commit's update_profile in a git worktree under target/ab-<commit> the first time.
#   deploy/experiments/update_ab.sh [BASE_COMMIT] [ROUNDS]
# Default base: aa7cda0, the commit the learner-speed issue started from.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
base=${1:-aa7cda0}
rounds=${2:-3}
deploy/bootstrap.sh
cargo build --release -q -p delayrl-learner --example update_profile
old=target/ab-$base
if [ ! -x "$old/bin/update_profile" ]; then
  [ -d "$old/src" ] || git worktree add --detach "$old/src" "$base"
  # The worktree shares this checkout's native libraries.
  ln -sfn "$PWD/.deps" "$old/src/.deps"
  ln -sfn "$PWD/.venv" "$old/src/.venv"
  (cd "$old/src" && CARGO_TARGET_DIR="$PWD/../target" cargo build --release -q -p delayrl-learner --example update_profile)
  mkdir -p "$old/bin" && cp "$old/target/release/examples/update_profile" "$old/bin/"
fi
for r in $(seq 1 "$rounds"); do
  echo "== round $r"
  echo -n "base $base (f32): " && "$old/bin/update_profile" HalfCheetah-v4 augmented-mlp
  target/release/examples/update_profile --precision f32,bf16 | grep -E '^\{'
done
