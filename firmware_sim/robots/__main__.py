"""``edge-sim-robots``: the simulated UR3, Robotiq gripper and diff-drive base, one process each.

    edge-sim-robots --robots ur3,robotiq,base [--stats FILE.json] [--duration S]
                    [--program-running true|false] [--gripper-interface gripper_command|
                    parallel_gripper_command] [--base-twist stamped|plain] [topic options]

Stdout contract: one line ``READY ur3,robotiq,base`` once every robot process is up (its topics
exist); at the end (SIGINT, SIGTERM or --duration) ``VIOLATIONS <n>`` and, with --stats,
``STATS <file>``. The stats file is JSON: {"ur3": {...}, "robotiq": {...}, "base": {...},
"violations": n}; each robot's entry has a "violations" list. Violations also go to stderr and
to /sim/violations (std_msgs/String JSON) as they happen. Exit code 0, or 1 when a robot
process failed to start.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROBOTS = ("ur3", "robotiq", "base")
START_TIMEOUT_S = 30.0  # importing rclpy and creating a node takes 1-3 s on a loaded 2-core box


def _bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean; use true or false")


def _robots(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROBOTS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown robot(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(ROBOTS)}"
        )
    return list(dict.fromkeys(names))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-sim-robots", description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=_robots, default=list(ROBOTS),
                   help="comma-separated: ur3,robotiq,base (default all)")
    p.add_argument("--stats", type=Path, default=None, help="write a JSON summary here at exit")
    p.add_argument("--duration", type=float, default=None, help="run this many seconds, then end")
    p.add_argument("--child", choices=ROBOTS, default=None, help=argparse.SUPPRESS)
    ur3 = p.add_argument_group("UR3")
    ur3.add_argument("--program-running", type=_bool, default=True)
    ur3.add_argument("--trajectory-topic",
                     default="/scaled_joint_trajectory_controller/joint_trajectory")
    ur3.add_argument("--joint-states-topic", default="/joint_states")
    ur3.add_argument("--program-running-topic",
                     default="/io_and_status_controller/robot_program_running")
    grip = p.add_argument_group("Robotiq")
    grip.add_argument("--gripper-action", default="/robotiq_gripper_controller/gripper_cmd")
    grip.add_argument("--gripper-interface", default="gripper_command",
                      choices=("gripper_command", "parallel_gripper_command"))
    grip.add_argument("--gripper-speed", type=int, default=255, help="rSP 0..255")
    grip.add_argument("--gripper-object-at", type=int, default=None,
                      help="an object stops closing at this rPR-scale position")
    base = p.add_argument_group("diff-drive base")
    base.add_argument("--base-twist", default="stamped", choices=("stamped", "plain"))
    base.add_argument("--base-topic", default="", help="default by twist kind")
    base.add_argument("--odom-topic", default="/diff_drive_controller/odom")
    base.add_argument("--wheel-radius", type=float, default=0.05)
    base.add_argument("--track-width", type=float, default=0.30)
    return p


def _child_args(args: argparse.Namespace, robot: str) -> list[str]:
    out = ["--child", robot, "--robots", robot]
    for key, value in vars(args).items():
        if key in ("child", "robots", "stats", "duration") or value is None:
            continue
        out += [f"--{key.replace('_', '-')}", str(value)]
    return out


def _run_child(args: argparse.Namespace) -> int:
    from firmware_sim.robots.common import run_robot

    robot = args.child
    if robot == "ur3":
        from firmware_sim.robots.ur3 import UR3Sim, UR3SimConfig

        cfg = UR3SimConfig(
            trajectory_topic=args.trajectory_topic,
            joint_states_topic=args.joint_states_topic,
            program_running_topic=args.program_running_topic,
            program_running=args.program_running,
        )
        return run_robot(robot, lambda ctx: UR3Sim(ctx, cfg), None)
    if robot == "robotiq":
        from firmware_sim.robots.robotiq import RobotiqSim, RobotiqSimConfig

        gcfg = RobotiqSimConfig(
            action=args.gripper_action,
            interface=args.gripper_interface,
            speed=max(0, min(255, args.gripper_speed)),
            object_at=args.gripper_object_at,
        )
        return run_robot(robot, lambda ctx: RobotiqSim(ctx, gcfg), None)
    from firmware_sim.robots.base import BaseSim, BaseSimConfig

    bcfg = BaseSimConfig(
        twist=args.base_twist,
        cmd_topic=args.base_topic,
        odom_topic=args.odom_topic,
        wheel_radius=args.wheel_radius,
        track_width=args.track_width,
    )
    return run_robot(robot, lambda ctx: BaseSim(ctx, bcfg), None)


class _Child:
    """One robot process and the lines it printed."""

    def __init__(self, robot: str, argv: list[str]) -> None:
        self.robot = robot
        self.ready = threading.Event()
        self.stats: dict[str, Any] | None = None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim.robots", *argv],
            stdout=subprocess.PIPE,
            text=True,
            # Own process group: a Ctrl-C in the terminal reaches the launcher only, which then
            # stops the children in order and collects their stats.
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._read, name=f"sim-{robot}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(f"READY {self.robot}"):
                self.ready.set()
            elif line.startswith(f"STATS {self.robot} "):
                self.stats = json.loads(line.split(" ", 2)[2])

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.child:
        return _run_child(args)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    children = [_Child(robot, _child_args(args, robot)) for robot in args.robots]
    deadline = time.monotonic() + START_TIMEOUT_S
    failed = False
    for child in children:
        while not child.ready.wait(0.05):
            if child.proc.poll() is not None or time.monotonic() > deadline or stop.is_set():
                print(f"edge-sim-robots: {child.robot} did not start (exit code "
                      f"{child.proc.poll()}); see its messages above", file=sys.stderr)
                failed = True
                break
        if failed:
            break
    if not failed:
        print(f"READY {','.join(args.robots)}", flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set():
            if end is not None and time.monotonic() >= end:
                break
            if any(c.proc.poll() is not None for c in children):
                print("edge-sim-robots: a robot process ended unexpectedly", file=sys.stderr)
                failed = True
                break
            stop.wait(0.05)
    for child in children:
        child.stop()
    summary: dict[str, Any] = {c.robot: c.stats for c in children}
    violations = sum(len((c.stats or {}).get("violations", [])) for c in children)
    summary["violations"] = violations
    print(f"VIOLATIONS {violations}", flush=True)
    if args.stats is not None:
        args.stats.parent.mkdir(parents=True, exist_ok=True)
        args.stats.write_text(json.dumps(summary, indent=2), encoding="utf-8")
        print(f"STATS {args.stats}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
