#!/usr/bin/env bash
# Fuzzes one target for SECONDS with cargo-fuzz (libFuzzer), on the stable toolchain:
#   deploy/fuzz.sh ingest|act|config|rollout_files SECONDS
# New inputs go into fuzz/corpus/TARGET/ (commit the interesting ones: the test suite
# replays them), crashes into fuzz/artifacts/TARGET/. SANITIZER=none|address (default
# address). Limits: 2 GiB RSS, 256 MiB per allocation, 10 s per input.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
target=${1:?usage: deploy/fuzz.sh TARGET SECONDS}
secs=${2:-600}
deploy/bootstrap.sh >/dev/null
if ! command -v cargo-fuzz >/dev/null; then
  cargo install cargo-fuzz --locked --version 0.13.2
fi
# cargo-fuzz passes -Z flags (sanitizers, coverage); stable rustc takes them with this.
export RUSTC_BOOTSTRAP=1
cd fuzz
mkdir -p "corpus/$target"
exec cargo fuzz run --sanitizer "${SANITIZER:-address}" "$target" "corpus/$target" -- \
  -max_total_time="$secs" -rss_limit_mb=2048 -malloc_limit_mb=256 -timeout=10 \
  -max_len=65536 -print_final_stats=1
