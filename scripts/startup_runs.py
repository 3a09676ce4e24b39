"""Time ``edge-run``'s start to first decision over repeated runs of one or more trees.

    python scripts/startup_runs.py --runs 10 --tree before=/tmp/base --tree after=. \
        [--profile profiles/dev-2core.toml] [--data /work/shared/data] [--domain 190] \
        [--out runs.jsonl]

Each run: ``time.monotonic_ns()`` just before starting ``edge-run --duration 2
--startup-trace T.json`` (from the tree's folder, its code first on PYTHONPATH), then the
trace's ``first_decision`` stamp (the same clock) minus that. With several trees the runs
alternate (before, after, before, ...), so both see the same machine. Prints one line per run
with every phase's seconds, then median / p90 / max per tree; ``--out`` keeps every run as JSON
lines. Runs one ``edge-run`` at a time; each takes about 5-10 s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_run(tree: Path, profile: str, data: str, domain: int, tmp: Path) -> dict[str, object]:
    trace = tmp / "trace.json"
    trace.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree), "ROS_DOMAIN_ID": str(domain),
           "GESTURE_EDGE_DATA": data}
    argv = [sys.executable, "-m", "app.run", "--profile", profile, "--data", data,
            "--events", str(tmp / "events.jsonl"), "--duration", "2", "--quiet",
            "--startup-trace", str(trace)]
    load = os.getloadavg()[0]
    t0 = time.monotonic_ns()
    done = subprocess.run(argv, cwd=tree, env=env, capture_output=True, text=True, timeout=120)
    record: dict[str, object] = {"tree": str(tree), "status": done.returncode,
                                 "load1": round(load, 2)}
    if not trace.is_file():
        record["error"] = done.stderr[-2000:]
        return record
    t = json.loads(trace.read_text(encoding="utf-8"))
    record["first_decision_s"] = round((t["marks_ns"]["first_decision"] - t0) / 1e9, 3)
    record["process_start_s"] = round((t["start_ns"] - t0) / 1e9, 3)
    record["phases_s"] = t["phases_s"]
    return record


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10, help="runs per tree")
    ap.add_argument("--tree", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--profile", default="profiles/dev-2core.toml")
    ap.add_argument("--data", default=os.environ.get("GESTURE_EDGE_DATA", "../shared/data"))
    ap.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    trees = {name: Path(folder).resolve()
             for name, _, folder in (t.partition("=") for t in args.tree)}
    firsts: dict[str, list[float]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory(prefix="startup-runs-") as tmp:
        for i in range(args.runs):
            for name, tree in trees.items():
                record = {"name": name, "run": i + 1,
                          **one_run(tree, args.profile, args.data, args.domain, Path(tmp))}
                if args.out is not None:
                    with args.out.open("a", encoding="utf-8") as f:
                        f.write(json.dumps(record) + "\n")
                if "first_decision_s" in record:
                    firsts[name].append(float(record["first_decision_s"]))  # type: ignore[arg-type]
                    phases = " ".join(f"{k} {v:.2f}"
                                      for k, v in record["phases_s"].items())  # type: ignore[union-attr]
                    print(f"{name} {i + 1}: {record['first_decision_s']:.2f} s (load"
                          f" {record['load1']}; {phases})", flush=True)
                else:
                    print(f"{name} {i + 1}: failed (status {record['status']}):"
                          f" {record.get('error', '')[-300:]}", flush=True)
    for name, values in firsts.items():
        if values:
            print(f"{name}: {len(values)} runs, start to first decision median"
                  f" {statistics.median(values):.2f} s, p90 {pct(values, 0.9):.2f} s,"
                  f" max {max(values):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
