"""A fixed-capacity ring of sensor samples with arrival times and recorded gaps.

One writer (the sensor callback) and any number of readers (windowing, recording).
Storage is preallocated; a write copies into it and allocates nothing per sample.
Sample indices grow monotonically from 0 and never wrap, so a reader can say
"the 52 samples from index i" and learn whether they were overwritten meanwhile.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge.errors import ConfigError, DataOverwrittenError

# ``_wake_at`` when nobody waits: no write reaches it.
_NOBODY = 2**62


@dataclass(frozen=True)
class Window:
    """Samples copied out of a ring: ``data`` (n, C), ``t_ns`` (n,), and the index of row 0."""

    data: np.ndarray
    t_ns: np.ndarray
    first_index: int


@dataclass(frozen=True)
class Gap:
    """``lost`` samples that never arrived just before sample ``index`` (noticed at ``t_ns``)."""

    index: int
    lost: int
    t_ns: int


class SampleRing:
    """Ring of ``capacity`` samples of ``channels`` values of ``dtype``.

    ``write`` never blocks on readers. Readers copy under a short lock; ``wait_for``
    blocks on a condition variable until a sample index exists, the timeout passes or
    its reader cancels it (``wake``: how a stopping reader leaves without polling).
    """

    def __init__(
        self, capacity: int, channels: int, dtype: np.dtype | type = np.int16, max_gaps: int = 4096
    ) -> None:
        if capacity < 1:
            raise ConfigError(f"ring capacity must be at least 1 sample, got {capacity}")
        if channels < 1:
            raise ConfigError(f"ring channels must be at least 1, got {channels}")
        self.capacity = int(capacity)
        self.channels = int(channels)
        self.dtype = np.dtype(dtype)
        self._data = np.zeros((self.capacity, self.channels), dtype=self.dtype)
        self._t = np.zeros(self.capacity, dtype=np.int64)
        self._head = 0
        self._gaps: list[Gap] = []
        self._max_gaps = max_gaps
        self._lost_total = 0
        self._cond = threading.Condition(threading.Lock())
        # The smallest sample index a reader waits for (_NOBODY: none).
        self._wake_at = _NOBODY

    @property
    def head(self) -> int:
        """Number of samples ever written; the index the next sample will get."""
        return self._head

    @property
    def oldest(self) -> int:
        """Index of the oldest sample still held."""
        return max(0, self._head - self.capacity)

    @property
    def lost_total(self) -> int:
        """Samples recorded as lost by ``mark_gap`` since creation."""
        return self._lost_total

    def write(self, samples: np.ndarray, t_ns: np.ndarray | int) -> int:
        """Append ``samples`` ((k, C) or (C,)) stamped ``t_ns``; return the first index written.

        ``t_ns`` is one stamp for every row or one per row. Never blocks on readers; wakes
        a ``wait_for`` only once the sample it waits for is written.
        """
        block = samples if type(samples) is np.ndarray else np.asarray(samples)
        if block.ndim == 1:
            block = block.reshape(1, -1)
        if block.ndim != 2 or block.shape[1] != self.channels:
            raise ValueError(
                f"ring holds {self.channels} channels; got samples of shape {block.shape}"
            )
        k = block.shape[0]
        # A scalar stamp is assigned by numpy's own broadcast into the slice; an array of
        # stamps must have one per row. (np.broadcast_to here was the largest cost of a
        # two-sample notification.)
        times: np.ndarray | int = t_ns if type(t_ns) is np.ndarray else (
            int(t_ns) if np.ndim(t_ns) == 0 else np.asarray(t_ns, dtype=np.int64))
        if isinstance(times, np.ndarray) and times.shape != (k,):
            raise ValueError(f"got {k} samples but stamps of shape {times.shape}; give one"
                             " stamp or one per sample")
        if k > self.capacity:  # only the newest `capacity` rows can be kept
            skip = k - self.capacity
            block = block[skip:]
            if isinstance(times, np.ndarray):
                times = times[skip:]
        else:
            skip = 0
        with self._cond:
            first = self._head
            start = (first + skip) % self.capacity
            n = block.shape[0]
            end = start + n
            if end <= self.capacity:
                self._data[start:end] = block
                self._t[start:end] = times
            else:
                split = self.capacity - start
                self._data[start:] = block[:split]
                self._data[: n - split] = block[split:]
                if isinstance(times, np.ndarray):
                    self._t[start:] = times[:split]
                    self._t[: n - split] = times[split:]
                else:
                    self._t[start:] = times
                    self._t[: n - split] = times
            self._head = first + k
            if self._head > self._wake_at:
                # Someone waits for an index now written: wake them. Below it, a waiter
                # would only wake to find its sample missing and wait again.
                self._wake_at = _NOBODY
                self._cond.notify_all()
        return first

    def mark_gap(self, lost: int, t_ns: int) -> None:
        """Record that ``lost`` samples were lost just before the next sample written."""
        if lost <= 0:
            return
        with self._cond:
            self._lost_total += lost
            self._gaps.append(Gap(self._head, int(lost), int(t_ns)))
            if len(self._gaps) > self._max_gaps:  # bounded: keep the newest
                del self._gaps[0]

    def gaps(self, since: int = 0) -> list[Gap]:
        """Gaps recorded at sample indices >= ``since``."""
        with self._cond:
            return [g for g in self._gaps if g.index >= since]

    def latest(self, n: int) -> Window:
        """The newest ``n`` samples (fewer if fewer were written), copied."""
        with self._cond:
            n = min(int(n), self._head, self.capacity)
            return self._copy(self._head - n, n)

    def read(self, start: int, n: int) -> Window:
        """Samples ``start`` .. ``start + n - 1``, copied.

        Raises ``DataOverwrittenError`` if the oldest of them is no longer held and
        ``ValueError`` if the newest has not been written yet.
        """
        with self._cond:
            if start < self.oldest:
                raise DataOverwrittenError(
                    f"samples from index {start} were overwritten (oldest held is {self.oldest},"
                    f" capacity {self.capacity}); read more often or enlarge the ring"
                )
            if start + n > self._head:
                raise ValueError(
                    f"samples up to index {start + n - 1} requested but only {self._head} written"
                )
            return self._copy(start, n)

    def wait_for(self, index: int, timeout_s: float | None,
                 cancelled: Callable[[], bool] | None = None) -> bool:
        """Block until sample ``index`` exists (``head > index``), ``timeout_s`` passes or
        ``cancelled()`` is true after a ``wake``; returns whether the sample exists.

        Blocks at most ``timeout_s`` seconds (None: until the sample, or a cancel). The
        writer wakes a waiter only once its sample is written, not on every write.
        ``cancelled`` is called under the ring's lock, so a flag set before ``wake`` is
        never missed: that is how a reader being stopped leaves a wait without a timeout.
        """
        with self._cond:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while self._head <= index and not (cancelled is not None and cancelled()):
                self._wake_at = min(self._wake_at, index)
                if deadline is None:
                    self._cond.wait()
                else:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            return self._head > index

    def wake(self) -> None:
        """Make every ``wait_for`` look at its ``cancelled`` again now (the others go on
        waiting). Holds the ring's lock only briefly."""
        with self._cond:
            self._wake_at = _NOBODY
            self._cond.notify_all()

    def _copy(self, start: int, n: int) -> Window:
        pos = start % self.capacity
        end = pos + n
        if end <= self.capacity:
            data = self._data[pos:end].copy()
            t = self._t[pos:end].copy()
        else:
            data = np.concatenate((self._data[pos:], self._data[: end - self.capacity]))
            t = np.concatenate((self._t[pos:], self._t[: end - self.capacity]))
        return Window(data, t, start)
