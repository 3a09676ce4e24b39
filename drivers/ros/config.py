"""The ROS side's settings: the profile sections ``[robots]``, ``[topics]`` and ``[qos]``, and
the node's own ``RosNodeConfig`` built from them. No rclpy here.

``MotionSupervisor`` (pure) and ``EdgeRosNode`` (rclpy) both read a ``RosNodeConfig``; a profile
validates on a machine without ROS, and ``node_config`` turns its sections into the node's
configuration. Everything is validated on construction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from drivers.ros import topics
from drivers.ros.limits import ArmLimits, BaseLimits, GripperLimits
from edge.config import require
from edge.errors import ConfigError

GripperInterface = Literal["gripper_command", "parallel_gripper_command"]
BaseTwist = Literal["stamped", "plain"]
ExecutorKind = Literal["events", "single_threaded"]
JointStatesRead = Literal["on_demand", "callback"]


@dataclass(frozen=True)
class RosNodeConfig:
    """Everything the node needs; every topic name is configurable (profiles set these)."""

    node_name: str = "gesture_edge"
    namespace: str = ""
    # Which robots this node drives.
    arm: bool = True
    gripper: bool = True
    base: bool = True
    # UR3 (ur_robot_driver)
    trajectory_topic: str = topics.TRAJECTORY
    joint_states_topic: str = topics.JOINT_STATES
    program_running_topic: str = topics.PROGRAM_RUNNING
    # Robotiq (ros2_robotiq_gripper): GripperCommand (older) or ParallelGripperCommand (newer)
    gripper_action: str = topics.GRIPPER_ACTION
    gripper_interface: GripperInterface = "gripper_command"
    gripper_joint_name: str = "robotiq_85_left_knuckle_joint"
    # Diff-drive: TwistStamped for ros2_control's diff_drive_controller (Jazzy), Twist for Nav2
    # and TurtleBot-style bases. base_topic "" picks the usual topic for the kind.
    base_twist: BaseTwist = "stamped"
    base_topic: str = ""
    # What the node tells people and loggers
    events_topic: str = topics.EVENTS
    diagnostics_topic: str = topics.DIAGNOSTICS
    # Watchdog time: a base velocity not repeated within it, or an arm motion with no decision
    # within it, is stopped. 300 ms stops a base at walking pace within 15 cm and spans the
    # decision layer's repeat period of a held gesture.
    motion_timeout_s: float = 0.3
    # Watchdog tick: the stop comes at most this late after the timeout.
    watchdog_period_s: float = 0.02
    # Twist re-send rate while a base command is fresh (controllers expect a stream and brake
    # after 0.5 s of silence).
    base_rate_hz: float = 20.0
    # A trajectory is planned from /joint_states no older than this; older means the robot or
    # its driver is gone, and motion is refused.
    joint_state_max_age_s: float = 0.25
    # The UR driver ignores commands while the program is not running; refuse them rather than
    # queue motion that would start by surprise when someone presses play.
    require_program_running: bool = True
    # What spins the node's callbacks: rclpy's EventsExecutor (rclpy.experimental; callbacks
    # queued from C++, no wait set rebuilt in Python on every wake-up) or the
    # SingleThreadedExecutor. docs/ros.md has the measured CPU of each.
    executor: ExecutorKind = "events"
    # /joint_states comes at the UR driver's 125-500 Hz but is needed only when a command or a
    # stop is decided. "on_demand": a reader that holds the newest sample only, taken when
    # needed (no Python work per message); "callback": every message converted in the executor.
    joint_states_read: JointStatesRead = "on_demand"
    arm_limits: ArmLimits = field(default_factory=ArmLimits)
    base_limits: BaseLimits = field(default_factory=BaseLimits)
    gripper_limits: GripperLimits = field(default_factory=GripperLimits)

    def __post_init__(self) -> None:
        if self.gripper_interface not in ("gripper_command", "parallel_gripper_command"):
            raise ConfigError(
                f"ros.gripper_interface = {self.gripper_interface!r}; allowed "
                "'gripper_command', 'parallel_gripper_command'"
            )
        if self.executor not in ("events", "single_threaded"):
            raise ConfigError(
                f"ros.executor = {self.executor!r}; allowed 'events', 'single_threaded'"
            )
        if self.joint_states_read not in ("on_demand", "callback"):
            raise ConfigError(
                f"ros.joint_states_read = {self.joint_states_read!r}; allowed 'on_demand', "
                "'callback'"
            )
        if self.base_twist not in ("stamped", "plain"):
            raise ConfigError(
                f"ros.base_twist = {self.base_twist!r}; allowed 'stamped', 'plain'"
            )
        for name, low, high in (
            ("motion_timeout_s", 0.05, 5.0),
            ("watchdog_period_s", 0.001, 0.5),
            ("base_rate_hz", 1.0, 200.0),
            ("joint_state_max_age_s", 0.01, 5.0),
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and low <= value <= high):
                raise ConfigError(f"ros.{name} = {value!r} is out of range; allowed {low}..{high}")
        for name in (
            "trajectory_topic",
            "joint_states_topic",
            "program_running_topic",
            "gripper_action",
            "events_topic",
            "diagnostics_topic",
        ):
            if not getattr(self, name):
                raise ConfigError(f"ros.{name} is empty; give a topic name")

    @property
    def resolved_base_topic(self) -> str:
        if self.base_topic:
            return self.base_topic
        return topics.BASE_CMD_STAMPED if self.base_twist == "stamped" else topics.BASE_CMD_PLAIN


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
    """The node's configuration for a profile's robots and topics (no rclpy needed)."""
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
