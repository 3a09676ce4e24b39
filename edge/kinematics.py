"""UR3 forward and inverse kinematics from Universal Robots' DH table, and safe Cartesian steps.

Standard (distal) Denavit-Hartenberg: ``A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, joints
in the order of ``edge.commands.UR3_JOINTS``, base frame at the base joint with z up, tool frame
at the flange. The inverse is analytic (up to eight branches: shoulder left/right, wrist up/down,
elbow up/down); every branch is checked with the forward kinematics before it is used.

Pure numpy; no I/O, no state. A few tens of microseconds per call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from edge.commands import UR3_JOINTS, CartesianStep, JointTarget
from edge.errors import SafetyError

# Universal Robots' published UR3 table (metres, radians).
D1, A2, A3, D4, D5, D6 = 0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819
DH_A = (0.0, A2, A3, 0.0, 0.0, 0.0)
DH_D = (D1, 0.0, 0.0, D4, D5, D6)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

TWO_PI = 2.0 * math.pi
# ur_description config/ur3/joint_limits.yaml: +-360 deg except the elbow (+-180 deg, its cable
# and self-collision limit); wrist 3 is unlimited (None).
JOINT_LIMITS: tuple[tuple[float, float] | None, ...] = (
    (-TWO_PI, TWO_PI),
    (-TWO_PI, TWO_PI),
    (-math.pi, math.pi),
    (-TWO_PI, TWO_PI),
    (-TWO_PI, TWO_PI),
    None,
)
# Joint speed limits (rad/s) from the same file: 180 deg/s for the big joints, 360 for wrists.
JOINT_SPEED_LIMITS: tuple[float, ...] = tuple(
    math.radians(v) for v in (180, 180, 180, 360, 360, 360)
)
# A single-point JointTrajectory with zero end velocity is interpolated by the controller as a
# cubic from the current state; a cubic with zero velocity at both ends peaks at 1.5 times the
# mean velocity. The node stretches durations by this factor so the peak joint speed, not the
# mean, is in limits (drivers.ros.limits.plan_motion); edge.task bounds the tool's peak speed
# with it.
CUBIC_PEAK_FACTOR = 1.5
# UR3 reach is 500 mm (datasheet); see ``wrist_reach`` for how it is measured here.
REACH_M = 0.5

Joints = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class StepLimits:
    """What a Cartesian step may do; every default says why."""

    # The datasheet reach; beyond it the arm is stretched into the elbow singularity.
    reach_m: float = REACH_M
    # Inside this radius around the base axis the shoulder-offset IK has no solution and the
    # tool would pass over the base: refuse rather than flip the shoulder.
    min_radius_m: float = 0.12
    # A 5 cm step needs a few degrees per joint; a bigger jump means the nearest branch changed
    # (a singularity), which would swing the arm: refuse.
    max_joint_delta_rad: float = 0.6
    # Margin kept from every joint position limit.
    limit_margin_rad: float = math.radians(2.0)
    # The IK answer must put the tool within this distance of the target (FK check).
    tolerance_m: float = 1e-6

    def within(self, max_step_rad: float, position_margin_rad: float) -> StepLimits:
        """These limits, tightened to a motion planner's per-command step and position margin.

        A planner that clamps single joints of a joint target moves the tool somewhere else
        than the Cartesian step asked (issue 10: up to 30 mm off, in another direction), so a
        step is resolved only inside the planner's limits and refused otherwise.
        """
        return replace(
            self,
            max_joint_delta_rad=min(self.max_joint_delta_rad, max_step_rad),
            limit_margin_rad=max(self.limit_margin_rad, position_margin_rad),
        )


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(q: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """The 4x4 pose of the flange in the base frame for joint angles ``q`` (radians)."""
    if len(q) != 6:
        raise ValueError(f"UR3 has 6 joints, got {len(q)} values")
    t = np.eye(4)
    for i in range(6):
        t = t @ _dh(float(q[i]), DH_D[i], DH_A[i], DH_ALPHA[i])
    return t


def inverse(pose: np.ndarray, q6_hint: float = 0.0) -> list[Joints]:
    """All joint solutions (each angle in (-pi, pi]) that put the flange at ``pose`` (4x4).

    Solutions are verified by ``forward``; an empty list means unreachable. ``q6_hint`` is used
    for wrist 3 at the wrist singularity (q5 = 0), where only q4 + q6 is determined.
    """
    pose = np.asarray(pose, dtype=np.float64)
    p = pose[:3, 3]
    x_axis, y_axis = pose[:3, 0], pose[:3, 1]
    wrist = p - D6 * pose[:3, 2]  # origin of frame 5
    r = math.hypot(wrist[0], wrist[1])
    if r < abs(D4):
        return []
    psi = math.atan2(wrist[1], wrist[0])
    phi = math.asin(D4 / r)
    out: list[Joints] = []
    for q1 in (psi + phi, psi + math.pi - phi):
        s1, c1 = math.sin(q1), math.cos(q1)
        # z1 = (s1, -c1, 0): the tool's z1 coordinate is d4 + d6 cos q5.
        c5 = (p[0] * s1 - p[1] * c1 - D4) / D6
        if abs(c5) > 1.0 + 1e-9:
            continue
        base5 = math.acos(max(-1.0, min(1.0, c5)))
        for q5 in (base5, -base5):
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = q6_hint
            else:
                # z1 seen from the tool frame is (s5 c6, -s5 s6, c5).
                q6 = math.atan2(
                    -(y_axis[0] * s1 - y_axis[1] * c1) / s5, (x_axis[0] * s1 - x_axis[1] * c1) / s5
                )
            t01 = _dh(q1, DH_D[0], DH_A[0], DH_ALPHA[0])
            t45 = _dh(q5, DH_D[4], DH_A[4], DH_ALPHA[4])
            t56 = _dh(q6, DH_D[5], DH_A[5], DH_ALPHA[5])
            t14 = np.linalg.solve(t01, pose) @ np.linalg.inv(t45 @ t56)
            px, py = t14[0, 3], t14[1, 3]
            c3 = (px * px + py * py - A2 * A2 - A3 * A3) / (2.0 * A2 * A3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            base3 = math.acos(max(-1.0, min(1.0, c3)))
            q234 = math.atan2(t14[1, 0], t14[0, 0])
            for q3 in (base3, -base3):
                q2 = math.atan2(py, px) - math.atan2(A3 * math.sin(q3), A2 + A3 * math.cos(q3))
                q4 = q234 - q2 - q3
                q = tuple(_wrap(v) for v in (q1, q2, q3, q4, q5, q6))
                if _pose_error(forward(q), pose) < 1e-6:
                    out.append(q)  # type: ignore[arg-type]
    return out


def _wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    w = math.remainder(a, TWO_PI)
    return math.pi if w == -math.pi else w


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]) + np.linalg.norm(a[:3, :3] - b[:3, :3]))


def _nearest_equivalent(
    q: Joints, current: Joints, limits: StepLimits
) -> Joints | None:
    """Shift each angle by multiples of 2 pi to lie nearest ``current`` within the limits."""
    out = []
    for i, (v, c) in enumerate(zip(q, current, strict=True)):
        v = c + _wrap(v - c)
        lim = JOINT_LIMITS[i]
        if lim is not None:
            lo, hi = lim[0] + limits.limit_margin_rad, lim[1] - limits.limit_margin_rad
            if not lo <= v <= hi:
                # The other equivalent may be inside (only possible for +-360 deg joints).
                alt = v - TWO_PI if v > hi else v + TWO_PI
                if not lo <= alt <= hi:
                    return None
                v = alt
        out.append(v)
    return tuple(out)  # type: ignore[return-value]


def wrist_reach(pose: np.ndarray) -> float:
    """Distance (m) from the shoulder joint (base axis, height d1) to the wrist centre.

    The wrist centre is the flange minus d6 along the tool axis, so the figure does not depend
    on how the tool is turned; at full stretch it reaches about 554 mm, and the 500 mm limit
    keeps the arm out of the stretched elbow singularity.
    """
    wrist = pose[:3, 3] - D6 * pose[:3, 2]
    return float(np.linalg.norm(wrist - np.array([0.0, 0.0, D1])))


def check_joint_limits(q: tuple[float, ...], limits: StepLimits | None = None) -> None:
    """Raise ``SafetyError`` naming the joint, value and limit if ``q`` is outside a limit."""
    limits = limits or StepLimits()
    for name, v, lim in zip(UR3_JOINTS, q, JOINT_LIMITS, strict=True):
        if lim is None:
            continue
        lo, hi = lim[0] + limits.limit_margin_rad, lim[1] - limits.limit_margin_rad
        if not lo <= v <= hi:
            raise SafetyError(
                f"{name} = {math.degrees(v):.1f} deg is outside its limit"
                f" [{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg; jog it back first"
            )


def cartesian_step_target(
    current: tuple[float, ...], step: CartesianStep, limits: StepLimits | None = None
) -> JointTarget:
    """Joint target that moves the flange by ``step`` (base frame) keeping its orientation.

    Picks the IK branch nearest ``current`` and raises ``SafetyError`` (with the reason and the
    values) when the target leaves the workspace, hits a joint limit, or needs a joint jump
    larger than ``limits.max_joint_delta_rad``. Pure computation, never blocks.
    """
    if len(current) != 6:
        raise ValueError(f"need 6 current joint angles, got {len(current)}")
    axis = step.axis.lower()
    if axis not in ("x", "y", "z"):
        raise ValueError(f"CartesianStep axis must be x, y or z, got {step.axis!r}")
    target = forward(tuple(float(v) for v in current))
    target[{"x": 0, "y": 1, "z": 2}[axis], 3] += step.metres
    return pose_target(current, target, limits, what=f"step {axis}{step.metres:+.3f} m")


def pose_target(
    current: tuple[float, ...], target: np.ndarray, limits: StepLimits | None = None,
    what: str = "target",
) -> JointTarget:
    """Joint target that puts the flange at ``target`` (4x4, base frame), nearest ``current``.

    The same checks as a Cartesian step (reach, keep-out radius, joint limits, the largest
    joint jump, the FK check); a ``SafetyError`` starts with ``what`` ("<what> refused: ...")
    and names the values. Pure computation, never blocks.
    """
    limits = limits or StepLimits()
    if len(current) != 6:
        raise ValueError(f"need 6 current joint angles, got {len(current)}")
    cur: Joints = tuple(float(v) for v in current)  # type: ignore[assignment]
    target = np.asarray(target, dtype=np.float64)
    pos = target[:3, 3]
    reach = wrist_reach(target)
    if reach > limits.reach_m:
        raise SafetyError(
            f"{what} refused: the wrist would be {reach * 1000:.0f} mm"
            f" from the shoulder, beyond the {limits.reach_m * 1000:.0f} mm reach; step back"
        )
    radius = math.hypot(pos[0], pos[1])
    if radius < limits.min_radius_m:
        raise SafetyError(
            f"{what} refused: the tool would be {radius * 1000:.0f} mm"
            f" from the base axis, inside the {limits.min_radius_m * 1000:.0f} mm keep-out"
        )
    candidates = []
    for q in inverse(target, q6_hint=cur[5]):
        near = _nearest_equivalent(q, cur, limits)
        if near is not None:
            candidates.append(near)
    if not candidates:
        raise SafetyError(
            f"{what} refused: no joint solution for tool position"
            f" {np.round(pos, 4).tolist()} within the joint limits"
        )
    best = min(candidates, key=lambda q: sum(abs(a - b) for a, b in zip(q, cur, strict=True)))
    jump = max(abs(a - b) for a, b in zip(best, cur, strict=True))
    if jump > limits.max_joint_delta_rad:
        worst = max(range(6), key=lambda i: abs(best[i] - cur[i]))
        raise SafetyError(
            f"{what} refused: {UR3_JOINTS[worst]} would move"
            f" {math.degrees(jump):.1f} deg (limit {math.degrees(limits.max_joint_delta_rad):.1f}"
            f" deg per step), the arm is near a singularity; jog the joints instead"
        )
    if _pose_error(forward(best), target) > limits.tolerance_m:
        raise SafetyError(f"{what} refused: IK check failed")
    return JointTarget(best)
