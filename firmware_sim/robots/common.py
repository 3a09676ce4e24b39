"""What every simulated robot process shares: its context, executor loop, signals and stats.

A robot process prints ``READY <robot>`` once its topics exist and, when it ends (SIGINT,
SIGTERM or ``--duration``), one line ``STATS <robot> <json>``; the launcher in ``__main__``
collects both.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from typing import Any, Protocol

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from drivers.ros import qos

VIOLATIONS_TOPIC = "/sim/violations"


class SimRobot(Protocol):
    """A simulated robot: a node that can say what happened to it."""

    node: Node

    def stats(self) -> dict[str, Any]: ...


class ViolationLog:
    """Records limit violations, publishes each on /sim/violations (std_msgs/String JSON)."""

    def __init__(self, node: Node, robot: str) -> None:
        self.robot = robot
        self.items: list[dict[str, Any]] = []
        self._pub = node.create_publisher(String, VIOLATIONS_TOPIC, qos.EVENTS)

    def record(self, what: str, **details: Any) -> None:
        item = {"robot": self.robot, "t_mono_s": round(time.monotonic(), 4), "what": what,
                **details}
        self.items.append(item)
        self._pub.publish(String(data=json.dumps(item)))
        print(f"VIOLATION {json.dumps(item)}", file=sys.stderr, flush=True)


def run_robot(name: str, make: Any, duration_s: float | None) -> int:
    """Create the robot with ``make(context)``, spin it until a signal or ``duration_s``.

    Blocks for the robot's whole life. Prints READY once the node exists and STATS at the end.
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    context = Context()
    # Our own handlers: rclpy's would shut the context down before the stats are gathered.
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    robot: SimRobot = make(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(robot.node)
    print(f"READY {name}", flush=True)
    end = None if duration_s is None else time.monotonic() + duration_s
    parent = os.getppid()
    try:
        while not stop.is_set() and context.ok():
            if end is not None and time.monotonic() >= end:
                break
            if os.getppid() != parent:
                break  # the launcher died without stopping us: do not linger on the domain
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stats = robot.stats()
        print(f"STATS {name} {json.dumps(stats)}", flush=True)
        executor.shutdown(timeout_sec=1.0)
        robot.node.destroy_node()
        context.try_shutdown()
    return 0
