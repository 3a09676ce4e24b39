"""How long ``EdgeRosNode`` takes to find robots that started before it, by Fast DDS profile.

    python scripts/discovery_late_join.py [--trials 4] [--delays 0.5,2] [--domain 190]

Each trial: ``edge-sim-robots`` for profiles/dev-2core.toml's robots; once it prints READY,
wait DELAY seconds (the node joins after the robots' initial announcements, as in
``edge-run``), then in a fresh interpreter start the node and time ``wait_for_robots`` from
the end of ``node.start()``. "default" gives every process Fast DDS's defaults, "edge-run"
the profile ``drivers.ros.discovery`` writes; both localhost discovery. Trials alternate.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.launch import Subprocess, sim_robots_argv  # noqa: E402
from app.profile import load_profile  # noqa: E402
from drivers.ros.discovery import PROFILE_VARIABLES, profile_xml  # noqa: E402

NODE = """
import sys, time
from pathlib import Path
from app.profile import load_profile
from drivers.ros.config import node_config
from drivers.ros.node import EdgeRosNode
p = load_profile(Path("profiles/dev-2core.toml"))
node = EdgeRosNode(node_config(p.robots, p.topics))
node.start()
t0 = time.monotonic()
node.wait_for_robots(timeout_s=30)
print(f"FOUND {time.monotonic() - t0:.3f}", flush=True)
node.close()
"""


def trial(env: dict[str, str], delay_s: float) -> float:
    profile = load_profile(REPO / "profiles/dev-2core.toml")
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        robots = Subprocess("edge-sim-robots", sim_robots_argv(profile, None))
    finally:
        os.environ.clear()
        os.environ.update(saved)
    try:
        robots.wait_line("READY", 60)
        time.sleep(delay_s)
        done = subprocess.run([sys.executable, "-c", NODE], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=90)
        found = [line for line in done.stdout.splitlines() if line.startswith("FOUND")]
        if not found:
            raise RuntimeError(f"the node did not find the robots: {done.stderr[-500:]}")
        return float(found[0].split()[1])
    finally:
        robots.close(10.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--delays", default="0.5,2")
    ap.add_argument("--domain", type=int, default=190)
    args = ap.parse_args()
    base = {k: v for k, v in os.environ.items() if k not in PROFILE_VARIABLES}
    base.update(ROS_DOMAIN_ID=str(args.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONPATH=str(REPO))
    with tempfile.TemporaryDirectory(prefix="late-join-") as tmp:
        xml = Path(tmp) / "discovery.xml"
        xml.write_text(profile_xml(), encoding="utf-8")
        envs = {"default": base, "edge-run": {**base, **{k: str(xml) for k in PROFILE_VARIABLES}}}
        for delay in (float(d) for d in args.delays.split(",")):
            found: dict[str, list[float]] = {name: [] for name in envs}
            for i in range(args.trials):
                for name, env in envs.items():
                    found[name].append(trial(env, delay))
                    print(f"delay {delay:g} s, {name} {i + 1}: found after"
                          f" {found[name][-1]:.3f} s", flush=True)
            for name, values in found.items():
                print(f"delay {delay:g} s, {name}: median {statistics.median(values):.3f} s,"
                      f" max {max(values):.3f} s ({len(values)} trials)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
