"""Device profiles: the schema of ``profiles/*.toml`` and its loader.

The tables are typed dataclasses, built by the generic loader ``edge.config`` and validated on
load. The core's own settings live here; each driver owns its section
(``drivers.myo.config`` the Myo's ``[sensor]``, ``drivers.ros.config`` ``[robots]``,
``[topics]`` and ``[qos]``), and the ``[sensor]`` table is built by the config type the
sensor kind registered (``edge.sensor.register_sensor``; ``kind`` defaults to ``myo``).

Every error names the field (``section.field``), the value and what is allowed. Relative paths
in a profile resolve against the profile's own folder, so a profile works from any directory.

Schema (every table and field optional unless marked; see ``profiles/*.toml`` for examples):

- ``[device]`` ``name``, ``cores``, ``realtime_priority`` (0, or SCHED_FIFO 1..99)
- ``[sensor]`` ``kind`` (default ``myo``; the rest is the kind's own section, for the Myo see
  ``drivers.myo.config``: ``source`` sim|ble, ``mode`` raw|filtered|smoothed, ``replay``,
  ``data_subdir``, ``address``, ``name``, ``connect_timeout_s``, ``stall_ms``,
  ``silence_reset_ms``; for ``camera`` ``drivers.camera.config.CameraSensorConfig``: the
  camera's fields (``backend``, ``replay``, ``width``, ``max_age_ms``, ...,
  ``[sensor.faults]``) with ``connect_timeout_s`` and ``silence_reset_ms``)
- ``[model]`` ``manifest`` (required), ``variant`` int8|fp32|baseline, ``force``,
  ``intra_threads``, ``spinning``, ``orientation`` as-worn|auto (EMG), ``adaptation``
  none|model or a method of ``edge.adaptation.ADAPT_METHODS``, and ``adaptation_s`` (EMG)
- ``[pipeline]`` ``stride``, ``threads`` 4|1, ``queue_depth``, ``ring_s``, ``join_timeout_s``
- ``[decision]`` ``labels``, ``threshold``, ``vote_window``, ``ci_counter``, ``ci_alpha``,
  ``ci_max``, ``rest``, ``stop_threshold``, ``repeat_s``, ``refractory_s``, ``min_hold_s``,
  ``require_agreement``
- ``[map]`` ``preset`` myo10|shared7|shared7_cartesian|shared7_base|fingers_base|mhi10|none and
  ``[map.gestures]`` ``<gesture> = { kind = ..., ... }`` (see ``edge.mapping.parse_action``);
  gestures mapped to ``kind = "stop"`` are the stop gestures
- ``[drive]`` ``max_v``, ``max_w``, ``max_acc``, ``max_alpha``, ``idle_s``, ``first_dt_s``
- ``[arm]`` ``reach_m``, ``min_radius_m``, ``max_joint_step_deg``, ``limit_margin_deg``
- ``[robots]`` ``targets`` (ur3, gripper, base), ``simulate``, ``gripper_interface``
  GripperCommand|ParallelGripperCommand, ``gripper_closed_rad``,
  ``base_topic_type`` TwistStamped|Twist, ``watchdog_ms``
- ``[topics]`` every ROS topic / action name the node uses
- ``[qos]`` ``reliability`` reliable, ``durability`` volatile, ``depth`` 1 (the only safe
  combination for robot commands; see ``drivers.ros.config.QosConfig``)
- ``[sentences]`` sign sentences (``edge.sentences.SentenceSettings``: ``codebook`` and
  ``signs`` required, ``confusion``, ``actions``, ``gesture_commands``, ``speak``, ...; paths
  relative to the profile's folder); example ``profiles/dev-2core-sentences.toml``
- ``[task]`` the fetch-and-deliver task (``edge.task.TaskSettings``: ``home_deg`` and
  ``[task.objects]`` ``<gesture> = { name = "bowl", pick = [x, y, z] }`` required, ``dwell_s``,
  ``approach_m``, ``hand_clearance_m``, ``tool_length_m``, ``max_speed_m_s``, ...); example
  ``profiles/dev-camera-task.toml``
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import drivers.camera  # noqa: F401  (registers sensor kind "camera" and its [sensor] section)
import drivers.myo  # noqa: F401  (registers sensor kind "myo" and its [sensor] section)
from drivers.myo.config import MyoSensorConfig
from drivers.ros.config import QosConfig, RobotsConfig, TopicsConfig
from edge.commands import Command, Stop
from edge.config import build, read_toml
from edge.config import require as _require
from edge.decision import DecisionConfig, DecisionSettings
from edge.errors import ConfigError
from edge.kinematics import REACH_M, StepLimits
from edge.mapping import (
    PRESET_LABELS,
    DriveLimits,
    GestureMapper,
    MapConfig,
    decision_config,
)
from edge.sensor import sensor_config_type
from edge.sentences import SentenceLayer, SentenceSettings, build_layer, sentence_settings_from_dict
from edge.task import TaskSettings, task_settings_from_dict

DEFAULT_SENSOR_KIND = "myo"


@dataclass(frozen=True)
class DeviceConfig:
    name: str = "unnamed"
    # The CPU budget the runtime may use; ORT threads and the profiler's affinity follow it.
    cores: int = 2
    # 1..99: the runtime's threads run under SCHED_FIFO at this priority, ahead of every
    # normal process on the device (needs CAP_SYS_NICE or an rtprio limit; the simulators it
    # starts keep normal scheduling; app.affinity.use_realtime). 0: normal scheduling.
    realtime_priority: int = 0

    def __post_init__(self) -> None:
        _require("device.cores", self.cores >= 1, self.cores, "an integer >= 1")
        _require("device.realtime_priority", 0 <= self.realtime_priority <= 99,
                 self.realtime_priority, "0 (normal scheduling) or a SCHED_FIFO priority 1..99")


@dataclass(frozen=True)
class ModelConfig:
    manifest: str
    variant: Literal["int8", "fp32", "baseline"] = "int8"
    # Use an int8 model even when the manifest marks it unfit (its accuracy dropped too far).
    force: bool = False
    # 1 thread, or 2 without spinning: spinning threads burn a core between 5 ms sensor ticks.
    intra_threads: int = 1
    spinning: bool = False
    # EMG models: "auto" finds how the armband is worn (rotation, direction) from the
    # wearer's first minute of activity and undoes it before the model, again after every
    # reconnection (edge.orientation.PatternDetector; docs/orientation.md); "as-worn" takes
    # the channels as they come.
    orientation: Literal["as-worn", "auto"] = "as-worn"
    # EMG models: re-estimate the input normalisation on the wearer's first
    # ``adaptation_s`` seconds (no labels; edge.adaptation, docs/adaptation.md), again after
    # every reconnection and orientation change. "model" takes the method the model's
    # manifest records (chosen by cross-validation, export.adapt_cv); "none" never adapts.
    adaptation: Literal["none", "model", "gain", "channel", "channel-half", "channel-quarter",
                        "pattern", "pattern-half"] = "none"
    adaptation_s: float = 60.0

    def __post_init__(self) -> None:
        _require("model.intra_threads", 1 <= self.intra_threads <= 64, self.intra_threads,
                 "an integer 1..64 (at most the device's cores)")
        _require("model.adaptation_s", 1.0 <= self.adaptation_s <= 3600.0, self.adaptation_s,
                 "seconds in 1..3600")


@dataclass(frozen=True)
class PipelineConfig:
    # A new window every 5 samples (25 ms at 200 Hz), as the shared dataset's paper.
    stride: int = 5
    # 4: a thread per stage with queues between (cameras: capture overlaps the CNN); 1: the
    # four stages in turn on one thread, no hand-offs (light per-window work such as the EMG
    # CRNN; edge.pipeline).
    threads: int = 4
    # Items waiting between two stages; beyond it the oldest is dropped (fresh data matters
    # more than old data for a robot).
    queue_depth: int = 4
    # Seconds of samples the ring holds: long enough to ride out a slow stage, bounded memory.
    ring_s: float = 10.0
    # Each thread gets this long to finish on stop; a stuck thread is reported, not waited for.
    join_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        _require("pipeline.stride", self.stride >= 1, self.stride, "samples >= 1")
        _require("pipeline.threads", self.threads in (1, 4), self.threads,
                 "4 (a thread per stage) or 1 (the stages in turn on one thread)")
        _require("pipeline.queue_depth", self.queue_depth >= 1, self.queue_depth, ">= 1")
        _require("pipeline.ring_s", self.ring_s >= 1.0, self.ring_s, "seconds >= 1")
        _require("pipeline.join_timeout_s", self.join_timeout_s > 0, self.join_timeout_s, "> 0")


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


@dataclass(frozen=True)
class Profile:
    """A whole device profile. ``path`` is the file it came from (relative paths resolve there)."""

    model: ModelConfig
    device: DeviceConfig = DeviceConfig()
    # The kind's own section (MyoSensorConfig for "myo"); built by the kind's config type.
    sensor: Any = MyoSensorConfig()
    pipeline: PipelineConfig = PipelineConfig()
    decision: DecisionSettings = DecisionSettings()
    map: MapConfig = MapConfig()
    drive: DriveConfig = DriveConfig()
    arm: ArmConfig = ArmConfig()
    robots: RobotsConfig = RobotsConfig()
    topics: TopicsConfig = TopicsConfig()
    qos: QosConfig = QosConfig()
    # Sign sentences on top of the decisions (issue 14); None: gestures command directly.
    sentences: SentenceSettings | None = None
    # The fetch-and-deliver task (issue 18); None: no task.
    task: TaskSettings | None = None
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
        replay = getattr(self.sensor, "replay", "")
        return self.resolve(replay) if replay else None

    @property
    def labels(self) -> tuple[str, ...]:
        """The class names the profile was written for (decision.labels or the preset's)."""
        if self.decision.labels:
            return self.decision.labels
        return PRESET_LABELS.get(self.map.preset, ())

    def actions(self) -> dict[str, Command | None]:
        """The gesture map: the preset's, overridden by ``[map.gestures]``."""
        return self.map.actions()

    def decision_config(self, labels: tuple[str, ...] | None = None) -> DecisionConfig:
        """The decision layer's settings for a model with class names ``labels``.

        Raises ``ConfigError`` if the map or rest gestures name classes the model lacks.
        """
        return decision_config(self.decision, self.map,
                               tuple(labels) if labels is not None else self.labels)

    def mapper(self, *, stops_only: bool = False) -> GestureMapper:
        """The gesture map's mapper; with ``stops_only`` only the stop gestures command."""
        actions = self.actions()
        if stops_only:
            actions = {g: a for g, a in actions.items() if isinstance(a, Stop)}
        return GestureMapper(actions, DriveLimits(**dataclasses.asdict(self.drive)))

    @property
    def signs_only(self) -> bool:
        """Whether gestures are signs of sentences and command nothing but a stop themselves
        (a ``[sentences]`` section with ``gesture_commands = false``)."""
        return self.sentences is not None and not self.sentences.gesture_commands

    def sentence_layer(self, labels: tuple[str, ...] | None = None) -> SentenceLayer | None:
        """The ``[sentences]`` layer for a model with class names ``labels`` (None without the
        section). Reads the codebook and confusion files it names, relative to the profile's
        folder; ``ConfigError`` naming the field or file that is wrong."""
        if self.sentences is None:
            return None
        labels = tuple(labels) if labels is not None else self.labels
        return build_layer(self.sentences, labels, base=self.path.parent,
                           decision=self.decision_config(labels))


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile; raises ``ConfigError`` naming the file and the field."""
    path = Path(path)
    return profile_from_dict(read_toml(path, "profile"), path)


def _sensor_section(table: Any) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[sensor] must be a table, got {table!r}")
    kind = table.get("kind", DEFAULT_SENSOR_KIND)
    if not isinstance(kind, str):
        raise ConfigError(f"sensor.kind = {kind!r} is not allowed; allowed: a sensor kind name")
    config_type = sensor_config_type(kind)
    # A kind whose section has nested tables or enums (the camera's) parses it itself.
    from_table = getattr(config_type, "from_table", None)
    if from_table is not None:
        return from_table({"kind": kind, **table})
    return build("sensor", config_type, {"kind": kind, **table})


def profile_from_dict(table: Mapping[str, Any], path: str | Path = "profile.toml") -> Profile:
    """Validate a parsed profile (as ``tomllib`` returns it); ``path`` anchors relative paths."""
    path = Path(path).resolve()
    try:
        rest = dict(table)
        sensor = _sensor_section(rest.pop("sensor", {}))
        sentences = rest.pop("sentences", None)
        if sentences is not None:
            if not isinstance(sentences, Mapping):
                raise ConfigError(f"[sentences] must be a table, got {sentences!r}")
            sentences = sentence_settings_from_dict(sentences)
        task = rest.pop("task", None)
        if task is not None:
            task = task_settings_from_dict(task)
        built: Profile = build("", Profile, rest)
        profile = dataclasses.replace(built, sensor=sensor, sentences=sentences, task=task,
                                      path=path)
        profile.actions()  # parse the map now, so a bad action fails at load
        if profile.labels:  # otherwise checked against the model's labels when it loads
            profile.decision_config()
            profile.sentence_layer()
    except ConfigError as exc:
        raise ConfigError(f"profile {path}: {exc}") from None
    return profile


def check_model_fits_sensor(profile: Profile, manifest: Any) -> None:
    """``ConfigError`` naming both when the profile's sensor cannot feed the manifest's model.

    The model kind (``edge.modelkinds``) names the sensor kinds that produce its input and
    checks the sensor's section (for EMG: mode and rate). A model trained on one input runs
    on any other without complaint and produces meaningless gestures, so this is refused at
    start-up.
    """
    sensor = profile.sensor
    kind = manifest.model_kind
    where = f"profile {profile.path.name} with model {manifest.path}"
    if sensor.kind not in kind.sensor_kinds:
        raise ConfigError(
            f"{where}: sensor.kind = {sensor.kind!r} cannot feed a {kind.name!r} model (it"
            f" takes input from sensor kinds {list(kind.sensor_kinds)})")
    try:
        kind.check_sensor(manifest.preprocessing, sensor)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
