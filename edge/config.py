"""Device profiles: typed dataclasses loaded from TOML and validated on load.

Every error names the field (``section.field``), the value and what is allowed. Relative paths
in a profile resolve against the profile's own folder, so a profile works from any directory.

Schema (every table and field optional unless marked; see ``profiles/*.toml`` for examples):

- ``[device]`` ``name``, ``cores``
- ``[sensor]`` ``source`` sim|ble, ``mode`` raw|filtered|smoothed, ``replay`` (simulator script),
  ``data_subdir`` (where the script's recordings lie under ``edge-run --data ROOT``),
  ``address``, ``name``, ``connect_timeout_s``, ``stall_ms``
- ``[model]`` ``manifest`` (required), ``variant`` int8|fp32|baseline, ``force``,
  ``intra_threads``, ``spinning``
- ``[pipeline]`` ``stride``, ``queue_depth``, ``ring_s``, ``join_timeout_s``
- ``[decision]`` ``labels``, ``threshold``, ``vote_window``, ``ci_counter``, ``ci_alpha``,
  ``ci_max``, ``rest``, ``stop_threshold``, ``repeat_s``, ``refractory_s``, ``min_hold_s``,
  ``require_agreement``
- ``[map]`` ``preset`` myo10|shared7|shared7_cartesian|shared7_base|mhi10|none and
  ``[map.gestures]`` ``<gesture> = { kind = ..., ... }`` (see ``edge.mapping.parse_action``);
  gestures mapped to ``kind = "stop"`` are the stop gestures
- ``[drive]`` ``max_v``, ``max_w``, ``max_acc``, ``max_alpha``, ``idle_s``, ``first_dt_s``
- ``[arm]`` ``reach_m``, ``min_radius_m``, ``max_joint_step_deg``, ``limit_margin_deg``
- ``[robots]`` ``targets`` (ur3, gripper, base), ``simulate``, ``gripper_interface``
  GripperCommand|ParallelGripperCommand, ``gripper_closed_rad``,
  ``base_topic_type`` TwistStamped|Twist, ``watchdog_ms``
- ``[topics]`` every ROS topic / action name the node uses
- ``[qos]`` ``reliability`` reliable, ``durability`` volatile, ``depth`` 1 (the only safe
  combination for robot commands; see ``QosConfig``)
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from drivers.ros import topics
from edge.commands import Command, Stop
from edge.decision import DecisionConfig
from edge.errors import ConfigError
from edge.kinematics import REACH_M, StepLimits
from edge.mapping import DEFAULT_MAPS, PRESET_LABELS, DriveLimits, GestureMapper, parse_action

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the edge group installs tomli on 3.10
    import tomli as tomllib


def _require(where: str, ok: bool, value: object, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {allowed}")


@dataclass(frozen=True)
class DeviceConfig:
    name: str = "unnamed"
    # The CPU budget the runtime may use; ORT threads and the profiler's affinity follow it.
    cores: int = 2

    def __post_init__(self) -> None:
        _require("device.cores", self.cores >= 1, self.cores, "an integer >= 1")


@dataclass(frozen=True)
class SensorConfig:
    source: Literal["sim", "ble"] = "sim"
    mode: Literal["raw", "filtered", "smoothed"] = "raw"
    replay: str = ""
    data_subdir: str = "myo-armband-dataset/PreTrainingDataset"
    address: str = ""
    name: str = ""
    # The armband normally connects within a few seconds; longer means it is asleep or taken.
    connect_timeout_s: float = 15.0
    # No sample for this long counts as a stalled sensor (40 samples at 200 Hz).
    stall_ms: int = 200

    def __post_init__(self) -> None:
        _require("sensor.connect_timeout_s", self.connect_timeout_s > 0, self.connect_timeout_s,
                 "seconds > 0")
        _require("sensor.stall_ms", self.stall_ms > 0, self.stall_ms, "milliseconds > 0")


@dataclass(frozen=True)
class ModelConfig:
    manifest: str
    variant: Literal["int8", "fp32", "baseline"] = "int8"
    # Use an int8 model even when the manifest marks it unfit (its accuracy dropped too far).
    force: bool = False
    # 1 thread, or 2 without spinning: spinning threads burn a core between 5 ms sensor ticks.
    intra_threads: int = 1
    spinning: bool = False

    def __post_init__(self) -> None:
        _require("model.intra_threads", 1 <= self.intra_threads <= 64, self.intra_threads,
                 "an integer 1..64 (at most the device's cores)")


@dataclass(frozen=True)
class PipelineConfig:
    # A new window every 5 samples (25 ms at 200 Hz), as the shared dataset's paper.
    stride: int = 5
    # Items waiting between two stages; beyond it the oldest is dropped (fresh data matters
    # more than old data for a robot).
    queue_depth: int = 4
    # Seconds of samples the ring holds: long enough to ride out a slow stage, bounded memory.
    ring_s: float = 10.0
    # Each thread gets this long to finish on stop; a stuck thread is reported, not waited for.
    join_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        _require("pipeline.stride", self.stride >= 1, self.stride, "samples >= 1")
        _require("pipeline.queue_depth", self.queue_depth >= 1, self.queue_depth, ">= 1")
        _require("pipeline.ring_s", self.ring_s >= 1.0, self.ring_s, "seconds >= 1")
        _require("pipeline.join_timeout_s", self.join_timeout_s > 0, self.join_timeout_s, "> 0")


@dataclass(frozen=True)
class DecisionSettings:
    """The profile's ``[decision]`` table; see ``edge.decision.DecisionConfig`` for the why."""

    labels: tuple[str, ...] = ()  # empty: the map preset's labels (then the model's)
    threshold: float = 0.6
    vote_window: int = 5
    ci_counter: bool = True
    ci_alpha: float = 0.05
    ci_max: int = 10
    rest: tuple[str, ...] = ("neutral",)
    stop_threshold: float = 0.8
    repeat_s: float = 0.5
    refractory_s: float = 0.175
    min_hold_s: float = 0.2
    require_agreement: bool = True


@dataclass(frozen=True)
class MapConfig:
    preset: Literal["myo10", "shared7", "shared7_cartesian", "shared7_base", "mhi10",
                    "none"] = "shared7"
    gestures: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DriveConfig:
    """The ``[drive]`` table; see ``edge.mapping.DriveLimits`` for the why of each default."""

    max_v: float = DriveLimits.max_v
    max_w: float = DriveLimits.max_w
    max_acc: float = DriveLimits.max_acc
    max_alpha: float = DriveLimits.max_alpha
    idle_s: float = DriveLimits.idle_s
    first_dt_s: float = DriveLimits.first_dt_s


@dataclass(frozen=True)
class ArmConfig:
    """The ``[arm]`` table; see ``edge.kinematics.StepLimits`` for the why of each default."""

    reach_m: float = REACH_M
    min_radius_m: float = 0.12
    max_joint_step_deg: float = 34.0
    limit_margin_deg: float = 2.0

    def __post_init__(self) -> None:
        # Never beyond the UR3 datasheet reach, whatever a profile says.
        _require("arm.reach_m", 0.1 <= self.reach_m <= REACH_M, self.reach_m,
                 f"0.1 .. {REACH_M} m (the UR3 reach)")
        _require("arm.min_radius_m", 0 <= self.min_radius_m < self.reach_m, self.min_radius_m,
                 "0 .. reach_m")
        _require("arm.max_joint_step_deg", 0 < self.max_joint_step_deg <= 90,
                 self.max_joint_step_deg, "0 .. 90 deg")
        _require("arm.limit_margin_deg", 0 <= self.limit_margin_deg <= 30,
                 self.limit_margin_deg, "0 .. 30 deg")

    def step_limits(self) -> StepLimits:
        return StepLimits(
            reach_m=self.reach_m,
            min_radius_m=self.min_radius_m,
            max_joint_delta_rad=math.radians(self.max_joint_step_deg),
            limit_margin_rad=math.radians(self.limit_margin_deg),
        )


RobotName = Literal["ur3", "gripper", "base"]


@dataclass(frozen=True)
class RobotsConfig:
    targets: tuple[RobotName, ...] = ("ur3", "gripper")
    # Start the simulated robots (edge-sim-robots) with --source sim.
    simulate: bool = True
    gripper_interface: Literal["GripperCommand", "ParallelGripperCommand"] = "GripperCommand"
    # Knuckle angle of a closed 2F-85 (0.695 for a 2F-140); 1.0 in a GripperCommand maps here.
    gripper_closed_rad: float = 0.7929
    base_topic_type: Literal["TwistStamped", "Twist"] = "TwistStamped"
    # Motion stops when no valid decision arrived for this long: well under the diff-drive
    # controller's own 0.5 s timeout, and longer than a few 25 ms decision periods.
    watchdog_ms: int = 300

    def __post_init__(self) -> None:
        _require("robots.watchdog_ms", 50 <= self.watchdog_ms <= 500, self.watchdog_ms,
                 "50 .. 500 ms (the base controller itself brakes only after 500 ms)")
        _require("robots.gripper_closed_rad", 0 < self.gripper_closed_rad <= 0.8,
                 self.gripper_closed_rad, "0 .. 0.8 rad (2F-85: 0.7929, 2F-140: 0.695)")
        _require("robots.targets", len(set(self.targets)) == len(self.targets), self.targets,
                 "each robot at most once")


@dataclass(frozen=True)
class TopicsConfig:
    trajectory: str = topics.TRAJECTORY
    joint_states: str = topics.JOINT_STATES
    program_running: str = topics.PROGRAM_RUNNING
    gripper_action: str = topics.GRIPPER_ACTION
    base_cmd: str = topics.BASE_CMD_STAMPED
    odom: str = topics.ODOM
    events: str = topics.EVENTS
    diagnostics: str = topics.DIAGNOSTICS

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _require(f"topics.{f.name}", value.startswith("/") and " " not in value, value,
                     "an absolute ROS name such as /joint_states")


@dataclass(frozen=True)
class QosConfig:
    """QoS of the robot command topics. Only the one safe combination is allowed.

    RELIABLE, VOLATILE, KEEP_LAST 1 matches every command subscriber of the robot drivers: a
    best-effort publisher cannot reach a reliable subscription (commands, and stops, would be
    lost), a transient-local one would replay an old command to a controller that joins late,
    and a deeper queue would run stale commands after a hiccup. ``drivers.ros.qos.COMMANDS``
    implements exactly this; the table exists so a profile states it and a typo is caught.
    """

    reliability: Literal["reliable"] = "reliable"
    durability: Literal["volatile"] = "volatile"
    depth: Literal[1] = 1


@dataclass(frozen=True)
class Profile:
    """A whole device profile. ``path`` is the file it came from (relative paths resolve there)."""

    model: ModelConfig
    device: DeviceConfig = DeviceConfig()
    sensor: SensorConfig = SensorConfig()
    pipeline: PipelineConfig = PipelineConfig()
    decision: DecisionSettings = DecisionSettings()
    map: MapConfig = MapConfig()
    drive: DriveConfig = DriveConfig()
    arm: ArmConfig = ArmConfig()
    robots: RobotsConfig = RobotsConfig()
    topics: TopicsConfig = TopicsConfig()
    qos: QosConfig = QosConfig()
    path: Path = Path("profile.toml")

    def resolve(self, relative: str) -> Path:
        """``relative`` as a path, against the profile's folder unless absolute."""
        p = Path(relative).expanduser()
        return p if p.is_absolute() else (self.path.parent / p).resolve()

    @property
    def manifest_path(self) -> Path:
        return self.resolve(self.model.manifest)

    @property
    def replay_path(self) -> Path | None:
        return self.resolve(self.sensor.replay) if self.sensor.replay else None

    @property
    def labels(self) -> tuple[str, ...]:
        """The class names the profile was written for (decision.labels or the preset's)."""
        if self.decision.labels:
            return self.decision.labels
        return PRESET_LABELS.get(self.map.preset, ())

    def actions(self) -> dict[str, Command | None]:
        """The gesture map: the preset's, overridden by ``[map.gestures]``."""
        actions: dict[str, Command | None] = dict(DEFAULT_MAPS.get(self.map.preset, {}))
        for gesture, table in self.map.gestures.items():
            actions[gesture] = parse_action(f"map.gestures.{gesture}", table)
        return actions

    def decision_config(self, labels: tuple[str, ...] | None = None) -> DecisionConfig:
        """The decision layer's settings for a model with class names ``labels``.

        Raises ``ConfigError`` if the map or rest gestures name classes the model lacks.
        """
        labels = tuple(labels) if labels is not None else self.labels
        check_labels(self, labels)
        d = self.decision
        stops = tuple(g for g, c in self.actions().items() if isinstance(c, Stop))
        return DecisionConfig(
            labels=labels, threshold=d.threshold, vote_window=d.vote_window,
            ci_counter=d.ci_counter, ci_alpha=d.ci_alpha, ci_max=d.ci_max, rest=d.rest,
            stop=stops, stop_threshold=d.stop_threshold, repeat_s=d.repeat_s,
            refractory_s=d.refractory_s, min_hold_s=d.min_hold_s,
            require_agreement=d.require_agreement,
        )

    def mapper(self) -> GestureMapper:
        return GestureMapper(self.actions(), DriveLimits(**dataclasses.asdict(self.drive)))


def check_labels(profile: Profile, labels: tuple[str, ...]) -> None:
    """Raise ``ConfigError`` if the profile names gestures outside ``labels``."""
    if not labels:
        raise ConfigError("no class labels known; set decision.labels or a map.preset")
    for where, names in (("map.gestures", list(profile.actions())),
                         ("decision.rest", list(profile.decision.rest))):
        unknown = [g for g in names if g not in labels]
        if unknown:
            raise ConfigError(
                f"{where} names {unknown}, which the model does not know;"
                f" allowed: {list(labels)}"
            )


# ---- generic loader ------------------------------------------------------------------------


def _convert(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = typing.get_args(tp)
        # True == 1 in Python: a boolean matches only a boolean literal.
        if value not in allowed or (isinstance(value, bool)
                                    and not any(isinstance(a, bool) for a in allowed)):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {list(allowed)}")
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            try:
                return _convert(where, value, arg)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError("; ".join(errors))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value
        ):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a list")
        return tuple(_convert(f"{where}[{i}]", v, args[0]) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: a table")
        return dict(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(where, tp, value)
    raise TypeError(f"config.py cannot convert {where} to {tp!r}")  # a bug here, not in a profile


def _build(where: str, cls: type, table: Any) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{where}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "path"}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown field {name!r}; allowed in [{where or 'top level'}]:"
                          f" {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{where}.{name}" if where else name
        if name in table:
            kwargs[name] = _convert(sub, table[name], hints[name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required field {sub!r}")
    return cls(**kwargs)


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """Parse the TOML file ``path``; ``ConfigError`` naming ``what`` and the problem."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}; check the path") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {path} is not valid TOML: {exc}") from None


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile; raises ``ConfigError`` naming the file and the field."""
    path = Path(path)
    return profile_from_dict(read_toml(path, "profile"), path)


def profile_from_dict(table: Mapping[str, Any], path: str | Path = "profile.toml") -> Profile:
    """Validate a parsed profile (as ``tomllib`` returns it); ``path`` anchors relative paths."""
    path = Path(path).resolve()
    try:
        built: Profile = _build("", Profile, table)
        profile = dataclasses.replace(built, path=path)
        profile.actions()  # parse the map now, so a bad action fails at load
        if profile.labels:  # otherwise checked against the model's labels when it loads
            profile.decision_config()
    except ConfigError as exc:
        raise ConfigError(f"profile {path}: {exc}") from None
    return profile
