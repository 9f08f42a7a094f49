#!/usr/bin/env bash
# Runs one of the bundle's programs against this host's own libtorch: the torch that
# `python3` imports (or $DELAYRL_TORCH, a torch package folder).
#   ./run.sh delayrl-learner train ...   |   ./run.sh update_profile --device cuda:0
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
prog="${1:?run.sh needs a program: delayrl-learner, update_profile or device_compare}"
shift
[ -x "$here/bin/$prog" ] || { echo "run.sh: no program '$prog' in $here/bin" >&2; exit 2; }
torch="${DELAYRL_TORCH:-}"
if [ -z "$torch" ]; then
  torch="$(python3 -c 'import os, torch; print(os.path.dirname(torch.__file__))' 2>/dev/null)" \
    || { echo "run.sh: python3 cannot import torch (set DELAYRL_TORCH to a torch package folder)" >&2; exit 2; }
fi
[ -e "$torch/lib/libtorch_cpu.so" ] || { echo "run.sh: no lib/libtorch_cpu.so under $torch" >&2; exit 2; }
export LD_LIBRARY_PATH="$here/lib:$torch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export DELAYRL_GYM_ASSETS="$here/share/assets"
# The binaries link libtorch_cpu alone; the learner loads the CUDA half at start.
if [ -z "${DELAYRL_TORCH_CUDA:-}" ] && [ -e "$torch/lib/libtorch_cuda.so" ]; then
  export DELAYRL_TORCH_CUDA="$torch/lib/libtorch_cuda.so"
fi
exec "$here/bin/$prog" "$@"
