"""``MotionSupervisor``: what may be sent to the robots, and when to stop them. No rclpy here.

The policy half of the ROS node, as a plain class with an injectable clock: command dispatch
(arm, gripper, base, ``Stop``), clamping to ``drivers.ros.limits``, refusals, the stop, the
dead-man on base velocities, the watchdog on arm motions and the sensor-link interlock. It
returns what to send as ``Actions``; ``drivers.ros.node.EdgeRosNode`` turns those into messages
and owns every ROS type, so this class is tested in microseconds on any machine.

It lives in ``drivers/ros`` rather than ``edge/`` because it applies the robots' own limits and
vocabulary (``drivers.ros.limits``: the UR3's joint table, the Robotiq's knuckle range, the
base's ramp), which is driver knowledge, and ``edge/`` may not import drivers.

Rules (the node's docstring and docs/ros.md say the same):

- A base velocity is a dead-man command, valid for ``motion_timeout_s`` after the command that
  asked for it; ``watchdog`` stops the base when that passes.
- An arm motion runs to its end only while valid decisions keep arriving (``command``,
  ``heartbeat``; a rest decision is one); ``watchdog`` holds the arm when they stop.
- Any sensor state but ``SensorState.STREAMING`` stops the robots at once and refuses motion
  until the sensor streams again.
- A stop zeroes the base (never ramped) and holds the arm where it is; the gripper is left.

Thread-safe: one lock guards the state; no call blocks or sends anything.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from drivers.ros.config import RosNodeConfig
from drivers.ros.limits import (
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
from edge.errors import SafetyError
from edge.sensor import SensorState

Status = Literal["sent", "clamped", "refused"]


@dataclass(frozen=True)
class CommandOutcome:
    """What was done with one command: sent as asked, sent clamped, or refused (and why)."""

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


@dataclass(frozen=True)
class Actions:
    """What to send now, in this order: a twist, a trajectory, a gripper goal.

    ``stop_reason`` is set when the actions are a stop: the node then tells its stop listeners
    (and may wait for the robots to acknowledge). Empty ``Actions()`` sends nothing.
    """

    twist: tuple[float, float] | None = None  # (v m/s, w rad/s), already clamped and ramped
    trajectory: JointMotion | None = None  # all six UR3 joints, inside the arm limits
    gripper_goal: tuple[float, float] | None = None  # (knuckle rad, max_effort)
    stop_reason: str | None = None


NOTHING = Actions()

COUNT_KEYS = ("commands", "refused", "clamped", "stops", "watchdog_stops")


class MotionSupervisor:
    """Decides every command, stop and watchdog expiry against the node's config.

    ``MotionSupervisor(config, clock=time.monotonic_ns)``: ``clock`` gives monotonic
    nanoseconds; tests pass a fake one. Robot state comes in through ``joint_state`` and
    ``program_running``, the sensor's through ``set_sensor_link``; ``command``, ``stop``,
    ``set_sensor_link``, ``watchdog`` and ``base_tick`` return the ``Actions`` to send.
    """

    def __init__(
        self, config: RosNodeConfig, clock: Callable[[], int] = time.monotonic_ns
    ) -> None:
        self.config = config
        self.clock = clock
        self._lock = threading.Lock()
        self._joint_positions: tuple[float, ...] | None = None
        self._joint_state_t_ns = 0
        self._program_running: bool | None = None
        self._sensor_link: SensorState | str = SensorState.STREAMING
        self._base_target: tuple[float, float] | None = None
        self._base_deadline_ns = 0
        self._limiter = TwistLimiter(config.base_limits)
        self._arm_motion_end_ns = 0  # when the running trajectory reaches its point
        self._last_decision_ns = 0  # the decision stream's heartbeat (watchdog)
        self._counts = dict.fromkeys(COUNT_KEYS, 0)
        self._last_stop_reason = ""

    # ----------------------------------------------------------------- robot state
    def joint_state(
        self, names: Sequence[str], positions: Sequence[float], t_ns: int | None = None
    ) -> bool:
        """Take a joint_states sample stamped ``t_ns`` (default: now); False if not the UR3's.

        A message of another robot (the gripper's knuckle alone, say) lacks the UR3 joints and
        is ignored.
        """
        t = self.clock() if t_ns is None else t_ns
        try:
            index = {name: i for i, name in enumerate(names)}
            current = tuple(float(positions[index[j]]) for j in UR3_JOINTS)
        except (KeyError, IndexError):
            return False
        with self._lock:
            self._joint_positions = current
            self._joint_state_t_ns = t
        return True

    def program_running(self, running: bool) -> None:
        """The UR driver's robot_program_running. Falling to false forgets the arm motion."""
        with self._lock:
            was = self._program_running
            self._program_running = bool(running)
            if was and not running:
                # The driver ignores commands now; forget the motion so it cannot resume on play.
                self._arm_motion_end_ns = 0

    @property
    def joint_positions(self) -> tuple[float, ...] | None:
        with self._lock:
            return self._joint_positions

    @property
    def is_program_running(self) -> bool | None:
        with self._lock:
            return self._program_running

    def joint_state_age_s(self) -> float | None:
        """Seconds since the last UR3 joint_states sample; None before the first."""
        with self._lock:
            if self._joint_positions is None:
                return None
            return (self.clock() - self._joint_state_t_ns) / 1e9

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def last_stop_reason(self) -> str:
        with self._lock:
            return self._last_stop_reason

    def needs_watchdog(self) -> bool:
        """Whether anything can expire: a base velocity in force or an arm motion running.

        While False the watchdog has nothing to do, and the node lets its timer sleep.
        """
        with self._lock:
            return self._base_target is not None or self.clock() < self._arm_motion_end_ns

    def base_in_force(self) -> bool:
        """Whether a base velocity is being re-sent (the node's base timer runs only then)."""
        with self._lock:
            return self._base_target is not None and self.clock() < self._base_deadline_ns

    # ----------------------------------------------------------------- commands
    def heartbeat(self) -> None:
        """The decision layer produced a valid decision now (it keeps an arm motion alive)."""
        now = self.clock()
        with self._lock:
            self._last_decision_ns = now

    def command(
        self, command: Command, *, gripper_ready: bool = False
    ) -> tuple[CommandOutcome, Actions]:
        """Decide one command: the outcome (sent, clamped or refused, and why) and what to send.

        ``gripper_ready`` says whether the gripper's action server answers. A refusal is an
        outcome, not an exception; TypeError for something that is not a command.
        """
        now = self.clock()
        with self._lock:
            self._last_decision_ns = now
            try:
                if isinstance(command, Stop):
                    actions = self._stop_locked("Stop command", base=True, arm=True, now=now)
                    outcome = CommandOutcome(command, "sent", "all robots stopped", now)
                elif isinstance(command, BaseVelocity):
                    outcome, actions = self._base(command, now)
                elif isinstance(command, JointJog | JointTarget):
                    outcome, actions = self._arm(command, now)
                elif isinstance(command, GripperCommand):
                    outcome, actions = self._gripper(command, now, gripper_ready)
                elif isinstance(command, CartesianStep):
                    outcome, actions = CommandOutcome(
                        command,
                        "refused",
                        "CartesianStep must be resolved to a JointTarget by edge.kinematics",
                        now,
                    ), NOTHING
                else:
                    raise TypeError(f"{command!r} is not an edge.commands command")
            except SafetyError as exc:
                outcome, actions = CommandOutcome(command, "refused", str(exc), now), NOTHING
            self._counts["commands"] += 1
            if outcome.status != "sent":
                self._counts[outcome.status] += 1
        return outcome, actions

    def _motion_allowed(self) -> None:
        if self._sensor_link != SensorState.STREAMING:
            raise SafetyError(f"motion refused: sensor link is {self._sensor_link}")

    def _base(self, command: BaseVelocity, now: int) -> tuple[CommandOutcome, Actions]:
        if not self.config.base:
            raise SafetyError("no base configured (ros.base = false)")
        lim = self.config.base_limits
        if not (math.isfinite(command.v) and math.isfinite(command.w)):
            raise SafetyError(f"base velocity {command} refused: not finite")
        self._motion_allowed()
        v = min(max(command.v, -lim.max_linear), lim.max_linear)
        w = min(max(command.w, -lim.max_angular), lim.max_angular)
        self._base_target = (v, w)
        self._base_deadline_ns = now + int(self.config.motion_timeout_s * 1e9)
        sent = self._limiter.step(v, w, now / 1e9)
        actions = Actions(twist=sent)
        if (v, w) != (command.v, command.w):
            return CommandOutcome(
                command, "clamped", f"clamped to v={v:.3f} w={w:.3f}", now
            ), actions
        return CommandOutcome(
            command, "sent", f"ramping, now v={sent[0]:.3f} w={sent[1]:.3f}", now
        ), actions

    def _arm(self, command: JointJog | JointTarget, now: int) -> tuple[CommandOutcome, Actions]:
        cfg = self.config
        if not cfg.arm:
            raise SafetyError("no arm configured (ros.arm = false)")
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
        self._arm_motion_end_ns = now + int(motion.duration_s * 1e9)
        detail = f"{motion.duration_s:.3f} s to {[round(p, 4) for p in motion.positions]}"
        actions = Actions(trajectory=motion)
        if motion.clamped:
            return CommandOutcome(
                command, "clamped", "; ".join(motion.notes) + "; " + detail, now
            ), actions
        return CommandOutcome(command, "sent", detail, now), actions

    def _gripper(
        self, command: GripperCommand, now: int, ready: bool
    ) -> tuple[CommandOutcome, Actions]:
        cfg = self.config
        if not cfg.gripper:
            raise SafetyError("no gripper configured (ros.gripper = false)")
        position = gripper_position(command.position, cfg.gripper_limits)
        effort = gripper_effort(command.max_effort, cfg.gripper_limits)
        if not ready:
            raise SafetyError(f"gripper refused: no action server on {cfg.gripper_action}")
        clamped = not (0.0 <= command.position <= 1.0) or effort != command.max_effort
        return CommandOutcome(
            command,
            "clamped" if clamped else "sent",
            f"goal position {position:.4f} rad, max_effort {effort:.1f}",
            now,
        ), Actions(gripper_goal=(position, effort))

    # ----------------------------------------------------------------- stopping
    def set_sensor_link(self, state: SensorState | str) -> Actions:
        """The sensor's state. A change to anything but streaming is a stop."""
        try:
            link: SensorState | str = SensorState(state)
        except ValueError:
            link = state  # a state this vocabulary lacks is still not "streaming"
        with self._lock:
            changed = link != self._sensor_link
            self._sensor_link = link
            if changed and link != SensorState.STREAMING:
                return self._stop_locked(f"sensor link {link}", base=True, arm=True)
        return NOTHING

    @property
    def sensor_link(self) -> SensorState | str:
        with self._lock:
            return self._sensor_link

    def stop(self, reason: str, *, base: bool = True, arm: bool = True) -> Actions:
        """Stop the base and/or the arm now, for ``reason``: a zero twist and a hold."""
        with self._lock:
            return self._stop_locked(reason, base=base, arm=arm)

    def _stop_locked(
        self, reason: str, *, base: bool, arm: bool, now: int | None = None
    ) -> Actions:
        now = self.clock() if now is None else now
        if base:
            self._base_target = None
            self._base_deadline_ns = 0
            self._limiter.reset(now / 1e9)
        if arm:
            self._arm_motion_end_ns = 0
        self._counts["stops"] += 1
        self._last_stop_reason = reason
        current = self._joint_positions
        # No trajectory while the program is not running ("none while false"): the driver
        # ignores it anyway. A hold needs positions, so none before the first joint_states.
        send_arm = (
            arm
            and self.config.arm
            and current is not None
            and (bool(self._program_running) or not self.config.require_program_running)
        )
        # The arm's stop is the one the UR driver documents: one point at the current positions,
        # zero velocity, a short time_from_start (an empty trajectory's hold varied by release).
        return Actions(
            twist=(0.0, 0.0) if base and self.config.base else None,
            trajectory=(
                JointMotion(current, self.config.arm_limits.hold_duration_s)
                if send_arm and current is not None else None
            ),
            stop_reason=reason,
        )

    def watchdog(self) -> Actions:
        """Stop what expired: a base velocity not repeated, an arm motion with no decisions."""
        now = self.clock()
        timeout_ns = self.config.motion_timeout_s * 1e9
        with self._lock:
            base_expired = self._base_target is not None and now >= self._base_deadline_ns
            # An arm motion runs to its end while decisions keep coming (a rest decision is
            # one); when the decision stream stops, the arm holds where it is.
            arm_expired = (
                now < self._arm_motion_end_ns and now - self._last_decision_ns >= timeout_ns
            )
            if not (base_expired or arm_expired):
                return NOTHING
            self._counts["watchdog_stops"] += 1
            return self._stop_locked(
                f"no command within {self.config.motion_timeout_s * 1000:.0f} ms",
                base=base_expired,
                arm=arm_expired,
                now=now,
            )

    def base_tick(self) -> Actions:
        """The next ramped twist while a base velocity is in force (called at ``base_rate_hz``)."""
        now = self.clock()
        with self._lock:
            target = self._base_target
            if target is None or now >= self._base_deadline_ns:
                return NOTHING
            return Actions(twist=self._limiter.step(target[0], target[1], now / 1e9))
