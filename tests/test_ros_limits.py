"""Property tests of the pure limit code: whatever is asked, nothing beyond a limit goes out."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.ros.limits import (
    CUBIC_PEAK_FACTOR,
    UR3_LIMITS,
    ArmLimits,
    BaseLimits,
    GripperLimits,
    TwistLimiter,
    gripper_effort,
    gripper_position,
    jog_target,
    plan_motion,
    trajectory_violations,
)
from edge.commands import UR3_JOINTS
from edge.errors import ConfigError, SafetyError

ARM = ArmLimits()
EPS = 1e-9

# Where the arm may be: anywhere inside the hard limits (wrist 3 within a few turns).
positions = st.tuples(
    *[
        st.floats(
            max(lim.lower, -4 * math.pi), min(lim.upper, 4 * math.pi), allow_nan=False
        )
        for lim in UR3_LIMITS
    ]
)
# What may be asked: anything finite, including absurd values.
wild = st.floats(-1e6, 1e6, allow_nan=False)
targets = st.tuples(*[wild] * 6)


def _inside(motion_positions: tuple[float, ...], current: tuple[float, ...]) -> None:
    for lim, p, a in zip(UR3_LIMITS, motion_positions, current, strict=True):
        lo, hi = lim.lower + ARM.position_margin_rad, lim.upper - ARM.position_margin_rad
        # Either inside the soft range, or not moved further out than where it already was.
        assert lo - EPS <= p <= hi + EPS or min(a, lo) - EPS <= p <= max(a, hi) + EPS
        assert abs(p - a) <= ARM.max_step_rad + EPS


@given(current=positions, target=targets)
@settings(max_examples=400, deadline=None)
def test_plan_motion_never_exceeds_position_or_velocity(
    current: tuple[float, ...], target: tuple[float, ...]
) -> None:
    try:
        motion = plan_motion(current, target, ARM)
    except SafetyError:
        return  # refusing is always allowed
    _inside(motion.positions, current)
    assert motion.duration_s >= ARM.min_duration_s
    for lim, p, a in zip(UR3_LIMITS, motion.positions, current, strict=True):
        # Peak of the controller's cubic within the commanded fraction of the limit.
        peak = CUBIC_PEAK_FACTOR * abs(p - a) / motion.duration_s
        assert peak <= lim.max_velocity * ARM.speed_fraction * (1 + 1e-9)
    # The simulated UR3's check agrees.
    assert trajectory_violations(current, motion.positions, [0.0] * 6, motion.duration_s) == []


@given(current=positions, joint=st.sampled_from(UR3_JOINTS), delta=wild)
@settings(max_examples=300, deadline=None)
def test_jogs_stay_inside(current: tuple[float, ...], joint: str, delta: float) -> None:
    try:
        motion = plan_motion(current, jog_target(current, joint, delta), ARM)
    except SafetyError:
        return
    _inside(motion.positions, current)
    moved = [i for i, (p, a) in enumerate(zip(motion.positions, current, strict=True))
             if abs(p - a) > 0]
    assert moved in ([], [UR3_JOINTS.index(joint)])
    if moved:
        # The right way: never opposite to the asked direction.
        i = moved[0]
        assert math.copysign(1, motion.positions[i] - current[i]) == math.copysign(1, delta)


def test_jog_at_the_limit_is_refused() -> None:
    at_limit = (UR3_LIMITS[0].upper - ARM.position_margin_rad, -1.57, 1.57, -1.57, -1.57, 0.0)
    with pytest.raises(SafetyError, match="limit"):
        plan_motion(at_limit, jog_target(at_limit, "shoulder_pan_joint", 0.1), ARM)
    # The other way is fine.
    motion = plan_motion(at_limit, jog_target(at_limit, "shoulder_pan_joint", -0.1), ARM)
    assert motion.positions[0] == pytest.approx(at_limit[0] - 0.1)


@pytest.mark.parametrize(
    "bad", [(0.0,) * 5, (math.nan, 0, 0, 0, 0, 0), (math.inf, 0, 0, 0, 0, 0)]
)
def test_bad_targets_are_refused(bad: tuple[float, ...]) -> None:
    with pytest.raises(SafetyError):
        plan_motion((0.0,) * 6, bad, ARM)


def test_unknown_joint_is_refused() -> None:
    with pytest.raises(SafetyError, match="unknown joint 'elbow'"):
        jog_target((0.0,) * 6, "elbow", 0.1)


@given(
    steps=st.lists(
        st.tuples(
            st.floats(-100, 100, allow_nan=False),
            st.floats(-100, 100, allow_nan=False),
            st.floats(0.0, 2.0, allow_nan=False),
            st.booleans(),
        ),
        min_size=1,
        max_size=60,
    )
)
@settings(max_examples=300, deadline=None)
def test_twist_limiter_clamps_and_ramps(steps: list[tuple[float, float, float, bool]]) -> None:
    lim = BaseLimits()
    limiter = TwistLimiter(lim)
    t = 0.0
    prev = (0.0, 0.0)
    fresh = True  # a new limiter's first step may assume max_step_s
    for v, w, dt, stop in steps:
        t += dt
        if stop:
            limiter.reset(t)
            prev = (0.0, 0.0)
            fresh = False
            continue
        out = limiter.step(v, w, t)
        assert abs(out[0]) <= lim.max_linear + EPS
        assert abs(out[1]) <= lim.max_angular + EPS
        step_dt = lim.max_step_s if fresh else min(dt, lim.max_step_s)
        fresh = False
        assert abs(out[0] - prev[0]) <= lim.max_linear_accel * step_dt + EPS
        assert abs(out[1] - prev[1]) <= lim.max_angular_accel * step_dt + EPS
        prev = out


def test_twist_limiter_reaches_target_and_ignores_nan() -> None:
    limiter = TwistLimiter(BaseLimits())
    for k in range(1, 40):
        out = limiter.step(0.3, -0.5, k * 0.05)
    assert out == pytest.approx((0.3, -0.5))
    # A non-finite request means stop: ramp toward zero (0.1 s at 1 m/s^2, 2 rad/s^2).
    assert limiter.step(math.nan, 1.0, 2.05) == pytest.approx((0.2, -0.3))


@given(fraction=wild, effort=wild)
def test_gripper_clamps(fraction: float, effort: float) -> None:
    g = GripperLimits()
    assert 0.0 <= gripper_position(fraction, g) <= g.closed_position_rad
    assert 0.0 <= gripper_effort(effort, g) <= g.max_effort


def test_gripper_refuses_nan() -> None:
    with pytest.raises(SafetyError):
        gripper_position(math.nan)


def test_limits_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"arm.speed_fraction = 1.5 .*0.01 .. 1.0"):
        ArmLimits(speed_fraction=1.5)
    with pytest.raises(ConfigError, match="base.max_linear"):
        BaseLimits(max_linear=-1.0)


def test_trajectory_violations_reports_each_excess() -> None:
    start = (0.0,) * 6
    too_fast = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # 1 rad in 0.1 s = 10 rad/s > pi
    problems = trajectory_violations(start, too_fast, [], 0.1)
    assert len(problems) == 1 and "shoulder_pan_joint mean velocity" in problems[0]
    beyond = (0.0, 0.0, 4.0, 0.0, 0.0, 0.0)  # elbow beyond +-pi
    assert any("elbow_joint position" in p for p in trajectory_violations(start, beyond, [], 10))
