"""picamera2 backend: a Raspberry Pi camera through libcamera.

``picamera2`` is imported in ``open`` only, so choosing another backend never needs it. It
ships with Raspberry Pi OS as a system package bound to the system's libcamera, not as a wheel
that works in any venv, hence the install hint in the error.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from drivers.camera.backends import (
    BackendUnavailableError,
    CameraBackend,
    CameraDisconnectedError,
    Clock,
    RawFrame,
)
from drivers.camera.config import CameraConfig, ColorOrder

INSTALL_HINT = (
    "on Raspberry Pi OS install it with `sudo apt install python3-picamera2` and run from the "
    "system Python or a venv made with `python3 -m venv --system-site-packages` (picamera2 needs "
    "the system's libcamera bindings); or choose camera.backend = \"opencv\"")


def import_picamera2() -> Any:
    """The ``picamera2.Picamera2`` class; ``BackendUnavailableError`` saying how to install it."""
    try:
        return importlib.import_module("picamera2").Picamera2
    except ImportError as exc:
        raise BackendUnavailableError(
            f"camera.backend = \"picamera2\" needs the picamera2 package, which cannot be imported"
            f" here ({exc}); {INSTALL_HINT}") from exc


class Picamera2Backend(CameraBackend):
    """Frames of the "main" stream as RGB888, which picamera2 lays out B, G, R in memory.

    Each frame carries libcamera's ``SensorTimestamp`` (ns, the kernel's monotonic clock, the
    one ``time.monotonic_ns`` reads). libcamera gives no frame counter here, so the sensor
    counts frames itself and a frame the camera dropped is not seen as lost.
    """

    name = "picamera2"

    def __init__(self, camera_num: int, *, width: int, height: int, fps: float) -> None:
        self.camera_num = camera_num
        self.width, self.height, self.fps = width, height, fps
        self._cam: Any = None
        self._job: Any = None

    @classmethod
    def from_config(cls, config: CameraConfig, *, base_dir: Path, data_root: Path | None,
                    clock: Clock) -> Picamera2Backend:
        return cls(int(config.device) if config.device.isdigit() else 0, width=config.width,
                   height=config.height, fps=config.fps)

    def open(self) -> None:
        picamera2 = import_picamera2()
        try:
            cam = picamera2(self.camera_num)
        except (IndexError, RuntimeError) as exc:
            raise CameraDisconnectedError(
                f"Pi camera {self.camera_num} cannot be opened ({exc}); is it connected and"
                " enabled (`rpicam-hello --list-cameras`)?") from exc
        config = cam.create_video_configuration(
            main={"size": (self.width, self.height), "format": "RGB888"},
            controls={"FrameRate": self.fps})
        cam.configure(config)
        cam.start()
        self._cam = cam

    def grab(self, timeout_s: float) -> RawFrame | None:
        if self._cam is None:
            raise CameraDisconnectedError(f"Pi camera {self.camera_num} is not open")
        # One pending request at a time: a timed-out wait keeps its job for the next grab
        # instead of queueing another.
        if self._job is None:
            self._job = self._cam.capture_request(wait=False)
        try:
            request = self._job.get_result(timeout=timeout_s)
        except TimeoutError:
            return None
        self._job = None
        try:
            image = request.make_array("main")
            t_ns = request.get_metadata().get("SensorTimestamp")
        finally:
            request.release()  # the buffer goes back to libcamera's small pool at once
        return RawFrame(image, ColorOrder.BGR, t_ns=int(t_ns) if t_ns is not None else None)

    def close(self) -> None:
        cam, self._cam, self._job = self._cam, None, None
        if cam is not None:
            cam.stop()
            cam.close()
