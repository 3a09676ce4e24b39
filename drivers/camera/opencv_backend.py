"""OpenCV ``VideoCapture`` backend: V4L2 USB cameras (a Jetson's too), device paths, video files.

``device`` is a V4L2 index (``"0"`` is ``/dev/video0``), a device path or a video file. Frames
are stamped on arrival by the sensor: OpenCV reports V4L2 buffer times only in whole
milliseconds and not for every capture API, so they are not used. A video file is paced at its
own frame rate on absolute deadlines (the replay backend does the same, with scripts and
faults); a live camera paces itself.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import cv2

from drivers.camera.backends import (
    CameraBackend,
    CameraDisconnectedError,
    Clock,
    EndOfStream,
    MonotonicClock,
    RawFrame,
)
from drivers.camera.config import CameraConfig, ColorOrder
from edge.errors import DeviceNotFoundError


class OpenCvBackend(CameraBackend):
    name = "opencv"

    def __init__(self, device: str, *, width: int, height: int, fps: float,
                 clock: Clock | None = None) -> None:
        self.device = device
        self.width, self.height, self.fps = width, height, fps
        self.clock: Clock = clock or MonotonicClock()
        self._cap: cv2.VideoCapture | None = None
        self._file = not device.isdigit() and Path(device).is_file() and not device.startswith(
            "/dev/")
        self._interrupt = threading.Event()
        self._t0_ns = 0
        self._period_ns = 0
        self._count = 0

    @classmethod
    def from_config(cls, config: CameraConfig, *, base_dir: Path, data_root: Path | None,
                    clock: Clock) -> OpenCvBackend:
        return cls(config.device, width=config.width, height=config.height, fps=config.fps,
                   clock=clock)

    def open(self) -> None:
        self._interrupt.clear()
        if self.device.isdigit():
            # V4L2 directly on Linux: the default (GStreamer first on some builds) can hide
            # which device failed behind a pipeline error.
            api = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
            cap = cv2.VideoCapture(int(self.device), api)
        else:
            cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            cap.release()
            raise DeviceNotFoundError(
                f"camera.device = {self.device!r}: OpenCV cannot open it; is the camera plugged in"
                " (ls /dev/video*), not held by another program, and is the index or path right?")
        if self._file:
            fps = cap.get(cv2.CAP_PROP_FPS)
            self._period_ns = round(1e9 / fps) if fps > 0 else round(1e9 / self.fps)
            self._t0_ns = self.clock.monotonic_ns()
            self._count = 0
        else:
            # A request: the camera picks its nearest mode and the reader resizes to the profile.
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            # One driver buffer: V4L2 queues four by default, and a reader that fell behind would
            # then be handed frames up to four periods old instead of the newest.
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap = cap

    def grab(self, timeout_s: float) -> RawFrame | None:
        """The next frame; blocks in ``VideoCapture.read`` (V4L2 gives up after about 10 s)."""
        if self._cap is None:
            raise CameraDisconnectedError(f"camera {self.device!r} is not open")
        if self._file:
            deadline = self._t0_ns + self._count * self._period_ns
            if deadline - self.clock.monotonic_ns() > timeout_s * 1e9:
                self.clock.sleep_until_ns(self.clock.monotonic_ns() + int(timeout_s * 1e9),
                                          self._interrupt)
                return None
            if not self.clock.sleep_until_ns(deadline, self._interrupt):
                return None
        ok, image = self._cap.read()
        if not ok:
            if self._file:
                raise EndOfStream(f"video {self.device} ended after {self._count} frames")
            raise CameraDisconnectedError(
                f"camera {self.device!r} returned no frame; was it unplugged or reset?")
        self._count += 1
        return RawFrame(image, ColorOrder.BGR)

    def interrupt(self) -> None:
        self._interrupt.set()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
