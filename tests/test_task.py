"""The fetch-and-deliver task (edge.task): its [task] table, its paths and its five stages.

The state machine runs against a fake arm that is where it was last sent on the next tick and a
gripper that answers each goal at once; the speed check runs the node's own planning
(``drivers.ros.limits.plan_motion``) and the controller's cubic over every step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest

from app.profile import profile_from_dict
from drivers.ros.limits import ArmLimits, plan_motion
from edge.commands import Command, GripperCommand, JointTarget, Stop
from edge.errors import ConfigError
from edge.kinematics import StepLimits, forward
from edge.task import (
    MAX_TCP_SPEED_M_S,
    FetchTask,
    GripperFeedback,
    Stage,
    TaskObject,
    TaskPlanner,
    TaskSettings,
    task_settings_from_dict,
)

HOME_DEG = (0.0, -90.0, 90.0, -90.0, -90.0, 0.0)
BOWL = (-0.30, 0.10, 0.02)
HAND = (-0.32, -0.12, 0.10)
FAR = (-0.60, 0.30, 0.02)  # 67 cm out: beyond the UR3's reach
ARM = ArmLimits()
TICK_NS = 20_000_000  # 50 Hz, as app.task.TaskRunner ticks


def settings(**changes: Any) -> TaskSettings:
    base = TaskSettings(objects={"fist": TaskObject("bowl", BOWL),
                                 "far": TaskObject("can", FAR)},
                        home_deg=HOME_DEG, dwell_s=0.5, abort_labels=("stop",))
    return replace(base, **changes)


def planner(s: TaskSettings | None = None) -> TaskPlanner:
    limits = StepLimits().within(ARM.max_step_rad, ARM.position_margin_rad)
    return TaskPlanner(s or settings(), limits, ARM.min_duration_s)


# ---- the [task] table ----------------------------------------------------------------------


def table(**changes: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "home_deg": list(HOME_DEG), "dwell_s": 1.0,
        "objects": {"fist": {"name": "bowl", "pick": list(BOWL)},
                    "pointing": {"name": "banana", "pick": [-0.25, -0.25, 0.02]},
                    "waving": {"name": "can", "pick": [-0.1, -0.35, 0.02]},
                    "beckoning": {"name": "cup", "pick": [-0.35, 0.0, 0.02]}},
    }
    out.update(changes)
    return out


def test_a_task_table_loads_with_any_labels_and_the_profile_carries_it() -> None:
    s = task_settings_from_dict(table())
    assert {k: o.name for k, o in s.objects.items()} == {
        "fist": "bowl", "pointing": "banana", "waving": "can", "beckoning": "cup"}
    assert s.objects["fist"].pick == BOWL and s.dwell_s == 1.0
    profile = profile_from_dict({"model": {"manifest": "m.json"}, "task": table()})
    assert profile.task == s
    assert profile_from_dict({"model": {"manifest": "m.json"}}).task is None


@pytest.mark.parametrize(("changes", "message"), [
    ({"objects": {"fist": {"name": "bowl", "pick": [0.1, 0.2]}}},
     r"task\.objects\.fist\.pick = \[0\.1, 0\.2\] is not allowed; allowed: \[x, y, z\]"),
    ({"objects": {"fist": {"name": "bowl", "pick": [0.1, "a", 0.2]}}},
     r"task\.objects\.fist\.pick\[1\] = 'a' is not allowed; allowed: a finite number"),
    ({"objects": {"fist": {"pick": [0.1, 0.2, 0.3]}}}, r"missing required field"
     r" 'task\.objects\.fist\.name'"),
    ({"objects": {}}, r"task\.objects = \{\} is not allowed; allowed: a table of gesture"),
    ({"max_speed_m_s": 0.8}, r"task\.max_speed_m_s = 0\.8 is not allowed; allowed: 0\.01 \.\."
     r" 0\.5 m/s"),
    ({"home_deg": [15.0, -105.0, 115.0, -65.0, -90.0, 0.0]},
     r"points the tool 35\.0 deg away from straight down .* choose a home with the tool down"),
    ({"home_deg": [0.0, 1.0]}, r"task\.home_deg = \[0\.0, 1\.0\] is not allowed"),
    ({"speed": 0.1}, r"unknown field 'task\.speed'"),
    ({"abort_labels": ["fist"]}, r"task\.abort_labels = \['fist'\] .*these do: \['fist'\]"),
])
def test_a_bad_task_table_is_refused_naming_the_field_and_the_value(
        changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        task_settings_from_dict(table(**changes))


# ---- paths ---------------------------------------------------------------------------------


def whole_path(p: TaskPlanner) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]]]:
    """(grasp + delivery + home waypoints, the grasp's down leg) from home."""
    home = p.settings.home
    to_pick, down, up = p.grasp(home, BOWL)
    there, back = p.delivery(up[-1], HAND)
    return [*to_pick, *down, *up, *there, *back, *p.home_path(back[-1])], down


def executed_tcp_speeds(p: TaskPlanner, start: Sequence[float],
                        path: Sequence[Sequence[float]]) -> list[float]:
    """The TCP's speed (m/s) sampled along each step as the node plans it and the controller
    moves it (a cubic with zero end velocities over plan_motion's duration)."""
    speeds, q = [], tuple(start)
    for target in path:
        motion = plan_motion(q, target, ARM)
        assert not motion.clamped, motion.notes  # the planner stays inside the node's limits
        a, b = np.asarray(q), np.asarray(motion.positions)
        ts = np.linspace(0.0, 1.0, 41)
        s = 3 * ts**2 - 2 * ts**3
        points = np.array([p.tcp(a + (b - a) * v) for v in s])
        dt = motion.duration_s / 40
        speeds += list(np.linalg.norm(np.diff(points, axis=0), axis=1) / dt)
        q = motion.positions
    return speeds


def test_every_step_of_a_delivery_keeps_the_tool_under_half_a_metre_a_second() -> None:
    p = planner()
    path, _ = whole_path(p)
    speeds = executed_tcp_speeds(p, p.settings.home, path)
    assert max(speeds) <= MAX_TCP_SPEED_M_S
    assert max(speeds) > 0.2  # the bound is used, the test sees real motion
    assert p.peak_speed_m_s(p.settings.home, path) <= MAX_TCP_SPEED_M_S
    # A lower bound in the profile slows every step down.
    slow = planner(settings(max_speed_m_s=0.2))
    slow_path, _ = whole_path(slow)
    assert max(executed_tcp_speeds(slow, slow.settings.home, slow_path)) <= 0.2
    assert len(slow_path) > 2 * len(path)


def test_the_approach_is_straight_down_with_the_tool_pointing_down() -> None:
    p = planner()
    _, down = whole_path(p)
    tcp = np.array([p.tcp(q) for q in down])
    assert tcp[-1] == pytest.approx(BOWL, abs=1e-6)
    assert tcp[:, :2] == pytest.approx(np.tile(BOWL[:2], (len(down), 1)), abs=1e-6)
    assert np.all(np.diff(tcp[:, 2]) < 0)
    for q in down:
        assert forward(q)[2, 2] == pytest.approx(-1.0, abs=1e-6)


def test_an_unreachable_pick_is_refused_with_where_and_why() -> None:
    with pytest.raises(Exception, match=r"above the object \(TCP .*\) refused: the wrist would"
                                        r" be \d+ mm from the shoulder, beyond the 500 mm reach"):
        planner().grasp(settings().home, FAR)


# ---- the state machine ---------------------------------------------------------------------


@dataclass
class FakeCell:
    """An arm that is where it was sent on the next tick, a gripper that answers at once, and
    the node's answer to each command (``answer``: "sent" unless it says otherwise)."""

    task: FetchTask
    joints: tuple[float, ...]
    answer: Callable[[Command], tuple[str, str]] = lambda c: ("sent", "")
    t_ns: int = 0
    sent: list[Command] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    gripper: GripperFeedback | None = None
    tcp_at_grip: list[np.ndarray] = field(default_factory=list)
    gripper_fails: bool = False

    def run(self, seconds: float, label: str | None = None,
            hand: Sequence[float] | None = HAND) -> None:
        for _ in range(round(seconds * 1e9 / TICK_NS)):
            self.t_ns += TICK_NS
            self.task.observe(label, hand, self.t_ns)
            tick = self.task.tick(self.t_ns, self.joints, self.gripper)
            self.events += [e.to_json() for e in tick.events]
            if tick.command is None:
                continue
            self.sent.append(tick.command)
            status, detail = self.answer(tick.command)
            self.task.outcome(status, detail, self.t_ns)
            if status == "refused":
                continue
            if isinstance(tick.command, JointTarget):
                self.joints = tick.command.positions
            elif isinstance(tick.command, GripperCommand):
                self.tcp_at_grip.append(self.task.planner.tcp(self.joints))
                self.gripper = GripperFeedback(self.t_ns, True, "reached",
                                               failed=self.gripper_fails)

    def kinds(self) -> list[str]:
        return [f"{e['kind']}:{e['stage']}" for e in self.events]


def cell(s: TaskSettings | None = None, **kw: Any) -> FakeCell:
    p = planner(s)
    return FakeCell(FetchTask(p.settings, p), p.settings.home, **kw)


def test_a_held_gesture_fetches_its_object_and_puts_it_into_the_hand() -> None:
    c = cell()
    c.run(0.4, "fist")
    assert c.sent == [] and c.task.stage == Stage.WAIT  # inside the dwell nothing moves
    c.run(0.2, "fist")
    assert c.task.stage == Stage.GRASP
    c.run(15.0, None)  # the gesture may go once the grasp started; the hand stays
    grips = [cmd for cmd in c.sent if isinstance(cmd, GripperCommand)]
    assert [g.position for g in grips] == [1.0, 0.0]
    # Closed at the pick position, opened at the clearance above the hand.
    assert c.tcp_at_grip[0] == pytest.approx(BOWL, abs=1e-6)
    assert c.tcp_at_grip[1] == pytest.approx(np.add(HAND, [0, 0, 0.08]), abs=1e-6)
    assert c.joints == pytest.approx(settings().home, abs=1e-9)
    assert c.kinds() == ["stage:recognised", "stage:wait", "stage:grasp", "gripper:grasp",
                         "stage:deliver", "gripper:deliver", "stage:home", "done:idle"]
    assert c.events[0]["object"] == "bowl" and c.events[-1]["object"] == "bowl"
    assert c.task.deliveries[0]["delivery_s"] > 0.5 and c.task.stage == Stage.IDLE
    assert not any(isinstance(cmd, Stop) for cmd in c.sent)


def test_an_unreachable_object_is_a_refusal_and_nothing_moves() -> None:
    c = cell()
    c.run(1.0, "far")
    assert c.sent == []
    refused = [e for e in c.events if e["kind"] == "refused"]
    assert len(refused) == 1, c.events  # once, not again while the gesture is still shown
    assert "beyond the 500 mm reach" in refused[0]["detail"]
    assert refused[0]["object"] == "can" and c.task.stage == Stage.IDLE
    # After the gesture went away, another one works.
    c.run(0.1, None)
    c.run(0.6, "fist")
    assert c.task.stage == Stage.GRASP


def test_an_unreachable_hand_is_refused_before_the_object_is_picked() -> None:
    c = cell()
    c.run(1.0, "fist", hand=(0.0, 0.70, 0.1))
    assert c.sent == []
    assert [e["kind"] for e in c.events][-1] == "refused"
    assert "above the hand" in c.events[-1]["detail"]


def test_a_gesture_not_held_for_the_dwell_is_cancelled() -> None:
    c = cell()
    c.run(0.3, "fist")
    c.run(0.6, None)
    assert c.sent == [] and c.task.stage == Stage.IDLE
    assert c.kinds()[-1] == "cancelled:idle"


def test_another_gesture_during_the_dwell_starts_it_again_for_that_object() -> None:
    c = cell()
    c.run(0.4, "far")
    c.run(0.3, "fist")
    assert c.task.stage == Stage.WAIT and c.sent == []
    c.run(0.3, "fist")
    assert c.task.stage == Stage.GRASP
    assert [e["object"] for e in c.events if e["kind"] == "stage"][:4] == [
        "can", "can", "bowl", "bowl"]


def test_a_step_the_node_refuses_aborts_with_a_hold_and_nothing_else_moves() -> None:
    count = {"n": 0}

    def third_refused(command: Command) -> tuple[str, str]:
        if isinstance(command, JointTarget):
            count["n"] += 1
            if count["n"] == 3:
                return "refused", "arm motion refused: robot program not running"
        return "sent", ""

    c = cell(answer=third_refused)
    c.run(0.6, "fist")
    c.run(2.0, None)
    targets = [cmd for cmd in c.sent if isinstance(cmd, JointTarget)]
    assert len(targets) == 3 and isinstance(c.sent[-1], Stop)
    assert c.task.stage == Stage.ABORTED
    assert "refused by the node: arm motion refused" in c.events[-1]["detail"]
    c.run(1.0, "fist")  # an aborted task moves for nothing until reset
    assert isinstance(c.sent[-1], Stop) and c.task.stage == Stage.ABORTED
    c.task.reset(c.t_ns)
    c.run(0.6, "fist")
    assert c.task.stage == Stage.GRASP


def test_a_clamped_step_is_not_the_path_and_aborts() -> None:
    c = cell(answer=lambda cmd: ("clamped", "elbow_joint step clamped")
             if isinstance(cmd, JointTarget) else ("sent", ""))
    c.run(0.6, "fist")
    c.run(0.1, None)
    assert c.task.stage == Stage.ABORTED and isinstance(c.sent[-1], Stop)
    assert "clamped" in c.events[-1]["detail"]


def test_an_arm_that_does_not_arrive_aborts_after_the_step_timeout() -> None:
    c = cell(settings(move_timeout_s=0.5))
    c.run(0.6, "fist")
    assert c.task.stage == Stage.GRASP
    c.answer = lambda cmd: ("sent", "")
    stuck = c.joints
    for _ in range(40):  # the arm never moves (the node held it, a protective stop)
        c.run(0.02, None)
        c.joints = stuck
    assert c.task.stage == Stage.ABORTED and isinstance(c.sent[-1], Stop)
    assert "not reached in 0.5 s" in c.events[-1]["detail"]


def test_the_hand_moving_out_of_reach_after_the_grasp_aborts_holding_the_object() -> None:
    c = cell()
    c.run(0.6, "fist")
    for _ in range(2000):
        # The deliver stage is planned with the hand's newest position: once the object is
        # held, the hand is seen far away.
        c.run(0.02, None, hand=(0.0, 0.70, 0.1) if c.gripper is not None else HAND)
        if c.task.stage == Stage.ABORTED:
            break
    assert c.task.stage == Stage.ABORTED
    assert "delivery refused" in c.events[-1]["detail"]
    assert [g.position for g in c.sent if isinstance(g, GripperCommand)] == [1.0]
    assert isinstance(c.sent[-1], Stop)


def test_no_hand_at_the_deliver_stage_waits_then_aborts() -> None:
    c = cell(settings(hand_wait_s=1.0, hand_max_age_s=0.1))
    c.run(0.6, "fist")
    for _ in range(500):  # the hand goes when the arm starts (older than hand_max_age_s)
        c.run(0.02, None, hand=None)
        if c.task.stage == Stage.ABORTED:
            break
    assert c.kinds()[-2:] == ["waiting:grasp", "aborted:aborted"]
    assert "no hand seen for 1 s" in c.events[-1]["detail"]
    assert [g.position for g in c.sent if isinstance(g, GripperCommand)] == [1.0]


def test_an_abort_gesture_stops_the_task_at_once() -> None:
    c = cell()
    c.run(0.6, "fist")
    c.run(0.1, None)
    c.run(0.02, "stop")
    assert c.task.stage == Stage.ABORTED and isinstance(c.sent[-1], Stop)
    assert "abort gesture 'stop'" in c.events[-1]["detail"]


def test_planning_is_from_where_the_arm_is_and_goes_home_first() -> None:
    s = settings()
    away = tuple(v + d for v, d in zip(s.home, (0.3, -0.2, 0.2, 0.0, 0.0, 0.5), strict=True))
    p = planner(s)
    c = FakeCell(FetchTask(s, p), away)
    c.run(0.6, "fist")
    first = [cmd for cmd in c.sent if isinstance(cmd, JointTarget)]
    assert first, c.events
    speeds = executed_tcp_speeds(p, away, [t.positions for t in first])
    assert max(speeds) <= MAX_TCP_SPEED_M_S
    assert not math.isclose(p.tcp(away)[0], p.tcp(s.home)[0], abs_tol=1e-3)


def test_a_gripper_goal_that_fails_aborts_with_a_hold() -> None:
    c = cell(gripper_fails=True)
    c.run(0.6, "fist")
    c.run(2.0, None)
    assert c.task.stage == Stage.ABORTED and isinstance(c.sent[-1], Stop)
    assert "gripper goal 1" in c.events[-1]["detail"]
    assert [g.position for g in c.sent if isinstance(g, GripperCommand)] == [1.0]
