"""Gesture-to-command maps (defaults and profile tables) and the diff-drive rate limiter.

A map is a plain ``dict[str, Command]``: gesture name to the command its firing sends. A
``BaseVelocity`` in a map is a *target*; ``GestureMapper`` passes it through ``DriveLimiter`` so
the base never exceeds its velocity or acceleration limits whatever the recogniser does.

Profiles write actions as small TOML tables (see ``parse_action``)::

    hand_close = { kind = "gripper", position = 1.0 }
    wrist_flexion = { kind = "joint", joint = "shoulder_pan", delta_deg = 5.0 }
    ulnar_deviation = { kind = "cartesian", axis = "z", metres = -0.05 }
    radial_deviation = { kind = "drive", v = 0.15, w = 0.0 }
    fist = { kind = "stop" }
    start = { kind = "pose", joints_deg = [0.0, -90.0, 90.0, -90.0, -90.0, 0.0] }
    neutral = { kind = "none" }

A ``pose`` is an absolute ``JointTarget`` (UR3 joint order, degrees): the node plans it with
its own limits like any arm command (each joint's step clamped to ``arm.max_step_rad``, the
target kept inside the joint range less the margin), so a far pose is reached in several
firings, never in one swing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from edge.commands import (
    UR3_JOINTS,
    BaseVelocity,
    CartesianStep,
    Command,
    GripperCommand,
    JointJog,
    JointTarget,
    Stop,
)
from edge.decision import NS_PER_S, DecisionConfig, DecisionSettings
from edge.errors import ConfigError
from edge.mhi_map import MHI10_LABELS, MHI10_MAP

#: The shared dataset's seven gestures in model output order (file ``classe_<i>.dat`` is i % 7).
SHARED7_LABELS: tuple[str, ...] = (
    "neutral", "radial_deviation", "wrist_flexion", "ulnar_deviation",
    "wrist_extension", "hand_close", "hand_open",
)
#: The Myo paper's ten gestures (rest first).
MYO10_LABELS: tuple[str, ...] = (
    "rest", "close", "open", "fist", "right", "left",
    "thumb_up", "thumb_down", "supination", "pronation",
)

# One jog is 5 degrees: small enough that a misrecognition moves the arm little, large enough
# that a held gesture (repeating every 0.5 s) moves at a usable 10 deg/s.
JOG_DEG = 5.0
# The motion-history paper's Cartesian step.
STEP_M = 0.05
# Largest single jog / step a profile may ask for: a wrong firing must never swing the arm far.
MAX_JOG_DEG = 15.0
MAX_STEP_M = 0.10
JOG = math.radians(JOG_DEG)
# A pose's joint angles: the UR3's joints turn +-360 degrees; anything outside is a typo (a
# radian value in a degrees field reads as a small angle, so this catches only the worst).
MAX_POSE_DEG = 360.0

# UR3 convention: positive shoulder_pan is counter-clockwise seen from above (z up); negative
# shoulder_lift raises the upper arm.
DEFAULT_MAPS: dict[str, dict[str, Command | None]] = {
    "myo10": {
        "rest": None,
        "close": GripperCommand(1.0),
        "open": GripperCommand(0.0),
        "fist": GripperCommand(0.5),
        "right": JointJog("shoulder_pan_joint", -JOG),  # clockwise
        "left": JointJog("shoulder_pan_joint", +JOG),  # counter-clockwise
        "thumb_up": JointJog("shoulder_lift_joint", -JOG),  # up
        "thumb_down": JointJog("shoulder_lift_joint", +JOG),  # down
        "supination": JointJog("wrist_3_joint", +JOG),
        "pronation": JointJog("wrist_3_joint", -JOG),
    },
    "shared7": {
        "neutral": None,
        "hand_close": GripperCommand(1.0),
        "hand_open": GripperCommand(0.0),
        "wrist_flexion": JointJog("shoulder_pan_joint", +JOG),  # counter-clockwise
        "wrist_extension": JointJog("shoulder_pan_joint", -JOG),  # clockwise
        "radial_deviation": JointJog("shoulder_lift_joint", -JOG),  # up
        "ulnar_deviation": JointJog("shoulder_lift_joint", +JOG),  # down
    },
    # The end effector in Cartesian steps (motion-history paper): deviations move up/down,
    # flexion/extension left/right (base y), hands the gripper.
    "shared7_cartesian": {
        "neutral": None,
        "hand_close": GripperCommand(1.0),
        "hand_open": GripperCommand(0.0),
        "radial_deviation": CartesianStep("z", +STEP_M),
        "ulnar_deviation": CartesianStep("z", -STEP_M),
        "wrist_flexion": CartesianStep("y", +STEP_M),
        "wrist_extension": CartesianStep("y", -STEP_M),
    },
    # The diff-drive base: deviations drive, flexion/extension turn, a closed hand stops.
    "shared7_base": {
        "neutral": None,
        "radial_deviation": BaseVelocity(0.15, 0.0),
        "ulnar_deviation": BaseVelocity(-0.10, 0.0),
        "wrist_flexion": BaseVelocity(0.0, 0.5),  # left (REP-103)
        "wrist_extension": BaseVelocity(0.0, -0.5),  # right
        "hand_close": Stop(),
        "hand_open": None,
    },
    # The camera's finger counts on the diff-drive base: the mobile-robot paper's five commands
    # at fixed speeds (backward slower: the camera does not see behind). A held count repeats and
    # the drive limiter raises the speed to its target at max_acc; a fist or an open palm stops.
    # "none" is a frame with no hand in view (edge.hand_models.NO_HAND): rest, never a command.
    "fingers_base": {
        "none": None,
        "0": Stop(),
        "1": BaseVelocity(0.15, 0.0),  # forward
        "2": BaseVelocity(-0.10, 0.0),  # backward
        "3": BaseVelocity(0.0, 0.5),  # left (REP-103: counter-clockwise)
        "4": BaseVelocity(0.0, -0.5),  # right
        "5": Stop(),
    },
}
#: The finger-count classifier's classes (models/hand-fingers) and the no-hand class.
FINGERS_LABELS: tuple[str, ...] = ("0", "1", "2", "3", "4", "5", "none")
PRESET_LABELS: dict[str, tuple[str, ...]] = {
    "myo10": MYO10_LABELS,
    "shared7": SHARED7_LABELS,
    "shared7_cartesian": SHARED7_LABELS,
    "shared7_base": SHARED7_LABELS,
    "fingers_base": FINGERS_LABELS,
}
# The camera's motion-history gestures (edge.mhi_map keeps the preset and its reasons).
DEFAULT_MAPS["mhi10"] = MHI10_MAP
PRESET_LABELS["mhi10"] = MHI10_LABELS

_ACTION_FIELDS: dict[str, tuple[str, ...]] = {
    "none": (),
    "stop": (),
    "gripper": ("position", "max_effort"),
    "joint": ("joint", "delta_deg"),
    "cartesian": ("axis", "metres"),
    "drive": ("v", "w"),
    "pose": ("joints_deg",),
}


def _number(where: str, table: Mapping[str, Any], key: str, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}: missing field {key!r}")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key} = {value!r}; allowed: a finite number")
    return float(value)


def parse_action(where: str, table: Mapping[str, Any]) -> Command | None:
    """One action table (see the module docstring) as a command; None for ``kind = "none"``.

    ``where`` names the table in errors (e.g. ``map.gestures.hand_close``).
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} = {table!r}; allowed: a table such as {{ kind = \"stop\" }}")
    kind = table.get("kind")
    if kind not in _ACTION_FIELDS:
        raise ConfigError(f"{where}.kind = {kind!r}; allowed: {sorted(_ACTION_FIELDS)}")
    allowed = ("kind", *_ACTION_FIELDS[kind])
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{where}: unknown field {unknown[0]!r} for kind {kind!r}; allowed: {list(allowed)}"
        )
    if kind == "none":
        return None
    if kind == "stop":
        return Stop()
    if kind == "gripper":
        pos = _number(where, table, "position")
        if not 0.0 <= pos <= 1.0:
            raise ConfigError(f"{where}.position = {pos}; allowed: 0.0 (open) .. 1.0 (closed)")
        effort = _number(where, table, "max_effort", 0.0)
        if effort < 0.0:
            raise ConfigError(f"{where}.max_effort = {effort}; allowed: >= 0 (0: driver default)")
        return GripperCommand(pos, effort)
    if kind == "joint":
        joint = table.get("joint")
        name = joint if joint in UR3_JOINTS else f"{joint}_joint"
        if name not in UR3_JOINTS:
            raise ConfigError(f"{where}.joint = {joint!r}; allowed: {list(UR3_JOINTS)}")
        delta = _number(where, table, "delta_deg")
        if not 0.0 < abs(delta) <= MAX_JOG_DEG:
            raise ConfigError(
                f"{where}.delta_deg = {delta}; allowed: non-zero, at most {MAX_JOG_DEG} deg"
                " per firing (a wrong firing must not swing the arm far)"
            )
        return JointJog(name, math.radians(delta))
    if kind == "cartesian":
        axis = table.get("axis")
        if axis not in ("x", "y", "z"):
            raise ConfigError(f"{where}.axis = {axis!r}; allowed: ['x', 'y', 'z']")
        metres = _number(where, table, "metres", STEP_M)
        if not 0.0 < abs(metres) <= MAX_STEP_M:
            raise ConfigError(
                f"{where}.metres = {metres}; allowed: non-zero, at most {MAX_STEP_M} m per step"
            )
        return CartesianStep(axis, metres)
    if kind == "pose":
        return JointTarget(_pose(where, table.get("joints_deg")))
    v = _number(where, table, "v", 0.0)
    w = _number(where, table, "w", 0.0)
    return BaseVelocity(v, w)


def _pose(where: str, joints: Any) -> tuple[float, float, float, float, float, float]:
    n = len(UR3_JOINTS)
    if not isinstance(joints, list) or len(joints) != n:
        raise ConfigError(f"{where}.joints_deg = {joints!r}; allowed: a list of {n} angles in"
                          f" degrees, in the order {list(UR3_JOINTS)}")
    rad = []
    for name, value in zip(UR3_JOINTS, joints, strict=True):
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value) or abs(value) > MAX_POSE_DEG):
            raise ConfigError(f"{where}.joints_deg: {name} = {value!r}; allowed: a finite angle"
                              f" in degrees within +-{MAX_POSE_DEG:g}")
        rad.append(math.radians(value))
    return (rad[0], rad[1], rad[2], rad[3], rad[4], rad[5])


def stop_gestures(actions: Mapping[str, Command | None]) -> tuple[str, ...]:
    """The gestures of a map whose command is ``Stop``, in map order."""
    return tuple(g for g, c in actions.items() if isinstance(c, Stop))


@dataclass(frozen=True)
class DriveLimits:
    """Limits of the diff-drive base; every default says why."""

    # Walking pace indoors: a misrecognised gesture must not drive the base into someone.
    max_v: float = 0.3
    # 45 deg/s: fast enough to turn on the spot, slow enough to follow by eye.
    max_w: float = math.radians(45.0)
    # 0.5 m/s^2 keeps a small base from tipping or slipping when a command jumps.
    max_acc: float = 0.5
    max_alpha: float = 2.0
    # The diff-drive controller brakes to zero after 0.5 s without commands (cmd_vel_timeout),
    # so a command older than this starts again from standstill.
    idle_s: float = 0.5
    # Time credited for the first command after standstill (one decision repeat period).
    first_dt_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_v", "max_w", "max_acc", "max_alpha", "idle_s", "first_dt_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"drive.{name} = {value}; allowed: a number > 0")


class DriveLimiter:
    """Clamps (v, w) targets to velocity limits and their change to acceleration limits.

    Driven by the timestamps passed in; pure apart from its remembered last output.
    """

    def __init__(self, limits: DriveLimits) -> None:
        self.limits = limits
        self._v = 0.0
        self._w = 0.0
        self._t: int | None = None

    def reset(self, t_ns: int | None = None) -> None:
        """Forget the previous output: the base is (or is being brought) at standstill."""
        self._v, self._w, self._t = 0.0, 0.0, t_ns

    def step(self, target: BaseVelocity, t_ns: int) -> BaseVelocity:
        """The command to send at ``t_ns`` on the way to ``target``."""
        lim = self.limits
        if self._t is None or (t_ns - self._t) / NS_PER_S > lim.idle_s:
            self._v = self._w = 0.0
            dt = lim.first_dt_s
        else:
            dt = max(0.0, (t_ns - self._t) / NS_PER_S)
        v = _clamp(target.v, -lim.max_v, lim.max_v)
        w = _clamp(target.w, -lim.max_w, lim.max_w)
        v = _clamp(v, self._v - lim.max_acc * dt, self._v + lim.max_acc * dt)
        w = _clamp(w, self._w - lim.max_alpha * dt, self._w + lim.max_alpha * dt)
        self._v, self._w, self._t = v, w, t_ns
        return BaseVelocity(v, w)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class GestureMapper:
    """Gesture name to the command to send, with drive targets rate limited.

    ``command`` never blocks; unknown or unmapped gestures give None.
    """

    def __init__(self, actions: Mapping[str, Command | None], drive: DriveLimits) -> None:
        # Read-only, so the stop gestures found once here stay those of the map in use.
        self.actions: Mapping[str, Command | None] = MappingProxyType(dict(actions))
        self.limiter = DriveLimiter(drive)
        #: Gestures whose command is ``Stop`` (computed once; the map cannot change).
        self.stop_gestures: tuple[str, ...] = stop_gestures(self.actions)

    def command(self, gesture: str, t_ns: int, *, repeat: bool = False) -> Command | None:
        """The command for a firing of ``gesture`` at ``t_ns``.

        ``repeat`` marks a firing of a held gesture: relative commands (jogs, steps,
        velocities, stop) repeat, an absolute gripper position does not (the goal is already
        on its way; re-sending it only pre-empts the running action goal).
        """
        action = self.actions.get(gesture)
        if repeat and isinstance(action, GripperCommand):
            return None
        if isinstance(action, BaseVelocity):
            return self.limiter.step(action, t_ns)
        if isinstance(action, Stop):
            self.limiter.reset(t_ns)
        return action


@dataclass(frozen=True)
class MapConfig:
    preset: Literal["myo10", "shared7", "shared7_cartesian", "shared7_base", "fingers_base",
                    "mhi10",
                    "none"] = "shared7"
    gestures: dict[str, Any] = field(default_factory=dict)

    def actions(self) -> dict[str, Command | None]:
        """The gesture map: the preset's, overridden by ``gestures``."""
        actions: dict[str, Command | None] = dict(DEFAULT_MAPS.get(self.preset, {}))
        for gesture, table in self.gestures.items():
            actions[gesture] = parse_action(f"map.gestures.{gesture}", table)
        return actions


def decision_config(settings: DecisionSettings, map_: MapConfig,
                    labels: tuple[str, ...]) -> DecisionConfig:
    """The decision layer's settings for a model with class names ``labels``: the profile's
    ``[decision]`` table, with the stop gestures of its ``[map]``.

    Raises ``ConfigError`` if the map or rest gestures name classes the model lacks.
    """
    if not labels:
        raise ConfigError("no class labels known; set decision.labels or a map.preset")
    actions = map_.actions()
    for where, names in (("map.gestures", list(actions)), ("decision.rest", list(settings.rest))):
        unknown = [g for g in names if g not in labels]
        if unknown:
            raise ConfigError(
                f"{where} names {unknown}, which the model does not know;"
                f" allowed: {list(labels)}"
            )
    d = settings
    return DecisionConfig(
        labels=labels, threshold=d.threshold, vote_window=d.vote_window,
        ci_counter=d.ci_counter, ci_alpha=d.ci_alpha, ci_max=d.ci_max, rest=d.rest,
        stop=stop_gestures(actions), stop_threshold=d.stop_threshold, repeat_s=d.repeat_s,
        refractory_s=d.refractory_s, min_hold_s=d.min_hold_s,
        require_agreement=d.require_agreement,
    )
