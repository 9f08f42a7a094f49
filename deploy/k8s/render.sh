#!/usr/bin/env bash
# Prints an overlay's manifests as one YAML stream on stdout:
#
#   deploy/k8s/render.sh cpu | kubectl apply -f -
#   deploy/k8s/render.sh gpu > delayrl-gpu.yaml
#
# It runs `kubectl kustomize deploy/k8s/overlays/OVERLAY` (kubectl's built-in
# kustomize: v2.0.3 in kubectl 1.14-1.20, v5 in kubectl >= 1.27; both render these
# overlays, ConfigMap hash suffixes aside). $KUBECTL picks another kubectl.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
kubectl="${KUBECTL:-kubectl}"

known() {
  local d names=()
  for d in "$here"/overlays/*/kustomization.yaml; do
    [ -e "$d" ] && names+=("$(basename "$(dirname "$d")")")
  done
  echo "${names[*]}"
}

if [ $# -ne 1 ] || [ "$1" = -h ] || [ "$1" = --help ]; then
  echo "usage: deploy/k8s/render.sh OVERLAY   (known: $(known))" >&2
  exit 2
fi
overlay="$1"
case "$overlay" in
  */*|.|..|'') dir="" ;;
  *) dir="$here/overlays/$overlay" ;;
esac
if [ -z "$dir" ] || [ ! -f "$dir/kustomization.yaml" ]; then
  echo "render: unknown overlay '$overlay' (known: $(known))" >&2
  exit 2
fi
command -v "$kubectl" >/dev/null 2>&1 || {
  echo "render: no '$kubectl' on PATH (deploy/bootstrap.sh installs one)" >&2
  exit 1
}

# kustomize v5 warns that `bases`, `patchesStrategicMerge` and `patchesJson6902` are
# deprecated; the overlays keep them on purpose (kustomize v2.0.3 knows nothing
# newer), so exactly those notices are dropped. Everything else on stderr stays.
err="$(mktemp)"
trap 'rm -f "$err"' EXIT
if ! "$kubectl" kustomize "$dir" 2>"$err"; then
  cat "$err" >&2
  echo "render: kubectl kustomize $dir failed" >&2
  exit 1
fi
grep -Ev "^# Warning: '(bases|patchesStrategicMerge|patchesJson6902)' is deprecated\." "$err" >&2 || true
