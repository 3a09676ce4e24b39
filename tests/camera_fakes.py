"""Fakes for the camera tests: a manual monotonic clock and a scripted backend."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np

from drivers.camera.backends import CameraBackend, EndOfStream, RawFrame
from drivers.camera.config import ColorOrder


class FakeClock:
    """A monotonic clock that moves only when told, or when something sleeps on it."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.now_ns = start_ns
        self._lock = threading.Lock()

    def monotonic_ns(self) -> int:
        with self._lock:
            return self.now_ns

    def advance(self, ns: int) -> None:
        with self._lock:
            self.now_ns += ns

    def sleep_until_ns(self, deadline_ns: int, stop: threading.Event) -> bool:
        if stop.is_set():
            return False
        with self._lock:
            self.now_ns = max(self.now_ns, deadline_ns)
        return True


def solid(width: int, height: int, bgr: tuple[int, int, int]) -> np.ndarray:
    image = np.empty((height, width, 3), np.uint8)
    image[:] = bgr
    return image


class ScriptedBackend(CameraBackend):
    """Hands out the frames of ``frames`` in order, then ends (or blocks when ``then_block``)."""

    name = "scripted"

    def __init__(self, frames: list[RawFrame], *, then_block: bool = False) -> None:
        self._frames: Iterator[RawFrame] = iter(frames)
        self.then_block = then_block
        self.opened = self.closed = 0
        self._interrupt = threading.Event()

    def open(self) -> None:
        self.opened += 1

    def grab(self, timeout_s: float) -> RawFrame | None:
        raw = next(self._frames, None)
        if raw is not None:
            return raw
        if not self.then_block:
            raise EndOfStream("scripted frames done")
        self._interrupt.wait(timeout_s)
        return None

    def interrupt(self) -> None:
        self._interrupt.set()

    def close(self) -> None:
        self.closed += 1


class StuckBackend(CameraBackend):
    """Delivers one frame, then blocks in grab, ignoring interrupt, until ``release`` is set."""

    name = "stuck"

    def __init__(self) -> None:
        self.release = threading.Event()
        self.sent = False

    def open(self) -> None:
        pass

    def grab(self, timeout_s: float) -> RawFrame | None:
        if not self.sent:
            self.sent = True
            return RawFrame(solid(32, 24, (0, 0, 0)), ColorOrder.BGR)
        self.release.wait()
        return None

    def close(self) -> None:
        pass
