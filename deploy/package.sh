#!/usr/bin/env bash
# delayrl release bundle: a folder that runs on a bare Debian/Ubuntu x86_64 host with no
# checkout, no Python and no Rust.
#
#   deploy/package.sh              # dist/delayrl-<version>-linux-x86_64/ (CPU libtorch)
#   deploy/package.sh --cuda       # dist/delayrl-<version>-linux-x86_64-cuda/ (run
#                                  # `deploy/bootstrap.sh --cuda` first, on a GPU host)
#   deploy/package.sh --no-build   # package target/<profile> as it is (no cargo build)
#   deploy/package.sh --profile debug --out DIR
#                                  # the test suite's bundle: the binaries `cargo test`
#                                  # built (optimised here too, see Cargo.toml), into DIR
#   deploy/package.sh --tar        # also dist/<bundle>.tar.gz, to copy to other hosts
#   deploy/package.sh --print-dir  # print the bundle's path and exit
#
# The bundle:
#   bin/           delayrl-learner, delayrl-actor, delayrl-env (rpath $ORIGIN/../lib)
#   lib/           the shared libraries of libtorch and MuJoCo the binaries load, and
#                  nothing else (libc, libstdc++ and libm come from the host)
#   share/assets/  the MJCF models (Gymnasium's envs/mujoco/assets)
#   share/fonts/   DejaVu Sans, for the learning-curve PNG
#   VERSION, MANIFEST (every file with its size and SHA-256)
# The binaries find share/ beside their bin/ at run time; nothing needs LD_LIBRARY_PATH.
# It prints the bundle's path on its last line.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
flavour=cpu
build=1
print_dir=0
tarball=0
profile=release
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --cuda) flavour=cuda ;;
    --no-build) build=0 ;;
    --print-dir) print_dir=1 ;;
    --tar) tarball=1 ;;
    --profile) profile="${2:?--profile needs release or debug}"; shift ;;
    --out) out="${2:?--out needs a folder}"; shift ;;
    -h|--help) sed -n '2,22p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "package: unknown option '$1' (known: --cuda, --no-build, --profile P, --out DIR, --tar, --print-dir)" >&2; exit 2 ;;
  esac
  shift
done
case "$profile" in release|debug) ;; *) echo "package: --profile is release or debug, not '$profile'" >&2; exit 2 ;; esac
log() { echo "package: $*" >&2; }
die() { echo "package: error: $*" >&2; exit 1; }

version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version *= *"\(.*\)"/\1/p' Cargo.toml)"
[ -n "$version" ] || die "no [workspace.package] version in Cargo.toml"
name="delayrl-$version-linux-x86_64"
[ "$flavour" = cuda ] && name="$name-cuda"
[ -n "$out" ] || out="$root/dist/$name"
case "$out" in /*) ;; *) out="$PWD/$out" ;; esac
if [ "$print_dir" = 1 ]; then echo "$out"; exit 0; fi

# patchelf rewrites the rpaths; it is a Debian package.
if ! command -v patchelf >/dev/null 2>&1; then
  log "installing patchelf"
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -q >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q patchelf >&2
fi

if [ "$build" = 1 ]; then
  if [ "$flavour" = cuda ]; then deploy/bootstrap.sh --cuda; else deploy/bootstrap.sh; fi
  have="$(cat .deps/flavour 2>/dev/null || echo none)"
  [ "$have" = "$flavour" ] || die ".deps holds the '$have' torch set, not '$flavour' (run deploy/bootstrap.sh${flavour/cpu/}${flavour/cuda/ --cuda})"
  log "building the $profile binaries"
  if [ "$profile" = release ]; then rel=(--release); else rel=(); fi
  cargo build "${rel[@]}" -p delayrl-learner -p delayrl-actor -p delayrl-common --bins >&2
fi
bins=(delayrl-learner delayrl-actor delayrl-env)
for b in "${bins[@]}"; do
  [ -x "target/$profile/$b" ] || die "target/$profile/$b is missing (run without --no-build)"
done

rm -rf "$out.tmp"
mkdir -p "$out.tmp/bin" "$out.tmp/lib" "$out.tmp/share/assets" "$out.tmp/share/fonts"
for b in "${bins[@]}"; do
  # Debug line tables are for developers; the bundle ships the code only.
  objcopy --strip-debug "target/$profile/$b" "$out.tmp/bin/$b"
done

# The libraries: every one the binaries resolve outside the system's folders (ldd
# follows the build's rpaths into .deps/, transitively).
system_lib() { case "$1" in /lib/*|/lib64/*|/usr/lib/*|/usr/lib64/*) return 0 ;; *) return 1 ;; esac; }
declare -A libs=()
for b in "${bins[@]}"; do
  while read -r soname path; do
    [ -n "$path" ] || continue
    [ "$path" = "not" ] && die "$b: $soname is not found (is .deps/ set up? run deploy/bootstrap.sh)"
    system_lib "$path" || libs["$soname"]="$path"
  done < <(ldd "target/$profile/$b" | awk '$2 == "=>" { print $1, $3 }')
done
if [ "$flavour" = cuda ]; then
  # CUDA's libraries are partly opened at run time (cuDNN, cuBLASLt, NVRTC, ...), which
  # ldd does not see: take every library of the nvidia wheels libtorch's rpath names.
  for f in .deps/libtorch/lib/../../nvidia/*/lib/*.so*; do
    [ -f "$f" ] && libs["$(basename "$f")"]="$f"
  done
fi
for soname in "${!libs[@]}"; do
  # The wheels' libraries keep their symbol tables (~90 MB of libtorch_cpu.so); the
  # dynamic symbols, all the loader needs, stay.
  strip --strip-unneeded -o "$out.tmp/lib/$soname" "${libs[$soname]}"
  chmod 0644 "$out.tmp/lib/$soname"
done
[ -e "$out.tmp/lib/libtorch_cpu.so" ] || die "libtorch_cpu.so was not among the libraries found"
[ -e "$out.tmp/lib/libmujoco.so" ] || [ -n "$(ls "$out.tmp"/lib/libmujoco.so.* 2>/dev/null)" ] \
  || die "libmujoco was not among the libraries found"

# Relative rpaths: binaries look in ../lib, libraries beside themselves.
for b in "${bins[@]}"; do
  patchelf --set-rpath '$ORIGIN/../lib' "$out.tmp/bin/$b"
done
for l in "$out.tmp"/lib/*; do
  patchelf --set-rpath '$ORIGIN' "$l"
done

cp -L .deps/gym-assets/*.xml "$out.tmp/share/assets/"
[ -d .deps/gym-assets/assets ] && cp -rL .deps/gym-assets/assets "$out.tmp/share/assets/"
font=""
for f in /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf /usr/share/fonts/dejavu/DejaVuSans.ttf; do
  [ -f "$f" ] && { font="$f"; break; }
done
[ -n "$font" ] || die "no DejaVuSans.ttf (run deploy/bootstrap.sh, which installs fonts-dejavu-core)"
cp "$font" "$out.tmp/share/fonts/DejaVuSans.ttf"
echo "$version $flavour $profile $(git rev-parse --short=12 HEAD 2>/dev/null || echo unknown)" > "$out.tmp/VERSION"

# Nothing may point back into this checkout.
for f in "$out.tmp"/bin/* "$out.tmp"/lib/*; do
  rp="$(patchelf --print-rpath "$f")"
  case "$rp" in '$ORIGIN'|'$ORIGIN/../lib') ;; *) die "$f keeps the rpath '$rp'" ;; esac
done
(cd "$out.tmp" && find . -type f ! -name MANIFEST -printf '%P\n' | LC_ALL=C sort \
  | while read -r f; do printf '%s %s %s\n' "$(sha256sum "$f" | cut -c1-64)" "$(stat -c %s "$f")" "$f"; done) \
  > "$out.tmp/MANIFEST"

rm -rf "$out"
mv "$out.tmp" "$out"
size="$(du -sh "$out" | cut -f1)"
log "bundle: $out ($size; lib/ $(du -sh "$out/lib" | cut -f1), ${#libs[@]} libraries)"
if [ "$tarball" = 1 ]; then
  tar -C "$(dirname "$out")" -czf "$out.tar.gz.tmp" "$(basename "$out")"
  mv "$out.tar.gz.tmp" "$out.tar.gz"
  log "tarball: $out.tar.gz ($(du -sh "$out.tar.gz" | cut -f1))"
fi
echo "$out"
