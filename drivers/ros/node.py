"""The thin rclpy node: typed commands in, the robots' own ROS 2 interfaces out.

``EdgeRosNode`` turns ``edge.commands`` records into

- UR3: ``trajectory_msgs/JointTrajectory`` (all six joints, one point, from the latest
  ``/joint_states``, inside the limits of ``drivers.ros.limits``), never while
  ``robot_program_running`` is false;
- Robotiq: goals of ``control_msgs/action/GripperCommand`` or ``ParallelGripperCommand``;
- diff-drive base: ``geometry_msgs/TwistStamped`` or ``Twist``, clamped and ramped, re-sent at a
  fixed rate while the command is fresh;
- gesture events (``std_msgs/String`` JSON) and ``diagnostic_msgs/DiagnosticArray``.

Safety: a base velocity is a dead-man command, valid for ``motion_timeout_s`` after the
command that asked for it (a held gesture repeats it); an arm motion runs to its end only while
valid decisions keep arriving (``publish``, ``report_decision`` and ``heartbeat`` all count, a
rest decision too). A watchdog timer stops the robots (zero twist; a trajectory holding the
current positions) when that time passes, at once when the sensor link reports anything but
``streaming``, on ``Stop``, on SIGINT/SIGTERM (``install_signal_handlers``) and on ``close``.

Threads: one SingleThreadedExecutor spins in its own thread (the measured fastest and most
predictable choice on these 2-core machines); ``publish`` and the other public methods may be
called from any plain Python thread. Recognition never lives here.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, Literal

import rclpy
from builtin_interfaces.msg import Duration as DurationMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from drivers.ros import qos, topics
from drivers.ros.limits import (
    ArmLimits,
    BaseLimits,
    GripperLimits,
    JointMotion,
    TwistLimiter,
    gripper_effort,
    gripper_position,
    jog_target,
    plan_motion,
)
from edge.commands import (
    UR3_JOINTS,
    BaseVelocity,
    CartesianStep,
    Command,
    GripperCommand,
    JointJog,
    JointTarget,
    Stop,
    command_to_dict,
)
from edge.errors import ConfigError, DeviceError, DeviceTimeoutError, SafetyError

GripperInterface = Literal["gripper_command", "parallel_gripper_command"]
BaseTwist = Literal["stamped", "plain"]
Status = Literal["sent", "clamped", "refused"]

SENSOR_OK = "streaming"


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
    arm_limits: ArmLimits = field(default_factory=ArmLimits)
    base_limits: BaseLimits = field(default_factory=BaseLimits)
    gripper_limits: GripperLimits = field(default_factory=GripperLimits)

    def __post_init__(self) -> None:
        if self.gripper_interface not in ("gripper_command", "parallel_gripper_command"):
            raise ConfigError(
                f"ros.gripper_interface = {self.gripper_interface!r}; allowed "
                "'gripper_command', 'parallel_gripper_command'"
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


@dataclass(frozen=True)
class CommandOutcome:
    """What the node did with one command: sent as asked, sent clamped, or refused (and why)."""

    command: Command
    status: Status
    detail: str = ""
    t_ns: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "command": command_to_dict(self.command),
            "status": self.status,
            "detail": self.detail,
        }


def _duration_msg(seconds: float) -> DurationMsg:
    sec = int(math.floor(seconds))
    return DurationMsg(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


class EdgeRosNode:
    """Publishes typed commands to the UR3, the Robotiq gripper and the diff-drive base.

    ``EdgeRosNode(config, context=None)``: with no context the node makes and owns one, without
    rclpy's signal handlers (they would shut the context down before a stop could be sent; use
    ``install_signal_handlers`` instead). Use as a context manager or call ``start``/``close``.
    """

    def __init__(self, config: RosNodeConfig | None = None, *, context: Context | None = None):
        self.config = config or RosNodeConfig()
        self._own_context = context is None
        self._context = context
        self._lock = threading.Lock()  # state shared with the subscription callbacks
        # Serialises every decide-and-send (commands, stops, watchdog, base timer) so a stop can
        # never be overtaken by a motion command checked before it. Taken before _lock.
        self._command_lock = threading.RLock()
        self._node: Node | None = None
        self._executor: SingleThreadedExecutor | None = None
        self._thread: threading.Thread | None = None
        self._spinning = threading.Event()
        self._closing = False
        # Robot state seen on topics (guarded by _lock)
        self._joint_positions: tuple[float, ...] | None = None
        self._joint_state_t_ns = 0
        self._program_running: bool | None = None
        # Motion state (guarded by _lock)
        self._sensor_link = SENSOR_OK
        self._base_target: tuple[float, float] | None = None
        self._base_deadline_ns = 0
        self._limiter = TwistLimiter(self.config.base_limits)
        self._arm_motion_end_ns = 0  # when the running trajectory reaches its point
        self._last_decision_ns = 0  # the decision stream's heartbeat (watchdog)
        self._gripper_pending: tuple[float, float] | None = None
        self._gripper_last: dict[str, Any] = {}
        self._counts: dict[str, int] = {
            "commands": 0,
            "refused": 0,
            "clamped": 0,
            "stops": 0,
            "watchdog_stops": 0,
            "trajectories": 0,
            "twists": 0,
            "gripper_goals": 0,
            "callback_errors": 0,
        }
        self._last_stop_reason = ""
        self._previous_handlers: dict[int, Any] = {}
        self.stop_listeners: list[Callable[[str], None]] = []

    # ----------------------------------------------------------------- life cycle
    def __enter__(self) -> EdgeRosNode:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, timeout_s: float = 5.0) -> None:
        """Create the node, its publishers and subscriptions, and spin it in a thread.

        Blocks until the executor thread runs, at most ``timeout_s`` (raises DeviceTimeoutError).
        Does not wait for the robots: see ``wait_for_robots``.
        """
        cfg = self.config
        if self._context is None:
            self._context = Context()
        if not self._context.ok():
            rclpy.init(context=self._context, signal_handler_options=SignalHandlerOptions.NO)
        node = Node(cfg.node_name, namespace=cfg.namespace, context=self._context)
        self._node = node
        if cfg.arm:
            self._traj_pub = node.create_publisher(
                JointTrajectory, cfg.trajectory_topic, qos.COMMANDS
            )
            node.create_subscription(
                JointState, cfg.joint_states_topic, self._on_joint_state, qos.SENSOR_DATA
            )
            node.create_subscription(
                Bool, cfg.program_running_topic, self._on_program_running, qos.ROBOT_STATUS_LATCHED
            )
        if cfg.base:
            twist_type = TwistStamped if cfg.base_twist == "stamped" else Twist
            self._twist_pub = node.create_publisher(
                twist_type, cfg.resolved_base_topic, qos.COMMANDS
            )
            node.create_timer(1.0 / cfg.base_rate_hz, self._on_base_timer)
        if cfg.gripper:
            if cfg.gripper_interface == "gripper_command":
                from control_msgs.action import GripperCommand as GripperAction
            else:
                from control_msgs.action import ParallelGripperCommand as GripperAction
            self._gripper_action_type = GripperAction
            self._gripper_client = ActionClient(node, GripperAction, cfg.gripper_action)
            # Goals are sent from the executor thread: ActionClient.send_goal_async records
            # its pending request only after sending it, racing a fast reply from another thread.
            self._gripper_wake = node.create_guard_condition(self._on_gripper_wake)
        self._events_pub = node.create_publisher(String, cfg.events_topic, qos.EVENTS)
        self._diag_pub = node.create_publisher(DiagnosticArray, cfg.diagnostics_topic, qos.EVENTS)
        node.create_timer(cfg.watchdog_period_s, self._on_watchdog)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, name="ros-executor", daemon=True)
        self._thread.start()
        if not self._spinning.wait(timeout_s):
            raise DeviceTimeoutError(f"ROS executor thread did not start within {timeout_s} s")

    def _spin(self) -> None:
        assert self._executor is not None and self._context is not None
        self._spinning.set()
        while self._context.ok() and not self._closing:
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except ExternalShutdownException:
                return  # the context was shut down elsewhere (a signal): close() does the rest
            except Exception as exc:  # the watchdog must outlive a bad callback
                # A callback failed: the executor thread (and with it the watchdog) must go
                # on. Log it, count it, and stop the robots, since state may be inconsistent.
                self.node.get_logger().error(f"callback failed, robots stopped: {exc!r}")
                with self._lock:
                    self._counts["callback_errors"] += 1
                self.stop(f"callback error {type(exc).__name__}")

    def close(self, stop_wait_s: float = 0.3) -> None:
        """Stop the robots, then the executor; destroy the node and the owned context.

        Blocks up to ``stop_wait_s`` for the stop to be acknowledged, plus up to 1 s for the
        executor thread. Safe to call twice.
        """
        if self._node is None:
            return
        if self._context is not None and self._context.ok():
            self.stop("node closing", wait_s=stop_wait_s)
        self._closing = True
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._node = None
        if self._own_context and self._context is not None:
            self._context.try_shutdown()
        self.uninstall_signal_handlers()

    @property
    def node(self) -> Node:
        if self._node is None:
            raise DeviceError("EdgeRosNode is not started (or already closed); call start()"
                              " first, or use it as a context manager")
        return self._node

    def wait_for_robots(self, timeout_s: float = 10.0) -> None:
        """Block until every configured robot is heard from, at most ``timeout_s``.

        Arm: a /joint_states message and a robot_program_running value; gripper: the action
        server; base: a subscriber on the twist topic. Raises DeviceTimeoutError naming what
        is missing.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            missing = self._missing_robots()
            if not missing:
                return
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"robots not ready after {timeout_s} s: {', '.join(missing)}; are the robot "
                    "drivers (or `edge-sim-robots`) running on this ROS_DOMAIN_ID?"
                )
            time.sleep(0.02)

    def _missing_robots(self) -> list[str]:
        cfg = self.config
        missing: list[str] = []
        with self._lock:
            if cfg.arm and self._joint_positions is None:
                missing.append(f"no {cfg.joint_states_topic}")
            if cfg.arm and self._program_running is None:
                missing.append(f"no {cfg.program_running_topic}")
        if cfg.gripper and not self._gripper_client.server_is_ready():
            missing.append(f"no action server {cfg.gripper_action}")
        if cfg.base and self._twist_pub.get_subscription_count() == 0:
            missing.append(f"no subscriber on {cfg.resolved_base_topic}")
        return missing

    # ----------------------------------------------------------------- state from topics
    def _on_joint_state(self, msg: JointState) -> None:
        t_ns = time.monotonic_ns()  # stamped on arrival, before any processing
        try:
            index = {name: i for i, name in enumerate(msg.name)}
            positions = tuple(float(msg.position[index[j]]) for j in UR3_JOINTS)
        except (KeyError, IndexError):
            return  # a joint_states message of another robot (e.g. the gripper's): not ours
        with self._lock:
            self._joint_positions = positions
            self._joint_state_t_ns = t_ns

    def _on_program_running(self, msg: Bool) -> None:
        with self._lock:
            was = self._program_running
            self._program_running = bool(msg.data)
        if was and not msg.data:
            # The driver ignores commands now; forget the motion so it cannot resume on play.
            with self._lock:
                self._arm_motion_end_ns = 0

    @property
    def joint_positions(self) -> tuple[float, ...] | None:
        with self._lock:
            return self._joint_positions

    @property
    def program_running(self) -> bool | None:
        with self._lock:
            return self._program_running

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    # ----------------------------------------------------------------- commands
    def publish(self, command: Command) -> CommandOutcome:
        """Send one command to its robot, inside every limit. Any thread; never blocks long.

        Returns what was done; a refusal (limit, robot not ready, sensor down) is an outcome,
        not an exception, so the decision stream goes on. TypeError for a non-command.
        """
        with self._command_lock:
            return self._publish(command)

    def _publish(self, command: Command) -> CommandOutcome:
        now = time.monotonic_ns()
        with self._lock:
            self._last_decision_ns = now
        try:
            if isinstance(command, Stop):
                self.stop("Stop command")
                outcome = CommandOutcome(command, "sent", "all robots stopped", now)
            elif isinstance(command, BaseVelocity):
                outcome = self._base(command, now)
            elif isinstance(command, JointJog | JointTarget):
                outcome = self._arm(command, now)
            elif isinstance(command, GripperCommand):
                outcome = self._gripper(command, now)
            elif isinstance(command, CartesianStep):
                outcome = CommandOutcome(
                    command,
                    "refused",
                    "CartesianStep must be resolved to a JointTarget by edge.kinematics",
                    now,
                )
            else:
                raise TypeError(f"{command!r} is not an edge.commands command")
        except SafetyError as exc:
            outcome = CommandOutcome(command, "refused", str(exc), now)
        with self._lock:
            self._counts["commands"] += 1
            if outcome.status != "sent":
                self._counts[outcome.status] += 1
        return outcome

    def _motion_allowed(self) -> None:
        if self._sensor_link != SENSOR_OK:
            raise SafetyError(f"motion refused: sensor link is {self._sensor_link}")

    def _base(self, command: BaseVelocity, now: int) -> CommandOutcome:
        if not self.config.base:
            raise SafetyError("no base configured (ros.base = false)")
        lim = self.config.base_limits
        if not (math.isfinite(command.v) and math.isfinite(command.w)):
            raise SafetyError(f"base velocity {command} refused: not finite")
        with self._lock:
            self._motion_allowed()
            v = min(max(command.v, -lim.max_linear), lim.max_linear)
            w = min(max(command.w, -lim.max_angular), lim.max_angular)
            self._base_target = (v, w)
            self._base_deadline_ns = now + int(self.config.motion_timeout_s * 1e9)
            sent = self._limiter.step(v, w, now / 1e9)
        self._send_twist(*sent)
        if (v, w) != (command.v, command.w):
            return CommandOutcome(command, "clamped", f"clamped to v={v:.3f} w={w:.3f}", now)
        return CommandOutcome(command, "sent", f"ramping, now v={sent[0]:.3f} w={sent[1]:.3f}", now)

    def _arm(self, command: JointJog | JointTarget, now: int) -> CommandOutcome:
        cfg = self.config
        if not cfg.arm:
            raise SafetyError("no arm configured (ros.arm = false)")
        with self._lock:
            self._motion_allowed()
            if cfg.require_program_running and not self._program_running:
                raise SafetyError(
                    "arm motion refused: robot program not running "
                    f"({cfg.program_running_topic} is {self._program_running}); press play on "
                    "the teach pendant"
                )
            current = self._joint_positions
            age_s = (now - self._joint_state_t_ns) / 1e9
            if current is None or age_s > cfg.joint_state_max_age_s:
                raise SafetyError(
                    f"arm motion refused: no {cfg.joint_states_topic} for {age_s:.2f} s "
                    f"(limit {cfg.joint_state_max_age_s} s); is the UR driver running?"
                )
        if isinstance(command, JointJog):
            target = jog_target(current, command.joint, command.delta_rad)
        else:
            target = tuple(command.positions)
        motion = plan_motion(current, target, cfg.arm_limits)
        self._send_trajectory(motion)
        with self._lock:
            self._arm_motion_end_ns = now + int(motion.duration_s * 1e9)
        detail = f"{motion.duration_s:.3f} s to {[round(p, 4) for p in motion.positions]}"
        if motion.clamped:
            return CommandOutcome(command, "clamped", "; ".join(motion.notes) + "; " + detail, now)
        return CommandOutcome(command, "sent", detail, now)

    def _gripper(self, command: GripperCommand, now: int) -> CommandOutcome:
        cfg = self.config
        if not cfg.gripper:
            raise SafetyError("no gripper configured (ros.gripper = false)")
        position = gripper_position(command.position, cfg.gripper_limits)
        effort = gripper_effort(command.max_effort, cfg.gripper_limits)
        if not self._gripper_client.server_is_ready():
            raise SafetyError(f"gripper refused: no action server on {cfg.gripper_action}")
        with self._lock:
            self._gripper_pending = (position, effort)
        self._gripper_wake.trigger()
        clamped = not (0.0 <= command.position <= 1.0) or effort != command.max_effort
        return CommandOutcome(
            command,
            "clamped" if clamped else "sent",
            f"goal position {position:.4f} rad, max_effort {effort:.1f}",
            now,
        )

    def _on_gripper_wake(self) -> None:
        with self._lock:
            pending, self._gripper_pending = self._gripper_pending, None
        if pending is None:
            return
        position, effort = pending
        goal = self._gripper_action_type.Goal()
        if self.config.gripper_interface == "gripper_command":
            goal.command.position = position
            goal.command.max_effort = effort
        else:
            goal.command = JointState(
                name=[self.config.gripper_joint_name], position=[position], effort=[effort]
            )
        record: dict[str, Any] = {
            "goal": position,
            "accepted": None,
            "result": None,
            "t_sent_ns": time.monotonic_ns(),
        }
        future = self._gripper_client.send_goal_async(goal)
        # Each goal's callbacks fill in its own record, so a late answer to a preempted goal
        # never overwrites the newer goal's.
        future.add_done_callback(lambda f: self._on_gripper_goal_response(f, record))
        with self._lock:
            self._counts["gripper_goals"] += 1
            self._gripper_last = record

    def _on_gripper_goal_response(self, future: Any, record: dict[str, Any]) -> None:
        handle = future.result()
        with self._lock:
            record["accepted"] = bool(handle.accepted)
            record["t_accepted_ns"] = time.monotonic_ns()
        if handle.accepted:
            handle.get_result_async().add_done_callback(
                lambda f: self._on_gripper_result(f, record)
            )

    def _on_gripper_result(self, future: Any, record: dict[str, Any]) -> None:
        result = future.result().result
        if self.config.gripper_interface == "gripper_command":
            position = float(result.position)
        else:
            position = float(result.state.position[0]) if result.state.position else math.nan
        with self._lock:
            record["result"] = {
                "reached_goal": bool(result.reached_goal),
                "stalled": bool(result.stalled),
                "position": position,
            }
            record["t_result_ns"] = time.monotonic_ns()

    def gripper_status(self) -> dict[str, Any]:
        """The last gripper goal: position asked, accepted, result (None until known)."""
        with self._lock:
            return dict(self._gripper_last)

    # ----------------------------------------------------------------- stopping
    def set_sensor_link(self, state: str) -> None:
        """Tell the node the sensor's state (the Myo driver's ``state``); any thread.

        Anything but ``streaming`` stops the robots at once and refuses motion until the link
        streams again.
        """
        with self._lock:
            changed = state != self._sensor_link
            self._sensor_link = state
        if changed and state != SENSOR_OK:
            self.stop(f"sensor link {state}")

    def heartbeat(self) -> None:
        """Note that the decision layer produced a valid decision now (any thread)."""
        now = time.monotonic_ns()
        with self._lock:
            self._last_decision_ns = now

    def stop(self, reason: str, *, wait_s: float = 0.0) -> None:
        """Stop every robot now: zero twist, hold the arm where it is; the gripper is left.

        Any thread. With ``wait_s`` > 0, blocks up to that long until the robots' subscribers
        acknowledged the stop (reliable QoS).
        """
        self._stop(reason, base=True, arm=True, wait_s=wait_s)

    def _stop(self, reason: str, *, base: bool, arm: bool, wait_s: float = 0.0) -> None:
        with self._command_lock:
            send_base, send_arm = self._stop_locked(reason, base=base, arm=arm)
        if wait_s > 0.0:
            timeout = Duration(nanoseconds=int(wait_s * 1e9))
            if send_base:
                self._twist_pub.wait_for_all_acked(timeout)
            if send_arm:
                self._traj_pub.wait_for_all_acked(timeout)
        for listener in list(self.stop_listeners):
            listener(reason)

    def _stop_locked(self, reason: str, *, base: bool, arm: bool) -> tuple[bool, bool]:
        now = time.monotonic_ns()
        with self._lock:
            if base:
                self._base_target = None
                self._base_deadline_ns = 0
                self._limiter.reset(now / 1e9)
            if arm:
                self._arm_motion_end_ns = 0
            self._counts["stops"] += 1
            self._last_stop_reason = reason
            current = self._joint_positions
            running = self._program_running
        send_base = base and self.config.base
        # No trajectory while the program is not running ("none while false"): the driver
        # ignores it anyway. A hold needs positions, so none before the first /joint_states.
        send_arm = (
            arm
            and self.config.arm
            and current is not None
            and (bool(running) or not self.config.require_program_running)
        )
        if send_base:
            self._send_twist(0.0, 0.0)
        if send_arm:
            assert current is not None
            self._send_hold(current)
        return send_base, send_arm

    def _on_watchdog(self) -> None:
        with self._command_lock:
            self._watchdog_locked()

    def _watchdog_locked(self) -> None:
        now = time.monotonic_ns()
        with self._lock:
            base_expired = self._base_target is not None and now >= self._base_deadline_ns
            # An arm motion runs to its end while decisions keep coming (a rest decision is
            # one); when the decision stream stops, the arm holds where it is.
            arm_expired = (
                now < self._arm_motion_end_ns
                and now - self._last_decision_ns >= self.config.motion_timeout_s * 1e9
            )
        if base_expired or arm_expired:
            with self._lock:
                self._counts["watchdog_stops"] += 1
            self._stop(
                f"no command within {self.config.motion_timeout_s * 1000:.0f} ms",
                base=base_expired,
                arm=arm_expired,
            )

    def _on_base_timer(self) -> None:
        with self._command_lock:
            now = time.monotonic_ns()
            with self._lock:
                target = self._base_target
                if target is None or now >= self._base_deadline_ns:
                    return
                sent = self._limiter.step(target[0], target[1], now / 1e9)
            self._send_twist(*sent)

    # ----------------------------------------------------------------- messages
    def _send_twist(self, v: float, w: float) -> None:
        if self.config.base_twist == "stamped":
            msg = TwistStamped()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.twist.linear.x = float(v)
            msg.twist.angular.z = float(w)
        else:
            msg = Twist()
            msg.linear.x = float(v)
            msg.angular.z = float(w)
        self._twist_pub.publish(msg)
        with self._lock:
            self._counts["twists"] += 1

    def _send_trajectory(self, motion: JointMotion) -> None:
        msg = JointTrajectory()
        # Header stamp zero: the controller starts the trajectory on receipt.
        msg.joint_names = list(UR3_JOINTS)
        point = JointTrajectoryPoint()
        point.positions = [float(p) for p in motion.positions]
        point.velocities = [0.0] * len(UR3_JOINTS)
        point.time_from_start = _duration_msg(motion.duration_s)
        msg.points = [point]
        self._traj_pub.publish(msg)
        with self._lock:
            self._counts["trajectories"] += 1

    def _send_hold(self, current: tuple[float, ...]) -> None:
        # The stop the UR driver documents: one point at the current positions, zero velocity,
        # a short time_from_start (an empty trajectory's hold behaviour varied by release).
        self._send_trajectory(JointMotion(current, self.config.arm_limits.hold_duration_s))

    # ----------------------------------------------------------------- events, diagnostics
    def report_decision(
        self,
        *,
        gesture: str | None,
        confidence: float | None,
        command: Command | None,
        outcome: CommandOutcome | None = None,
        t_ns: int | None = None,
        latency_ms: Mapping[str, float] | None = None,
    ) -> None:
        """Publish one gesture event (std_msgs/String, JSON). Any thread; does not block.

        Call it for every decision, rest and rejected ones included: it is the watchdog's
        heartbeat (``publish`` is one too). Does not send the command: call ``publish``.
        """
        self.heartbeat()
        event = {
            "t_ns": time.monotonic_ns() if t_ns is None else t_ns,
            "gesture": gesture,
            "confidence": None if confidence is None else round(float(confidence), 4),
            "command": command_to_dict(command),
            "status": None if outcome is None else outcome.status,
            "detail": None if outcome is None else outcome.detail,
            "latency_ms": dict(latency_ms or {}),
        }
        self._events_pub.publish(String(data=json.dumps(event)))

    def publish_diagnostics(
        self,
        *,
        sensor_link: str,
        drops: Mapping[str, int],
        latency_ms: Mapping[str, float],
        model: str,
        extra: Mapping[str, object] | None = None,
        sensor: Mapping[str, object] | None = None,
    ) -> None:
        """Publish a DiagnosticArray: sensor link, pipeline drops and latency, model, robots.

        ``sensor`` adds the armband's counters (lost notifications, reconnects, ...) to the
        sensor status. Any thread; does not block.
        """
        ok, warn, error = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR

        def status(name: str, level: bytes, message: str, values: Mapping[str, object]) -> Any:
            return DiagnosticStatus(
                level=level,
                name=f"gesture_edge: {name}",
                hardware_id=self.config.node_name,
                message=message,
                values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
            )

        link_level = ok if sensor_link == SENSOR_OK else (
            error if sensor_link == "disconnected" else warn
        )
        with self._lock:
            counts = dict(self._counts)
            robots = {
                "program_running": self._program_running,
                "joint_state_age_ms": round((time.monotonic_ns() - self._joint_state_t_ns) / 1e6)
                if self._joint_state_t_ns
                else None,
                "last_stop": self._last_stop_reason,
            }
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status = [
            status("sensor", link_level, sensor_link, {"state": sensor_link, **(sensor or {})}),
            status("pipeline", warn if any(drops.values()) else ok, "drops and latency",
                   {**{f"drops.{k}": v for k, v in drops.items()},
                    **{f"latency_ms.{k}": v for k, v in latency_ms.items()}}),
            status("model", ok, model, {"model": model, **(extra or {})}),
            status("robots", ok, "commands", {**counts, **robots}),
        ]
        self._diag_pub.publish(msg)

    # ----------------------------------------------------------------- signals
    def install_signal_handlers(self) -> None:
        """On SIGINT/SIGTERM: stop the robots (waiting up to 0.3 s for the acks), then exit.

        Must be called from the main thread. SIGINT then raises KeyboardInterrupt, SIGTERM
        SystemExit(143), unless a previous Python handler was installed, which is then called.
        """
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.signal(signum, self._on_signal)

    def uninstall_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for signum, previous in self._previous_handlers.items():
            signal.signal(signum, previous)
        self._previous_handlers.clear()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self._node is not None and self._context is not None and self._context.ok():
            self.stop(f"signal {name}", wait_s=0.3)
        previous = self._previous_handlers.get(signum)
        if callable(previous) and previous is not signal.default_int_handler:
            previous(signum, frame)
            return
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)
