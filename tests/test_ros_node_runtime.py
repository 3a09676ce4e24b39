"""EdgeRosNode's runtime options: executors, on-demand /joint_states, sleeping timers, CPU."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402

from drivers.ros import qos  # noqa: E402
from drivers.ros.node import EdgeRosNode, RosNodeConfig  # noqa: E402
from edge.commands import UR3_JOINTS, BaseVelocity, JointJog  # noqa: E402
from edge.errors import ConfigError  # noqa: E402

HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


def wait_until(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def config(name: str, **options: object) -> RosNodeConfig:
    return RosNodeConfig(  # type: ignore[arg-type]
        node_name=name, gripper=False,
        trajectory_topic=f"/{name}/joint_trajectory",
        joint_states_topic=f"/{name}/joint_states",
        program_running_topic=f"/{name}/program_running",
        base_topic=f"/{name}/cmd_vel", **options,
    )


@pytest.mark.parametrize("executor", ["events", "single_threaded"])
@pytest.mark.parametrize("joint_states", ["on_demand", "callback"])
def test_joint_states_from_a_publisher_reach_the_supervisor(executor: str,
                                                             joint_states: str) -> None:
    """A real publisher in this process; the node plans from its newest sample, either way."""
    name = f"js_{executor}_{joint_states}"
    with EdgeRosNode(config(name, executor=executor, joint_states_read=joint_states)) as edge:
        pub = edge.node.create_publisher(JointState, f"/{name}/joint_states",
                                         qos.STATE_PUBLISHER)
        running = edge.node.create_publisher(Bool, f"/{name}/program_running",
                                             qos.ROBOT_STATUS_LATCHED)
        running.publish(Bool(data=True))
        stop = threading.Event()

        def publish_states() -> None:  # the UR driver's 125 Hz, a slowly moving pan joint
            k = 0
            while not stop.is_set():
                positions = [0.001 * k, *HOME[1:]]
                pub.publish(JointState(name=list(UR3_JOINTS), position=positions))
                # A gripper's own broadcaster on the same topic, after every arm message: it
                # must not hide the arm's state (JointState has no key; one reader queue).
                pub.publish(JointState(name=["robotiq_85_left_knuckle_joint"], position=[0.1]))
                k += 1
                time.sleep(0.008)

        publisher = threading.Thread(target=publish_states, name="test-joint-states")
        publisher.start()
        try:
            assert wait_until(lambda: edge.joint_positions is not None
                              and edge.program_running is True)
            first = edge.joint_positions
            assert first is not None
            assert wait_until(lambda: (edge.joint_positions or first)[0] > first[0])
            outcome = edge.publish(JointJog("elbow_joint", 0.1))
            assert outcome.status == "sent", outcome.detail
            age_s = edge.supervisor.joint_state_age_s()
            assert age_s is not None and age_s < edge.config.joint_state_max_age_s
        finally:
            stop.set()
            publisher.join(5.0)
        # The publisher is gone: its last sample ages until motion is refused.
        assert wait_until(lambda: edge.publish(JointJog("elbow_joint", 0.1)).status
                          == "refused")
        assert "no /" + name + "/joint_states" in edge.publish(JointJog("elbow_joint", 0.1)).detail


def test_timers_sleep_while_nothing_moves_and_wake_for_a_motion() -> None:
    with EdgeRosNode(config("timers")) as edge:
        assert edge._watchdog_timer.is_canceled() and edge._base_timer.is_canceled()
        edge.supervisor.program_running(True)
        edge.supervisor.joint_state(UR3_JOINTS, HOME)
        assert edge.publish(BaseVelocity(0.2, 0.0)).status == "sent"
        assert not edge._watchdog_timer.is_canceled() and not edge._base_timer.is_canceled()
        # The dead-man stops the base, then both timers go back to sleep by themselves.
        assert wait_until(lambda: edge.counts()["watchdog_stops"] == 1)
        assert wait_until(lambda: edge._watchdog_timer.is_canceled()
                          and edge._base_timer.is_canceled())
        assert edge.counts()["twists"] >= 2  # the command, re-sends, the stop


def test_diagnostics_carry_cpu_per_thread() -> None:
    from diagnostic_msgs.msg import DiagnosticArray

    received: list[DiagnosticArray] = []
    burnt, release = threading.Event(), threading.Event()

    def burn() -> None:
        start = time.thread_time()
        while time.thread_time() - start < 0.2:  # 0.2 s of CPU, however long that takes
            sum(range(1000))
        burnt.set()
        release.wait()  # alive when the meter samples: /proc lists live threads only

    with EdgeRosNode(config("cpu_diag")) as edge:
        edge.node.create_subscription(DiagnosticArray, edge.config.diagnostics_topic,
                                      received.append, qos.EVENTS)
        burner = threading.Thread(target=burn, name="test-burner")
        burner.start()
        try:
            assert burnt.wait(60.0)
            assert wait_until(lambda: edge._diag_pub.get_subscription_count() > 0)
            edge.publish_diagnostics(sensor_link="streaming", drops={}, latency_ms={},
                                     model="m")
            assert wait_until(lambda: bool(received))
        finally:
            release.set()
            burner.join(5.0)
    pipeline = received[0].status[1]
    cpu = {kv.key: float(kv.value) for kv in pipeline.values if kv.key.startswith("cpu.")}
    # At least the 0.2 s it burnt, over the time since the node started (a few seconds).
    assert cpu["cpu.test-burner"] > 0.0, cpu
    assert cpu["cpu.process_percent"] >= cpu["cpu.test-burner"]


def test_unknown_options_name_the_field() -> None:
    with pytest.raises(ConfigError, match="ros.executor = 'multi'"):
        RosNodeConfig(executor="multi")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="ros.joint_states_read = 'poll'"):
        RosNodeConfig(joint_states_read="poll")  # type: ignore[arg-type]
