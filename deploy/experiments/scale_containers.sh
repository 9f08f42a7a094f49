#!/usr/bin/env bash
# Actors with a policy in the loop, over gRPC with TLS and a token, as processes on
# loopback and as containers on a Docker network (docs/benchmarks.md, "Scale
# projection"); then the learner's update rate with training on.
#
#   deploy/experiments/scale_containers.sh [IMAGE] [STEPS] [ROUNDS]
#
# IMAGE (default delayrl:<version>, from deploy/image.sh) and target/release (the same
# binaries, deploy/package.sh builds them). Each round, alternating: serve HalfCheetah-v4,
# fixed delay 4, augmented-mlp [256, 256], update_ratio = 0 and no warm-up (the actors run
# the policy from the first step), then
#   loopback:     1 actor process (M = 1) over grpcs://127.0.0.1
#   container:    1 actor container over grpcs://learner (the learner in a container)
#   container x2: 2 actor containers at once
# each actor for STEPS env steps; prints env steps/s and records/s per actor (its report:
# env steps and records over its stepping seconds). Last, training on (update_ratio = 1,
# warm-up 1000): the learner container's updates/s over 20 s with one actor container.
set -euo pipefail
cd "$(dirname "$0")/../.."
version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version *= *"\(.*\)"/\1/p' Cargo.toml)"
image=${1:-delayrl:$version}
steps=${2:-20000}
rounds=${3:-2}
bin=target/release
for b in delayrl-learner delayrl-actor; do
  [ -x "$bin/$b" ] || { echo "build first: cargo build --release" >&2; exit 1; }
done
docker image inspect "$image" >/dev/null || { echo "no image $image: run deploy/image.sh" >&2; exit 1; }

work=$(mktemp -d)
net="delayrl-scale-$$"
cleanup() {
  docker ps -aq --filter "label=delayrl.scale=$$" | xargs -r docker rm -f >/dev/null
  docker network rm "$net" >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT
docker network create "$net" >/dev/null

# A CA and a learner certificate for both names, and a token.
pki="$work/pki"
mkdir -p "$pki"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 1 \
  -subj /CN=scale-ca -keyout "$pki/ca.key" -out "$pki/ca.pem" \
  -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign 2>/dev/null
openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj /CN=learner \
  -keyout "$pki/server.key" -out "$pki/server.csr" 2>/dev/null
printf 'subjectAltName=DNS:learner,IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n' > "$pki/ext"
openssl x509 -req -in "$pki/server.csr" -CA "$pki/ca.pem" -CAkey "$pki/ca.key" -days 1 \
  -extfile "$pki/ext" -out "$pki/server.pem" 2>/dev/null
head -c 24 /dev/urandom | base64 > "$pki/token"
chmod 755 "$work" "$pki"; chmod 644 "$pki"/*

sets=(--set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp
      --set run.total_steps=100000000 --set run.eval_every=100000000 --set run.num_envs=1
      --set run.torch_threads=1)
paused=(--set run.warmup_steps=0 --set run.update_ratio=0)
security=(--token-file /pki/token --tls-cert /pki/server.pem --tls-key /pki/server.key)
actor_args=(--token-file /pki/token --tls-ca /pki/ca.pem --max-steps "$steps")

rate() {  # report files -> "steps/s records/s" per actor
  python3 - "$@" <<'PY'
import json, sys
for f in sys.argv[1:]:
    r = json.loads(open(f).read().strip().splitlines()[-1])
    s = r["stepping_seconds"]
    print(f"{r['env_steps'] / s:8.0f} env steps/s {r['records'] / s:8.0f} records/s")
PY
}

loopback() {
  local dir="$work/loop"; rm -rf "$dir"; mkdir -p "$dir"
  "$bin/delayrl-learner" serve --no-progress --no-shm --listen 127.0.0.1:0 --run-dir "$dir/run" \
    --token-file "$pki/token" --tls-cert "$pki/server.pem" --tls-key "$pki/server.key" \
    "${sets[@]}" "${paused[@]}" > "$dir/serve.out" 2> "$dir/serve.err" &
  local learner=$!
  until grep -q "listening on grpcs" "$dir/serve.out" 2>/dev/null; do sleep 0.2; done
  local addr; addr=$(sed -n 's/^listening on grpcs:\/\///p' "$dir/serve.out")
  "$bin/delayrl-actor" --learner "grpcs://$addr" --token-file "$pki/token" --tls-ca "$pki/ca.pem" \
    --max-steps "$steps" > "$dir/actor.json" 2>/dev/null
  kill -TERM "$learner"; wait "$learner" || true
  echo "loopback      1 actor:  $(rate "$dir/actor.json")"
}

in_containers() {  # N actors
  local n=$1 dir="$work/c$1"; rm -rf "$dir"; mkdir -p "$dir"
  docker run -d --name "$net-learner" --network "$net" --network-alias learner \
    --label "delayrl.scale=$$" -v "$pki:/pki:ro" "$image" delayrl-learner serve --no-progress \
    --no-shm --listen 0.0.0.0:50051 --run-dir /var/lib/delayrl/run "${security[@]}" \
    "${sets[@]}" "${paused[@]}" >/dev/null
  until docker logs "$net-learner" 2>/dev/null | grep -q "listening on grpcs"; do sleep 0.2; done
  local names=()
  for i in $(seq 1 "$n"); do
    docker run -d --name "$net-a$i" --network "$net" --label "delayrl.scale=$$" \
      -v "$pki:/pki:ro" "$image" delayrl-actor --learner grpcs://learner:50051 \
      "${actor_args[@]}" >/dev/null
    names+=("$net-a$i")
  done
  local files=()
  for c in "${names[@]}"; do
    docker wait "$c" >/dev/null
    docker logs "$c" 2>/dev/null > "$dir/$c.json"
    files+=("$dir/$c.json")
  done
  docker rm -f "${names[@]}" "$net-learner" >/dev/null
  rate "${files[@]}" | sed "s/^/container     $n actors: /"
}

for r in $(seq 1 "$rounds"); do
  echo "round $r ($steps env steps per actor)"
  loopback
  in_containers 1
  in_containers 2
done

# Training on: the learner's update rate with one actor container feeding it.
docker run -d --name "$net-learner" --network "$net" --network-alias learner \
  --label "delayrl.scale=$$" -v "$pki:/pki:ro" "$image" delayrl-learner serve --no-progress \
  --no-shm --listen 0.0.0.0:50051 --metrics 0.0.0.0:9100 --run-dir /var/lib/delayrl/run \
  "${security[@]}" "${sets[@]}" --set run.warmup_steps=1000 --set run.update_ratio=1 >/dev/null
until docker logs "$net-learner" 2>/dev/null | grep -q "listening on grpcs"; do sleep 0.2; done
docker run -d --name "$net-a1" --network "$net" --label "delayrl.scale=$$" -v "$pki:/pki:ro" \
  "$image" delayrl-actor --learner grpcs://learner:50051 --token-file /pki/token \
  --tls-ca /pki/ca.pem >/dev/null
ip=$(docker inspect -f '{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}' "$net-learner")
updates() { python3 - "$ip" <<'PY'
import sys, urllib.request
text = urllib.request.urlopen(f"http://{sys.argv[1]}:9100/metrics", timeout=5).read().decode()
print(next(l.split()[-1] for l in text.splitlines() if l.startswith("delayrl_updates_total{")))
PY
}
until [ "$(updates 2>/dev/null || echo 0)" != 0 ]; do sleep 1; done
sleep 5
u0=$(updates); t0=$(date +%s.%N)
sleep 20
u1=$(updates); t1=$(date +%s.%N)
python3 -c "print(f'training on (update_ratio 1, one actor container): {($u1 - $u0) / ($t1 - $t0):.0f} updates/s = env steps/s taken')"
