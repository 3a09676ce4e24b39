"""What the ROS node costs in CPU with each executor and /joint_states option.

    python -m drivers.ros.bench --seconds 12 [--executor events|single_threaded]
                                [--joint-states on_demand|callback] [--json OUT]

Starts the simulated UR3 and Robotiq (``edge-sim-robots``, their own processes; the UR3 publishes
/joint_states at 125 Hz), makes an ``EdgeRosNode`` with the options given, and drives it as
``edge-run`` does for ``make run``: a decision every 25 ms (``report_decision``, an event on the
events topic), diagnostics once a second, a joint jog every 2 s and a gripper goal every 5 s.
Then it prints this process's CPU per thread over the window (``edge.cputime``) with the
machine's load. Runs on its own ROS domain (``ROS_DOMAIN_ID`` if set, else a random one) so other
nodes on the machine do not add traffic.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from edge.commands import GripperCommand, JointJog
from edge.cputime import (
    ThreadCpuMeter,
    machine_busy_percent,
    machine_busy_ticks,
    machine_load,
    python_thread_names,
)
from edge.errors import DeviceTimeoutError

# Plain strings, not the config's Literal types: the bench also runs against older trees
# (without these options) to measure what a change saved.
EXECUTORS = ("events", "single_threaded")
JOINT_STATES_READS = ("on_demand", "callback")

DECISION_PERIOD_S = 0.025  # a window every 25 ms, as the dev-2core profile's stride
WARMUP_S = 2.0


def _start_robots() -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim.robots", "--robots", "ur3,robotiq"],
        stdout=subprocess.PIPE, text=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 60.0
    for line in proc.stdout:
        if line.startswith("READY"):
            return proc
        if time.monotonic() > deadline:
            break
    proc.terminate()
    raise DeviceTimeoutError("edge-sim-robots did not print READY within 60 s; run it alone "
                             "(python -m firmware_sim.robots --robots ur3,robotiq) to see why")


def run(seconds: float, executor: str | None, joint_states: str | None) -> dict[str, Any]:
    """Drive the node for ``WARMUP_S`` + ``seconds`` (blocks that long); the CPU report.

    ``None`` leaves an option at the config's default.
    """
    from drivers.ros.node import EdgeRosNode, RosNodeConfig

    options: dict[str, Any] = {}
    if executor is not None:
        options["executor"] = executor
    if joint_states is not None:
        options["joint_states_read"] = joint_states
    robots = _start_robots()
    try:
        config = RosNodeConfig(node_name="ros_bench", base=False, **options)
        with EdgeRosNode(config) as node:
            node.wait_for_robots(timeout_s=20.0)
            start = time.monotonic()
            meter: ThreadCpuMeter | None = None
            busy_before = machine_busy_ticks()
            load_before = machine_load()
            n = 0
            while True:
                now = time.monotonic()
                if meter is None and now - start >= WARMUP_S:
                    meter, busy_before, load_before = (
                        ThreadCpuMeter(names=python_thread_names), machine_busy_ticks(),
                        machine_load())
                if now - start >= WARMUP_S + seconds:
                    break
                command: Any = None
                outcome = None
                if n % 80 == 40:  # every 2 s, alternating left and right
                    command = JointJog("shoulder_pan_joint", 0.05 if n % 160 == 40 else -0.05)
                elif n % 200 == 100:  # every 5 s
                    command = GripperCommand(1.0 if n % 400 == 100 else 0.0)
                if command is not None:
                    outcome = node.publish(command)
                node.report_decision(gesture="neutral", confidence=0.99, command=command,
                                     outcome=outcome, latency_ms={"total": 5.0})
                if n % 40 == 0:
                    node.publish_diagnostics(sensor_link="streaming", drops={},
                                             latency_ms={"p50": 5.0}, model="bench")
                n += 1
                time.sleep(max(0.0, start + n * DECISION_PERIOD_S - time.monotonic()))
            assert meter is not None
            report = meter.sample()
            counts = node.counts()
    finally:
        robots.terminate()
        robots.wait(10)
    busy = machine_busy_percent(busy_before, machine_busy_ticks())
    assert report is not None
    return {
        "executor": executor,
        "joint_states_read": joint_states,
        "report": report.as_dict(),
        "table": report.table(),
        "counts": counts,
        "load_before": load_before,
        "load_after": machine_load(),
        "machine_busy_percent_of_all_cpus": busy,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.ros.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--executor", choices=EXECUTORS, help="default: the config's")
    ap.add_argument("--joint-states", choices=JOINT_STATES_READS, help="default: the config's")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(101, 200)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    result = run(args.seconds, args.executor, args.joint_states)
    print(f"executor={args.executor} joint_states={args.joint_states} "
          f"domain={os.environ['ROS_DOMAIN_ID']}")
    print(result["table"])
    print(f"load {result['load_before']} -> {result['load_after']}; machine busy "
          f"{result['machine_busy_percent_of_all_cpus']} % of all CPUs")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
