"""The thin rclpy node: typed commands in, the robots' own ROS 2 interfaces out.

``EdgeRosNode`` turns ``edge.commands`` records into

- UR3: ``trajectory_msgs/JointTrajectory`` (all six joints, one point, from the latest
  ``/joint_states``, inside the limits of ``drivers.ros.limits``), never while
  ``robot_program_running`` is false;
- Robotiq: goals of ``control_msgs/action/GripperCommand`` or ``ParallelGripperCommand``;
- diff-drive base: ``geometry_msgs/TwistStamped`` or ``Twist``, clamped and ramped, re-sent at a
  fixed rate while the command is fresh;
- gesture events (``std_msgs/String`` JSON) and ``diagnostic_msgs/DiagnosticArray``.

Safety: every decision about what may be sent is ``drivers.ros.supervisor.MotionSupervisor``'s
(pure, tested without rclpy); this node feeds it the robots' topics and the sensor's state and
publishes the ``Actions`` it returns. A base velocity is a dead-man command, valid for
``motion_timeout_s`` after the command that asked for it (a held gesture repeats it); an arm
motion runs to its end only while valid decisions keep arriving (``publish``,
``report_decision`` and ``heartbeat`` all count, a rest decision too). A watchdog timer stops
the robots (zero twist; a trajectory holding the current positions) when that time passes, at
once when the sensor's state is anything but ``SensorState.STREAMING``, on ``Stop``, on
SIGINT/SIGTERM (``install_signal_handlers``) and on ``close``.

Threads: one executor spins in its own thread, ``ros-executor``: rclpy's EventsExecutor by
default (``RosNodeConfig.executor``), which queues callbacks from C++ instead of rebuilding a
wait set in Python on every wake-up. Nothing wakes it while the robots stand still: /joint_states
is taken on demand from a reader that keeps the newest sample (``joint_states_read``), and the
watchdog and base timers run only while a motion can expire (docs/ros.md has the measured CPU).
``publish`` and the other public methods may be called from any plain Python thread.
Recognition never lives here.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping
from types import FrameType
from typing import Any

import rclpy
from builtin_interfaces.msg import Duration as DurationMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_services_default
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from drivers.ros import qos
from drivers.ros.config import BaseTwist, GripperInterface, RosNodeConfig
from drivers.ros.limits import JointMotion
from drivers.ros.supervisor import Actions, CommandOutcome, MotionSupervisor, Status
from edge.commands import UR3_JOINTS, Command, GripperCommand, command_to_dict
from edge.cputime import ThreadCpuMeter
from edge.errors import DeviceError, DeviceTimeoutError
from edge.sensor import SensorState

__all__ = [
    "BaseTwist",
    "CommandOutcome",
    "EdgeRosNode",
    "GripperInterface",
    "RosNodeConfig",
    "Status",
]


def _never_called(msg: JointState) -> None:
    """The on-demand /joint_states subscription's callback: no executor spins its node."""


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
        # What may be sent and when to stop: the pure policy; this class only carries it.
        self.supervisor = MotionSupervisor(self.config)
        self._lock = threading.Lock()  # the send counters and the gripper's goal records
        # Serialises every decide-and-send (commands, stops, watchdog, base timer) so a stop can
        # never be overtaken by a motion command decided before it. Taken before _lock.
        self._command_lock = threading.RLock()
        self._node: Node | None = None
        self._executor: Executor | None = None
        # On-demand /joint_states: a subscription on a node no executor spins (see start).
        self._state_node: Node | None = None
        self._joint_sub: Subscription | None = None
        self._take_lock = threading.Lock()
        self._cpu_meter: ThreadCpuMeter | None = None
        self._thread: threading.Thread | None = None
        self._spinning = threading.Event()
        self._closing = False
        self._gripper_pending: tuple[float, float] | None = None
        self._gripper_last: dict[str, Any] = {}
        # What went out (the supervisor counts what was decided).
        self._counts = dict.fromkeys(
            ("trajectories", "twists", "gripper_goals", "callback_errors"), 0
        )
        self._previous_handlers: dict[int, Any] = {}
        self.stop_listeners: list[Callable[[str], None]] = []
        # Called with (topic, message, QoS profile) after every message this node sends (a
        # recorder): from the publishing thread, so a listener must only queue, never block
        # or raise.
        self.publish_listeners: list[Callable[[str, Any, Any], None]] = []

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
            if cfg.joint_states_read == "callback":
                node.create_subscription(
                    JointState, cfg.joint_states_topic, self._on_joint_state, qos.SENSOR_DATA
                )
            else:
                # Its reader keeps the newest samples (qos.LATEST_STATE) and nothing runs per
                # message: no executor sees this node; _refresh_joint_state takes the samples.
                self._state_node = Node(f"{cfg.node_name}_joint_states",
                                        namespace=cfg.namespace, context=self._context)
                self._joint_sub = self._state_node.create_subscription(
                    JointState, cfg.joint_states_topic, _never_called, qos.LATEST_STATE
                )
            node.create_subscription(
                Bool, cfg.program_running_topic, self._on_program_running, qos.ROBOT_STATUS_LATCHED
            )
        if cfg.base:
            twist_type = TwistStamped if cfg.base_twist == "stamped" else Twist
            self._twist_pub = node.create_publisher(
                twist_type, cfg.resolved_base_topic, qos.COMMANDS
            )
            self._base_timer = node.create_timer(1.0 / cfg.base_rate_hz, self._on_base_timer)
            self._base_timer.cancel()  # runs only while a base velocity is in force
        if cfg.gripper:
            if cfg.gripper_interface == "gripper_command":
                from control_msgs.action import GripperCommand as GripperAction
            else:
                from control_msgs.action import ParallelGripperCommand as GripperAction
            self._gripper_action_type = GripperAction
            self._gripper_client = ActionClient(node, GripperAction, cfg.gripper_action)
            self._gripper_goal_topic = node.resolve_topic_name(f"{cfg.gripper_action}/goal")
        self._events_pub = node.create_publisher(String, cfg.events_topic, qos.EVENTS)
        self._diag_pub = node.create_publisher(DiagnosticArray, cfg.diagnostics_topic, qos.EVENTS)
        self._watchdog_timer = node.create_timer(cfg.watchdog_period_s, self._on_watchdog)
        self._watchdog_timer.cancel()  # runs only while something can expire
        # Per-thread CPU for the diagnostics, where the kernel has /proc (Linux: every device).
        self._cpu_meter = ThreadCpuMeter() if os.path.isdir("/proc/self/task") else None
        if cfg.executor == "events":
            from rclpy.experimental import EventsExecutor

            self._executor = EventsExecutor(context=self._context)
        else:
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
                # Nothing polls: close() wakes the executor, so the timeout only bounds how
                # long a lost wake-up could delay the exit.
                self._executor.spin_once(timeout_sec=0.5)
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
        if self._executor is not None and self._context is not None and self._context.ok():
            self._executor.wake()  # out of spin_once now, not at its timeout
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._node = None
        if self._state_node is not None:
            self._state_node.destroy_node()
            self._state_node = None
            self._joint_sub = None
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
        if cfg.arm and self.joint_positions is None:
            missing.append(f"no {cfg.joint_states_topic}")
        if cfg.arm and self.program_running is None:
            missing.append(f"no {cfg.program_running_topic}")
        if cfg.gripper and not self._gripper_client.server_is_ready():
            missing.append(f"no action server {cfg.gripper_action}")
        if cfg.base and self._twist_pub.get_subscription_count() == 0:
            missing.append(f"no subscriber on {cfg.resolved_base_topic}")
        return missing

    # ----------------------------------------------------------------- state from topics
    def _on_joint_state(self, msg: JointState) -> None:
        t_ns = time.monotonic_ns()  # stamped on arrival, before any processing
        self.supervisor.joint_state(msg.name, msg.position, t_ns)

    def _refresh_joint_state(self) -> None:
        """Hand the on-demand /joint_states samples that came since the last read to the supervisor.

        Takes what the reader holds, oldest first (at most ``qos.LATEST_STATE.depth``, about
        0.1-0.3 ms each); the supervisor keeps the newest of the UR3's. Never blocks.
        """
        sub = self._joint_sub
        if sub is None:
            return
        # Held until the supervisor has the samples: two threads reading at once must not hand
        # it an older sample after a newer one.
        with self._take_lock:
            while (taken := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                msg, info = taken
                # The reader stamped the arrival with the system clock; the supervisor's clock
                # is monotonic, so carry the age over. A wall-clock step while the sample
                # waited shifts the age by the step (clamped at zero).
                age_ns = max(0, time.time_ns() - int(info["received_timestamp"]))
                self.supervisor.joint_state(msg.name, msg.position,
                                            time.monotonic_ns() - age_ns)

    def _on_program_running(self, msg: Bool) -> None:
        self.supervisor.program_running(bool(msg.data))

    @property
    def joint_positions(self) -> tuple[float, ...] | None:
        """The newest UR3 joint positions (any age); None before the first /joint_states."""
        self._refresh_joint_state()
        return self.supervisor.joint_positions

    @property
    def program_running(self) -> bool | None:
        return self.supervisor.is_program_running

    def counts(self) -> dict[str, int]:
        """What was decided (commands, refused, clamped, stops, watchdog_stops) and sent."""
        with self._lock:
            sent = dict(self._counts)
        return {**self.supervisor.counts(), **sent}

    # ----------------------------------------------------------------- commands
    def publish(self, command: Command) -> CommandOutcome:
        """Send one command to its robot, inside every limit. Any thread; never blocks long.

        Returns what was done; a refusal (limit, robot not ready, sensor down) is an outcome,
        not an exception, so the decision stream goes on. TypeError for a non-command.
        """
        ready = (
            self.config.gripper
            and isinstance(command, GripperCommand)
            and self._gripper_client.server_is_ready()
        )
        with self._command_lock:
            self._refresh_joint_state()
            outcome, actions = self.supervisor.command(command, gripper_ready=ready)
            self._send(actions)
            self._wake_timers()
        self._after_stop(actions)
        return outcome

    def _wake_timers(self) -> None:
        """Start the watchdog and the base timer if a motion needs them (_command_lock held).

        They sleep otherwise: nothing wakes the executor while the robots stand still.
        """
        if self._watchdog_timer.is_canceled() and self.supervisor.needs_watchdog():
            self._watchdog_timer.reset()
        if (self.config.base and self._base_timer.is_canceled()
                and self.supervisor.base_in_force()):
            self._base_timer.reset()

    def _send(self, actions: Actions) -> None:
        """Send what the supervisor decided (called with _command_lock held)."""
        if actions.twist is not None:
            self._send_twist(*actions.twist)
        if actions.trajectory is not None:
            self._send_trajectory(actions.trajectory)
        if actions.gripper_goal is not None:
            with self._lock:
                self._gripper_pending = actions.gripper_goal
            # Goals are sent from the executor thread: ActionClient.send_goal_async records
            # its pending request only after sending it, racing a fast reply from another thread.
            # A task, not a guard condition: the EventsExecutor has no guard conditions.
            assert self._executor is not None
            self._executor.create_task(self._on_gripper_wake)

    def _published(self, topic: str, msg: Any, qos_profile: Any) -> None:
        for listener in self.publish_listeners:
            listener(topic, msg, qos_profile)

    def _after_stop(self, actions: Actions, wait_s: float = 0.0) -> None:
        """For a stop: wait up to ``wait_s`` for the robots' acks, then tell the listeners."""
        if actions.stop_reason is None:
            return
        if wait_s > 0.0:
            timeout = Duration(nanoseconds=int(wait_s * 1e9))
            if actions.twist is not None:
                self._twist_pub.wait_for_all_acked(timeout)
            if actions.trajectory is not None:
                self._traj_pub.wait_for_all_acked(timeout)
        for listener in list(self.stop_listeners):
            listener(actions.stop_reason)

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
        # An action goal is no topic; a recording keeps it under the action's name.
        self._published(self._gripper_goal_topic, goal, qos_profile_services_default)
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
    def set_sensor_link(self, state: SensorState | str) -> None:
        """Tell the node the sensor's state (``edge.sensor.SensorState``); any thread.

        Anything but ``SensorState.STREAMING`` stops the robots at once and refuses motion
        until the sensor streams again.
        """
        self._carry_out(lambda: self.supervisor.set_sensor_link(state))

    def heartbeat(self) -> None:
        """Note that the decision layer produced a valid decision now (any thread)."""
        self.supervisor.heartbeat()

    def stop(self, reason: str, *, wait_s: float = 0.0) -> None:
        """Stop every robot now: zero twist, hold the arm where it is; the gripper is left.

        Any thread. With ``wait_s`` > 0, blocks up to that long until the robots' subscribers
        acknowledged the stop (reliable QoS).
        """
        self._carry_out(lambda: self.supervisor.stop(reason), wait_s)

    def _carry_out(self, decide: Callable[[], Actions], wait_s: float = 0.0) -> None:
        with self._command_lock:
            self._refresh_joint_state()  # a hold holds where the arm is now
            actions = decide()
            self._send(actions)
        self._after_stop(actions, wait_s)

    def _on_watchdog(self) -> None:
        with self._command_lock:
            self._carry_out(self.supervisor.watchdog)
            if not self.supervisor.needs_watchdog():
                self._watchdog_timer.cancel()

    def _on_base_timer(self) -> None:
        with self._command_lock:
            self._carry_out(self.supervisor.base_tick)
            if not self.supervisor.base_in_force():
                self._base_timer.cancel()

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
        self._published(self._twist_pub.topic_name, msg, qos.COMMANDS)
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
        self._published(self._traj_pub.topic_name, msg, qos.COMMANDS)
        with self._lock:
            self._counts["trajectories"] += 1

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
        self._publish_event(String(data=json.dumps(event)))

    def report_event(self, record: Mapping[str, Any]) -> None:
        """Publish any other event record (e.g. a sentence, ``type`` "sentence") as JSON on
        the events topic. Any thread; does not block. Not a heartbeat: only decisions are."""
        self._publish_event(String(data=json.dumps(dict(record))))

    def _publish_event(self, msg: String) -> None:
        self._events_pub.publish(msg)
        self._published(self._events_pub.topic_name, msg, qos.EVENTS)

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
        sensor status. The pipeline status also carries this process's CPU since the previous
        call, from /proc: ``cpu.process_percent`` and ``cpu.<thread name>`` (percent of one
        core, Python thread names). Any thread; does not block (reads one /proc file a thread).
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

        link_level = ok if sensor_link == SensorState.STREAMING else (
            error if sensor_link == SensorState.DISCONNECTED else warn
        )
        counts = self.counts()
        self._refresh_joint_state()
        age_s = self.supervisor.joint_state_age_s()
        robots = {
            "program_running": self.program_running,
            "joint_state_age_ms": None if age_s is None else round(age_s * 1000),
            "last_stop": self.supervisor.last_stop_reason,
        }
        report = self._cpu_meter.sample() if self._cpu_meter is not None else None
        cpu = {} if report is None else {
            "cpu.process_percent": round(report.total_percent, 1),
            **{f"cpu.{name}": pct for name, pct in report.by_name().items() if pct > 0},
        }
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status = [
            status("sensor", link_level, sensor_link, {"state": sensor_link, **(sensor or {})}),
            status("pipeline", warn if any(drops.values()) else ok, "drops, latency, CPU",
                   {**{f"drops.{k}": v for k, v in drops.items()},
                    **{f"latency_ms.{k}": v for k, v in latency_ms.items()}, **cpu}),
            status("model", ok, model, {"model": model, **(extra or {})}),
            status("robots", ok, "commands", {**counts, **robots}),
        ]
        self._diag_pub.publish(msg)
        self._published(self._diag_pub.topic_name, msg, qos.EVENTS)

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
