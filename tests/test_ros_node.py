"""EdgeRosNode in this process without robots: random command streams never leave the limits."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402

from drivers.ros.limits import UR3_LIMITS, JointMotion, trajectory_violations  # noqa: E402
from drivers.ros.node import EdgeRosNode, RosNodeConfig  # noqa: E402
from edge.commands import (  # noqa: E402
    UR3_JOINTS,
    BaseVelocity,
    CartesianStep,
    GripperCommand,
    JointJog,
    JointTarget,
    Stop,
)
from edge.errors import ConfigError, DeviceTimeoutError  # noqa: E402

HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
EPS = 1e-9


class Capture:
    """Replaces the node's senders: records what would have gone out, and when."""

    def __init__(self, node: EdgeRosNode) -> None:
        self.node = node
        self.lock = threading.Lock()
        self.trajectories: list[tuple[tuple[float, ...], JointMotion]] = []
        self.twists: list[tuple[float, float, float]] = []
        node._send_trajectory = self._trajectory  # type: ignore[method-assign]
        node._send_twist = self._twist  # type: ignore[method-assign]

    def _trajectory(self, motion: JointMotion) -> None:
        with self.lock:
            self.trajectories.append((self.node.joint_positions or (), motion))
        # The arm "arrives": the next command plans from the target.
        feed_joint_state(self.node, motion.positions)

    def _twist(self, v: float, w: float) -> None:
        with self.lock:
            self.twists.append((time.monotonic(), v, w))

    def clear(self) -> None:
        with self.lock:
            self.trajectories.clear()
            self.twists.clear()


def feed_joint_state(node: EdgeRosNode, positions: tuple[float, ...]) -> None:
    node._on_joint_state(JointState(name=list(UR3_JOINTS), position=list(positions)))


@pytest.fixture(scope="module")
def edge_node() -> Iterator[tuple[EdgeRosNode, Capture]]:
    # No gripper: no action server runs here. Topics are private to this test.
    cfg = RosNodeConfig(
        node_name="edge_node_test",
        gripper=False,
        trajectory_topic="/test_node/joint_trajectory",
        joint_states_topic="/test_node/joint_states",
        program_running_topic="/test_node/program_running",
        base_topic="/test_node/cmd_vel",
    )
    node = EdgeRosNode(cfg)
    node.start()
    capture = Capture(node)
    node._on_program_running(Bool(data=True))
    feed_joint_state(node, HOME)
    yield node, capture
    node.close()


wild = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-10, 10)
commands = st.one_of(
    st.builds(JointJog, st.sampled_from((*UR3_JOINTS, "elbow", "")), wild),
    st.builds(JointTarget, st.tuples(*[wild] * 6)),
    st.builds(BaseVelocity, wild, wild),
    st.builds(GripperCommand, wild),
    st.builds(CartesianStep, st.sampled_from("xyz"), wild),
    st.just(Stop()),
)


@given(stream=st.lists(st.tuples(commands, st.sampled_from([0.0, 0.0, 0.01, 0.03])),
                       min_size=1, max_size=25))
@settings(max_examples=60, deadline=None)
def test_random_command_streams_stay_inside_limits(
    edge_node: tuple[EdgeRosNode, Capture], stream: list[tuple[Any, float]]
) -> None:
    node, capture = edge_node
    node.stop("reset")
    feed_joint_state(node, HOME)
    capture.clear()
    for command, pause in stream:
        node.publish(command)
        if pause:
            time.sleep(pause)
    time.sleep(0.06)  # let the base timer and the watchdog run
    assert_sent_within_limits(node, capture)


def assert_sent_within_limits(node: EdgeRosNode, capture: Capture) -> None:
    """Every trajectory and twist captured stayed inside the arm's and the base's limits."""
    lim = node.config.base_limits
    arm = node.config.arm_limits
    with capture.lock:
        trajectories = list(capture.trajectories)
        twists = list(capture.twists)
    for start, motion in trajectories:
        assert len(motion.positions) == 6
        assert trajectory_violations(start, motion.positions, [0.0] * 6, motion.duration_s) == []
        for joint, p, a in zip(UR3_LIMITS, motion.positions, start, strict=True):
            lo, hi = joint.lower + arm.position_margin_rad, joint.upper - arm.position_margin_rad
            assert min(lo, a) - EPS <= p <= max(hi, a) + EPS
            assert abs(p - a) <= arm.max_step_rad + EPS
    prev_t, prev_v, prev_w = None, 0.0, 0.0
    for t, v, w in twists:
        assert math.isfinite(v) and math.isfinite(w)
        assert abs(v) <= lim.max_linear + EPS and abs(w) <= lim.max_angular + EPS
        # Speeding up is ramped; slowing down (a stop) may jump to zero.
        dt = lim.max_step_s if prev_t is None else min(t - prev_t + 0.005, lim.max_step_s)
        assert abs(v) - abs(prev_v) <= lim.max_linear_accel * dt + 1e-6
        assert abs(w) - abs(prev_w) <= lim.max_angular_accel * dt + 1e-6
        prev_t, prev_v, prev_w = t, v, w


# (class index, its probability, how many 25 ms windows in a row) of a 7-class recogniser
decision_streams = st.lists(
    st.tuples(st.integers(0, 6), st.floats(0.0, 1.0), st.integers(1, 30)),
    min_size=1, max_size=30,
)


@given(preset=st.sampled_from(["shared7", "shared7_cartesian", "shared7_base"]),
       stream=decision_streams)
@settings(max_examples=40, deadline=None)
def test_random_decision_streams_never_command_beyond_a_limit(
    edge_node: tuple[EdgeRosNode, Capture], preset: str, stream: list[tuple[int, float, int]]
) -> None:
    """Issue 4's property: recogniser output -> decision layer -> gesture map -> (kinematics)
    -> node, as edge-run wires them; whatever the stream, nothing sent exceeds a limit."""
    import numpy as np

    from app.profile import profile_from_dict
    from app.run import RosSink
    from edge.decision import Decision, DecisionLayer
    from edge.errors import SafetyError

    node, capture = edge_node
    profile = profile_from_dict({"model": {"manifest": "m.json"}, "map": {"preset": preset}})
    layer = DecisionLayer(profile.decision_config())
    mapper = profile.mapper()
    sink = RosSink(node, profile.arm.step_limits())
    node.stop("reset")
    feed_joint_state(node, HOME)
    capture.clear()
    t = time.monotonic_ns()
    commands = 0
    for cls, prob, windows in stream:
        probs = np.full(7, (1.0 - prob) / 6)
        probs[cls] = prob
        for _ in range(windows):
            t += 25_000_000
            verdict = layer.update(t, probs)
            command = (mapper.command(verdict.fire, t, repeat=verdict.reason == "repeat")
                       if verdict.fire else None)
            commands += command is not None
            try:
                sink.send(Decision(t, verdict.label, verdict.confidence, command,
                                   {"sample": t}, verdict.reason))
            except SafetyError:
                continue  # a refusal (workspace edge, joint limit) is the node doing its job
    time.sleep(0.06)  # let the base timer and the watchdog run
    assert_sent_within_limits(node, capture)


def test_refusals_say_why(edge_node: tuple[EdgeRosNode, Capture]) -> None:
    node, capture = edge_node
    feed_joint_state(node, HOME)
    out = node.publish(CartesianStep("x", 0.05))
    assert out.status == "refused" and "edge.kinematics" in out.detail
    out = node.publish(GripperCommand(1.0))
    assert out.status == "refused" and "no gripper configured" in out.detail
    out = node.publish(JointJog("wrist_9_joint", 0.1))
    assert out.status == "refused" and "unknown joint" in out.detail
    node._on_program_running(Bool(data=False))
    out = node.publish(JointJog("shoulder_pan_joint", 0.1))
    assert out.status == "refused" and "program not running" in out.detail
    node._on_program_running(Bool(data=True))
    with pytest.raises(TypeError):
        node.publish("close")  # type: ignore[arg-type]


def test_stale_joint_states_refuse_motion(edge_node: tuple[EdgeRosNode, Capture]) -> None:
    node, _ = edge_node
    feed_joint_state(node, HOME)
    time.sleep(node.config.joint_state_max_age_s + 0.05)
    out = node.publish(JointJog("shoulder_pan_joint", 0.1))
    assert out.status == "refused" and "no /test_node/joint_states" in out.detail
    feed_joint_state(node, HOME)
    assert node.publish(JointJog("shoulder_pan_joint", 0.1)).status == "sent"


def test_sensor_link_down_stops_and_refuses(edge_node: tuple[EdgeRosNode, Capture]) -> None:
    node, capture = edge_node
    feed_joint_state(node, HOME)
    node.publish(BaseVelocity(0.2, 0.0))
    capture.clear()
    node.set_sensor_link("stalled")
    with capture.lock:
        assert capture.twists and capture.twists[-1][1:] == (0.0, 0.0)
        assert capture.trajectories and capture.trajectories[-1][1].positions == HOME
    out = node.publish(BaseVelocity(0.2, 0.0))
    assert out.status == "refused" and "sensor link is stalled" in out.detail
    node.set_sensor_link("streaming")
    assert node.publish(BaseVelocity(0.2, 0.0)).status == "sent"
    node.stop("test done")


def test_watchdog_stops_base_in_process(edge_node: tuple[EdgeRosNode, Capture]) -> None:
    node, capture = edge_node
    feed_joint_state(node, HOME)
    capture.clear()
    t_before = time.monotonic()  # the command's deadline counts from inside publish()
    node.publish(BaseVelocity(0.3, 0.0))
    t_last = time.monotonic()
    time.sleep(node.config.motion_timeout_s + 0.15)
    with capture.lock:
        zeros = [t for t, v, w in capture.twists if v == 0.0 and w == 0.0]
        moving = [t for t, v, _ in capture.twists if v > 0]
    assert moving and zeros
    # Never before the watchdog time; after it, within the 100 ms issue 4 allows (a tighter
    # bound only measures how loaded the CI machine is).
    assert zeros[0] - t_before >= node.config.motion_timeout_s
    assert zeros[0] - t_last <= node.config.motion_timeout_s + 0.1


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match="gripper_interface = 'modbus'"):
        RosNodeConfig(gripper_interface="modbus")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="motion_timeout_s"):
        RosNodeConfig(motion_timeout_s=0.0)
    assert RosNodeConfig(base_twist="plain").resolved_base_topic == "/cmd_vel"


def test_wait_for_robots_names_what_is_missing() -> None:
    cfg = RosNodeConfig(node_name="lonely", gripper=False, base=False,
                        joint_states_topic="/nobody/joint_states",
                        program_running_topic="/nobody/running")
    with EdgeRosNode(cfg) as node:
        with pytest.raises(DeviceTimeoutError, match="no /nobody/joint_states"):
            node.wait_for_robots(timeout_s=0.2)


def test_arm_motion_runs_while_decisions_come_and_holds_when_they_stop(
    edge_node: tuple[EdgeRosNode, Capture],
) -> None:
    node, capture = edge_node
    feed_joint_state(node, HOME)
    capture.clear()
    assert node.publish(JointJog("elbow_joint", 0.5)).status == "sent"  # about 0.48 s
    for _ in range(12):  # rest decisions keep arriving for 0.6 s
        time.sleep(0.05)
        node.heartbeat()
    with capture.lock:
        assert len(capture.trajectories) == 1
    feed_joint_state(node, HOME)
    capture.clear()
    t0 = time.monotonic()
    assert node.publish(JointJog("elbow_joint", 0.5)).status == "sent"
    time.sleep(node.config.motion_timeout_s + 0.1)  # no decisions now
    with capture.lock:
        assert len(capture.trajectories) == 2
        hold = capture.trajectories[1][1]
    assert hold.duration_s == node.config.arm_limits.hold_duration_s
    assert time.monotonic() - t0 < 1.0


def test_events_and_diagnostics_are_published(edge_node: tuple[EdgeRosNode, Capture]) -> None:
    import json

    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String

    from drivers.ros import qos

    node, _ = edge_node
    events: list[dict[str, Any]] = []
    diags: list[DiagnosticArray] = []
    node.node.create_subscription(
        String, node.config.events_topic, lambda m: events.append(json.loads(m.data)), qos.EVENTS
    )
    node.node.create_subscription(
        DiagnosticArray, node.config.diagnostics_topic, diags.append, qos.EVENTS
    )
    feed_joint_state(node, HOME)
    command = JointJog("shoulder_pan_joint", 0.05)
    deadline = time.monotonic() + 5.0
    while (not events or not diags) and time.monotonic() < deadline:
        outcome = node.publish(command)
        node.report_decision(gesture="wrist_flexion", confidence=0.91, command=command,
                             outcome=outcome, latency_ms={"total": 12.5})
        node.publish_diagnostics(sensor_link="streaming", drops={"recognition": 2},
                                 latency_ms={"p50": 11.0}, model="crnn-int8")
        time.sleep(0.05)
    assert events and diags
    event = events[0]
    assert event["gesture"] == "wrist_flexion" and event["confidence"] == 0.91
    assert event["command"] == {"type": "JointJog", "joint": "shoulder_pan_joint",
                                "delta_rad": 0.05}
    assert event["status"] == "sent" and event["latency_ms"] == {"total": 12.5}
    names = [s.name for s in diags[0].status]
    assert names == ["gesture_edge: sensor", "gesture_edge: pipeline", "gesture_edge: model",
                     "gesture_edge: robots"]
    pipeline = {kv.key: kv.value for kv in diags[0].status[1].values}
    assert pipeline["drops.recognition"] == "2"
    node.stop("test done")


def test_every_topic_is_configurable_and_commands_are_reliable_volatile_keep_last_1() -> None:
    """What the ROS graph shows of a node whose every name is changed from its default."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    names = {
        "trajectory_topic": "/cfg_test/traj",
        "joint_states_topic": "/cfg_test/js",
        "program_running_topic": "/cfg_test/running",
        "gripper_action": "/cfg_test/gripper",
        "base_topic": "/cfg_test/twist",
        "events_topic": "/cfg_test/events",
        "diagnostics_topic": "/cfg_test/diag",
    }
    defaults = RosNodeConfig()
    for field_name, value in names.items():
        assert getattr(defaults, field_name) != value
    with EdgeRosNode(RosNodeConfig(node_name="cfg_test", **names)) as edge:
        node = edge.node
        deadline = time.monotonic() + 5.0
        while True:
            pubs = {t: node.get_publishers_info_by_topic(t) for t in (
                names["trajectory_topic"], names["base_topic"], names["events_topic"],
                names["diagnostics_topic"])}
            subs = {t: node.get_subscriptions_info_by_topic(t) for t in (
                names["joint_states_topic"], names["program_running_topic"],
                names["gripper_action"] + "/_action/status")}
            if all(pubs.values()) and all(subs.values()) or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert all(pubs.values()), {t: len(v) for t, v in pubs.items()}
        assert all(subs.values()), {t: len(v) for t, v in subs.items()}
        # The defaults are not used anywhere.
        own = {t for t, _ in node.get_publisher_names_and_types_by_node("cfg_test", "/")}
        own |= {t for t, _ in node.get_subscriber_names_and_types_by_node("cfg_test", "/")}
        default_names = [getattr(defaults, f) for f in names if f != "base_topic"]
        for default in [*default_names, defaults.resolved_base_topic]:
            assert not any(t.startswith(default) for t in own), (default, own)
        # Robot commands: RELIABLE, VOLATILE on the wire, KEEP_LAST depth 1 in the writer.
        for topic, pub in ((names["trajectory_topic"], edge._traj_pub),
                           (names["base_topic"], edge._twist_pub)):
            (info,) = pubs[topic]
            assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE, topic
            assert info.qos_profile.durability == DurabilityPolicy.VOLATILE, topic
            assert pub.topic_name == topic
            assert pub.qos_profile.history == HistoryPolicy.KEEP_LAST, topic
            assert pub.qos_profile.depth == 1, topic
