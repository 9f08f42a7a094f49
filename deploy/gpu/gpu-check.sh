#!/usr/bin/env bash
# The whole GPU check, on a GPU host, from the bundle `deploy/gpu/pack.sh` makes (no Rust,
# no network; the host's own torch through run.sh). About 5 minutes on an H100:
#   1. update_profile on the CPU, then on the GPU (f32 and bf16), same binary, same run;
#   2. the losses of the first 100 updates, GPU against CPU (same seed, same batches):
#      the largest relative difference of each loss, which must stay under the stated
#      tolerance (f32 ${F32_TOL}, bf16 ${BF16_TOL}), for augmented-mlp and
#      encoding-detached;
#   3. a 20k-step HalfCheetah-v4 run on the GPU (fixed delay 4, augmented-mlp), its env
#      steps/s while learning against the goal (1.5 × LeanRL's 725 on an H100).
#   ./gpu-check.sh [DEVICE] [TRAIN_STEPS] [OUT_DIR]   (OUT_DIR default /tmp/delayrl-gpu-check;
#   on a borrowed GPU host keep it there and tee stdout to $OUT/check.log)
# Prints a line per threshold, PASS or FAIL, and exits non-zero if any failed.
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
dev="${1:-cuda:0}"
steps="${2:-20000}"
outdir="${3:-/tmp/delayrl-gpu-check}"
F32_TOL="${F32_TOL:-1e-3}"
BF16_TOL="${BF16_TOL:-5e-2}"
GOAL_SPS="${GOAL_SPS:-1088}"
mkdir -p "$outdir"
fails=0
verdict() { # NAME OK DETAIL
  if [ "$2" = 1 ]; then echo "PASS $1: $3"; else echo "FAIL $1: $3"; fails=$((fails + 1)); fi
}
echo "== host: $(nvidia-smi -L 2>/dev/null | head -1); $(python3 -c 'import torch; print("torch", torch.__version__)' 2>&1); $(cat "$here/VERSION")"

echo "== 1. update profile: cpu, then $dev"
"$here/run.sh" update_profile --device cpu | grep '^{' | tee "$outdir/profile-cpu.jsonl"
"$here/run.sh" update_profile --device "$dev" | grep '^{' | tee "$outdir/profile-gpu.jsonl"
verdict "update_profile on $dev" "$([ -s "$outdir/profile-gpu.jsonl" ] && echo 1 || echo 0)" \
  "$(wc -l < "$outdir/profile-gpu.jsonl") lines"

echo "== 2. first 100 updates, cpu vs $dev"
for p in f32 bf16; do
  tol=$F32_TOL
  [ "$p" = bf16 ] && tol=$BF16_TOL
  for m in augmented-mlp encoding-detached; do
    "$here/run.sh" device_compare --device "$dev" --precision "$p" --updates 100 --method "$m" \
      --max-rel "$tol" | tee "$outdir/compare-$p-$m.txt"
    verdict "losses $m $p within $tol" "$([ "${PIPESTATUS[0]}" = 0 ] && echo 1 || echo 0)" \
      "$(grep 'largest relative difference' "$outdir/compare-$p-$m.txt")"
  done
done

echo "== 3. training on $dev, $steps steps"
run="$outdir/train"
"$here/run.sh" delayrl-learner train --in-process --no-progress --overwrite --run-dir "$run" \
  --set env.id=HalfCheetah-v4 --set env.delay.max=4 --set agent.method=augmented-mlp \
  --set agent.device="$dev" --set run.total_steps="$steps" --set run.warmup_steps=5000 \
  --set run.eval_every="$steps" --set run.eval_episodes=2 2>"$outdir/train.log" | tee "$outdir/train.txt"
line="$(grep '^trained' "$outdir/train.txt")"
sps="$(sed -n 's/.*(\([0-9.]*\) after the warm-up).*/\1/p' <<< "$line")"
verdict "training on $dev ran" "$([ -n "$sps" ] && echo 1 || echo 0)" "${line:-no summary line; see $outdir/train.log}"
if [ -n "$sps" ]; then
  verdict "env steps/s ≥ $GOAL_SPS (1.5 × LeanRL's 725)" \
    "$(awk -v a="$sps" -v b="$GOAL_SPS" 'BEGIN { print (a >= b) ? 1 : 0 }')" "$sps"
fi
grep -E '^(device|precision|learner_threads)' "$run/config.toml" 2>/dev/null
echo "== $fails failed"
[ "$fails" = 0 ]
