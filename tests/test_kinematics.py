"""UR3 kinematics: FK against known poses, FK/IK round trips, safe Cartesian steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from edge.commands import CartesianStep, JointTarget
from edge.errors import SafetyError
from edge.kinematics import (
    A2,
    A3,
    D1,
    D4,
    D5,
    D6,
    StepLimits,
    cartesian_step_target,
    check_joint_limits,
    forward,
    inverse,
    wrist_reach,
)

# A comfortable working pose: wrist about 32 cm from the shoulder, tool pointing down.
HOME = (0.3, -2.0, 2.0, -1.6, -math.pi / 2, 0.0)


def test_fk_at_zero_matches_the_dh_table() -> None:
    # All joints at zero: arm stretched along -x, wrist offsets along y and z.
    t = forward((0, 0, 0, 0, 0, 0))
    assert t[:3, 3] == pytest.approx([A2 + A3, -(D4 + D6), D1 - D5], abs=1e-12)


def test_fk_upright_pose() -> None:
    # shoulder_lift = -90 deg points the upper arm straight up.
    t = forward((0, -math.pi / 2, 0, -math.pi / 2, 0, 0))
    assert t[:3, 3] == pytest.approx([0.0, -(D4 + D6), D1 - A2 - A3 + D5], abs=1e-12)


def test_fk_rotation_is_orthonormal() -> None:
    r = forward(HOME)[:3, :3]
    assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


joint_angles = st.tuples(*(st.floats(-math.pi, math.pi) for _ in range(6)))


@settings(max_examples=300, deadline=None)
@given(joint_angles)
def test_ik_round_trip_on_random_reachable_poses(q: tuple[float, ...]) -> None:
    pose = forward(q)
    # Away from the wrist singularity (q5 = 0), q is one of the branches.
    assume(abs(math.sin(q[4])) > 1e-3)
    sols = inverse(pose)
    assert sols, "a pose made by FK must be reachable"
    for s in sols:
        assert forward(s) == pytest.approx(pose, abs=1e-6)
    wrapped = [math.remainder(v, 2 * math.pi) for v in q]
    best = min(sols, key=lambda s: max(abs(math.remainder(a - b, 2 * math.pi))
                                       for a, b in zip(s, wrapped, strict=True)))
    assert max(abs(math.remainder(a - b, 2 * math.pi))
               for a, b in zip(best, wrapped, strict=True)) < 1e-5


def test_ik_of_an_unreachable_pose_is_empty() -> None:
    pose = forward(HOME)
    pose[:3, 3] = [2.0, 0.0, 0.5]
    assert inverse(pose) == []


@pytest.mark.parametrize(("axis", "metres"), [("x", 0.05), ("x", -0.05), ("y", 0.05),
                                               ("y", -0.05), ("z", 0.05), ("z", -0.05)])
def test_step_moves_the_tool_by_the_step_keeping_orientation(axis: str, metres: float) -> None:
    target = cartesian_step_target(HOME, CartesianStep(axis, metres))
    assert isinstance(target, JointTarget)
    before, after = forward(HOME), forward(target.positions)
    delta = after[:3, 3] - before[:3, 3]
    expected = np.zeros(3)
    expected["xyz".index(axis)] = metres
    assert delta == pytest.approx(expected, abs=1e-6)
    assert after[:3, :3] == pytest.approx(before[:3, :3], abs=1e-6)
    # The nearest branch: every joint moves a few degrees at most.
    assert max(abs(a - b) for a, b in zip(target.positions, HOME, strict=True)) < 0.3


def test_step_keeps_joint_turns_near_current() -> None:
    # Shoulder pan one full turn round: the answer must stay on that turn, not jump 360 deg.
    current = (HOME[0] - 2 * math.pi, *HOME[1:])
    target = cartesian_step_target(current, CartesianStep("z", 0.02))
    assert abs(target.positions[0] - current[0]) < 0.3


def test_step_beyond_reach_is_refused_with_values() -> None:
    # Walk outwards along the tool's horizontal direction until the reach stops us.
    q = HOME
    with pytest.raises(SafetyError, match=r"mm reach"):
        for _ in range(40):
            q = cartesian_step_target(q, CartesianStep("y", -0.05)).positions
    assert wrist_reach(forward(q)) <= 0.5


def test_step_into_the_base_keep_out_is_refused() -> None:
    pose = forward(HOME)
    r = math.hypot(pose[0, 3], pose[1, 3])
    limits = StepLimits(min_radius_m=r - 0.01)
    axis = "x" if abs(pose[0, 3]) > abs(pose[1, 3]) else "y"
    toward = -0.05 * math.copysign(1.0, pose["xy".index(axis), 3])
    with pytest.raises(SafetyError, match="keep-out"):
        cartesian_step_target(HOME, CartesianStep(axis, toward), limits)


def test_step_that_would_leave_a_joint_limit_is_refused() -> None:
    # Elbow at the edge of its +-180 deg range (minus margin): no branch near it stays inside.
    q = (0.0, -1.0, math.pi - math.radians(2.05), -1.0, -math.pi / 2, 0.0)
    with pytest.raises(SafetyError, match="refused"):
        cartesian_step_target(q, CartesianStep("z", 0.05))


def test_joint_limit_check_names_the_joint() -> None:
    with pytest.raises(SafetyError, match="elbow_joint"):
        check_joint_limits((0, 0, 3.3, 0, 0, 0))
    check_joint_limits(HOME)


def test_bad_axis_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="axis"):
        cartesian_step_target(HOME, CartesianStep("w", 0.05))


def test_dh_constants_are_the_ur3_table() -> None:
    assert (D1, A2, A3, D4, D5, D6) == (0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(*(st.floats(-math.pi, math.pi) for _ in range(6))),
    st.sampled_from(["x", "y", "z"]),
    st.sampled_from([0.05, -0.05, 0.02, -0.1]),
)
def test_a_step_is_either_refused_or_exact_and_inside_every_limit(
    q: tuple[float, ...], axis: str, metres: float
) -> None:
    limits = StepLimits()
    try:
        target = cartesian_step_target(q, CartesianStep(axis, metres), limits)
    except SafetyError as exc:
        assert "refused" in str(exc)
        return
    t = target.positions
    check_joint_limits(t, limits)
    assert max(abs(a - b) for a, b in zip(t, q, strict=True)) <= limits.max_joint_delta_rad
    before, after = forward(q), forward(t)
    expected = before[:3, 3].copy()
    expected["xyz".index(axis)] += metres
    assert after[:3, 3] == pytest.approx(expected, abs=1e-6)
    assert after[:3, :3] == pytest.approx(before[:3, :3], abs=1e-6)
    assert wrist_reach(after) <= limits.reach_m
