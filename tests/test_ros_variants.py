"""The other profile choices, across processes: ParallelGripperCommand and a plain Twist base."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402

from drivers.ros import qos  # noqa: E402
from drivers.ros.node import EdgeRosNode, RosNodeConfig  # noqa: E402
from edge.commands import BaseVelocity, GripperCommand  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def test_parallel_gripper_and_plain_twist(tmp_path: Path) -> None:
    stats = tmp_path / "stats.json"
    action = "/variant_gripper/gripper_cmd"
    sims = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim.robots", "--robots", "robotiq,base",
         "--gripper-interface", "parallel_gripper_command", "--gripper-action", action,
         "--base-twist", "plain", "--base-topic", "/variant/cmd_vel",
         "--odom-topic", "/variant/odom", "--stats", str(stats)],
        stdout=subprocess.PIPE, text=True, cwd=REPO,
    )
    assert sims.stdout is not None
    try:
        assert sims.stdout.readline().startswith("READY robotiq,base")
        cfg = RosNodeConfig(
            node_name="variant_test", arm=False, gripper_action=action,
            gripper_interface="parallel_gripper_command", base_twist="plain",
            base_topic="/variant/cmd_vel",
        )
        with EdgeRosNode(cfg) as node:
            node.wait_for_robots(timeout_s=20)
            speeds: list[float] = []
            lock = threading.Lock()

            def on_odom(msg: Odometry) -> None:
                with lock:
                    speeds.append(msg.twist.twist.linear.x)

            node.node.create_subscription(Odometry, "/variant/odom", on_odom, qos.SENSOR_DATA)
            assert node.publish(GripperCommand(0.5)).status == "sent"
            deadline = time.monotonic() + 5
            while node.gripper_status().get("result") is None and time.monotonic() < deadline:
                time.sleep(0.01)
            result = node.gripper_status()["result"]
            assert result["reached_goal"]
            assert result["position"] == pytest.approx(0.5 * 0.7929, abs=0.01)
            for _ in range(5):
                node.publish(BaseVelocity(0.2, 0.0))
                time.sleep(0.1)
            with lock:
                assert max(speeds) == pytest.approx(0.2, abs=1e-6)
    finally:
        sims.send_signal(signal.SIGINT)
        out, _ = sims.communicate(timeout=20)
    summary = json.loads(stats.read_text())
    assert summary["violations"] == 0
    assert summary["robotiq"]["succeeded"] == 1
    assert summary["base"]["commands"] >= 5
    assert "VIOLATIONS 0" in out
