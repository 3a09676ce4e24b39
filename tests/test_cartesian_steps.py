"""Cartesian steps through the runtime land within 1 mm of their target or are refused (issue 10).

The runtime resolves a ``CartesianStep`` into a ``JointTarget`` (``edge.run.RosSink`` with
``edge.kinematics``); the ROS node then plans it with ``drivers.ros.limits.plan_motion``, which
clamps single joints to its step limit. The fake node here plans with that same function and
moves its arm to the planned positions, as the real node and the arm would.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.run import RosSink
from drivers.ros.limits import ArmLimits, plan_motion
from edge.commands import CartesianStep, Command, JointTarget
from edge.decision import Decision
from edge.errors import SafetyError
from edge.kinematics import StepLimits, cartesian_step_target, forward

# The acceptance bound: a step ends within 1 mm of where it was asked to go.
LANDING_TOLERANCE_M = 1e-3


class PlanningArmNode:
    """The parts of ``EdgeRosNode`` that ``RosSink`` uses; the arm arrives where it is planned."""

    def __init__(self, joints: tuple[float, ...], arm_limits: ArmLimits) -> None:
        self.config = SimpleNamespace(arm_limits=arm_limits)
        self.joint_positions = joints
        self.reported: list[dict[str, object]] = []

    def publish(self, command: Command) -> object:
        assert isinstance(command, JointTarget)
        motion = plan_motion(self.joint_positions, command.positions, self.config.arm_limits)
        self.joint_positions = motion.positions
        return SimpleNamespace(status="clamped" if motion.clamped else "sent",
                               detail="; ".join(motion.notes))

    def report_decision(self, *, outcome: object = None, **event: object) -> None:
        # What the real node puts in its events topic for this outcome.
        self.reported.append({**event, "status": getattr(outcome, "status", None),
                              "detail": getattr(outcome, "detail", None)})


def _tool(q: tuple[float, ...]) -> np.ndarray:
    return forward(q)[:3, 3]


steps = st.builds(
    CartesianStep,
    st.sampled_from(["x", "y", "z"]),
    st.sampled_from([0.1, -0.1, 0.05, -0.05, 0.02, -0.02]),
)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(*(st.floats(-math.pi, math.pi) for _ in range(6))),
    st.lists(steps, min_size=1, max_size=8),
)
def test_a_step_lands_within_1_mm_of_its_target_or_is_refused_with_its_reason(
    start: tuple[float, ...], sequence: list[CartesianStep]
) -> None:
    node = PlanningArmNode(start, ArmLimits())
    # The profile default (34 deg per step) is looser than the node's 0.5 rad step limit.
    sink = RosSink(node, StepLimits(max_joint_delta_rad=math.radians(34.0)))
    for i, step in enumerate(sequence):
        before = node.joint_positions
        target = _tool(before).copy()
        target["xyz".index(step.axis)] += step.metres
        try:
            sink.send(Decision(i, "g", 0.9, step, {}))
        except SafetyError as exc:
            assert "refused" in str(exc)
            event = node.reported[-1]
            assert event["status"] == "refused" and event["detail"] == str(exc)
            assert node.joint_positions == before  # a refused step does not move the arm
            continue
        miss = float(np.linalg.norm(_tool(node.joint_positions) - target))
        assert miss <= LANDING_TOLERANCE_M, (
            f"{step} from {before} landed {miss * 1000:.1f} mm from its target")
        assert node.reported[-1]["status"] == "sent"


PROFILE_STEP_LIMITS = StepLimits(max_joint_delta_rad=math.radians(34.0))


def _step_beyond_the_node_limit() -> tuple[tuple[float, ...], CartesianStep]:
    """A start and a step whose IK needs more than the node's 0.5 rad per joint but less than
    the 34 deg (0.593 rad) the profile allows (these are near the wrist singularity)."""
    arm = ArmLimits()
    rng = np.random.default_rng(7)
    for _ in range(20000):
        q = tuple(float(v) for v in rng.uniform(-math.pi, math.pi, 6))
        step = CartesianStep(str(rng.choice(list("xyz"))), float(rng.choice([0.1, -0.1])))
        try:
            t = cartesian_step_target(q, step, PROFILE_STEP_LIMITS)
        except SafetyError:
            continue
        if max(abs(a - b) for a, b in zip(t.positions, q, strict=True)) > arm.max_step_rad:
            return q, step
    raise AssertionError("no such step in 20000 random ones")


def test_a_step_needing_more_than_the_nodes_step_limit_is_refused_not_clamped() -> None:
    q, step = _step_beyond_the_node_limit()
    profile = PROFILE_STEP_LIMITS
    node = PlanningArmNode(q, ArmLimits())
    with pytest.raises(SafetyError, match=r"refused: .* would move .* \(limit 28\.6 deg"):
        RosSink(node, profile).send(Decision(0, "g", 0.9, step, {}))
    assert node.joint_positions == q
    assert node.reported[-1]["status"] == "refused"


def test_step_limits_within_tightens_and_never_loosens() -> None:
    loose = StepLimits(max_joint_delta_rad=0.6, limit_margin_rad=0.01)
    tight = loose.within(0.5, 0.02)
    assert (tight.max_joint_delta_rad, tight.limit_margin_rad) == (0.5, 0.02)
    assert tight.within(0.9, 0.0) == tight
    assert tight.reach_m == loose.reach_m and tight.min_radius_m == loose.min_radius_m


@pytest.mark.ros
def test_the_real_node_lands_a_step_exactly_and_publishes_a_refusal_with_its_reason() -> None:
    pytest.importorskip("rclpy")
    import json
    import time

    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, String

    from drivers.ros import qos
    from drivers.ros.node import EdgeRosNode, RosNodeConfig
    from edge.commands import UR3_JOINTS

    def feed(positions: tuple[float, ...]) -> None:
        node._on_joint_state(JointState(name=list(UR3_JOINTS), position=list(positions)))

    # No robots: the trajectory the node would send "arrives" at once (as in test_ros_node).
    node = EdgeRosNode(RosNodeConfig(
        node_name="cartesian_step_test", gripper=False, base=False,
        trajectory_topic="/cartesian_test/joint_trajectory",
        joint_states_topic="/cartesian_test/joint_states",
        program_running_topic="/cartesian_test/program_running",
        events_topic="/cartesian_test/events"))
    node._send_trajectory = lambda motion: feed(motion.positions)  # type: ignore[method-assign]
    events: list[dict[str, object]] = []
    node.start()
    try:
        node.node.create_subscription(String, node.config.events_topic,
                                      lambda m: events.append(json.loads(m.data)), qos.EVENTS)
        deadline = time.monotonic() + 10.0  # the events publisher must see its reader first
        while node.node.count_subscribers(node.config.events_topic) < 1:
            assert time.monotonic() < deadline, "events subscription never matched"
            time.sleep(0.01)
        node._on_program_running(Bool(data=True))
        node.set_sensor_link("streaming")
        start, far = _step_beyond_the_node_limit()
        feed(start)
        sink = RosSink(node, PROFILE_STEP_LIMITS)
        with pytest.raises(SafetyError, match="refused"):
            sink.send(Decision(1, "far", 0.9, far, {}))
        assert node.joint_positions == start
        home = (0.3, -2.0, 2.0, -1.6, -1.5707963, 0.0)
        feed(home)
        target = _tool(home) + np.array([0.0, 0.0, 0.05])
        sink.send(Decision(2, "up", 0.9, CartesianStep("z", 0.05), {}))
        assert node.joint_positions is not None
        assert float(np.linalg.norm(_tool(node.joint_positions) - target)) <= 1e-6
        deadline = time.monotonic() + 10.0
        while len(events) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [e["gesture"] for e in events] == ["far", "up"]
        assert events[0]["status"] == "refused"
        detail = str(events[0]["detail"])
        assert "refused" in detail and "limit 28.6 deg" in detail
        assert events[1]["status"] == "sent"
    finally:
        node.close()
