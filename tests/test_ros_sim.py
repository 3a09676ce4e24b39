"""Across processes: the simulated robots (edge-sim-robots) in a subprocess, the node here.

The tests run in file order on one set of simulated robots; the last one stops them and reads
their stats. Measured figures are printed (run with -s) and written to
``artifacts/ros_latency.json``; only the requirement (the watchdog stops the base within its
time + 100 ms) is asserted about timing.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool, String  # noqa: E402

from drivers.ros import qos  # noqa: E402
from drivers.ros.limits import UR3_LIMITS  # noqa: E402
from drivers.ros.node import EdgeRosNode, RosNodeConfig  # noqa: E402
from edge.commands import BaseVelocity, GripperCommand, JointJog, JointTarget  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FIGURES: dict[str, Any] = {}


class Probe:
    """An independent observer in its own context: odometry, joint states, violations."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("test_probe", context=self.context)
        self.lock = threading.Lock()
        self.odom: list[tuple[int, float, float]] = []
        self.joints: list[tuple[int, tuple[float, ...]]] = []
        self.violations: list[dict[str, Any]] = []
        self.node.create_subscription(Odometry, "/diff_drive_controller/odom", self._on_odom,
                                      qos.SENSOR_DATA)
        self.node.create_subscription(JointState, "/joint_states", self._on_joints,
                                      qos.SENSOR_DATA)
        self.node.create_subscription(String, "/sim/violations", self._on_violation, qos.EVENTS)
        self.set_running = self.node.create_publisher(Bool, "/sim/ur3/set_program_running",
                                                      qos.COMMANDS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_odom(self, msg: Odometry) -> None:
        t = time.monotonic_ns()
        with self.lock:
            self.odom.append((t, msg.twist.twist.linear.x, msg.twist.twist.angular.z))

    def _on_joints(self, msg: JointState) -> None:
        t = time.monotonic_ns()
        with self.lock:
            self.joints.append((t, tuple(msg.position)))

    def _on_violation(self, msg: String) -> None:
        with self.lock:
            self.violations.append(json.loads(msg.data))

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


class Sims:
    """edge-sim-robots in a subprocess."""

    def __init__(self, stats: Path) -> None:
        self.stats_path = stats
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim.robots", "--robots", "ur3,robotiq,base",
             "--stats", str(stats)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        assert self.proc.stdout is not None
        t0 = time.monotonic()
        line = self.proc.stdout.readline()
        if not line.startswith("READY ur3,robotiq,base"):
            self.proc.kill()
            pytest.fail(f"edge-sim-robots did not start: {line!r}")
        FIGURES["sim_start_s"] = round(time.monotonic() - t0, 2)
        self.result: dict[str, Any] | None = None

    def finish(self) -> dict[str, Any]:
        if self.result is None:
            self.proc.send_signal(signal.SIGINT)
            out, _ = self.proc.communicate(timeout=20)  # also closes its stdout
            assert "VIOLATIONS" in out
            self.result = json.loads(self.stats_path.read_text())
        return self.result


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[EdgeRosNode, Probe, Sims]]:
    sims = Sims(tmp_path_factory.mktemp("sim") / "stats.json")
    probe = Probe()
    node = EdgeRosNode(RosNodeConfig(node_name="edge_test"))
    node.start()
    try:
        t0 = time.monotonic()
        node.wait_for_robots(timeout_s=20)
        FIGURES["discovery_s"] = round(time.monotonic() - t0, 2)
        yield node, probe, sims
    finally:
        node.close()
        probe.close()
        sims.finish()
        out = REPO / "artifacts" / "ros_latency.json"
        out.parent.mkdir(exist_ok=True)
        out.write_text(json.dumps(FIGURES, indent=2))
        print("\nmeasured:", json.dumps(FIGURES))


def _wait(
    predicate: Any, timeout_s: float, what: str, heartbeat: EdgeRosNode | None = None
) -> None:
    """Poll ``predicate``; with ``heartbeat``, act as the decision layer (rest decisions)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        if heartbeat is not None:
            heartbeat.heartbeat()
        time.sleep(0.01)


def _gripper_result(node: EdgeRosNode) -> dict[str, Any]:
    _wait(lambda: node.gripper_status().get("result") is not None, 5.0, "gripper result")
    return node.gripper_status()


def test_gripper_closes_then_opens(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    node, _, _ = world
    assert node.publish(GripperCommand(1.0)).status == "sent"
    closed = _gripper_result(node)
    assert closed["accepted"] and closed["result"]["reached_goal"]
    assert closed["result"]["position"] > 0.6  # knuckle near closed (0.7929 rad)
    FIGURES["gripper_goal_accept_ms"] = round(
        (closed["t_accepted_ns"] - closed["t_sent_ns"]) / 1e6, 2)
    FIGURES["gripper_close_s"] = round((closed["t_result_ns"] - closed["t_sent_ns"]) / 1e9, 3)
    assert node.publish(GripperCommand(0.0)).status == "sent"
    _wait(lambda: node.gripper_status()["goal"] == 0.0, 2.0, "open goal sent")
    opened = _gripper_result(node)
    assert opened["result"]["reached_goal"] and opened["result"]["position"] < 0.05


def test_joint_jog_moves_shoulder_pan_the_right_way(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    node, probe, _ = world
    start = node.joint_positions
    assert start is not None
    t_send = time.monotonic_ns()
    out = node.publish(JointJog("shoulder_pan_joint", 0.2))
    assert out.status == "sent", out.detail

    def moved() -> bool:
        with probe.lock:
            return any(t > t_send and p[0] > start[0] + 1e-4 for t, p in probe.joints)

    _wait(moved, 2.0, "shoulder_pan to move")
    with probe.lock:
        first = next(t for t, p in probe.joints if t > t_send and p[0] > start[0] + 1e-4)
    FIGURES["jog_to_first_motion_ms"] = round((first - t_send) / 1e6, 2)
    _wait(lambda: abs(node.joint_positions[0] - (start[0] + 0.2)) < 1e-3, 2.0, "jog to finish")
    end = node.joint_positions
    assert end[0] == pytest.approx(start[0] + 0.2, abs=1e-3)
    assert end[1:] == pytest.approx(start[1:], abs=1e-6)  # nothing else moved
    with probe.lock:
        assert probe.violations == []


def test_no_motion_while_program_not_running(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    node, probe, _ = world
    probe.set_running.publish(Bool(data=False))
    _wait(lambda: node.program_running is False, 2.0, "program_running false")
    before = node.joint_positions
    out = node.publish(JointJog("shoulder_pan_joint", 0.2))
    assert out.status == "refused" and "program not running" in out.detail
    node.stop("test")  # a stop must not send a trajectory either
    time.sleep(0.3)
    assert node.joint_positions == before
    probe.set_running.publish(Bool(data=True))
    _wait(lambda: node.program_running is True, 2.0, "program_running true")
    assert node.publish(JointJog("shoulder_pan_joint", -0.2)).status == "sent"
    _wait(lambda: abs(node.joint_positions[0] - (before[0] - 0.2)) < 1e-3, 2.0, "jog back")


def test_commands_beyond_limits_are_clamped_across_processes(
    world: tuple[EdgeRosNode, Probe, Sims],
) -> None:
    node, _, _ = world
    start = node.joint_positions
    far = (start[0] + 3.0, start[1], start[2] + 9.0, start[3], start[4], start[5])
    out = node.publish(JointTarget(far))
    assert out.status == "clamped"
    limits = node.config.arm_limits
    _wait(lambda: abs(node.joint_positions[0] - (start[0] + limits.max_step_rad)) < 1e-3, 3.0,
          "clamped target", heartbeat=node)
    elbow_hi = UR3_LIMITS[2].upper - limits.position_margin_rad
    assert node.joint_positions[2] == pytest.approx(
        min(start[2] + limits.max_step_rad, elbow_hi), abs=1e-3)
    assert node.publish(BaseVelocity(5.0, -9.0)).status == "clamped"
    time.sleep(0.2)
    node.stop("test")


def test_watchdog_stops_base_within_its_time(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    node, probe, _ = world
    timeout = node.config.motion_timeout_s
    stops: list[int] = []
    node.stop_listeners.append(lambda reason: stops.append(time.monotonic_ns()))
    t_first = time.monotonic_ns()
    for _ in range(10):  # a held gesture: the command repeats every 100 ms for 1 s
        node.publish(BaseVelocity(0.3, 0.0))
        time.sleep(0.1)
    node.publish(BaseVelocity(0.3, 0.0))
    t_last = time.monotonic_ns()  # decisions stop here
    with probe.lock:
        assert any(v > 0.25 for _, v, _ in probe.odom), "base never reached 0.3 m/s"
        t_moving = next(t for t, v, _ in probe.odom if t > t_first and v > 0)
    # Node -> base (which publishes odometry on each command) -> probe: two process hops.
    FIGURES["twist_to_odometry_ms"] = round((t_moving - t_first) / 1e6, 2)

    def stopped() -> bool:
        with probe.lock:
            return any(t > t_last and v == 0.0 and w == 0.0 for t, v, w in probe.odom)

    _wait(stopped, timeout + 1.0, "odometry at zero velocity")
    with probe.lock:
        t_zero = next(t for t, v, w in probe.odom if t > t_last and v == 0.0 and w == 0.0)
    latency = (t_zero - t_last) / 1e9
    FIGURES["watchdog_stop_latency_ms"] = round(latency * 1000, 1)
    # Of which: the node's watchdog firing, and the stop reaching the base and its odometry.
    FIGURES["watchdog_fire_ms"] = round((stops[0] - t_last) / 1e6, 1)
    FIGURES["stop_to_zero_odometry_ms"] = round((t_zero - stops[0]) / 1e6, 1)
    node.stop_listeners.clear()
    assert latency <= timeout + 0.1


def test_sigterm_stops_the_base_before_exit(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    _, probe, _ = world
    # A node in another process driving the base with a long watchdog, so only the signal
    # can stop it within the time asserted here.
    script = textwrap.dedent(
        """
        import time
        from drivers.ros.node import EdgeRosNode, RosNodeConfig
        from edge.commands import BaseVelocity
        node = EdgeRosNode(RosNodeConfig(node_name="sigterm_test", arm=False, gripper=False,
                                         motion_timeout_s=3.0))
        node.start()
        node.install_signal_handlers()
        node.wait_for_robots(10)
        print("READY", flush=True)
        try:
            while True:
                node.publish(BaseVelocity(0.2, 0.0))
                time.sleep(0.1)
        finally:
            node.close()
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=REPO, env=os.environ.copy())
    assert proc.stdout is not None
    ready = proc.stdout.readline()
    proc.stdout.close()
    assert ready.startswith("READY")
    t_ready = time.monotonic_ns()

    def driving() -> bool:
        with probe.lock:
            return any(t > t_ready and v > 0.15 for t, v, _ in probe.odom)

    _wait(driving, 3.0, "the base to drive")
    t_sig = time.monotonic_ns()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=5)

    def stopped() -> bool:
        with probe.lock:
            return any(t > t_sig and v == 0.0 for t, v, _ in probe.odom)

    _wait(stopped, 2.0, "zero velocity after SIGTERM")
    with probe.lock:
        t_zero = next(t for t, v, _ in probe.odom if t > t_sig and v == 0.0)
    FIGURES["sigterm_stop_latency_ms"] = round((t_zero - t_sig) / 1e6, 1)
    assert code == 128 + signal.SIGTERM
    # Well before the base's own 0.5 s brake: the node stopped it.
    assert (t_zero - t_sig) / 1e9 < 0.4


def test_simulated_robots_recorded_no_violation(world: tuple[EdgeRosNode, Probe, Sims]) -> None:
    node, _, sims = world
    node.stop("end of test")
    time.sleep(0.1)
    stats = sims.finish()
    assert stats["violations"] == 0, stats
    ur3 = stats["ur3"]
    assert ur3["ignored_not_running"] == 0  # the node sent nothing while not running
    assert ur3["trajectories"] >= 4
    # Every trajectory and gripper goal is stamped on receipt on this machine's monotonic
    # clock (edge-profile's window -> received): in order, and before now.
    receipts = ur3["receipts_ns"]
    assert len(receipts) == ur3["trajectories"] and receipts == sorted(receipts)
    assert 0 < receipts[0] and receipts[-1] < time.monotonic_ns()
    assert len(stats["robotiq"]["receipts_ns"]) >= len(stats["robotiq"]["history"])
    base = stats["base"]
    assert len(base["receipts_ns"]) == base["commands"] + base["stale_ignored"] > 0
    for lim, speed in zip(UR3_LIMITS, ur3["max_speed"], strict=True):
        assert speed <= lim.max_velocity * node.config.arm_limits.speed_fraction * 1.5 + 1e-6
    assert ur3["joint_state_rate_hz"] > 60  # 125 Hz asked; the figure itself is reported
    FIGURES["joint_state_rate_hz"] = ur3["joint_state_rate_hz"]
    history = stats["robotiq"]["history"]
    assert [h["goal_rad"] for h in history[:2]] == [pytest.approx(0.7929), 0.0]
    base = stats["base"]
    assert base["max_v"] <= node.config.base_limits.max_linear + 1e-9
    assert base["max_w"] <= node.config.base_limits.max_angular + 1e-9
    assert math.isfinite(base["distance"]) and base["distance"] > 0
