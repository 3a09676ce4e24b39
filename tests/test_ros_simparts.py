"""The simulated robots' models in this process: wheel kinematics, stale stamps, registers."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from edge.commands import UR3_JOINTS  # noqa: E402
from firmware_sim.robots.base import (  # noqa: E402
    BaseSim,
    BaseSimConfig,
    body_velocity,
    wheel_speeds,
)
from firmware_sim.robots.robotiq import Registers  # noqa: E402
from firmware_sim.robots.ur3 import HOME, UR3Sim, UR3SimConfig  # noqa: E402


@pytest.fixture()
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    ctx.try_shutdown()


@given(v=st.floats(-2, 2), w=st.floats(-5, 5))
def test_wheel_speeds_round_trip(v: float, w: float) -> None:
    r, track = 0.05, 0.3
    w_r, w_l = wheel_speeds(v, w, r, track)
    assert w_r == pytest.approx((2 * v + w * track) / (2 * r))
    assert body_velocity(w_r, w_l, r, track) == pytest.approx((v, w), abs=1e-9)


def test_turning_left_spins_the_right_wheel_faster() -> None:
    w_r, w_l = wheel_speeds(0.0, 1.0, 0.05, 0.3)  # REP-103: +z turns left
    assert w_r > 0 > w_l


def test_base_ignores_stale_stamps_and_brakes(context: Context) -> None:
    base = BaseSim(context, BaseSimConfig(cmd_topic="/simparts/cmd_vel",
                                          odom_topic="/simparts/odom"))
    now = base.node.get_clock().now()
    old = TwistStamped()
    old.header.stamp = (now - Duration(seconds=1.0)).to_msg()
    old.twist.linear.x = 0.3
    base._on_stamped(old)
    assert base.counts["stale_ignored"] == 1 and base.v == 0.0
    fresh = TwistStamped()  # zero stamp means now
    fresh.twist.linear.x = 0.3
    fresh.twist.angular.z = 0.5
    base._on_stamped(fresh)
    assert (base.v, base.w) == pytest.approx((0.3, 0.5))
    base._last_cmd -= 0.6  # 0.6 s of silence
    base._tick()
    assert (base.v, base.w) == (0.0, 0.0) and base.counts["brakes"] == 1
    base.node.destroy_node()


def test_robotiq_status_bytes() -> None:
    reg = Registers(rGTO=1, rPR=200, gOBJ=3, gPO=198.6, gCU=12)
    data = reg.status_bytes()
    assert data[0] == 0x01 | 0x08 | (3 << 4) | (3 << 6)
    assert data[3] == 200 and data[4] == 199 and data[5] == 12


def _trajectory(positions: tuple[float, ...], seconds: float,
                names: tuple[str, ...] = UR3_JOINTS) -> JointTrajectory:
    msg = JointTrajectory(joint_names=list(names))
    sec = int(seconds)
    point = JointTrajectoryPoint(positions=list(positions), velocities=[0.0] * 6)
    point.time_from_start.sec = sec
    point.time_from_start.nanosec = int((seconds - sec) * 1e9)
    msg.points = [point]
    return msg


def test_ur3_records_violations_and_never_moves_too_fast(context: Context) -> None:
    sim = UR3Sim(context, UR3SimConfig(trajectory_topic="/simparts/traj",
                                       joint_states_topic="/simparts/joint_states",
                                       program_running_topic="/simparts/running"))
    target = (1.0, *HOME[1:])  # 1 rad of shoulder_pan in 0.1 s: 10 rad/s > pi
    sim._on_trajectory(_trajectory(target, 0.1))
    assert len(sim.violations.items) == 1
    assert "shoulder_pan_joint mean velocity" in sim.violations.items[0]["detail"]
    t_end = time.monotonic() + 0.2
    while time.monotonic() < t_end:
        sim._tick()
        time.sleep(0.008)
    assert max(sim.max_speed) <= math.pi + 1e-9  # it moved at most at the limit
    assert 0.0 < sim.q[0] < 1.0
    # Missing joints are refused and recorded.
    sim._on_trajectory(_trajectory(HOME, 1.0, names=UR3_JOINTS[:5] + ("gripper",)))
    assert sim.counts["rejected"] == 1 and sim.violations.items[-1]["what"] == "joint_names"
    sim.node.destroy_node()
