"""Simulated UR3 behind ur_robot_driver's topics.

Subscribes the scaled joint trajectory controller's topic, follows each trajectory (a new one
replaces the running one, as the real controller does) with its joints moving at most at the
UR3's velocity limits, publishes ``/joint_states`` at the CB3's 125 Hz and
``robot_program_running`` (transient local), and records every command that asks for more than
a limit (drivers.ros.limits.trajectory_violations) or names the wrong joints.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory

from drivers.ros import qos
from drivers.ros.limits import UR3_LIMITS, trajectory_violations
from edge.commands import UR3_JOINTS
from firmware_sim.robots.common import ViolationLog

# A pose away from every limit, with the elbow bent as the UR driver's default "home".
HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
SET_PROGRAM_RUNNING_TOPIC = "/sim/ur3/set_program_running"


@dataclass(frozen=True)
class UR3SimConfig:
    trajectory_topic: str = "/scaled_joint_trajectory_controller/joint_trajectory"
    joint_states_topic: str = "/joint_states"
    program_running_topic: str = "/io_and_status_controller/robot_program_running"
    rate_hz: float = 125.0  # CB3 controller rate
    program_running: bool = True
    initial: tuple[float, ...] = HOME


@dataclass
class _Segment:
    t0: float  # monotonic s at which the segment starts
    t1: float
    q0: tuple[float, ...]
    v0: tuple[float, ...]
    q1: tuple[float, ...]
    v1: tuple[float, ...]

    def sample(self, t: float) -> tuple[float, ...]:
        """Cubic Hermite between the segment's end states, as the controller interpolates."""
        h = self.t1 - self.t0
        if h <= 0.0 or t >= self.t1:
            return self.q1
        s = max(0.0, (t - self.t0) / h)
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        return tuple(
            h00 * a + h10 * h * va + h01 * b + h11 * h * vb
            for a, va, b, vb in zip(self.q0, self.v0, self.q1, self.v1, strict=True)
        )


class UR3Sim:
    """The simulated arm; all callbacks run in its process's one executor thread."""

    def __init__(self, context: Context, config: UR3SimConfig | None = None) -> None:
        self.config = cfg = config or UR3SimConfig()
        self.node = Node("ur3_sim", context=context)
        self.q = list(cfg.initial)
        self.qd = [0.0] * 6
        self.program_running = cfg.program_running
        self.segments: list[_Segment] = []
        self.violations = ViolationLog(self.node, "ur3")
        # Bounded: about 3 hours of commands at one a second; a long session keeps the newest.
        self.receipts_ns: deque[int] = deque(maxlen=10_000)
        self.counts = {"trajectories": 0, "ignored_not_running": 0, "rejected": 0,
                       "joint_states": 0}
        self.max_speed = [0.0] * 6
        self._t_last = time.monotonic()
        self._t_start = self._t_last
        self._js_pub = self.node.create_publisher(
            JointState, cfg.joint_states_topic, qos.STATE_PUBLISHER
        )
        self._running_pub = self.node.create_publisher(
            Bool, cfg.program_running_topic, qos.ROBOT_STATUS_LATCHED
        )
        self.node.create_subscription(
            JointTrajectory, cfg.trajectory_topic, self._on_trajectory, qos.COMMANDS
        )
        self.node.create_subscription(
            Bool, SET_PROGRAM_RUNNING_TOPIC, self._on_set_running, qos.COMMANDS
        )
        self.node.create_timer(1.0 / cfg.rate_hz, self._tick)
        self._running_pub.publish(Bool(data=self.program_running))

    def _on_set_running(self, msg: Bool) -> None:
        self.program_running = bool(msg.data)
        if not self.program_running:
            self.segments = []  # the program stopped: the arm stops where it is
        self._running_pub.publish(Bool(data=self.program_running))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        # Receipt stamp on CLOCK_MONOTONIC, which every process of the machine shares: edge-profile
        # subtracts the runtime's publish stamp from it (window -> received by the robot).
        self.receipts_ns.append(time.monotonic_ns())
        t_now = time.monotonic()
        self.counts["trajectories"] += 1
        if not self.program_running:
            # The driver ignores commands while the program is not running; count them, since
            # the node should not send any.
            self.counts["ignored_not_running"] += 1
            return
        if sorted(msg.joint_names) != sorted(UR3_JOINTS):
            self.counts["rejected"] += 1
            self.violations.record("joint_names", joint_names=list(msg.joint_names))
            return
        order = [list(msg.joint_names).index(j) for j in UR3_JOINTS]
        if not msg.points:
            self.counts["rejected"] += 1
            self.violations.record("empty_trajectory")
            return
        segments: list[_Segment] = []
        start = tuple(self.q)
        v_start = tuple(self.qd)
        t_prev = 0.0
        for k, point in enumerate(msg.points):
            positions = tuple(float(point.positions[i]) for i in order)
            velocities = (
                tuple(float(point.velocities[i]) for i in order)
                if len(point.velocities) == 6
                else (0.0,) * 6
            )
            t_point = point.time_from_start.sec + point.time_from_start.nanosec * 1e-9
            problems = trajectory_violations(start, positions, velocities, t_point - t_prev)
            for problem in problems:
                self.violations.record("limit", point=k, detail=problem)
            segments.append(
                _Segment(t_now + t_prev, t_now + t_point, start, v_start, positions, velocities)
            )
            start, v_start, t_prev = positions, velocities, t_point
        self.segments = segments  # a new trajectory replaces the running one

    def _tick(self) -> None:
        t = time.monotonic()
        dt = max(t - self._t_last, 1e-6)
        self._t_last = t
        while self.segments and t >= self.segments[0].t1 and len(self.segments) > 1:
            self.segments.pop(0)
        if self.segments:
            desired = self.segments[0].sample(t)
            for i, lim in enumerate(UR3_LIMITS):
                # The arm moves at most at its velocity limit, whatever it is asked.
                step = desired[i] - self.q[i]
                max_step = lim.max_velocity * dt
                step = min(max(step, -max_step), max_step)
                self.q[i] = min(max(self.q[i] + step, lim.lower), lim.upper)
                self.qd[i] = step / dt
                self.max_speed[i] = max(self.max_speed[i], abs(self.qd[i]))
            if t >= self.segments[0].t1 and all(
                abs(a - b) < 1e-9 for a, b in zip(self.q, self.segments[0].q1, strict=True)
            ):
                self.segments = []
                self.qd = [0.0] * 6
        else:
            self.qd = [0.0] * 6
        msg = JointState()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.name = list(UR3_JOINTS)
        msg.position = list(self.q)
        msg.velocity = list(self.qd)
        msg.effort = [0.0] * 6
        self._js_pub.publish(msg)
        self.counts["joint_states"] += 1

    def stats(self) -> dict[str, Any]:
        elapsed = max(time.monotonic() - self._t_start, 1e-9)
        return {
            **self.counts,
            "joint_state_rate_hz": round(self.counts["joint_states"] / elapsed, 1),
            "positions": [round(v, 6) for v in self.q],
            "max_speed": [round(v, 4) for v in self.max_speed],
            "program_running": self.program_running,
            "violations": self.violations.items,
            "receipts_ns": list(self.receipts_ns),
        }
