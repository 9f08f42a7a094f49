"""Plot and summarise a soak run (deploy/experiments/soak.sh).

    soak_plot.py SOAK.CSV OUT.PNG --capacity N [--interval S] [--metrics FILE]
                 [--actor-report NAME=FILE ...] [--note TEXT]

Reads the CSV the soak script writes (one row per process per sample), draws RSS, open
fds, threads and CPU per process and the learner's records/s and updates/s over time
(PNG), and prints the summary: the replay's fill point (the first sample whose
delayrl_env_steps_total reaches the capacity), each process's RSS slope in MiB/hour
fitted by least squares over the samples from the fill point on, min/max fds and
threads, mean throughput, each actor's own mean rate from its JSON report, and the
learner's input counters at the end.
"""

import argparse
import csv
import json
import math
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def num(x):
    return float(x) if x not in ("", None) else math.nan


def load(path):
    rows = defaultdict(list)
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows[r["process"]].append({k: (v if k == "process" else num(v)) for k, v in r.items()})
    return rows


def slope_mib_per_h(t_s, rss_kib):
    """Least-squares slope of RSS (MiB) against time (hours); nan with < 2 points."""
    if len(t_s) < 2:
        return math.nan
    return float(np.polyfit(np.asarray(t_s) / 3600.0, np.asarray(rss_kib) / 1024.0, 1)[0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("csv")
    ap.add_argument("png")
    ap.add_argument("--capacity", type=int, required=True)
    ap.add_argument("--interval", type=float, default=60.0)
    ap.add_argument("--metrics")
    ap.add_argument("--actor-report", action="append", default=[])
    ap.add_argument("--note", default="")
    a = ap.parse_args()

    rows = load(a.csv)
    learner = rows["learner"]
    procs = ["learner"] + sorted(p for p in rows if p != "learner")
    minutes = [r["minute"] for r in learner]
    last = minutes[-1]

    fill = next((r["minute"] for r in learner if r["env_steps_total"] >= a.capacity), None)
    if fill is not None:
        fill_how = (f"minute {fill:.0f}: first sample with delayrl_env_steps_total ≥ "
                    f"replay.capacity = {a.capacity}")
        fit_from = fill
    else:
        fit_from = math.floor(last / 2)
        fill_how = (f"the replay never filled (env steps at the end: "
                    f"{learner[-1]['env_steps_total']:.0f} < {a.capacity}); "
                    f"fitting from minute {fit_from:.0f} (second half) instead")

    out = []
    p = out.append
    p(f"soak: {last:.0f} min ({len(minutes)} samples, one every {a.interval:.0f} s), "
      f"{len(procs)} processes" + (f"; machine: {a.note}" if a.note else ""))
    p(f"replay fill point: {fill_how}")
    p(f"RSS slope: least squares over the samples from minute {fit_from:.0f} to {last:.0f} "
      f"({sum(1 for m in minutes if m >= fit_from)} samples)")
    p("")
    p(f"{'process':10} {'RSS start':>10} {'at fill':>9} {'end':>9} {'slope':>12} "
      f"{'2nd half':>12} {'fds min/max':>12} {'threads min/max':>16} {'CPU %':>6}")
    half = math.floor(last / 2)
    slopes = {}
    for name in procs:
        rs = rows[name]
        after = [r for r in rs if r["minute"] >= fit_from]
        late = [r for r in rs if r["minute"] >= half]
        at_fill = next((r["rss_kib"] for r in rs if r["minute"] >= fit_from), math.nan)
        s = slope_mib_per_h([r["t_s"] for r in after], [r["rss_kib"] for r in after])
        s2 = slope_mib_per_h([r["t_s"] for r in late], [r["rss_kib"] for r in late])
        slopes[name] = s
        fds = [r["fds"] for r in rs]
        thr = [r["threads"] for r in rs]
        cpu = [r["cpu_pct"] for r in rs if not math.isnan(r["cpu_pct"])]
        p(f"{name:10} {rs[0]['rss_kib'] / 1024:8.1f} M {at_fill / 1024:7.1f} M "
          f"{rs[-1]['rss_kib'] / 1024:7.1f} M {s:+8.2f} M/h {s2:+8.2f} M/h "
          f"{min(fds):>5.0f} / {max(fds):<5.0f} {min(thr):>7.0f} / {max(thr):<7.0f} "
          f"{(sum(cpu) / len(cpu)) if cpu else math.nan:6.1f}")
    p("(RSS in MiB; slope: from the fill point on; 2nd half: from minute "
      f"{half:.0f} on; CPU %: of one core, mean of the per-minute values)")
    p("")

    first, end = learner[0], learner[-1]
    dt = end["t_s"] - first["t_s"]
    rec = (end["records_total"] - first["records_total"]) / dt
    upd = (end["updates_total"] - first["updates_total"]) / dt
    steps = (end["env_steps_total"] - first["env_steps_total"]) / dt
    stale = end["stale_total"] - first["stale_total"]
    taken = end["records_total"] - first["records_total"]
    p(f"learner totals (both actors; the metrics have no per-actor labels), minute 0 to "
      f"{last:.0f}: {rec:.1f} records/s taken in, {upd:.1f} updates/s, {steps:.1f} env steps/s "
      f"inserted (mean); {end['env_steps_total']:.0f} env steps, {end['updates_total']:.0f} "
      f"updates, policy v{end['policy_version']:.0f}; records dropped for policy lag: "
      f"{stale:.0f} of {taken:.0f} taken in ({100 * stale / max(taken, 1):.1f} %)")
    per_min = [r for r in learner if not math.isnan(r["records_per_s"])]
    if per_min:
        rps = [r["records_per_s"] for r in per_min]
        ups = [r["updates_per_s"] for r in per_min]
        p(f"  per minute: records/s {min(rps):.1f} .. {max(rps):.1f}, "
          f"updates/s {min(ups):.1f} .. {max(ups):.1f}")
    post = [r for r in learner if r["minute"] >= fit_from]
    if len(post) >= 2 and post[-1]["t_s"] > post[0]["t_s"]:
        d = post[-1]["t_s"] - post[0]["t_s"]
        p(f"  from minute {fit_from:.0f} on: "
          f"{(post[-1]['records_total'] - post[0]['records_total']) / d:.1f} records/s, "
          f"{(post[-1]['updates_total'] - post[0]['updates_total']) / d:.1f} updates/s")

    for spec in a.actor_report:
        name, _, path = spec.partition("=")
        try:
            with open(path) as f:
                line = [ln for ln in f if ln.strip().startswith("{")][-1]
            r = json.loads(line)
            p(f"{name} (its report at SIGTERM): {r['records']} records in {r['seconds']:.0f} s = "
              f"{r['records'] / max(r['seconds'], 1e-9):.1f} records/s "
              f"({r['env_steps_per_s']:.1f} env steps/s while stepping), "
              f"{r['episodes']} episodes, {r['swaps']} policy swaps, "
              f"{r['connections']} connection(s), {r['lost_records']} records lost")
        except (OSError, IndexError, KeyError, ValueError) as e:
            p(f"{name}: no report ({e})")

    if a.metrics:
        try:
            counters = {}
            with open(a.metrics) as f:
                for ln in f:
                    if ln.startswith("delayrl_") and "_total" in ln.split("{")[0]:
                        counters[ln.split("{")[0][len("delayrl_"):]] = float(ln.split()[-1])
            odd = {k: v for k, v in counters.items()
                   if k not in ("env_steps_total", "updates_total", "records_total")}
            p("learner input counters at the end: " +
              ", ".join(f"{k} {v:.0f}" for k, v in sorted(odd.items())))
        except OSError as e:
            p(f"final metrics: {e}")
    print("\n".join(out))

    fig, ax = plt.subplots(2, 3, figsize=(15, 8), sharex=True)
    ax = ax.ravel()
    for name in procs:
        rs = rows[name]
        m = [r["minute"] for r in rs]
        ax[0].plot(m, [r["rss_kib"] / 1024 for r in rs], marker=".",
                   label=f"{name} ({slopes[name]:+.2f} MiB/h from min {fit_from:.0f})")
        ax[1].plot(m, [r["fds"] for r in rs], marker=".", label=name)
        ax[2].plot(m, [r["threads"] for r in rs], marker=".", label=name)
        ax[3].plot(m, [r["cpu_pct"] for r in rs], marker=".", label=name)
    ax[4].plot(minutes, [r["records_per_s"] for r in learner], marker=".", label="records/s")
    ax[4].plot(minutes, [r["updates_per_s"] for r in learner], marker=".", label="updates/s")
    ax[4].plot(minutes, [r["env_steps_per_s"] for r in learner], marker=".", ls="--",
               label="env steps/s inserted")
    ax[5].plot(minutes, [r["env_steps_total"] for r in learner], marker=".", label="env steps")
    ax[5].axhline(a.capacity, color="grey", ls=":", label=f"replay capacity {a.capacity}")
    titles = ["RSS (MiB)", "open fds", "threads", "CPU (% of one core)",
              "learner throughput (both actors)", "env steps inserted"]
    for x, t in zip(ax, titles):
        x.set_title(t)
        if fill is not None:
            x.axvline(fill, color="grey", ls="--", lw=0.8)
        x.grid(alpha=0.3)
        x.legend(fontsize=8)
    for x in ax[1:4]:
        x.set_ylim(bottom=0)
    ax[4].set_yscale("log")
    for x in ax[3:]:
        x.set_xlabel("minute")
    fig.suptitle(f"delayrl soak: serve + 2 gRPC actors, {last:.0f} min"
                 + (f" (dashed: replay full, minute {fill:.0f})" if fill is not None else ""))
    fig.tight_layout()
    fig.savefig(a.png, dpi=100)
    print(f"wrote {a.png}", file=sys.stderr)


if __name__ == "__main__":
    main()
