#!/usr/bin/env bash
# The quickstart run over gRPC on loopback: `serve` (no shared memory) + 2 delayrl-actor
# processes, InvertedPendulum-v4, fixed delay 2, 12 000 env steps. Prints one line:
# records the actors sent, the learner's policy lag at each evaluation, the last
# metrics row (step, wall time, eval return) and the learner's "run finished" counters
# (stale = records dropped as too old). For A/B runs of two builds (docs/benchmarks.md):
#
#   deploy/experiments/grpc_quickstart.sh BINDIR TAG     # BINDIR: e.g. target/release
#
# The run's files go to /tmp/delayrl-grpc-quickstart/TAG.
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=$(cd "$1" && pwd); tag=$2; dir=/tmp/delayrl-grpc-quickstart/$tag; rm -rf $dir; mkdir -p $dir
$bin/delayrl-learner serve --listen 127.0.0.1:0 --no-shm --no-progress --config deploy/configs/quickstart.toml --run-dir $dir/run --set run.torch_threads=1 > $dir/serve.out 2> $dir/serve.err &
L=$!
until grep -q "listening on grpc" $dir/serve.out 2>/dev/null; do sleep 0.2; done
addr=$(sed -n 's/^listening on grpc:\/\///p' $dir/serve.out)
for i in 1 2; do $bin/delayrl-actor --learner grpc://$addr --actor-id $i > $dir/a$i.json 2>/dev/null & done
wait $L
sed 's/\x1b\[[0-9;]*m//g' $dir/serve.err > $dir/serve.log
fin=$(grep "run finished" $dir/serve.log | sed 's/.*run finished//')
lag=$(grep "policy lag" $dir/serve.log | sed 's/.*policy_lag="\([0-9.]*\)".*/\1/' | tr '\n' ' ')
ev=$(tail -1 $dir/run/metrics.csv | cut -d, -f1-3)
recs=$(python3 -c "import json;print(sum(json.loads(open(f).read().strip().splitlines()[-1])['records'] for f in ['$dir/a1.json','$dir/a2.json']))")
echo "$tag: records_sent=$recs lag_per_eval=[$lag] last_eval=$ev |$fin"
