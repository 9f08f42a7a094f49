#!/usr/bin/env bash
# CPU that an idle `delayrl-learner serve` uses: no actor ever connects, so the learner
# waits for records (HalfCheetah-v4, the default config otherwise). For each binary
# given, alternating between them REPEATS times (default 3), once with shared memory
# and once with `--no-shm`: start `serve` on a free loopback port, let it settle for
# 8 s, then read its CPU time (user + system, /proc/PID/stat) over WINDOW seconds
# (default 20). Prints one line per measurement, "% of one core". Compare two builds in
# the same run (the machine is noisy):
#
#   deploy/experiments/idle_cpu.sh OLD/delayrl-learner target/release/delayrl-learner
#
# Needs the release binaries and deploy/bootstrap.sh's assets.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
if [ $# -lt 1 ]; then
  echo "usage: deploy/experiments/idle_cpu.sh BIN [BIN...]   (delayrl-learner binaries)" >&2
  exit 2
fi
for bin in "$@"; do
  if [ ! -x "$bin" ]; then
    echo "idle_cpu: $bin is not an executable" >&2
    exit 1
  fi
done
export DELAYRL_GYM_ASSETS=${DELAYRL_GYM_ASSETS:-$PWD/.deps/gym-assets}
export NO_COLOR=1
repeats=${REPEATS:-3}
window=${WINDOW:-20}
tick=$(getconf CLK_TCK)
cpu_ticks() { awk '{print $14 + $15}' "/proc/$1/stat"; }
for ((r = 1; r <= repeats; r++)); do
  for bin in "$@"; do
    for mode in shm no-shm; do
      work=$(mktemp -d /tmp/idle_cpu.XXXXXX)
      flags=(--listen 127.0.0.1:0 --no-progress --run-dir "$work/run" --set 'env.id="HalfCheetah-v4"')
      [ "$mode" = no-shm ] && flags+=(--no-shm)
      "$bin" serve "${flags[@]}" > "$work/log" 2>&1 &
      pid=$!
      sleep 8
      if ! kill -0 "$pid" 2>/dev/null; then
        echo "idle_cpu: $bin serve exited early; its log:" >&2
        cat "$work/log" >&2
        exit 1
      fi
      t0=$(cpu_ticks "$pid")
      sleep "$window"
      t1=$(cpu_ticks "$pid")
      kill -INT "$pid"
      wait "$pid" || true
      rm -rf "$work"
      awk -v b="$bin" -v m="$mode" -v r="$r" -v d=$((t1 - t0)) -v hz="$tick" -v w="$window" \
        'BEGIN { printf "repeat %d  %-8s %s: %.2f %% of one core\n", r, m, b, 100 * d / hz / w }'
    done
  done
done
