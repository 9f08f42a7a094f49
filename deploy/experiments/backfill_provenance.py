#!/usr/bin/env python3
"""Backfill provenance.json for committed runs made before runs recorded their own.

    python3 deploy/experiments/backfill_provenance.py [docs/results]

Every run directory under the folder (one holding config.toml and metrics.csv) that has
no provenance.json gets one in the learner's format (learner/src/provenance.rs), holding
only what the repository itself tells, and `unknown` / null for the rest:

- cpu_model, cpu_flags: from the run's sweep-run.json `cpu` (a record of the CPU it ran
  on, written by the sweep since 2026-12-19); unknown where there is none. The CPU's
  family/model numbers were never recorded before provenance.json (cpu_id null): an
  "AMD EPYC [avx2]" may be Zen 1, 2 or 3.
- device, precision, learner_threads: from the run's own config.toml (the resolved
  values a run writes there).
- libtorch, mujoco, mkl: the versions deploy/bootstrap.sh pinned at the commit that added
  the run's metrics.csv (torch 2.13.0 and MuJoCo 3.17.0 at every such commit; MKL 2024.2
  is the one inside that torch wheel), i.e. what a run made from the project's bootstrap
  loaded. Inferred, and said so under `backfilled`.
- commit, dirty, rustc, started, finished: unknown. The commit that added the run's
  files is given under `backfilled.results_commit`: the binary was built at it or at
  an earlier commit, which is all the history tells.

Runs that have a provenance.json are left as they are. The output depends only on the
repository (git history included), so running the script twice changes nothing.
"""

import json
import pathlib
import re
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]
MKL_OF_TORCH = {
    "2.13.0": "Intel(R) oneAPI Math Kernel Library Version 2024.2-Product Build 20240605 "
    "for Intel(R) 64 architecture applications",
}


def git(*args):
    return subprocess.run(
        ["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def pins_at(commit):
    text = git("show", f"{commit}:deploy/bootstrap.sh")
    pin = lambda name: re.search(rf"^{name}=(\S+)", text, re.M).group(1)
    return pin("TORCH_VERSION"), pin("MUJOCO_VERSION")


def cpu_of(run):
    record = run / "sweep-run.json"
    if not record.exists():
        return None
    cpu = json.loads(record.read_text()).get("cpu")
    m = re.fullmatch(r"(.*) \[(.*)\]", cpu or "")
    return (m.group(1), m.group(2).split()) if m else None


def backfill(run):
    metrics = run / "metrics.csv"
    rel = metrics.relative_to(ROOT)
    added = git("log", "--diff-filter=A", "--format=%H", "--", str(rel)).splitlines()
    if not added:
        return None  # not committed: a run of this machine, not a committed one
    results_commit = added[-1]
    torch, mujoco = pins_at(results_commit)
    cfg = tomllib.loads((run / "config.toml").read_text())
    # Where a key lived when the run was made: [agent] / [run] now, the top level in
    # the first configs.
    def key(*names):
        for table in (cfg.get("run", {}), cfg.get("agent", {}), cfg):
            for n in names:
                if n in table:
                    return table[n]
        return None

    threads = key("learner_threads", "torch_threads")
    cpu = cpu_of(run)
    known = ["device", "precision", "learner_threads"]
    if cpu:
        known[:0] = ["cpu_model", "cpu_flags"]
    return {
        "commit": "unknown",
        "dirty": None,
        "delayrl": "unknown",
        "rustc": "unknown",
        "libtorch": torch,
        "mujoco": mujoco,
        "mkl": MKL_OF_TORCH.get(torch.split("+")[0]),
        "cpu_model": cpu[0] if cpu else "unknown",
        "cpu_id": None,
        "cpu_flags": cpu[1] if cpu else [],
        "device": key("device") or "unknown",
        "precision": key("precision") or "unknown",
        "learner_threads": threads if isinstance(threads, int) else 0,
        "started": "unknown",
        "finished": "unknown",
        "resumes": [],
        "backfilled": {
            "by": "deploy/experiments/backfill_provenance.py",
            "results_commit": results_commit,
            "recorded": known,
            "inferred": ["libtorch", "mujoco", "mkl"],
            "how": "libtorch and mujoco: deploy/bootstrap.sh's pins at results_commit; "
            "mkl: the one inside that torch wheel"
            + ("" if cpu else "; the CPU was not recorded (no sweep-run.json cpu)"),
            "unknown": ["commit", "dirty", "delayrl", "rustc", "cpu_id", "started", "finished"]
            + ([] if cpu else ["cpu_model", "cpu_flags"]),
        },
    }


def main():
    base = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "docs/results").resolve()
    written = kept = 0
    for config in sorted(base.rglob("config.toml")):
        run = config.parent
        if not (run / "metrics.csv").exists():
            continue
        if (run / "provenance.json").exists():
            kept += 1
            continue
        record = backfill(run)
        if record is None:
            continue
        (run / "provenance.json").write_text(json.dumps(record, indent=2) + "\n")
        written += 1
    print(f"backfill: {written} provenance.json written, {kept} runs had one")


if __name__ == "__main__":
    main()
