#!/usr/bin/env bash
# delayrl bootstrap: everything a fresh machine needs before any `cargo` command.
#
#   deploy/bootstrap.sh          # lean CPU libtorch (default)
#   deploy/bootstrap.sh --cuda   # full CUDA torch wheel set, for GPU hosts
#
# It creates the project-local Python environment `.venv/` (pinned torch, mujoco and
# gymnasium wheels from PyPI), and `.deps/` with three stable links that
# `.cargo/config.toml` points every cargo command at:
#   .deps/libtorch   -> the torch package (LIBTORCH for tch)
#   .deps/mujoco     -> a folder holding libmujoco.so (MUJOCO_DYNAMIC_LINK_DIR)
#   .deps/gym-assets -> gymnasium/envs/mujoco/assets (the MJCF models, never copied)
# It also installs the Python package `python/` (editable, its gRPC stubs generated
# from proto/ as it is installed) and pytest into `.venv/`, again whenever proto/ or the
# package's build files change.
# Idempotent: when everything is in place it returns in well under a second.
set -euo pipefail

TORCH_VERSION=2.13.0
CUDA_RUNTIME=13.0.96
CUDA_CUPTI=13.0.85
MUJOCO_VERSION=3.17.0
GYMNASIUM_VERSION=1.4.0
# The Python gRPC client test generates its stubs from proto/ with grpcio-tools.
GRPCIO_VERSION=1.86.0
# The Kubernetes manifests (deploy/k8s/) are validated offline against the API's
# schemas, which kubernetes-validate carries (deploy/k8s/validate.sh, tests/tests/k8s.rs);
# they are rendered with kubectl's built-in kustomize.
KUBERNETES_VALIDATE_VERSION=1.37.0
# The Python package python/ (`delayrl`) and its tests (python/tests, run by
# learner/tests/python.rs); setuptools builds it (setup.py generates the stubs).
PYTEST_VERSION=9.2.0
SETUPTOOLS_VERSION=80.9.0

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
deps="$root/.deps"
flavour=cpu
for arg in "$@"; do
  case "$arg" in
    --cuda) flavour=cuda ;;
    -h|--help) sed -n '2,17p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "bootstrap: unknown option '$arg' (known: --cuda)" >&2; exit 2 ;;
  esac
done

log() { echo "bootstrap: $*" >&2; }

# The Python package, installed editable (tests always see the sources). Its stubs are
# generated from proto/ at install time, so it is installed again when the schema or
# the packaging changes, or the checkout moved (the editable install points at it): the
# stamp holds their hash, the checkout's path and the pinned versions.
python_package() {
  local want
  want="$(cat "$root/proto/delayrl/v1/delayrl.proto" "$root/python/pyproject.toml" \
    "$root/python/setup.py" <(echo "$root") | sha256sum | cut -c1-16)-pytest$PYTEST_VERSION-setuptools$SETUPTOOLS_VERSION"
  if [ "$(cat "$deps/.python-package" 2>/dev/null)" = "$want" ] \
     && [ -e "$root/python/delayrl/_proto/delayrl/v1/delayrl_pb2_grpc.py" ]; then
    return 0
  fi
  log "installing pytest==$PYTEST_VERSION and the delayrl Python package (editable; stubs from proto/)"
  local pip=("$venv/bin/python" -m pip install --disable-pip-version-check -q)
  # Usually there already (the install below); here for a version bump alone.
  "${pip[@]}" "pytest==$PYTEST_VERSION" "setuptools==$SETUPTOOLS_VERSION"
  # The build requirements (setuptools, grpcio-tools) are the ones pinned here.
  "${pip[@]}" --no-build-isolation -e "$root/python"
  echo "$want" > "$deps/.python-package"
}

stamp="$deps/.bootstrap-$flavour-torch$TORCH_VERSION-mujoco$MUJOCO_VERSION-gym$GYMNASIUM_VERSION-grpc$GRPCIO_VERSION-kv$KUBERNETES_VALIDATE_VERSION"
if [ -f "$stamp" ] && [ -e "$deps/libtorch/lib/libtorch_cpu.so" ] \
   && [ -e "$deps/mujoco/libmujoco.so" ] && [ -e "$deps/gym-assets/half_cheetah.xml" ] \
   && [ -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -e "$deps/flavour" ] \
   && [ -x "$venv/bin/kubernetes-validate" ] && command -v kubectl >/dev/null 2>&1; then
  python_package
  exit 0
fi

# System packages: a C/C++ toolchain (torch-sys's shim, mujoco-rs) and Python with venv.
need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(gcc)
command -v c++ >/dev/null 2>&1 || need_apt+=(g++)
command -v python3 >/dev/null 2>&1 || need_apt+=(python3 python3-venv python3-pip)
if command -v python3 >/dev/null 2>&1 && ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
  need_apt+=(python3-venv)
fi
# The learning-curve PNG needs a TrueType font.
[ -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || need_apt+=(fonts-dejavu-core)
# kubectl renders deploy/k8s/ (`kubectl kustomize`). Any kubectl on PATH will do;
# Debian's kubernetes-client is kubectl 1.20 with kustomize v2.0.3, which the
# manifests are written for as well as for today's kustomize v5.
command -v kubectl >/dev/null 2>&1 || need_apt+=(kubernetes-client)
if [ ${#need_apt[@]} -gt 0 ]; then
  log "installing system packages: ${need_apt[*]}"
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q "${need_apt[@]}"
fi

if [ ! -x "$venv/bin/python" ]; then
  log "creating $venv"
  python3 -m venv "$venv"
fi
py="$venv/bin/python"
pip=("$py" -m pip install --disable-pip-version-check -q)

# gymnasium and mujoco first: torch goes in last with --no-deps (lean flavour), so
# pip has no reason to complain about the CUDA wheels the lean set leaves out.
log "installing mujoco==$MUJOCO_VERSION gymnasium[mujoco]==$GYMNASIUM_VERSION grpcio(-tools)==$GRPCIO_VERSION pytest==$PYTEST_VERSION"
"${pip[@]}" "mujoco==$MUJOCO_VERSION" "gymnasium[mujoco]==$GYMNASIUM_VERSION" \
  "grpcio==$GRPCIO_VERSION" "grpcio-tools==$GRPCIO_VERSION" \
  "pytest==$PYTEST_VERSION" "setuptools==$SETUPTOOLS_VERSION"
log "installing kubernetes-validate==$KUBERNETES_VALIDATE_VERSION (Kubernetes schemas, offline)"
"${pip[@]}" "kubernetes-validate==$KUBERNETES_VALIDATE_VERSION"
if [ "$flavour" = cuda ]; then
  log "installing torch==$TORCH_VERSION with its CUDA dependencies"
  "${pip[@]}" "torch==$TORCH_VERSION"
else
  log "installing lean CPU torch==$TORCH_VERSION (libtorch for tch, no CUDA libraries)"
  "${pip[@]}" --no-deps "torch==$TORCH_VERSION" \
    "nvidia-cuda-runtime==$CUDA_RUNTIME" "nvidia-cuda-cupti==$CUDA_CUPTI"
fi

site="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
[ -e "$site/torch/lib/libtorch_cpu.so" ] || { log "torch wheel has no lib/libtorch_cpu.so under $site/torch"; exit 1; }
[ -e "$site/mujoco/libmujoco.so.$MUJOCO_VERSION" ] || { log "mujoco wheel has no libmujoco.so.$MUJOCO_VERSION"; exit 1; }
assets="$site/gymnasium/envs/mujoco/assets"
[ -e "$assets/half_cheetah.xml" ] || { log "gymnasium has no MuJoCo assets at $assets"; exit 1; }

# mujoco-rs wants an unversioned libmujoco.so in MUJOCO_DYNAMIC_LINK_DIR.
ln -sf "libmujoco.so.$MUJOCO_VERSION" "$site/mujoco/libmujoco.so"

mkdir -p "$deps"
ln -sfn "$site/torch" "$deps/libtorch"
ln -sfn "$site/mujoco" "$deps/mujoco"
ln -sfn "$assets" "$deps/gym-assets"
rm -f "$deps"/.bootstrap-*
echo "$flavour" > "$deps/flavour"
touch "$stamp"
python_package
log "ready: LIBTORCH=$deps/libtorch MUJOCO_DYNAMIC_LINK_DIR=$deps/mujoco assets=$deps/gym-assets"
