"""Summarise runs/precision/ (deploy/experiments/precision.sh): bf16 against f32.

Score of a run: mean evaluation return over its last 3 evaluations (10 deterministic
episodes each). Prints a markdown table: per precision, the score of each seed, their
mean and the seeds' spread (max − min), and the env steps/s while learning.
Usage: precision_report.py [RUNS_DIR]
"""
import csv
import os
import statistics
import sys

root = sys.argv[1] if len(sys.argv) > 1 else "runs/precision"
runs = {}
for name in sorted(os.listdir(root)):
    path = os.path.join(root, name, "metrics.csv")
    if not os.path.isfile(path) or not os.path.exists(os.path.join(root, name, "done")):
        continue
    precision, seed = name.rsplit("-", 1)
    with open(path) as f:
        rows = list(csv.DictReader(f))
    last = [float(r["eval_return"]) for r in rows[-3:]]
    runs.setdefault(precision, []).append((int(seed[1:]), statistics.mean(last), rows))

print("| precision | score per seed | mean | spread (max − min) | env steps/s over the last 50k steps (evaluations included) |")
print("|---|---|---:|---:|---:|")
for precision in ("f32", "bf16"):
    if precision not in runs:
        continue
    items = sorted(runs[precision])
    scores = [s for _, s, _ in items]
    speeds = []
    for _, _, rows in items:
        by_step = {int(r["step"]): float(r["wall_time"]) for r in rows}
        steps = sorted(by_step)
        hi = steps[-1]
        lo = min(steps, key=lambda s: abs(s - (hi - 50000)))
        if hi > lo:
            speeds.append((hi - lo) / (by_step[hi] - by_step[lo]))
    per_seed = ", ".join(f"s{seed}: {s:.0f}" for seed, s, _ in items)
    speed = ", ".join(f"{v:.0f}" for v in speeds)
    print(f"| {precision} | {per_seed} | {statistics.mean(scores):.0f} | {max(scores) - min(scores):.0f} | {speed} |")
