"""Camera backends: one interface, chosen by name through a registry with lazy imports.

A backend opens a camera, hands over raw frames one at a time and closes it. It knows nothing
of sizes the runtime wants, colour orders or slots: ``CameraSensor``'s reader thread resizes,
converts and stores. Backend modules are imported only when their name is chosen, so a Pi
without OpenCV's V4L2 support, or a laptop without picamera2, never imports what it cannot run.
Tests pass a backend object to ``CameraSensor`` directly instead of a name.
"""

from __future__ import annotations

import importlib
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from edge.errors import ConfigError, DeviceError

if TYPE_CHECKING:
    from drivers.camera.config import CameraConfig, ColorOrder


class BackendUnavailableError(DeviceError, ImportError):
    """The package a backend needs is not installed (the message says how to install it)."""


class CameraDisconnectedError(DeviceError):
    """The camera went away while streaming (unplugged, driver reset, a disconnect fault)."""


class EndOfStream(Exception):  # noqa: N818 - a signal like StopIteration, not an error
    """A finite source (a non-looping replay, a video file) has no more frames."""


@dataclass(frozen=True)
class RawFrame:
    """A frame as the backend got it, before resizing and colour conversion.

    ``index`` is the backend's own frame counter when it has one (a replay numbers the frames of
    its schedule, dropped ones included), else None and the sensor counts; ``t_ns`` is the
    capture time on the ``time.monotonic_ns`` clock when the backend knows it, else None and the
    arrival time is used.
    """

    image: np.ndarray
    color: ColorOrder
    index: int | None = None
    t_ns: int | None = None
    label: str | None = None


class Clock(Protocol):
    """The monotonic clock a backend paces on; a fake one makes pacing tests deterministic."""

    def monotonic_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int, stop: threading.Event) -> bool:
        """Block until ``deadline_ns`` or until ``stop`` is set; return False if stopped."""
        ...


class MonotonicClock:
    """``time.monotonic_ns`` and a sleep that wakes early when asked to stop."""

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int, stop: threading.Event) -> bool:
        while True:
            left_ns = deadline_ns - time.monotonic_ns()
            if left_ns <= 0:
                return not stop.is_set()
            if stop.wait(left_ns / 1e9):
                return False


class CameraBackend(ABC):
    """One camera. ``open`` and ``close`` are called from the sensor's reader thread."""

    name: str = ""

    @abstractmethod
    def open(self) -> None:
        """Open the camera; raise ``DeviceError`` (or a subclass) naming it if it cannot."""

    @abstractmethod
    def grab(self, timeout_s: float) -> RawFrame | None:
        """The next frame, waiting at most about ``timeout_s``; None if none came in time.

        Raises ``EndOfStream`` when a finite source is done and ``CameraDisconnectedError``
        when the camera went away.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the camera; never raises for a camera already closed."""

    def interrupt(self) -> None:
        """Ask a blocked ``grab`` to return soon (called from another thread on stop).

        The default does nothing: a backend whose ``grab`` returns within its timeout by
        itself needs no interruption.
        """
        return None

    def stats(self) -> dict[str, object]:
        """Backend counters (a replay's injected faults); empty by default."""
        return {}


# name -> "module:Class"; imported on first use only.
_BACKENDS: dict[str, str] = {
    "picamera2": "drivers.camera.picamera2_backend:Picamera2Backend",
    "opencv": "drivers.camera.opencv_backend:OpenCvBackend",
    "replay": "drivers.camera.replay:ReplayBackend",
}


def backend_names() -> tuple[str, ...]:
    return tuple(sorted(_BACKENDS))


def make_backend(config: CameraConfig, *, base_dir: Path = Path("."),
                 data_root: Path | None = None, clock: Clock | None = None) -> CameraBackend:
    """The backend ``config.backend`` names, built from ``config``.

    ``base_dir`` anchors a relative ``replay`` path (the profile's folder); ``data_root`` (what
    ``edge-run --data`` gives) replaces a replay script's ``root`` with
    ``data_root / config.data_subdir``; ``clock`` paces replays (the monotonic clock if None).
    Raises ``BackendUnavailableError`` when the backend's package is missing.
    """
    target = _BACKENDS.get(str(config.backend))
    if target is None:
        raise ConfigError(f"camera.backend = {str(config.backend)!r} has no backend; known: "
                          f"{list(backend_names())}")
    module_name, cls_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    backend: CameraBackend = cls.from_config(config, base_dir=base_dir, data_root=data_root,
                                             clock=clock or MonotonicClock())
    return backend
