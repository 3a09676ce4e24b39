"""The camera's profile section: typed dataclasses validated on load.

The table a profile holds as ``[camera]`` (with ``[camera.faults]``), built by
``camera_config_from_dict``. Every error names the field (``camera.width``), the value and what
is allowed. Fields:

- ``backend`` picamera2|opencv|replay; ``device`` the camera for opencv (a V4L2 index such as
  ``"0"``, a device path such as ``"/dev/video2"`` or a video file) or picamera2 (the camera
  number, ``"0"``); unused by replay
- ``width``, ``height`` the size every frame is resized to (once, in the reader); ``fps`` the
  rate asked of the camera and the rate a replay script plays at unless it sets its own
- ``color`` rgb|bgr, the channel order of the frames handed on
- ``max_age_ms`` a frame older than this is refused (``StaleDataError``) and a camera that has
  delivered nothing for this long is ``stalled``
- ``replay`` a TOML script or a video file (backend replay); relative to the profile's folder
- ``data_subdir`` where the script's images lie under ``edge-run --data ROOT``
- ``loop`` replay the script again from the start when it ends
- ``reconnect`` reopen a camera that went away (default true) instead of ending the reader
- ``[camera.faults]`` (replay only): ``drop`` fraction of frames not delivered, ``seed``,
  ``stall_after_s``, ``disconnect_after_s``
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge.errors import ConfigError


def _require(where: str, ok: bool, value: object, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {allowed}")


class Backend(str, enum.Enum):
    """Where frames come from. A ``str`` enum; an unknown name lists the known ones."""

    PICAMERA2 = "picamera2"  # libcamera on a Raspberry Pi (CSI camera)
    OPENCV = "opencv"        # cv2.VideoCapture: V4L2 USB cameras, Jetson, video files
    REPLAY = "replay"        # a TOML script of images, folders and videos, or one video file

    @classmethod
    def _missing_(cls, value: object) -> Backend:
        raise ConfigError(f"camera.backend = {value!r} is not allowed; allowed: "
                          f"{[b.value for b in cls]}")

    def __str__(self) -> str:
        return self.value


class ColorOrder(str, enum.Enum):
    RGB = "rgb"  # what the MediaPipe hand networks take
    BGR = "bgr"  # OpenCV's own order (cv2.imread, VideoCapture)

    @classmethod
    def _missing_(cls, value: object) -> ColorOrder:
        raise ConfigError(f"camera.color = {value!r} is not allowed; allowed: "
                          f"{[c.value for c in cls]}")

    def __str__(self) -> str:
        return self.value


# Largest frame the reader resizes to: 1920x1080 is already more than any hand model here takes
# (palm 192x192, landmarks 224x224); a bigger frame only costs memory and resize time on a Pi.
MAX_WIDTH = 1920
MAX_HEIGHT = 1080
# A camera rate above 120 fps is beyond the sensors this targets (Pi camera modules, UVC webcams)
# in the sizes above, so a larger number is a typo.
MAX_FPS = 120.0


@dataclass(frozen=True)
class CameraFaults:
    """Faults the replay backend injects, like the simulated armband's.

    ``drop`` is the fraction of frames numbered but not delivered (seeded by ``seed``, so a run
    drops the same frames again); ``stall_after_s`` stops delivery that long after the replay
    started, with the camera still open (a frozen camera); ``disconnect_after_s`` makes the next
    read fail as an unplugged camera's does. Times count from the first frame.
    """

    drop: float = 0.0
    seed: int = 0
    stall_after_s: float | None = None
    disconnect_after_s: float | None = None

    def __post_init__(self) -> None:
        _require("camera.faults.drop", 0.0 <= self.drop < 1.0, self.drop, "a fraction in [0, 1)")
        for name in ("stall_after_s", "disconnect_after_s"):
            value = getattr(self, name)
            if value is not None:
                _require(f"camera.faults.{name}", value > 0, value, "seconds > 0")

    @property
    def any(self) -> bool:
        return bool(self.drop or self.stall_after_s or self.disconnect_after_s)


@dataclass(frozen=True)
class CameraConfig:
    backend: Backend = Backend.OPENCV
    device: str = "0"
    width: int = 640
    height: int = 480
    fps: float = 30.0
    color: ColorOrder = ColorOrder.RGB
    # Older frames are refused: at 30 fps this is six frame periods, past any hiccup of a
    # working camera, and a base driving 0.2 m/s on a 200 ms old view is only 4 cm behind it.
    max_age_ms: float = 200.0
    replay: str = ""
    data_subdir: str = "hand-photos"
    loop: bool = False
    # Reopen a camera that went away (every camera.RECONNECT_INTERVAL_S) instead of ending.
    reconnect: bool = True
    faults: CameraFaults = field(default_factory=CameraFaults)

    def __post_init__(self) -> None:
        object.__setattr__(self, "backend", Backend(self.backend))
        object.__setattr__(self, "color", ColorOrder(self.color))
        _require("camera.width", 16 <= self.width <= MAX_WIDTH, self.width,
                 f"pixels 16..{MAX_WIDTH}")
        _require("camera.height", 16 <= self.height <= MAX_HEIGHT, self.height,
                 f"pixels 16..{MAX_HEIGHT}")
        _require("camera.fps", 0 < self.fps <= MAX_FPS, self.fps, f"frames/s in (0, {MAX_FPS:g}]")
        _require("camera.max_age_ms", self.max_age_ms > 0, self.max_age_ms, "milliseconds > 0")
        if self.backend is Backend.REPLAY:
            _require("camera.replay", bool(self.replay), self.replay,
                     "a .toml replay script or a video file (backend replay needs one)")
        elif self.faults.any:
            raise ConfigError(f"camera.faults = {self.faults} is only for backend replay, not "
                              f"{self.backend}; remove [camera.faults] or use backend replay")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), the order OpenCV takes."""
        return self.width, self.height

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.fps)

    def with_replay(self, replay: str | Path) -> CameraConfig:
        """This config playing ``replay`` (what ``edge-run --replay SCRIPT`` does to a profile)."""
        return dataclasses.replace(self, backend=Backend.REPLAY, replay=str(replay))

    def replay_path(self, base_dir: Path) -> Path:
        """``replay`` as a path, against ``base_dir`` (the profile's folder) unless absolute."""
        path = Path(self.replay).expanduser()
        return path if path.is_absolute() else (base_dir / path).resolve()


# ---- loading ----------------------------------------------------------------------------------

_FLOAT_FIELDS = {"fps", "max_age_ms", "drop", "stall_after_s", "disconnect_after_s"}
_INT_FIELDS = {"width", "height", "seed"}
_STR_FIELDS = {"backend", "device", "color", "replay", "data_subdir"}
_BOOL_FIELDS = {"loop", "reconnect"}


@dataclass(frozen=True)
class CameraSensorConfig(CameraConfig):
    """A profile's ``[sensor]`` table of kind ``camera``: the camera's fields (as ``[camera]``
    above, with ``[sensor.faults]``) and what every sensor section has. Registered with
    ``edge.sensor`` as the kind's config type; ``from_table`` builds it."""

    kind: str = "camera"
    # Opening a camera and its first frame: a USB camera's V4L2 negotiation or libcamera's
    # start take 1-3 s; replay decodes its first image at once.
    connect_timeout_s: float = 20.0
    # Frames further apart than this mean the camera went quiet: the decision layer forgets
    # what it saw before (half a second is 15 frames at 30 fps, past any hiccup).
    silence_reset_ms: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        _require("sensor.kind", self.kind == "camera", self.kind, "'camera'")
        _require("sensor.connect_timeout_s", self.connect_timeout_s > 0, self.connect_timeout_s,
                 "seconds > 0")
        _require("sensor.silence_reset_ms", self.silence_reset_ms > 0, self.silence_reset_ms,
                 "milliseconds > 0")

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> CameraSensorConfig:
        """Validate a parsed ``[sensor]`` table (``ConfigError`` naming ``sensor.<field>``)."""
        try:
            return camera_config_from_dict(table, cls=cls, where="sensor")
        except ConfigError as exc:
            # The checks shared with [camera] name their field "camera.<field>"; in a profile
            # the field is the sensor section's.
            message = str(exc)
            if message.startswith("camera."):
                raise ConfigError("sensor." + message.removeprefix("camera.")) from None
            raise


_FLOAT_FIELDS |= {"connect_timeout_s"}
_INT_FIELDS |= {"silence_reset_ms"}
_STR_FIELDS |= {"kind"}


def _value(where: str, name: str, value: Any) -> Any:
    """``value`` checked against the TOML type field ``name`` takes."""
    if name in _FLOAT_FIELDS:
        ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
              and math.isfinite(value))
        _require(where, ok, value, "a finite number")
        return float(value)
    if name in _INT_FIELDS:
        _require(where, isinstance(value, int) and not isinstance(value, bool), value,
                 "an integer")
        return value
    if name in _BOOL_FIELDS:
        _require(where, isinstance(value, bool), value, "true or false")
        return value
    if name == "device" and isinstance(value, int) and not isinstance(value, bool):
        return str(value)  # device = 0 means the same as device = "0"
    _require(where, isinstance(value, str), value, "a string")
    return value


def _fields(cls: type, where: str, table: Any) -> dict[str, Any]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{where}] must be a table, got {table!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ConfigError(f"unknown field '{where}.{unknown[0]}'; allowed in [{where}]: "
                          f"{sorted(names)}")
    return {k: v for k, v in table.items()}


def camera_config_from_dict(table: Mapping[str, Any], *, cls: type[CameraConfig] = CameraConfig,
                            where: str = "camera") -> Any:
    """Validate a parsed ``[camera]`` table (as ``tomllib`` returns it).

    Raises ``ConfigError`` naming the field, the value and what is allowed.
    """
    kwargs = _fields(cls, where, table)
    faults = kwargs.pop("faults", {})
    fault_kwargs = {k: _value(f"{where}.faults.{k}", k, v)
                    for k, v in _fields(CameraFaults, f"{where}.faults", faults).items()}
    built = {k: _value(f"{where}.{k}", k, v) for k, v in kwargs.items()}
    return cls(**built, faults=CameraFaults(**fault_kwargs))
