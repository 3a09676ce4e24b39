"""Latest-value slot for cameras: a reader thread keeps only the newest frame.

A camera produces frames faster than, or as fast as, recognition takes them; a robot wants the
newest one, never a backlog. The camera's reader thread ``put``s every frame it gets (already
resized and colour-converted, once, in the reader); the acquisition stage ``read``s the newest
frame it has not seen yet, waiting at most a timeout, and refuses one older than its maximum age
with the age in the message. Frames carry the sensor's own counter, so frames lost before the
slot (by the camera or the link), frames overwritten in the slot (nobody read them in time)
and reads refused as stale are all counted exactly.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge.errors import StaleDataError


@dataclass(frozen=True)
class Frame:
    """One image with its stamps.

    ``index`` is the sensor's frame counter (0, 1, 2, ... as the sensor produced them; a jump
    means frames were lost upstream). ``t_ns`` is the capture time on the ``time.monotonic_ns``
    clock when the backend gives one, else the arrival time in the reader; ``arrival_ns`` is
    always the arrival in the reader.
    """

    image: np.ndarray
    index: int
    t_ns: int
    arrival_ns: int
    label: str | None = None


class LatestFrame:
    """One slot holding the newest ``Frame``; one writer, any number of readers."""

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self._cond = threading.Condition(threading.Lock())
        self.written = 0
        self.lost_upstream = 0  # counter jumps: frames the sensor numbered but never delivered
        self.overwritten = 0  # frames replaced in the slot before any reader took them
        self.stale_refused = 0  # reads refused because the frame was older than max_age_ms
        self._taken_index = -1
        # Called with each frame after it is in the slot, on the writer's (the camera reader's)
        # thread: a recorder sees every frame, not only the newest at its own pace. A listener
        # must only queue, never block or raise.
        self.listeners: list[Callable[[Frame], None]] = []

    def put(self, frame: Frame) -> None:
        with self._cond:
            last = self._frame
            if last is not None:
                if frame.index <= last.index:
                    raise ValueError(
                        f"frame index went from {last.index} to {frame.index}; a sensor's "
                        "counter only grows")
                self.lost_upstream += frame.index - last.index - 1
                if last.index > self._taken_index:
                    self.overwritten += 1
            self._frame = frame
            self.written += 1
            self._cond.notify_all()
        for listener in self.listeners:
            listener(frame)

    def wake(self) -> None:
        """Make every blocked ``read`` look at its ``cancelled`` again now (a reader without
        one, or not cancelled, goes on waiting). Holds the slot's lock only briefly."""
        with self._cond:
            self._cond.notify_all()

    def newest(self) -> Frame | None:
        """The newest frame, seen or not, without waiting."""
        with self._cond:
            return self._frame

    def read(self, timeout_s: float | None, max_age_ms: float | None = None,
             now_ns: int | None = None, clock: Callable[[], int] | None = None,
             cancelled: Callable[[], bool] | None = None) -> Frame | None:
        """The newest frame not read before, waiting up to ``timeout_s``; None if none came.

        Blocks until a frame is ``put`` (the writer's notify wakes it, nothing polls), at most
        ``timeout_s`` seconds (None: no limit), or until ``cancelled()`` is true after a
        ``wake`` (then None). ``cancelled`` is called under the slot's lock, so a flag set
        before ``wake`` is never missed: that is how a reader being stopped leaves a wait
        without a timeout.

        Raises ``StaleDataError`` (the frame is still marked read) when that frame is older
        than ``max_age_ms`` by the monotonic clock, so a frozen camera is never mistaken for a
        still scene. The age is taken at ``now_ns`` if given, else by ``clock()`` (default
        ``time.monotonic_ns``) once the frame is in hand, after any wait.
        """
        def unseen() -> bool:
            return self._frame is not None and self._frame.index > self._taken_index

        with self._cond:
            self._cond.wait_for(lambda: unseen() or (cancelled is not None and cancelled()),
                                timeout=timeout_s)
            if not unseen() or (cancelled is not None and cancelled()):
                return None
            frame = self._frame
            assert frame is not None
            self._taken_index = frame.index
        if max_age_ms is not None:
            if now_ns is None:
                now_ns = (clock or time.monotonic_ns)()
            age_ms = (now_ns - frame.t_ns) / 1e6
            if age_ms > max_age_ms:
                with self._cond:
                    self.stale_refused += 1
                raise StaleDataError(
                    f"newest camera frame {frame.index} is {age_ms:.0f} ms old, more than the "
                    f"profile's max_age_ms = {max_age_ms:g}; is the camera still delivering?")
        return frame
