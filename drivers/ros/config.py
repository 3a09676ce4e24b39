"""The ROS side's profile sections: ``[robots]``, ``[topics]`` and ``[qos]``.

Pure dataclasses, no rclpy, so a profile validates on a machine without ROS. ``node_config``
turns them into the node's ``RosNodeConfig`` (it imports rclpy, lazily).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from drivers.ros import topics
from edge.config import require

if TYPE_CHECKING:
    from drivers.ros.node import RosNodeConfig

RobotName = Literal["ur3", "gripper", "base"]


@dataclass(frozen=True)
class RobotsConfig:
    targets: tuple[RobotName, ...] = ("ur3", "gripper")
    # Start the simulated robots (edge-sim-robots) with --source sim.
    simulate: bool = True
    gripper_interface: Literal["GripperCommand", "ParallelGripperCommand"] = "GripperCommand"
    # Knuckle angle of a closed 2F-85 (0.695 for a 2F-140); 1.0 in a GripperCommand maps here.
    gripper_closed_rad: float = 0.7929
    base_topic_type: Literal["TwistStamped", "Twist"] = "TwistStamped"
    # Motion stops when no valid decision arrived for this long: well under the diff-drive
    # controller's own 0.5 s timeout, and longer than a few 25 ms decision periods.
    watchdog_ms: int = 300

    def __post_init__(self) -> None:
        require("robots.watchdog_ms", 50 <= self.watchdog_ms <= 500, self.watchdog_ms,
                "50 .. 500 ms (the base controller itself brakes only after 500 ms)")
        require("robots.gripper_closed_rad", 0 < self.gripper_closed_rad <= 0.8,
                self.gripper_closed_rad, "0 .. 0.8 rad (2F-85: 0.7929, 2F-140: 0.695)")
        require("robots.targets", len(set(self.targets)) == len(self.targets), self.targets,
                "each robot at most once")

    @property
    def gripper_interface_name(self) -> Literal["gripper_command", "parallel_gripper_command"]:
        """The interface as the node and ``edge-sim-robots`` spell it."""
        return ("gripper_command" if self.gripper_interface == "GripperCommand"
                else "parallel_gripper_command")

    @property
    def base_twist(self) -> Literal["stamped", "plain"]:
        """The base's message type as the node and ``edge-sim-robots`` spell it."""
        return "stamped" if self.base_topic_type == "TwistStamped" else "plain"


@dataclass(frozen=True)
class TopicsConfig:
    trajectory: str = topics.TRAJECTORY
    joint_states: str = topics.JOINT_STATES
    program_running: str = topics.PROGRAM_RUNNING
    gripper_action: str = topics.GRIPPER_ACTION
    base_cmd: str = topics.BASE_CMD_STAMPED
    odom: str = topics.ODOM
    events: str = topics.EVENTS
    diagnostics: str = topics.DIAGNOSTICS

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            require(f"topics.{f.name}", value.startswith("/") and " " not in value, value,
                    "an absolute ROS name such as /joint_states")


@dataclass(frozen=True)
class QosConfig:
    """QoS of the robot command topics. Only the one safe combination is allowed.

    RELIABLE, VOLATILE, KEEP_LAST 1 matches every command subscriber of the robot drivers: a
    best-effort publisher cannot reach a reliable subscription (commands, and stops, would be
    lost), a transient-local one would replay an old command to a controller that joins late,
    and a deeper queue would run stale commands after a hiccup. ``drivers.ros.qos.COMMANDS``
    is built from these values (``qos.command_profile``), so the profile's table and what the
    node publishes with are one thing; a typo in a profile is caught at load.
    """

    reliability: Literal["reliable"] = "reliable"
    durability: Literal["volatile"] = "volatile"
    depth: Literal[1] = 1


def node_config(robots: RobotsConfig, names: TopicsConfig) -> RosNodeConfig:
    """The node's configuration for a profile's robots and topics (imports rclpy)."""
    from drivers.ros.limits import GripperLimits
    from drivers.ros.node import RosNodeConfig

    return RosNodeConfig(
        arm="ur3" in robots.targets,
        gripper="gripper" in robots.targets,
        base="base" in robots.targets,
        trajectory_topic=names.trajectory,
        joint_states_topic=names.joint_states,
        program_running_topic=names.program_running,
        gripper_action=names.gripper_action,
        gripper_interface=robots.gripper_interface_name,
        base_twist=robots.base_twist,
        base_topic=names.base_cmd,
        events_topic=names.events,
        diagnostics_topic=names.diagnostics,
        motion_timeout_s=robots.watchdog_ms / 1000.0,
        gripper_limits=GripperLimits(closed_position_rad=robots.gripper_closed_rad),
    )
