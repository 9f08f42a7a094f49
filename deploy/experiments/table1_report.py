"""Summarise runs/table1/ (deploy/experiments/table1.sh) as a Table-1 style markdown table.

Score of a run: mean evaluation return over its last 3 evaluations (10 deterministic
episodes each). Percent: the mean score over seeds divided by the mean score of vanilla
SAC at delay 0 (same env, same budget), times 100.
Usage: table1_report.py [RUNS_DIR]
"""
import csv
import os
import statistics
import sys

root = sys.argv[1] if len(sys.argv) > 1 else "runs/table1"
scores = {}
for name in sorted(os.listdir(root)):
    path = os.path.join(root, name, "metrics.csv")
    if not os.path.isfile(path) or not os.path.exists(os.path.join(root, name, "done")):
        continue
    method, delay, seed = name.rsplit("-", 2)
    with open(path) as f:
        rows = list(csv.DictReader(f))
    last = [float(r["eval_return"]) for r in rows[-3:]]
    steps = int(rows[-1]["step"])
    scores.setdefault((method, int(delay[1:])), []).append((int(seed[1:]), sum(last) / len(last), steps))

base = scores.get(("vanilla", 0))
ref = statistics.mean(s for _, s, _ in base) if base else None
delays = sorted({d for _, d in scores})
methods = [m for m in ("vanilla", "reconciled-critic", "augmented-mlp", "encoding-detached") if any(k[0] == m for k in scores)]
print("| method | " + " | ".join(f"delay {d}: return (seeds) | delay {d}: % of vanilla d0" for d in delays) + " |")
print("|---|" + "---|---|" * len(delays))
for m in methods:
    cells = []
    for d in delays:
        runs = scores.get((m, d))
        if not runs:
            cells += ["—", "—"]
            continue
        mean = statistics.mean(s for _, s, _ in runs)
        per_seed = ", ".join(f"s{seed}: {s:.0f}" for seed, s, _ in sorted(runs))
        pct = f"{100 * mean / ref:.1f}" if ref else "—"
        cells += [f"{mean:.0f} ({per_seed})", pct]
    print(f"| `{m}` | " + " | ".join(cells) + " |")
steps = {s for runs in scores.values() for _, _, s in runs}
print(f"\nruns: {sum(len(v) for v in scores.values())}, env steps per run: {sorted(steps)}")
