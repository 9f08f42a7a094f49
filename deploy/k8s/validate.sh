#!/usr/bin/env bash
# Validates the Kubernetes manifests offline against the API's schemas, strictly
# (an unknown field fails, not only a wrong type):
#
#   deploy/k8s/validate.sh              # render and validate every overlay
#   deploy/k8s/validate.sh gpu          # one (or several) overlays
#   deploy/k8s/validate.sh --file F...  # manifests already rendered (YAML streams)
#
# The validator is kubernetes-validate from the project venv (.venv, pinned and
# installed by deploy/bootstrap.sh); it carries the schemas of every Kubernetes
# version it knows and reads no network. The manifests are checked against
# Kubernetes $K8S_VERSION: the first release in which every field they use is GA
# (StatefulSet persistentVolumeClaimRetentionPolicy; grpc probes since 1.27,
# PodDisruptionBudget unhealthyPodEvictionPolicy since 1.31).
#
# kubernetes-validate passes a resource it has no schema for with a warning (a
# misspelt kind or apiVersion); here anything but a "passed" line fails, and so
# does a stream with no resources in it.
set -euo pipefail

K8S_VERSION=1.32.0

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
validator="$root/.venv/bin/kubernetes-validate"
[ -x "$validator" ] || {
  echo "validate: no $validator (run deploy/bootstrap.sh)" >&2
  exit 1
}

# Validates one rendered stream; $2 names it in messages.
check() {
  local file="$1" what="$2" out rc=0 passed bad
  out="$("$validator" --strict --kubernetes-version "$K8S_VERSION" "$file" 2>&1)" || rc=$?
  passed="$(grep -c '^INFO .* passed for resource ' <<<"$out" || true)"
  bad="$(grep -v '^INFO .* passed for resource ' <<<"$out" || true)"
  if [ "$rc" -ne 0 ] || [ -n "$bad" ] || [ "$passed" -eq 0 ]; then
    echo "validate: $what: REJECTED against Kubernetes $K8S_VERSION (strict)" >&2
    [ -n "$bad" ] && echo "$bad" >&2
    [ -z "$bad" ] && [ "$passed" -eq 0 ] && echo "validate: $what: no resources in it" >&2
    return 1
  fi
  echo "validate: $what: $passed resources valid against Kubernetes $K8S_VERSION (strict, kubernetes-validate $("$validator" --version))"
}

failed=0
if [ "${1:-}" = --file ]; then
  shift
  [ $# -gt 0 ] || { echo "usage: deploy/k8s/validate.sh --file FILE..." >&2; exit 2; }
  for f in "$@"; do
    [ -f "$f" ] || { echo "validate: no file $f" >&2; failed=1; continue; }
    check "$f" "$f" || failed=1
  done
  exit "$failed"
fi

overlays=("$@")
if [ ${#overlays[@]} -eq 0 ]; then
  for d in "$here"/overlays/*/kustomization.yaml; do
    overlays+=("$(basename "$(dirname "$d")")")
  done
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
n=0
for overlay in "${overlays[@]}"; do
  n=$((n + 1))
  stream="$tmp/$n.yaml"
  if ! "$here/render.sh" "$overlay" >"$stream"; then
    echo "validate: overlay $overlay: render failed" >&2
    failed=1
    continue
  fi
  check "$stream" "overlay $overlay" || failed=1
done
exit "$failed"
