"""Typed robot commands: what the decision layer asks for, before any ROS message exists.

The runtime produces these; only ``drivers.ros`` turns them into messages. Units are SI
(metres, radians, seconds) throughout.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

UR3_JOINTS: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


@dataclass(frozen=True)
class GripperCommand:
    """Move the gripper to ``position`` as a fraction: 0.0 fully open, 1.0 fully closed."""

    position: float
    max_effort: float = 0.0  # 0 lets the driver use its default force


@dataclass(frozen=True)
class JointJog:
    """Move one UR3 joint by ``delta_rad`` from where it is now."""

    joint: str
    delta_rad: float


@dataclass(frozen=True)
class JointTarget:
    """Move all six UR3 joints (order of ``UR3_JOINTS``) to ``positions`` in radians."""

    positions: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class CartesianStep:
    """Move the UR3 tool by ``metres`` along base-frame ``axis`` ("x", "y" or "z")."""

    axis: str
    metres: float


@dataclass(frozen=True)
class BaseVelocity:
    """Drive the base at ``v`` m/s forward and ``w`` rad/s counter-clockwise (REP-103)."""

    v: float
    w: float


@dataclass(frozen=True)
class Stop:
    """Stop every robot now: zero twist, hold the arm where it is, leave the gripper."""


Command = GripperCommand | JointJog | JointTarget | CartesianStep | BaseVelocity | Stop


def command_to_dict(command: Command | None) -> dict[str, Any] | None:
    """A JSON-ready form of a command: ``{"type": class name, **fields}``, or None for None."""
    if command is None:
        return None
    return {"type": type(command).__name__, **asdict(command)}
