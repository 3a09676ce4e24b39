"""A fixed-capacity ring of sensor samples with arrival times and recorded gaps.

One writer (the sensor callback) and any number of readers (windowing, recording).
Storage is preallocated; a write copies into it and allocates nothing per sample.
Sample indices grow monotonically from 0 and never wrap, so a reader can say
"the 52 samples from index i" and learn whether they were overwritten meanwhile.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from edge.errors import ConfigError, DataOverwrittenError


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
    blocks on a condition variable until a sample index exists or the timeout passes.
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
        """Append ``samples`` ((k, C) or (C,)) stamped ``t_ns``; return the first index written."""
        block = np.asarray(samples)
        if block.ndim == 1:
            block = block.reshape(1, -1)
        if block.ndim != 2 or block.shape[1] != self.channels:
            raise ValueError(
                f"ring holds {self.channels} channels; got samples of shape {block.shape}"
            )
        k = block.shape[0]
        times = np.broadcast_to(np.asarray(t_ns, dtype=np.int64), (k,))
        if k > self.capacity:  # only the newest `capacity` rows can be kept
            skip = k - self.capacity
            block, times = block[skip:], times[skip:]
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
                self._t[start:] = times[:split]
                self._data[: n - split] = block[split:]
                self._t[: n - split] = times[split:]
            self._head = first + k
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

    def wait_for(self, index: int, timeout_s: float | None) -> bool:
        """Block until sample ``index`` exists (``head > index``) or ``timeout_s`` passes.

        Returns whether it exists. Blocks at most ``timeout_s`` seconds (forever for None).
        """
        with self._cond:
            return self._cond.wait_for(lambda: self._head > index, timeout=timeout_s)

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
