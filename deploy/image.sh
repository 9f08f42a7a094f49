#!/usr/bin/env bash
# delayrl container image, built from parts this project makes: no registry, no pulls.
#
#   deploy/image.sh                    # delayrl:<version> from the release bundle
#   deploy/image.sh --cuda             # delayrl:<version>-cuda from the CUDA bundle
#   deploy/image.sh --profile debug --tag delayrl:test
#                                      # the test suite's image (the binaries cargo test
#                                      # built; see deploy/package.sh)
#   deploy/image.sh --base-only        # only the base image
#   deploy/image.sh --no-build         # package target/release as it is
#
# Two stages, both local:
#   1. the base `delayrl-base:bookworm-<n>`: a minimal Debian 12 root filesystem made
#      with debootstrap (variant minbase, plus ca-certificates) from Debian's package
#      mirror and loaded with `docker import`. Made once per machine: kept in Docker,
#      its tarball cached under target/image-cache/.
#   2. the image: the release bundle (deploy/package.sh) copied onto the base, libraries
#      and binaries in separate layers (an unchanged lib/ is not copied again), run as
#      the non-root user `delayrl` (uid 10001), the binaries on PATH, the working folder
#      /var/lib/delayrl. No compiler, no Python, no Rust in it.
# Then it checks the image: the three binaries start, run as uid 10001, no cc/gcc/rustc/
# python3 on PATH. It prints the image's tag on its last line.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
# Bump when the base's recipe changes (a new tag makes the next run build it again).
base_rev=1
suite=bookworm
mirror="${DELAYRL_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
base_tag="delayrl-base:$suite-$base_rev"
flavour_arg=()
profile=release
tag=""
base_only=0
no_build=0
while [ $# -gt 0 ]; do
  case "$1" in
    --cuda) flavour_arg=(--cuda) ;;
    --profile) profile="${2:?--profile needs release or debug}"; shift ;;
    --tag) tag="${2:?--tag needs NAME:TAG}"; shift ;;
    --base-only) base_only=1 ;;
    --no-build) no_build=1 ;;
    -h|--help) sed -n '2,22p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "image: unknown option '$1' (known: --cuda, --profile P, --tag T, --base-only, --no-build)" >&2; exit 2 ;;
  esac
  shift
done
log() { echo "image: $*" >&2; }
die() { echo "image: error: $*" >&2; exit 1; }
command -v docker >/dev/null 2>&1 || die "docker is not installed"
docker info >/dev/null 2>&1 || die "the Docker daemon does not answer (is it running? may this user use it?)"
if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi

# 1. The base.
if docker image inspect "$base_tag" >/dev/null 2>&1; then
  log "base $base_tag is there"
else
  cache="$root/target/image-cache"
  tarball="$cache/$suite-minbase-$base_rev.tar"
  if [ ! -s "$tarball" ]; then
    if ! command -v debootstrap >/dev/null 2>&1; then
      log "installing debootstrap"
      $sudo apt-get update -q >&2
      DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q debootstrap >&2
    fi
    rootfs="$cache/rootfs-$suite"
    $sudo rm -rf "$rootfs"
    mkdir -p "$cache"
    log "making a Debian $suite root filesystem with debootstrap from $mirror (a minute or two, once)"
    $sudo debootstrap --variant=minbase --include=ca-certificates "$suite" "$rootfs" "$mirror" >&2
    # What a runtime image does not need: package lists, caches, documentation.
    $sudo rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* \
      "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
      "$rootfs"/var/log/*.log "$rootfs"/var/cache/debconf/*-old
    $sudo tar --numeric-owner -C "$rootfs" -cf "$tarball.tmp" .
    mv "$tarball.tmp" "$tarball"
    $sudo rm -rf "$rootfs"
  fi
  log "importing $tarball as $base_tag"
  docker import --change 'CMD ["/bin/bash"]' \
    --change "LABEL org.opencontainers.image.title=delayrl-base org.opencontainers.image.base.name=debian:$suite-minbase" \
    "$tarball" "$base_tag" >&2
fi
if [ "$base_only" = 1 ]; then echo "$base_tag"; exit 0; fi

# 2. The image, from the bundle.
version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version *= *"\(.*\)"/\1/p' Cargo.toml)"
if [ -z "$tag" ]; then
  tag="delayrl:$version"
  [ ${#flavour_arg[@]} -gt 0 ] && tag="$tag-cuda"
fi
ctx="$root/target/image-ctx/${tag//[:\/]/_}"
build_arg=()
# The test suite's binaries are built by cargo test itself.
{ [ "$profile" = debug ] || [ "$no_build" = 1 ]; } && build_arg=(--no-build)
bundle="$(deploy/package.sh "${flavour_arg[@]}" "${build_arg[@]}" --profile "$profile" --out "$ctx/bundle" | tail -n 1)"
[ -f "$bundle/MANIFEST" ] || die "deploy/package.sh made no bundle"
cat > "$ctx/Dockerfile" <<EOF
FROM $base_tag
RUN groupadd --gid 10001 delayrl \\
 && useradd --uid 10001 --gid 10001 --home-dir /var/lib/delayrl --create-home \\
      --shell /usr/sbin/nologin delayrl
COPY bundle/lib/ /opt/delayrl/lib/
COPY bundle/share/ /opt/delayrl/share/
COPY bundle/bin/ /opt/delayrl/bin/
COPY bundle/VERSION bundle/MANIFEST /opt/delayrl/
ENV PATH=/opt/delayrl/bin:/usr/local/bin:/usr/bin:/bin
USER 10001:10001
WORKDIR /var/lib/delayrl
# gRPC, the plain-text health service, Prometheus metrics (the ports the docs use).
EXPOSE 50051 50052 9100
LABEL org.opencontainers.image.title="delayrl" \\
      org.opencontainers.image.version="$version" \\
      org.opencontainers.image.revision="$(git rev-parse HEAD 2>/dev/null || echo unknown)" \\
      org.opencontainers.image.description="delayrl: deep RL under signal delay (learner, actor, env tools)"
CMD ["delayrl-learner", "--help"]
EOF
log "building $tag"
docker build --quiet --tag "$tag" "$ctx" >&2

# The checks.
for b in delayrl-learner delayrl-actor delayrl-env; do
  docker run --rm --network none "$tag" "$b" --version >/dev/null \
    || die "$b does not start in $tag"
done
[ "$(docker run --rm --network none "$tag" id -u)" = 10001 ] || die "$tag does not run as uid 10001"
if docker run --rm --network none "$tag" sh -c 'command -v cc || command -v gcc || command -v rustc || command -v cargo || command -v python3' >/dev/null; then
  die "$tag holds build tools or Python"
fi
log "$tag: $(docker image inspect --format '{{.Size}}' "$tag" | awk '{ printf "%.0f MB", $1 / 1e6 }') (base $(docker image inspect --format '{{.Size}}' "$base_tag" | awk '{ printf "%.0f MB", $1 / 1e6 }'))"
echo "$tag"
