"""The camera sensor (kind ``camera``): picamera2, OpenCV and replay backends; see docs/camera.md.

Importing this package registers the kind with ``edge.sensor``; backends import lazily, and so
does the sensor itself (``CameraSensor``, ``make_camera_sensor``: they import OpenCV), on the
first camera built or the first use of either name, so a profile without a camera (the EMG
runtime loads every profile through this registry) never loads OpenCV.
"""

from typing import Any

from drivers.camera.backends import (
    BackendUnavailableError,
    CameraBackend,
    CameraDisconnectedError,
    EndOfStream,
    MonotonicClock,
    RawFrame,
    backend_names,
    make_backend,
)
from drivers.camera.config import (
    Backend,
    CameraConfig,
    CameraFaults,
    CameraSensorConfig,
    ColorOrder,
    camera_config_from_dict,
)
from edge.sensor import register_sensor

KIND = "camera"  # CameraSensor.kind, without importing it


def _make_camera_sensor(*args: Any, **kwargs: Any) -> Any:
    """``make_camera_sensor``, imported when the first camera is built."""
    from drivers.camera.camera import make_camera_sensor

    return make_camera_sensor(*args, **kwargs)


def __getattr__(name: str) -> Any:
    """``CameraSensor`` and ``make_camera_sensor`` on first use (they import OpenCV)."""
    if name in ("CameraSensor", "make_camera_sensor"):
        from drivers.camera import camera

        return getattr(camera, name)
    raise AttributeError(f"module 'drivers.camera' has no attribute {name!r}")


register_sensor(KIND, _make_camera_sensor, CameraSensorConfig)

__all__ = [
    "Backend", "BackendUnavailableError", "CameraBackend", "CameraConfig",
    "CameraDisconnectedError", "CameraFaults", "CameraSensor", "CameraSensorConfig", "ColorOrder",
    "EndOfStream", "KIND",
    "MonotonicClock", "RawFrame", "backend_names", "camera_config_from_dict", "make_backend",
    "make_camera_sensor",
]
