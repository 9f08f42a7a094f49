#!/usr/bin/env bash
# The GPU check's bundle: the learner built here against the libtorch of the GPU hosts
# this project can borrow (one H100 or H200 with Python's torch 2.11.0+cu130, no Rust,
# no network, at most 64 MiB copied to it), carrying none of libtorch: on the host the
# binaries load that host's own torch (`run.sh` finds it through python3).
#
#   deploy/gpu/pack.sh [OUT]        # default OUT: gpu-pack/ in the checkout (git-ignored)
#   DELAYRL_HOST_TORCH=2.11.0 ...   # the host's torch version (default 2.11.0)
#
# How: torch==$DELAYRL_HOST_TORCH (the PyPI wheel, without its CUDA wheels) goes into
# .deps/torch-<version>/; tch 0.26 expects torch 2.13, so torch-sys is built against the
# older headers with LIBTORCH_BYPASS_VERSION_CHECK=1 and its C++ shim's wrappers of the
# operators the older torch lacks stubbed (below; none is one delayrl calls), into
# target/torch-<version>/ so the main build is untouched. The binaries link
# libtorch_cpu alone and load the host's libtorch_cuda at start (run.sh sets
# $DELAYRL_TORCH_CUDA), so they run on a CPU host too. The bundle:
#   bin/    delayrl-learner, update_profile, device_compare (stripped; rpath ../lib)
#   lib/    libmujoco only
#   share/assets/  the MJCF models;  run.sh, gpu-check.sh;  VERSION
# and OUT.tar.xz of it (what is carried). It prints the tarball's path and size last.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
version="${DELAYRL_HOST_TORCH:-2.11.0}"
out="${1:-$root/gpu-pack}"
case "$out" in /*) ;; *) out="$PWD/$out" ;; esac
log() { echo "gpu-pack: $*" >&2; }
die() { echo "gpu-pack: error: $*" >&2; exit 1; }

deploy/bootstrap.sh >&2
command -v patchelf >/dev/null 2>&1 || {
  log "installing patchelf"
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -q >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q patchelf xz-utils >&2
}

venv="$root/.deps/torch-$version"
site() { ls -d "$venv"/lib/python3*/site-packages 2>/dev/null | head -1; }
# libtorch_cpu needs CUDA's runtime and CUPTI to load (also on a CPU): the bootstrap's
# versions of those two wheels, and nothing else of CUDA.
cuda_runtime="$(sed -n 's/^CUDA_RUNTIME=//p' deploy/bootstrap.sh)"
cuda_cupti="$(sed -n 's/^CUDA_CUPTI=//p' deploy/bootstrap.sh)"
if [ ! -e "$(site)/torch/lib/libtorch_cpu.so" ] || [ -z "$(ls "$(site)"/nvidia/cu13/lib/libcudart.so* 2>/dev/null)" ]; then
  log "installing torch==$version with CUDA's runtime $cuda_runtime and CUPTI $cuda_cupti (the wheels alone)"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps "torch==$version" \
    "nvidia-cuda-runtime==$cuda_runtime" "nvidia-cuda-cupti==$cuda_cupti" >&2
fi
torch="$(site)/torch"
[ -e "$torch/lib/libtorch_cpu.so" ] || die "no libtorch_cpu.so under $torch"
[ -e "$torch/lib/libtorch_cuda.so" ] || die "the torch $version wheel has no libtorch_cuda.so"
# Not linked to libtorch_cuda: run.sh has the learner load the host's at start
# ($DELAYRL_TORCH_CUDA, learner/src/hardware.rs), so the same binary runs on a CPU host.
rm -f "$(site)/flavour"

target="$root/target/torch-$version"
mkdir -p "$target"
# torch-sys's C++ shim wraps every operator of the torch it was generated for; the
# wrappers of operators the older torch lacks (or has with other arguments) cannot
# compile there. A copy of the shim, with those wrappers' bodies replaced by a throw
# (deploy/gpu/stub_ops.py; found by one syntax-only pass of the compiler), is built in
# its place. None of them is an operator delayrl calls.
sys_version="$(grep -A1 '^name = "torch-sys"' Cargo.lock | sed -n 's/^version = "\(.*\)"/\1/p')"
cargo fetch -q >&2
src="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/"torch-sys-$sys_version" 2>/dev/null | head -1)"
[ -d "$src" ] || die "no torch-sys $sys_version source in cargo's registry"
patched="$target/torch-sys-$sys_version-for-torch-$version"
gen="$patched/libtch/torch_api_generated.cpp"
if [ ! -f "$patched/.stubbed" ]; then
  rm -rf "$patched"
  cp -r "$src" "$patched"
  log "checking torch-sys's shim against torch $version's headers"
  bad="$(c++ -fsyntax-only -std=c++17 -D_GLIBCXX_USE_CXX11_ABI=1 -w -I"$torch/include" \
    -I"$torch/include/torch/csrc/api/include" "$gen" 2>&1 \
    | sed -n 's/^[^:]*torch_api_generated\.cpp:\([0-9]*\):[0-9]*: error:.*/\1/p' | sort -un)" || true
  if [ -n "$bad" ]; then
    # shellcheck disable=SC2086
    stubbed="$(python3 deploy/gpu/stub_ops.py "$gen" $bad)"
    log "stubbed $(wc -w <<< "$stubbed") wrappers torch $version cannot build: $stubbed"
    echo "$stubbed" > "$patched/.stubbed"
  else
    : > "$patched/.stubbed"
  fi
fi
log "building against torch $version into $target"
# The patch would rewrite Cargo.lock (a path source): the checkout's file is put back.
cp Cargo.lock "$target/Cargo.lock.kept"
trap 'cp "$target/Cargo.lock.kept" "$root/Cargo.lock"' EXIT
LIBTORCH="$torch" LIBTORCH_BYPASS_VERSION_CHECK=1 CARGO_TARGET_DIR="$target" \
  cargo build --release -q --config "patch.crates-io.torch-sys.path='$patched'" \
  -p delayrl-learner --bin delayrl-learner --example update_profile --example device_compare >&2
cp "$target/Cargo.lock.kept" Cargo.lock
trap - EXIT

rm -rf "$out"
mkdir -p "$out/bin" "$out/lib" "$out/share/assets"
for b in delayrl-learner examples/update_profile examples/device_compare; do
  strip --strip-all -o "$out/bin/$(basename "$b")" "$target/release/$b"
  patchelf --set-rpath '$ORIGIN/../lib' "$out/bin/$(basename "$b")"
done
mujoco="$(ldd "$target/release/delayrl-learner" | awk '/libmujoco/ { print $3 }')"
[ -n "$mujoco" ] || die "the learner does not load libmujoco"
strip --strip-unneeded -o "$out/lib/$(basename "$mujoco")" "$mujoco"
cp -L .deps/gym-assets/*.xml "$out/share/assets/"
[ -d .deps/gym-assets/assets ] && cp -rL .deps/gym-assets/assets "$out/share/assets/"
cp deploy/gpu/run.sh deploy/gpu/gpu-check.sh "$out/"
echo "delayrl $(git rev-parse --short=12 HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo -dirty) torch $version" > "$out/VERSION"

# What must come from the host: libtorch (and CUDA through it), nothing of this checkout.
for f in "$out"/bin/*; do
  rp="$(patchelf --print-rpath "$f")"
  [ "$rp" = '$ORIGIN/../lib' ] || die "$f keeps the rpath '$rp'"
done
tar -C "$(dirname "$out")" -cJf "$out.tar.xz" "$(basename "$out")"
size=$(stat -c %s "$out.tar.xz")
[ "$size" -le $((64 << 20)) ] || die "$out.tar.xz is $size bytes, over the 64 MiB a GPU host takes"
echo "$out.tar.xz $((size >> 20)) MiB"
