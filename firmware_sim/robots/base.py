"""Simulated differential-drive base behind ros2_control's diff_drive_controller.

Takes ``geometry_msgs/TwistStamped`` on ``/diff_drive_controller/cmd_vel`` (or ``Twist`` on
``/cmd_vel``), turns (v, w) into wheel speeds ω_R = (2v + ω·L)/(2r), ω_L = (2v − ω·L)/(2r),
integrates them into ``nav_msgs/Odometry`` on ``/diff_drive_controller/odom``, brakes to zero
after ``cmd_vel_timeout`` (0.5 s) without commands, and ignores commands stamped older than
that timeout (a zero stamp means now), as the controller does.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.node import Node
from rclpy.time import Time

from drivers.ros import qos
from firmware_sim.robots.common import ViolationLog


@dataclass(frozen=True)
class BaseSimConfig:
    twist: str = "stamped"  # or "plain"
    cmd_topic: str = ""  # "" picks the usual topic for the twist kind
    odom_topic: str = "/diff_drive_controller/odom"
    wheel_radius: float = 0.05  # r, m
    track_width: float = 0.30  # L, m
    max_wheel_speed: float = 30.0  # rad/s: the motors' limit (1.5 m/s at r = 5 cm)
    cmd_vel_timeout: float = 0.5  # s, diff_drive_controller's default
    # Commands beyond these are recorded as violations (drivers.ros.limits.BaseLimits' values).
    max_linear: float = 0.5
    max_angular: float = 1.0
    rate_hz: float = 100.0

    @property
    def resolved_cmd_topic(self) -> str:
        if self.cmd_topic:
            return self.cmd_topic
        return "/diff_drive_controller/cmd_vel" if self.twist == "stamped" else "/cmd_vel"


def wheel_speeds(v: float, w: float, r: float, track: float) -> tuple[float, float]:
    """(ω_R, ω_L) in rad/s for body velocity v (m/s) and yaw rate w (rad/s)."""
    return (2 * v + w * track) / (2 * r), (2 * v - w * track) / (2 * r)


def body_velocity(w_r: float, w_l: float, r: float, track: float) -> tuple[float, float]:
    """(v, w) of the body from wheel speeds: the inverse of ``wheel_speeds``."""
    return r * (w_r + w_l) / 2, r * (w_r - w_l) / track


class BaseSim:
    """The simulated base; callbacks run in its process's one executor thread."""

    def __init__(self, context: Context, config: BaseSimConfig | None = None) -> None:
        self.config = cfg = config or BaseSimConfig()
        self.node = Node("diff_drive_sim", context=context)
        self.cmd = (0.0, 0.0)
        self.wheels = (0.0, 0.0)
        self.pose = [0.0, 0.0, 0.0]  # x, y, yaw
        self.v = 0.0
        self.w = 0.0
        self._last_cmd = -math.inf
        self._t_last = time.monotonic()
        self.counts = {"commands": 0, "stale_ignored": 0, "brakes": 0, "odometry": 0}
        # Receipt stamps on CLOCK_MONOTONIC, as the UR3's and the gripper's (edge-profile's
        # window -> received); bounded like theirs. The node re-sends a velocity in force at a
        # fixed rate, so there are more receipts than commands.
        self.receipts_ns: deque[int] = deque(maxlen=10_000)
        self.max_v = 0.0
        self.max_w = 0.0
        self.distance = 0.0
        self._braked = True
        self.violations = ViolationLog(self.node, "base")
        if cfg.twist == "stamped":
            self.node.create_subscription(
                TwistStamped, cfg.resolved_cmd_topic, self._on_stamped, qos.COMMANDS
            )
        else:
            self.node.create_subscription(Twist, cfg.resolved_cmd_topic, self._on_twist,
                                          qos.COMMANDS)
        self._odom_pub = self.node.create_publisher(Odometry, cfg.odom_topic,
                                                    qos.STATE_PUBLISHER)
        self.node.create_timer(1.0 / cfg.rate_hz, self._tick)

    def _on_stamped(self, msg: TwistStamped) -> None:
        self.receipts_ns.append(time.monotonic_ns())  # first: the stamp is the arrival
        stamp = Time.from_msg(msg.header.stamp, clock_type=self.node.get_clock().clock_type)
        if stamp.nanoseconds != 0:
            age = (self.node.get_clock().now() - stamp).nanoseconds / 1e9
            if age > self.config.cmd_vel_timeout:
                self.counts["stale_ignored"] += 1
                return
        self._command(msg.twist)

    def _on_twist(self, msg: Twist) -> None:
        self.receipts_ns.append(time.monotonic_ns())
        self._command(msg)

    def _command(self, twist: Twist) -> None:
        self.counts["commands"] += 1
        self.cmd = (float(twist.linear.x), float(twist.angular.z))
        cfg = self.config
        if abs(self.cmd[0]) > cfg.max_linear + 1e-9 or abs(self.cmd[1]) > cfg.max_angular + 1e-9:
            self.violations.record("base_velocity", v=self.cmd[0], w=self.cmd[1],
                                   limits=[cfg.max_linear, cfg.max_angular])
        self._last_cmd = time.monotonic()
        self._braked = False
        self._apply()
        self._publish()  # the new velocity is visible on odometry at once

    def _apply(self) -> None:
        cfg = self.config
        w_r, w_l = wheel_speeds(*self.cmd, cfg.wheel_radius, cfg.track_width)
        # Saturating motors: scale both wheels alike so the path's curvature is kept.
        peak = max(abs(w_r), abs(w_l))
        if peak > cfg.max_wheel_speed:
            w_r, w_l = w_r * cfg.max_wheel_speed / peak, w_l * cfg.max_wheel_speed / peak
        self.wheels = (w_r, w_l)
        self.v, self.w = body_velocity(w_r, w_l, cfg.wheel_radius, cfg.track_width)

    def _tick(self) -> None:
        t = time.monotonic()
        dt = t - self._t_last
        self._t_last = t
        if not self._braked and t - self._last_cmd > self.config.cmd_vel_timeout:
            self._braked = True
            if self.cmd != (0.0, 0.0):
                self.counts["brakes"] += 1  # braked by the timeout, not by a zero command
            self.cmd = (0.0, 0.0)
            self._apply()
        x, y, yaw = self.pose
        mid = yaw + self.w * dt / 2
        self.pose = [x + self.v * dt * math.cos(mid), y + self.v * dt * math.sin(mid),
                     yaw + self.w * dt]
        self.distance += abs(self.v) * dt
        self.max_v = max(self.max_v, abs(self.v))
        self.max_w = max(self.max_w, abs(self.w))
        self._publish()

    def _publish(self) -> None:
        msg = Odometry()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = "odom"
        msg.child_frame_id = "base_link"
        msg.pose.pose.position.x, msg.pose.pose.position.y = self.pose[0], self.pose[1]
        msg.pose.pose.orientation.z = math.sin(self.pose[2] / 2)
        msg.pose.pose.orientation.w = math.cos(self.pose[2] / 2)
        msg.twist.twist.linear.x = self.v
        msg.twist.twist.angular.z = self.w
        self._odom_pub.publish(msg)
        self.counts["odometry"] += 1

    def stats(self) -> dict[str, Any]:
        return {
            **self.counts,
            "pose": [round(v, 4) for v in self.pose],
            "velocity": [round(self.v, 4), round(self.w, 4)],
            "max_v": round(self.max_v, 4),
            "max_w": round(self.max_w, 4),
            "distance": round(self.distance, 4),
            "violations": self.violations.items,
            "receipts_ns": list(self.receipts_ns),
        }
