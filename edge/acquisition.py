"""The acquisition seam: how the pipeline's first stage takes input from a sensor's sink.

Two kinds, one interface (``Acquisition``):

- ``RingWindows``: a sliding window over an ``edge.ringbuffer.SampleRing`` (EMG: ``window``
  and ``stride`` in samples). It starts at the newest data, never a backlog; a starved reader
  jumps to the newest window on the stride grid and counts the windows it skipped; a window
  that holds a recorded gap is marked.
- ``LatestFrames``: the newest value of an ``edge.frames.LatestFrame`` slot (cameras). A frame
  older than ``max_age_ms`` is refused (``StaleDataError``, counted in ``stale``), so a frozen
  camera never passes for a still scene; a jump of the sensor's frame counter marks a gap.

Each also carries ``reset_after_ns``: consecutive inputs further apart than this mean the
sensor went quiet, and the decision layer forgets what it saw before. That time is the
sensor's own setting (the profile's sensor section), because what counts as silence depends on
the sensor's rate and the model's window, not on the pipeline.

Both are read from the pipeline's acquisition thread only; their counters are written there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from edge.errors import ConfigError, DataOverwrittenError, StaleDataError
from edge.frames import LatestFrame
from edge.ringbuffer import SampleRing


@dataclass
class Acquired:
    """One input for recognition: the data, its sensor index, and the newest sample's stamp."""

    first_index: int
    data: np.ndarray
    t_ns: int
    gap: bool = False


class Acquisition(Protocol):
    """The pipeline's view of a sensor's sink. ``next`` blocks at most ``timeout_s`` (None:
    until an input comes).

    A source may also have ``interrupt()``, after which ``next`` returns None at once, also a
    ``next`` blocked then (``RingWindows`` and ``LatestFrames`` have it); the pipeline then
    waits in ``next`` without a timeout and calls it on stop. Without one, the pipeline
    passes its ``poll_s`` as the timeout.
    """

    reset_after_ns: int
    skipped: int

    def begin(self) -> None:
        """Forget the position: the next input is the newest one available."""
        ...

    def next(self, timeout_s: float | None) -> Acquired | None:
        """The next input, or None if none arrived (or one was refused) within ``timeout_s``."""
        ...


def _check_reset(reset_after_ns: int) -> None:
    if reset_after_ns <= 0:
        raise ConfigError(f"reset_after_ns = {reset_after_ns}; allowed: > 0 (a sensor's"
                          " silence time, e.g. one model window)")


class RingWindows:
    """Windows of ``window`` samples every ``stride`` samples from ``ring``."""

    def __init__(self, ring: SampleRing, *, window: int, stride: int,
                 reset_after_ns: int) -> None:
        if window < 1 or window > ring.capacity:
            raise ConfigError(f"window = {window} samples; allowed: 1 .. ring capacity"
                              f" {ring.capacity}")
        if stride < 1:
            raise ConfigError(f"stride = {stride} samples; allowed: >= 1")
        _check_reset(reset_after_ns)
        self.ring = ring
        self.window = window
        self.stride = stride
        self.reset_after_ns = reset_after_ns
        self.skipped = 0
        self._next_end = window
        self._interrupted = False

    def begin(self) -> None:
        self._next_end = max(self.window, self.ring.head)

    def interrupt(self) -> None:
        """From now on ``next`` returns None at once, also one blocked now in another thread
        (the pipeline is stopping). Final: make a new ``RingWindows`` to read again."""
        self._interrupted = True
        self.ring.wake()

    def next(self, timeout_s: float | None) -> Acquired | None:
        ring, w, s = self.ring, self.window, self.stride
        if not ring.wait_for(self._next_end - 1, timeout_s, lambda: self._interrupted):
            return None
        behind = ring.head - self._next_end
        if behind >= s:
            # The reader was starved: jump to the newest window on the stride grid.
            skip = behind // s
            self._next_end += skip * s
            self.skipped += skip
        end = self._next_end
        start = end - w
        try:
            win = ring.read(start, w)
        except DataOverwrittenError:
            self.skipped += 1
            self.begin()
            return None
        gap = any(start < g.index < end for g in ring.gaps(since=start + 1))
        self._next_end += s
        return Acquired(start, win.data, int(win.t_ns[-1]), gap)


class LatestFrames:
    """The newest unseen frame of ``slot``, refused when older than ``max_age_ms``."""

    def __init__(self, slot: LatestFrame, *, max_age_ms: float, reset_after_ns: int) -> None:
        if not max_age_ms > 0:
            raise ConfigError(f"max_age_ms = {max_age_ms}; allowed: > 0")
        _check_reset(reset_after_ns)
        self.slot = slot
        self.max_age_ms = max_age_ms
        self.reset_after_ns = reset_after_ns
        self.skipped = 0  # frames refused as stale
        self.last_stale: str | None = None
        self._lost_seen = 0
        self._interrupted = False

    def begin(self) -> None:
        self._lost_seen = self.slot.lost_upstream

    def interrupt(self) -> None:
        """From now on ``next`` returns None at once, also one blocked now in another thread
        (the pipeline is stopping). Final: make a new ``LatestFrames`` to read again."""
        self._interrupted = True
        self.slot.wake()

    def next(self, timeout_s: float | None) -> Acquired | None:
        try:
            frame = self.slot.read(timeout_s, self.max_age_ms,
                                   cancelled=lambda: self._interrupted)
        except StaleDataError as exc:
            self.skipped += 1
            self.last_stale = str(exc)
            return None
        if frame is None:
            return None
        # Frames replaced in the slot before this reader took them are not a gap (a camera
        # model looks at one frame); frames the sensor numbered but never delivered are.
        lost = self.slot.lost_upstream
        gap = lost > self._lost_seen
        self._lost_seen = lost
        return Acquired(frame.index, frame.image, frame.t_ns, gap)
