"""Robot limits and the pure code that keeps every command inside them.

No ROS here: the node and the simulated robots both use these functions, and the property
tests drive them with random command streams. Units are SI (rad, rad/s, m/s, s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from edge.commands import UR3_JOINTS
from edge.errors import ConfigError, SafetyError
from edge.kinematics import CUBIC_PEAK_FACTOR

TWO_PI = 2.0 * math.pi



@dataclass(frozen=True)
class JointLimit:
    """Position and velocity limits of one joint (``ur_description`` joint_limits.yaml)."""

    name: str
    lower: float
    upper: float
    max_velocity: float


# UR3 (CB3) limits from ur_description config/ur3/joint_limits.yaml: exceeding a position limit
# faults the controller; exceeding a velocity limit makes it refuse or protective-stop.
UR3_LIMITS: tuple[JointLimit, ...] = (
    JointLimit("shoulder_pan_joint", -TWO_PI, TWO_PI, math.pi),  # +-360 deg, 180 deg/s
    JointLimit("shoulder_lift_joint", -TWO_PI, TWO_PI, math.pi),  # +-360 deg, 180 deg/s
    JointLimit("elbow_joint", -math.pi, math.pi, math.pi),  # +-180 deg (cable), 180 deg/s
    JointLimit("wrist_1_joint", -TWO_PI, TWO_PI, TWO_PI),  # +-360 deg, 360 deg/s
    JointLimit("wrist_2_joint", -TWO_PI, TWO_PI, TWO_PI),  # +-360 deg, 360 deg/s
    JointLimit("wrist_3_joint", -math.inf, math.inf, TWO_PI),  # unlimited turns, 360 deg/s
)
assert tuple(j.name for j in UR3_LIMITS) == UR3_JOINTS


@dataclass(frozen=True)
class ArmLimits:
    """How far inside the UR3's limits the node keeps its trajectories."""

    joints: tuple[JointLimit, ...] = UR3_LIMITS
    # Stay this far off each position limit: at the hard limit the controller faults and the
    # arm needs a manual reset.
    position_margin_rad: float = 0.02
    # Gesture jogs run at this fraction of the rated joint speed: a person stands next to an arm
    # driven by an uncertain classifier.
    speed_fraction: float = 0.5
    # One command never moves any joint further than this: a misrecognised gesture must not
    # swing the arm across the cell.
    max_step_rad: float = 0.5
    # Shortest trajectory: below this the controller's interpolation would demand large
    # accelerations for even tiny moves.
    min_duration_s: float = 0.1
    # time_from_start of the stop trajectory (one point at the current positions): short, so the
    # arm stops now, but not zero, which the controller rejects.
    hold_duration_s: float = 0.1

    def __post_init__(self) -> None:
        if len(self.joints) != len(UR3_JOINTS):
            raise ConfigError(f"arm limits: joints has {len(self.joints)} entries, need 6")
        _check_range("arm.position_margin_rad", self.position_margin_rad, 0.0, 0.5)
        _check_range("arm.speed_fraction", self.speed_fraction, 0.01, 1.0)
        _check_range("arm.max_step_rad", self.max_step_rad, 0.001, math.pi)
        _check_range("arm.min_duration_s", self.min_duration_s, 0.008, 10.0)
        _check_range("arm.hold_duration_s", self.hold_duration_s, 0.008, 1.0)


@dataclass(frozen=True)
class BaseLimits:
    """Velocity and acceleration limits of the diff-drive base."""

    # Walking pace: the base drives among people on an EMG classifier's decisions.
    max_linear: float = 0.5  # m/s
    max_angular: float = 1.0  # rad/s
    # Ramp limits so a recognised gesture never jerks the base (wheel slip, tipping loads).
    max_linear_accel: float = 1.0  # m/s^2
    max_angular_accel: float = 2.0  # rad/s^2
    # A ramp step never assumes more elapsed time than this, so a command after a long idle
    # period still starts from a ramp, not a jump.
    max_step_s: float = 0.1

    def __post_init__(self) -> None:
        _check_range("base.max_linear", self.max_linear, 0.0, 3.0)
        _check_range("base.max_angular", self.max_angular, 0.0, 6.0)
        _check_range("base.max_linear_accel", self.max_linear_accel, 0.01, 20.0)
        _check_range("base.max_angular_accel", self.max_angular_accel, 0.01, 40.0)
        _check_range("base.max_step_s", self.max_step_s, 0.001, 1.0)


@dataclass(frozen=True)
class GripperLimits:
    """Robotiq 2F position and force range as the action interface sees them."""

    # Knuckle angle at fully closed: 0.7929 rad on a 2F-85, 0.695 on a 2F-140 (0 is open).
    closed_position_rad: float = 0.7929
    # Largest max_effort sent; 2F-85 grip force tops out near 235 N.
    max_effort: float = 235.0

    def __post_init__(self) -> None:
        _check_range("gripper.closed_position_rad", self.closed_position_rad, 0.1, 1.5)
        _check_range("gripper.max_effort", self.max_effort, 0.0, 1000.0)


def _check_range(name: str, value: float, low: float, high: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        raise ConfigError(f"{name} = {value!r} is out of range; allowed {low} .. {high}")


@dataclass(frozen=True)
class JointMotion:
    """A planned single-point trajectory: where all six joints go and how long it takes."""

    positions: tuple[float, ...]
    duration_s: float
    clamped: bool = False
    notes: tuple[str, ...] = field(default_factory=tuple)


def _finite_six(name: str, values: Sequence[float]) -> tuple[float, ...]:
    if len(values) != len(UR3_JOINTS):
        raise SafetyError(f"{name} has {len(values)} joint values; the UR3 needs 6")
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise SafetyError(f"{name} {out} contains a non-finite value; refused")
    return out


def plan_motion(
    current: Sequence[float], target: Sequence[float], limits: ArmLimits = ArmLimits()
) -> JointMotion:
    """Plan a move from ``current`` to ``target`` that respects every limit.

    Each joint's step is clamped to ``max_step_rad`` and its target to the position range less
    the margin; the duration makes every joint's cubic peak velocity at most
    ``speed_fraction`` of its limit. Raises SafetyError when nothing would move (already at the
    limit in the asked direction) or an input is not six finite numbers.
    """
    q0 = _finite_six("current position", current)
    q1 = _finite_six("target", target)
    clamped = False
    notes: list[str] = []
    goal: list[float] = []
    duration = limits.min_duration_s
    for lim, a, b in zip(limits.joints, q0, q1, strict=True):
        step = b - a
        if abs(step) > limits.max_step_rad:
            step = math.copysign(limits.max_step_rad, step)
            clamped = True
            notes.append(f"{lim.name} step clamped to {step:+.3f} rad")
        want = a + step
        lo = lim.lower + limits.position_margin_rad
        hi = lim.upper - limits.position_margin_rad
        # A joint already inside the margin band (moved there by hand) may stay or move back
        # in, never further out; a joint not asked to move never moves.
        bounded = min(max(want, min(lo, a)), max(hi, a))
        if bounded != want:
            clamped = True
            notes.append(f"{lim.name} target {want:+.3f} clamped to {bounded:+.3f} rad")
        goal.append(bounded)
        speed = lim.max_velocity * limits.speed_fraction
        duration = max(duration, CUBIC_PEAK_FACTOR * abs(bounded - a) / speed)
    if all(abs(g - a) < 1e-6 for g, a in zip(goal, q0, strict=True)) and any(
        abs(b - a) >= 1e-6 for b, a in zip(q1, q0, strict=True)
    ):
        raise SafetyError(
            "refused: every joint asked to move is at its limit "
            f"({'; '.join(notes) or 'no room left'})"
        )
    return JointMotion(tuple(goal), duration, clamped, tuple(notes))


def jog_target(current: Sequence[float], joint: str, delta_rad: float) -> tuple[float, ...]:
    """Target positions for moving ``joint`` by ``delta_rad`` from ``current`` (not yet clamped)."""
    if joint not in UR3_JOINTS:
        raise SafetyError(f"unknown joint {joint!r}; the UR3's are {', '.join(UR3_JOINTS)}")
    if not math.isfinite(delta_rad):
        raise SafetyError(f"jog of {joint} by {delta_rad!r} rad refused: not finite")
    index = UR3_JOINTS.index(joint)
    out = list(current)
    out[index] = out[index] + delta_rad
    return tuple(out)


def trajectory_violations(
    start: Sequence[float],
    positions: Sequence[float],
    velocities: Sequence[float],
    duration_s: float,
    joints: Sequence[JointLimit] = UR3_LIMITS,
    tolerance: float = 1e-6,
) -> list[str]:
    """What in a single-point trajectory exceeds a UR3 limit (empty when none does).

    ``start`` is where the arm is when the point arrives; the mean velocity to reach the point
    in ``duration_s`` and any commanded velocity must be within the velocity limit, the point
    within the position range. Used by the simulated UR3 to record violations.
    """
    problems: list[str] = []
    for i, lim in enumerate(joints):
        p = positions[i]
        if not math.isfinite(p) or p < lim.lower - tolerance or p > lim.upper + tolerance:
            problems.append(f"{lim.name} position {p:+.4f} outside [{lim.lower}, {lim.upper}]")
        if velocities and abs(velocities[i]) > lim.max_velocity + tolerance:
            problems.append(f"{lim.name} velocity {velocities[i]:+.4f} > {lim.max_velocity}")
        if duration_s <= 0.0:
            if abs(p - start[i]) > tolerance:
                problems.append(f"{lim.name} asked to move {p - start[i]:+.4f} rad in 0 s")
        else:
            mean = abs(p - start[i]) / duration_s
            if mean > lim.max_velocity * (1.0 + tolerance):
                problems.append(
                    f"{lim.name} mean velocity {mean:.4f} rad/s > {lim.max_velocity:.4f}"
                )
    return problems


class TwistLimiter:
    """Clamps (v, w) to the base's velocity limits and ramps changes by its acceleration limits.

    ``step`` is called at the publishing rate; a stop (``reset``) is never ramped: it goes to
    zero at once and leaves deceleration to the base controller's own limits.
    """

    def __init__(self, limits: BaseLimits = BaseLimits()) -> None:
        self.limits = limits
        self.v = 0.0
        self.w = 0.0
        self._t_s: float | None = None

    def reset(self, t_s: float | None = None) -> None:
        self.v = 0.0
        self.w = 0.0
        self._t_s = t_s

    def step(self, v_target: float, w_target: float, t_s: float) -> tuple[float, float]:
        """Next (v, w) toward the target at monotonic time ``t_s`` (seconds)."""
        lim = self.limits
        if not (math.isfinite(v_target) and math.isfinite(w_target)):
            v_target, w_target = 0.0, 0.0
        v_target = min(max(v_target, -lim.max_linear), lim.max_linear)
        w_target = min(max(w_target, -lim.max_angular), lim.max_angular)
        dt = lim.max_step_s if self._t_s is None else t_s - self._t_s
        dt = min(max(dt, 0.0), lim.max_step_s)
        self._t_s = t_s
        self.v += min(max(v_target - self.v, -lim.max_linear_accel * dt), lim.max_linear_accel * dt)
        self.w += min(
            max(w_target - self.w, -lim.max_angular_accel * dt), lim.max_angular_accel * dt
        )
        return self.v, self.w


def gripper_position(fraction: float, limits: GripperLimits = GripperLimits()) -> float:
    """Knuckle angle (rad) for a closing fraction, clamped to 0 (open) .. fully closed."""
    if not math.isfinite(fraction):
        raise SafetyError(f"gripper position {fraction!r} refused: not finite")
    return min(max(fraction, 0.0), 1.0) * limits.closed_position_rad


def gripper_effort(effort: float, limits: GripperLimits = GripperLimits()) -> float:
    """max_effort clamped to 0 .. the gripper's limit (0 lets the driver use its default)."""
    if not math.isfinite(effort):
        raise SafetyError(f"gripper max_effort {effort!r} refused: not finite")
    return min(max(effort, 0.0), limits.max_effort)
