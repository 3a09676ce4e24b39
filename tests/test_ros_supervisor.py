"""MotionSupervisor with a fake clock: no rclpy, no sleeps, every branch of the policy."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.ros.config import RosNodeConfig
from drivers.ros.limits import BaseLimits, trajectory_violations
from drivers.ros.supervisor import NOTHING, Actions, MotionSupervisor
from edge.commands import (
    UR3_JOINTS,
    BaseVelocity,
    CartesianStep,
    GripperCommand,
    JointJog,
    JointTarget,
    Stop,
    command_to_dict,
)
from edge.sensor import SensorState

HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
MS = 1_000_000
TIMEOUT_NS = 300 * MS  # RosNodeConfig's default motion_timeout_s


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 1_000_000_000_000

    def __call__(self) -> int:
        return self.t_ns

    def advance_ms(self, ms: float) -> None:
        self.t_ns += int(ms * MS)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


def make(clock: FakeClock, **config: object) -> MotionSupervisor:
    """A supervisor whose UR3 runs its program and has just reported HOME."""
    sup = MotionSupervisor(RosNodeConfig(**config), clock=clock)  # type: ignore[arg-type]
    sup.program_running(True)
    assert sup.joint_state(UR3_JOINTS, HOME)
    return sup


# ---------------------------------------------------------------------- base: dead-man, clamping
def test_base_velocity_is_ramped_and_resent_while_fresh(clock: FakeClock) -> None:
    sup = make(clock)
    lim = BaseLimits()
    outcome, actions = sup.command(BaseVelocity(0.4, 0.0))
    assert outcome.status == "sent" and "ramping" in outcome.detail
    # First step after idle assumes max_step_s: 1 m/s^2 * 0.1 s.
    assert actions.twist == pytest.approx((lim.max_linear_accel * lim.max_step_s, 0.0))
    assert actions.trajectory is None and actions.stop_reason is None
    speeds = []
    for _ in range(5):
        clock.advance_ms(50)
        tick = sup.base_tick()
        assert tick.twist is not None
        speeds.append(tick.twist[0])
    assert speeds == sorted(speeds) and speeds[-1] == pytest.approx(0.35)
    assert sup.needs_watchdog()


def test_base_velocity_is_clamped_to_the_limits(clock: FakeClock) -> None:
    sup = make(clock)
    outcome, actions = sup.command(BaseVelocity(2.0, -5.0))
    assert outcome.status == "clamped"
    assert outcome.detail == "clamped to v=0.500 w=-1.000"
    assert actions.twist is not None and abs(actions.twist[0]) <= 0.5
    assert sup.counts()["clamped"] == 1


def test_dead_man_stops_the_base_at_the_timeout_and_not_before(clock: FakeClock) -> None:
    sup = make(clock)
    sup.command(BaseVelocity(0.3, 0.0))
    clock.advance_ms(299)
    assert sup.watchdog() == NOTHING
    assert sup.base_tick().twist is not None
    clock.advance_ms(1)
    stop = sup.watchdog()
    assert stop.twist == (0.0, 0.0)
    assert stop.trajectory is None  # only the base expired; the arm is not touched
    assert stop.stop_reason == "no command within 300 ms"
    assert sup.base_tick() == NOTHING
    assert sup.watchdog() == NOTHING  # stopped once, not again on every tick
    assert sup.counts()["watchdog_stops"] == 1 and not sup.needs_watchdog()


def test_repeating_the_base_command_keeps_it_alive(clock: FakeClock) -> None:
    sup = make(clock)
    for _ in range(10):  # a held gesture repeats every 200 ms: two seconds of driving
        sup.command(BaseVelocity(0.3, 0.0))
        clock.advance_ms(200)
        assert sup.watchdog() == NOTHING
    clock.advance_ms(100)
    assert sup.watchdog().twist == (0.0, 0.0)


def test_heartbeats_do_not_keep_a_base_velocity_alive(clock: FakeClock) -> None:
    sup = make(clock)
    sup.command(BaseVelocity(0.3, 0.0))
    for _ in range(3):
        clock.advance_ms(100)
        sup.heartbeat()  # rest decisions: not a repeat of the velocity
    assert sup.watchdog().twist == (0.0, 0.0)


def test_a_non_finite_velocity_is_refused_and_nothing_is_sent(clock: FakeClock) -> None:
    sup = make(clock)
    outcome, actions = sup.command(BaseVelocity(math.nan, 0.0))
    assert outcome.status == "refused" and "not finite" in outcome.detail
    assert actions == NOTHING and not sup.needs_watchdog()


# ---------------------------------------------------------------------- arm: watchdog, clamping
def test_arm_motion_runs_while_decisions_come_and_holds_when_they_stop(clock: FakeClock) -> None:
    sup = make(clock)
    outcome, actions = sup.command(JointJog("elbow_joint", 0.5))
    assert outcome.status == "sent" and actions.trajectory is not None
    duration_ms = actions.trajectory.duration_s * 1000  # 0.48 s at half speed
    assert actions.trajectory.positions[2] == pytest.approx(HOME[2] + 0.5)
    start_ns = clock.t_ns
    for _ in range(3):  # decisions every 50 ms keep it running
        clock.advance_ms(50)
        sup.heartbeat()
        assert sup.watchdog() == NOTHING
    clock.advance_ms(TIMEOUT_NS / MS - 1)
    assert sup.watchdog() == NOTHING
    clock.advance_ms(1)
    assert clock.t_ns < start_ns + duration_ms * MS  # still moving
    hold = sup.watchdog()
    assert hold.trajectory is not None and hold.twist is None
    assert hold.trajectory.positions == HOME  # where joint_states last put it
    assert hold.trajectory.duration_s == sup.config.arm_limits.hold_duration_s
    assert sup.watchdog() == NOTHING and not sup.needs_watchdog()


def test_a_finished_arm_motion_needs_no_decisions(clock: FakeClock) -> None:
    sup = make(clock)
    _, actions = sup.command(JointJog("shoulder_pan_joint", 0.1))
    assert actions.trajectory is not None
    clock.advance_ms(actions.trajectory.duration_s * 1000 + 1)
    assert not sup.needs_watchdog()
    clock.advance_ms(5000)
    assert sup.watchdog() == NOTHING


def test_a_long_step_is_clamped_and_says_which_joint(clock: FakeClock) -> None:
    sup = make(clock)
    outcome, actions = sup.command(JointTarget((2.0, *HOME[1:])))  # type: ignore[arg-type]
    assert outcome.status == "clamped"
    assert "shoulder_pan_joint step clamped to +0.500 rad" in outcome.detail
    assert actions.trajectory is not None and actions.trajectory.positions[0] == 0.5


@pytest.mark.parametrize(
    ("prepare", "command", "detail"),
    [
        (lambda s: s.program_running(False), JointJog("elbow_joint", 0.1),
         "robot program not running"),
        (lambda s: None, JointJog("wrist_9_joint", 0.1), "unknown joint 'wrist_9_joint'"),
        (lambda s: None, JointJog("elbow_joint", math.inf), "not finite"),
        (lambda s: None, JointTarget((math.nan,) * 6), "non-finite"),  # type: ignore[arg-type]
        (lambda s: s.joint_state(UR3_JOINTS, (0, 0, math.pi - 0.02, 0, 0, 0)),
         JointJog("elbow_joint", 0.3), "at its limit"),
        (lambda s: s.set_sensor_link(SensorState.STALLED), JointJog("elbow_joint", 0.1),
         "sensor link is stalled"),
        (lambda s: None, CartesianStep("x", 0.05), "edge.kinematics"),
        (lambda s: None, GripperCommand(1.0), "no action server on"),
        (lambda s: None, GripperCommand(math.nan), "not finite"),
    ],
)
def test_refusals_say_why_and_send_nothing(
    clock: FakeClock, prepare: object, command: object, detail: str
) -> None:
    sup = make(clock)
    prepare(sup)  # type: ignore[operator]
    outcome, actions = sup.command(command)  # type: ignore[arg-type]
    assert outcome.status == "refused" and detail in outcome.detail, outcome.detail
    assert actions.trajectory is None and actions.twist is None and actions.gripper_goal is None
    assert sup.counts()["refused"] == 1 and sup.counts()["commands"] == 1


def test_stale_or_missing_joint_states_refuse_arm_motion(clock: FakeClock) -> None:
    sup = MotionSupervisor(RosNodeConfig(), clock=clock)
    sup.program_running(True)
    outcome, _ = sup.command(JointJog("elbow_joint", 0.1))
    assert outcome.status == "refused" and "no /joint_states" in outcome.detail
    sup.joint_state(UR3_JOINTS, HOME)
    clock.advance_ms(251)
    outcome, _ = sup.command(JointJog("elbow_joint", 0.1))
    assert outcome.status == "refused" and "for 0.25 s (limit 0.25 s)" in outcome.detail
    sup.joint_state(UR3_JOINTS, HOME)
    assert sup.command(JointJog("elbow_joint", 0.1))[0].status == "sent"


def test_motion_without_the_program_running_is_allowed_when_not_required(
    clock: FakeClock,
) -> None:
    sup = make(clock, require_program_running=False)
    sup.program_running(False)
    assert sup.command(JointJog("elbow_joint", 0.1))[0].status == "sent"
    assert sup.stop("test").trajectory is not None


def test_robots_not_configured_are_refused(clock: FakeClock) -> None:
    sup = make(clock, arm=False, base=False, gripper=False)
    for command, detail in ((JointJog("elbow_joint", 0.1), "no arm configured"),
                            (BaseVelocity(0.1, 0.0), "no base configured"),
                            (GripperCommand(0.5), "no gripper configured")):
        outcome, actions = sup.command(command)
        assert outcome.status == "refused" and detail in outcome.detail
        assert actions == NOTHING
    stop = sup.stop("nothing to stop")
    assert stop.twist is None and stop.trajectory is None and stop.stop_reason


def test_other_robots_joint_states_are_ignored(clock: FakeClock) -> None:
    sup = make(clock)
    assert not sup.joint_state(["robotiq_85_left_knuckle_joint"], [0.3])
    assert not sup.joint_state(UR3_JOINTS, HOME[:3])
    assert sup.joint_positions == HOME


# ---------------------------------------------------------------------- gripper
def test_gripper_goals_are_clamped_to_the_knuckle_and_effort_range(clock: FakeClock) -> None:
    sup = make(clock)
    outcome, actions = sup.command(GripperCommand(0.5, 100.0), gripper_ready=True)
    assert outcome.status == "sent"
    assert actions.gripper_goal == pytest.approx((0.5 * 0.7929, 100.0))
    outcome, actions = sup.command(GripperCommand(1.7, 900.0), gripper_ready=True)
    assert outcome.status == "clamped"
    assert actions.gripper_goal == pytest.approx((0.7929, 235.0))
    assert sup.stop("gripper left alone").gripper_goal is None


# ---------------------------------------------------------------------- stop, sensor link
def test_stop_command_preempts_a_running_base_and_arm(clock: FakeClock) -> None:
    sup = make(clock)
    sup.command(BaseVelocity(0.3, 0.5))
    sup.command(JointJog("elbow_joint", 0.5))
    outcome, actions = sup.command(Stop())
    assert outcome.status == "sent" and outcome.detail == "all robots stopped"
    assert actions.twist == (0.0, 0.0)
    assert actions.trajectory is not None and actions.trajectory.positions == HOME
    assert actions.stop_reason == "Stop command"
    # Nothing it stopped comes back: no re-sent twist, no watchdog stop later.
    assert sup.base_tick() == NOTHING and not sup.needs_watchdog()
    clock.advance_ms(1000)
    assert sup.watchdog() == NOTHING
    assert sup.last_stop_reason == "Stop command"
    # A new command after a stop ramps up from zero again.
    _, again = sup.command(BaseVelocity(0.3, 0.0))
    assert again.twist is not None and again.twist[0] <= 0.1 + 1e-9


def test_stop_needs_joint_states_and_a_running_program_to_hold_the_arm(
    clock: FakeClock,
) -> None:
    sup = MotionSupervisor(RosNodeConfig(), clock=clock)
    assert sup.stop("no joint_states yet") == Actions(twist=(0.0, 0.0),
                                                      stop_reason="no joint_states yet")
    sup.joint_state(UR3_JOINTS, HOME)
    sup.program_running(False)
    assert sup.stop("program stopped").trajectory is None
    sup.program_running(True)
    assert sup.stop("now").trajectory is not None
    assert sup.counts()["stops"] == 3


def test_program_stopping_forgets_the_arm_motion(clock: FakeClock) -> None:
    sup = make(clock)
    sup.command(JointJog("elbow_joint", 0.5))
    assert sup.needs_watchdog()
    sup.program_running(False)
    assert not sup.needs_watchdog()
    clock.advance_ms(400)
    assert sup.watchdog() == NOTHING  # nothing to hold: the motion cannot resume on play


@pytest.mark.parametrize("state", [SensorState.STALLED, SensorState.DISCONNECTED,
                                   SensorState.CONNECTING, "stalled", "lost-in-space"])
def test_sensor_link_down_stops_once_and_refuses_until_streaming(
    clock: FakeClock, state: SensorState | str
) -> None:
    sup = make(clock)
    sup.command(BaseVelocity(0.2, 0.0))
    stop = sup.set_sensor_link(state)
    assert stop.twist == (0.0, 0.0) and stop.trajectory is not None
    assert stop.stop_reason == f"sensor link {state}"
    assert sup.set_sensor_link(state) == NOTHING  # no change: no second stop
    outcome, _ = sup.command(BaseVelocity(0.2, 0.0))
    assert outcome.status == "refused" and f"sensor link is {state}" in outcome.detail
    assert sup.set_sensor_link("streaming") == NOTHING
    assert sup.sensor_link is SensorState.STREAMING
    assert sup.command(BaseVelocity(0.2, 0.0))[0].status == "sent"


def test_a_non_command_is_a_type_error(clock: FakeClock) -> None:
    sup = make(clock)
    with pytest.raises(TypeError, match="not an edge.commands command"):
        sup.command("close")  # type: ignore[arg-type]


def test_diagnostic_state(clock: FakeClock) -> None:
    sup = MotionSupervisor(RosNodeConfig(), clock=clock)
    assert sup.joint_state_age_s() is None and sup.is_program_running is None
    sup.joint_state(UR3_JOINTS, HOME)
    clock.advance_ms(40)
    assert sup.joint_state_age_s() == pytest.approx(0.04)


def test_command_to_dict_is_json_ready() -> None:
    assert command_to_dict(None) is None
    assert command_to_dict(Stop()) == {"type": "Stop"}
    assert command_to_dict(JointJog("elbow_joint", 0.1)) == {
        "type": "JointJog", "joint": "elbow_joint", "delta_rad": 0.1}


def test_the_supervisor_imports_no_ros() -> None:
    code = ("import sys, drivers.ros.supervisor; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'rosidl_runtime_py', 'std_msgs', 'sensor_msgs')]; "
            "sys.exit(', '.join(bad) or None)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stderr


def test_base_in_force_only_until_the_dead_man_time(clock: FakeClock) -> None:
    sup = make(clock)
    assert not sup.base_in_force()
    sup.command(BaseVelocity(0.2, 0.0))
    assert sup.base_in_force()
    clock.advance_ms(300)
    assert not sup.base_in_force()  # the base timer may sleep; the watchdog still stops it
    assert sup.watchdog().twist == (0.0, 0.0)


wild = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-10, 10)
any_command = st.one_of(
    st.builds(JointJog, st.sampled_from((*UR3_JOINTS, "elbow")), wild),
    st.builds(JointTarget, st.tuples(*[wild] * 6)),
    st.builds(BaseVelocity, wild, wild),
    st.builds(GripperCommand, wild, wild),
    st.just(Stop()),
)
events = st.one_of(
    st.tuples(st.just("command"), any_command),
    st.tuples(st.just("tick"), st.integers(0, 400)),  # ms, then watchdog + base tick
    st.tuples(st.just("link"), st.sampled_from(list(SensorState))),
)


@given(stream=st.lists(events, min_size=1, max_size=40))
@settings(max_examples=150, deadline=None)
def test_whatever_happens_nothing_sent_leaves_the_limits(stream: list[tuple[str, Any]]) -> None:
    """Random commands, clock jumps and sensor changes, no ROS: every twist and trajectory the
    supervisor returns is inside the base's and the arm's limits."""
    clock = FakeClock()
    sup = make(clock)
    cfg = sup.config
    lim, arm = cfg.base_limits, cfg.arm_limits
    v_prev, w_prev, t_prev = 0.0, 0.0, None
    for kind, value in stream:
        if kind == "command":
            _, out = sup.command(value, gripper_ready=True)
            actions = [out]
        elif kind == "tick":
            clock.advance_ms(value)
            actions = [sup.watchdog(), sup.base_tick()]
        else:
            actions = [sup.set_sensor_link(value)]
        for a in actions:
            if a.twist is not None:
                v, w = a.twist
                assert abs(v) <= lim.max_linear and abs(w) <= lim.max_angular
                dt = lim.max_step_s if t_prev is None else min(
                    (clock.t_ns - t_prev) / 1e9, lim.max_step_s)
                if a.stop_reason is None:  # speeding up is ramped; a stop may jump to zero
                    assert abs(v - v_prev) <= lim.max_linear_accel * dt + 1e-9
                    assert abs(w - w_prev) <= lim.max_angular_accel * dt + 1e-9
                v_prev, w_prev, t_prev = v, w, clock.t_ns
            if a.trajectory is not None:
                start = sup.joint_positions
                assert start is not None
                assert trajectory_violations(start, a.trajectory.positions, [0.0] * 6,
                                             a.trajectory.duration_s) == []
                assert all(abs(p - q) <= arm.max_step_rad + 1e-9
                           for p, q in zip(a.trajectory.positions, start, strict=True))
                sup.joint_state(UR3_JOINTS, a.trajectory.positions)  # the arm arrives
            if a.gripper_goal is not None:
                position, effort = a.gripper_goal
                assert 0.0 <= position <= cfg.gripper_limits.closed_position_rad
                assert 0.0 <= effort <= cfg.gripper_limits.max_effort
