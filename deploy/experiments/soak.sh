#!/usr/bin/env bash
# Soak test of a distributed run: `delayrl-learner serve` with training on plus two
# `delayrl-actor` processes over gRPC (loopback, bearer token), for MINUTES minutes.
# Once after start-up (minute 0) and then every minute it samples, for each of the
# three processes, from /proc/PID: RSS (VmRSS), open fds (/proc/PID/fd), threads and
# CPU use; and from the learner's Prometheus endpoint (`serve --metrics`) the counters
# delayrl_records_total, delayrl_updates_total and delayrl_env_steps_total, differenced
# between samples into records/s (taken in, policy-lag drops included), updates/s and
# env steps/s (inserted into the replay), with delayrl_records_dropped_total{reason="stale"}. The metrics
# have no per-actor labels, so these are the learner's totals (learner rows of the
# CSV); each actor's own mean rate comes from the JSON report it prints when it stops.
#
#   deploy/experiments/soak.sh MINUTES
#
# Run: the quickstart config (InvertedPendulum-v4, fixed delay 2, augmented-mlp SAC,
# update_ratio 1) with total_steps = 1e9 (never finishes), replay.capacity =
# $SOAK_CAPACITY (default 10000: full within the first minutes even on a busy
# machine), one torch thread, an evaluation (and checkpoint) every 20000 env steps.
# Writes $SOAK_OUTDIR/soak.csv, soak.png and summary.txt (default docs/results/soak/);
# the run directory and the process logs go to $SOAK_WORKDIR (default: a new temp dir).
# The summary gives each process's RSS slope (MiB/hour) fitted over the samples taken
# once the replay is full: the first sample with delayrl_env_steps_total ≥ the
# capacity (the replay inserts one slot per env step and never grows past it).
# Needs the release binaries: cargo build --release --workspace
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
root=$PWD

minutes=${1:-}
if ! [[ "$minutes" =~ ^[0-9]+$ ]] || [ "$minutes" -lt 1 ]; then
  echo "usage: deploy/experiments/soak.sh MINUTES   (MINUTES ≥ 1; ≥ 30 for a real soak)" >&2
  exit 2
fi
outdir=${SOAK_OUTDIR:-docs/results/soak}
capacity=${SOAK_CAPACITY:-10000}
interval=${SOAK_INTERVAL:-60} # seconds between samples (a "minute")
bin=target/release
for exe in delayrl-learner delayrl-actor; do
  if [ ! -x "$bin/$exe" ]; then
    echo "soak: $bin/$exe is missing; build the release binaries first: cargo build --release --workspace" >&2
    exit 1
  fi
done
deploy/bootstrap.sh
export DELAYRL_GYM_ASSETS=${DELAYRL_GYM_ASSETS:-$root/.deps/gym-assets}
export NO_COLOR=1 # plain logs

py=.venv/bin/python
if ! "$py" -c 'import matplotlib' >/dev/null 2>&1; then
  echo "soak: installing matplotlib into .venv" >&2
  "$py" -m pip install --disable-pip-version-check -q "matplotlib==3.11.2"
fi

work=${SOAK_WORKDIR:-$(mktemp -d /tmp/soak.XXXXXX)}
mkdir -p "$work" "$outdir"
csv=$outdir/soak.csv
run_id="soak-$$"
head -c 32 /dev/urandom | base64 > "$work/token"
chmod 600 "$work/token"

names=() # process name per slot: learner, actor-1, actor-2
pids=()
logs=()
cleanup() {
  local rc=$?
  trap - EXIT INT TERM
  local alive=()
  for p in "${pids[@]}"; do
    if kill -0 "$p" 2>/dev/null; then kill -TERM "$p" 2>/dev/null || true; alive+=("$p"); fi
  done
  for _ in $(seq 1 50); do
    local any=0
    for p in "${alive[@]}"; do kill -0 "$p" 2>/dev/null && any=1; done
    [ "$any" = 0 ] && break
    sleep 0.2
  done
  for p in "${alive[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
  exit "$rc"
}
trap cleanup EXIT
trap 'echo "soak: interrupted" >&2; exit 130' INT TERM

# Fails the soak when a process is gone, with its exit status and log tail.
check_alive() {
  local i
  for i in "${!pids[@]}"; do
    if ! kill -0 "${pids[$i]}" 2>/dev/null; then
      local st=0
      wait "${pids[$i]}" || st=$?
      echo "soak: FAILED: ${names[$i]} (pid ${pids[$i]}) exited early with status $st ($1); its log (${logs[$i]}):" >&2
      tail -n 30 "${logs[$i]}" >&2 || true
      [ "${names[$i]}" = learner ] && tail -n 5 "$work/serve.out" >&2
      exit 1
    fi
  done
}

echo "soak: $minutes min, work dir $work, output $outdir"
"$bin/delayrl-learner" serve --no-progress --no-shm --listen 127.0.0.1:0 --metrics 127.0.0.1:0 \
  --token-file "$work/token" --run-id "$run_id" --run-dir "$work/run" \
  --config deploy/configs/quickstart.toml \
  --set run.total_steps=1000000000 --set replay.capacity="$capacity" \
  --set run.torch_threads=1 --set run.eval_every=20000 --set run.eval_episodes=2 \
  > "$work/serve.out" 2> "$work/serve.log" &
names+=(learner); pids+=($!); logs+=("$work/serve.log")
for _ in $(seq 1 600); do
  grep -q "^metrics on http" "$work/serve.out" 2>/dev/null && break
  check_alive "starting"
  sleep 0.2
done
grpc=$(sed -n 's|^listening on grpc://||p' "$work/serve.out")
metrics=$(sed -n 's|^metrics on ||p' "$work/serve.out")
if [ -z "$grpc" ] || [ -z "$metrics" ]; then
  echo "soak: FAILED: serve printed no gRPC or metrics address within 120 s" >&2
  tail -n 30 "$work/serve.log" >&2
  exit 1
fi
echo "soak: learner pid ${pids[0]}, grpc://$grpc, $metrics"
for i in 1 2; do
  RUST_LOG=info "$bin/delayrl-actor" --learner "grpc://$grpc" --token-file "$work/token" --actor-id "$i" \
    > "$work/actor-$i.json" 2> "$work/actor-$i.log" &
  names+=("actor-$i"); pids+=($!); logs+=("$work/actor-$i.log")
done
echo "soak: actor pids ${pids[1]} ${pids[2]}"

# One metric's value from the scraped text (empty if absent).
metric() { awk -v n="delayrl_$1" '$1 ~ "^"n"[{ ]" || $1 == n { print $2; exit }' "$work/metrics.txt"; }
scrape() { curl -fsS --max-time 10 "$metrics" > "$work/metrics.txt"; }

# Start-up: both actors sending (connected_actors = 2), at most 3 minutes.
for _ in $(seq 1 180); do
  check_alive "starting"
  if scrape 2>/dev/null && [ "$(metric connected_actors)" = 2 ]; then break; fi
  sleep 1
done
if [ "$(metric connected_actors)" != 2 ]; then
  echo "soak: FAILED: the actors did not both connect within 3 minutes" >&2
  tail -n 10 "$work"/actor-*.log >&2
  exit 1
fi

hz=$(getconf CLK_TCK)
echo "minute,t_s,process,pid,rss_kib,fds,threads,cpu_pct,env_steps_total,records_total,updates_total,records_per_s,updates_per_s,env_steps_per_s,stale_total,policy_version" > "$csv"
declare -A prev_cpu
prev_t="" prev_rec="" prev_upd="" prev_steps=""
sample() { # $1 = minute
  check_alive "minute $1"
  local now
  now=$(date +%s.%N)
  scrape || { echo "soak: FAILED: metrics scrape failed at minute $1" >&2; exit 1; }
  local steps rec upd ver stale rps="" ups="" sps=""
  steps=$(metric env_steps_total); rec=$(metric records_total); upd=$(metric updates_total)
  ver=$(metric policy_version)
  stale=$(awk '/^delayrl_records_dropped_total\{.*reason="stale"/ { print $2; exit }' "$work/metrics.txt")
  if [ -n "$prev_t" ]; then
    rps=$(awk -v a="$rec" -v b="$prev_rec" -v t="$now" -v s="$prev_t" 'BEGIN { printf "%.2f", (a - b) / (t - s) }')
    ups=$(awk -v a="$upd" -v b="$prev_upd" -v t="$now" -v s="$prev_t" 'BEGIN { printf "%.2f", (a - b) / (t - s) }')
    sps=$(awk -v a="$steps" -v b="$prev_steps" -v t="$now" -v s="$prev_t" 'BEGIN { printf "%.2f", (a - b) / (t - s) }')
  fi
  local t_s i p rss thr fds cpu pct
  t_s=$(awk -v t="$now" -v s="$t0" 'BEGIN { printf "%.1f", t - s }')
  for i in "${!pids[@]}"; do
    p=${pids[$i]}
    rss=$(awk '/^VmRSS:/ { print $2 }' "/proc/$p/status")
    thr=$(awk '/^Threads:/ { print $2 }' "/proc/$p/status")
    fds=$(find "/proc/$p/fd" -mindepth 1 -maxdepth 1 2>/dev/null | wc -l)
    # utime + stime (fields 14, 15 of /proc/PID/stat, after the parenthesised name).
    cpu=$(sed 's/^.*) //' "/proc/$p/stat" | awk '{ print $12 + $13 }')
    pct=""
    if [ -n "${prev_cpu[$p]:-}" ]; then
      pct=$(awk -v c="$cpu" -v d="${prev_cpu[$p]}" -v hz="$hz" -v t="$now" -v s="$prev_t" \
        'BEGIN { printf "%.1f", 100 * (c - d) / hz / (t - s) }')
    fi
    prev_cpu[$p]=$cpu
    if [ "$i" = 0 ]; then
      echo "$1,$t_s,${names[$i]},$p,$rss,$fds,$thr,$pct,$steps,$rec,$upd,$rps,$ups,$sps,$stale,$ver" >> "$csv"
    else
      echo "$1,$t_s,${names[$i]},$p,$rss,$fds,$thr,$pct,,,,,,,," >> "$csv"
    fi
  done
  prev_t=$now prev_rec=$rec prev_upd=$upd prev_steps=$steps
  echo "soak: minute $1: env steps $steps, records/s ${rps:--} (stale in total $stale), updates/s ${ups:--}, env steps/s ${sps:--}, learner RSS $(awk -F, -v m="$1" '$1 == m && $3 == "learner" { printf "%.1f MiB", $5 / 1024 }' "$csv")"
}

t0=$(date +%s.%N)
sample 0
for m in $(seq 1 "$minutes"); do
  due=$(awk -v s="$t0" -v m="$m" -v i="$interval" 'BEGIN { printf "%.3f", s + m * i }')
  while :; do
    check_alive "minute $m"
    left=$(awk -v d="$due" -v n="$(date +%s.%N)" 'BEGIN { x = d - n; printf "%.3f", (x > 5 ? 5 : x) }')
    awk -v x="$left" 'BEGIN { exit !(x > 0) }' || break
    sleep "$left"
  done
  sample "$m"
done
cp "$work/metrics.txt" "$work/metrics-final.txt"
# Which threads each process has at the end, by name (a growing pool shows here).
for i in "${!pids[@]}"; do
  echo "${names[$i]} threads by name at the end: $(cat /proc/"${pids[$i]}"/task/*/comm 2>/dev/null \
    | sort | uniq -c | awk '{ printf "%s%s %s", (NR > 1 ? ", " : ""), $1, $2 }')"
done > "$work/threads-final.txt"

# Stop: the actors first (each prints its report), then the learner (clean stop).
for i in 1 2; do kill -TERM "${pids[$i]}" 2>/dev/null || true; done
for i in 1 2; do
  st=0
  wait "${pids[$i]}" || st=$?
  [ "$st" = 0 ] || echo "soak: warning: ${names[$i]} exited with status $st on SIGTERM" >&2
done
kill -TERM "${pids[0]}" 2>/dev/null || true
for _ in $(seq 1 300); do kill -0 "${pids[0]}" 2>/dev/null || break; sleep 0.2; done
if kill -0 "${pids[0]}" 2>/dev/null; then
  echo "soak: warning: the learner did not stop within 60 s of SIGTERM; killing it" >&2
  kill -KILL "${pids[0]}" 2>/dev/null || true
fi
st=0
wait "${pids[0]}" || st=$?
[ "$st" = 0 ] || echo "soak: warning: the learner exited with status $st on SIGTERM" >&2
pids=()

"$py" deploy/experiments/soak_plot.py "$csv" "$outdir/soak.png" --capacity "$capacity" \
  --interval "$interval" --metrics "$work/metrics-final.txt" \
  --actor-report "actor-1=$work/actor-1.json" --actor-report "actor-2=$work/actor-2.json" \
  --note "$(nproc) cores; $(uptime | sed 's/.*load average/load average/')" \
  | tee "$outdir/summary.txt"
tee -a "$outdir/summary.txt" < "$work/threads-final.txt"
echo "logs: $work/serve.log, $work/actor-1.log, $work/actor-2.log (warnings/errors below, if any)"
for f in "$work/serve.log" "$work"/actor-*.log; do
  sed 's/\x1b\[[0-9;]*m//g' "$f" | grep -E "^[^ ]+ +(WARN|ERROR) " | cut -d' ' -f2- | sed 's/^ *//' \
    | sort | uniq -c | sort -rn | head -n 10 | sed "s|^|$(basename "$f"): |" || true
done
