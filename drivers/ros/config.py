"""The ROS node's settings: robots, topic names, watchdog times and limits. No rclpy here.

``MotionSupervisor`` (pure) and ``EdgeRosNode`` (rclpy) both read a ``RosNodeConfig``; the
profiles (``edge.config``) fill it in, and it is validated on construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivers.ros import topics
from drivers.ros.limits import ArmLimits, BaseLimits, GripperLimits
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
