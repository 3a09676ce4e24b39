"""The camera sensor (kind ``camera``): picamera2, OpenCV and replay backends; see docs/camera.md.

Importing this package registers the kind with ``edge.sensor``; backends import lazily.
"""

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
from drivers.camera.camera import CameraSensor, make_camera_sensor
from drivers.camera.config import (
    Backend,
    CameraConfig,
    CameraFaults,
    CameraSensorConfig,
    ColorOrder,
    camera_config_from_dict,
)
from edge.sensor import register_sensor

register_sensor(CameraSensor.kind, make_camera_sensor, CameraSensorConfig)

__all__ = [
    "Backend", "BackendUnavailableError", "CameraBackend", "CameraConfig",
    "CameraDisconnectedError", "CameraFaults", "CameraSensor", "CameraSensorConfig", "ColorOrder",
    "EndOfStream",
    "MonotonicClock", "RawFrame", "backend_names", "camera_config_from_dict", "make_backend",
    "make_camera_sensor",
]
