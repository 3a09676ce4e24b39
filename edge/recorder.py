"""Recording without slowing the runtime: a bounded queue drained by a writer thread of its own.

``BackgroundWriter`` takes items from any thread (``offer`` never blocks: a full queue refuses
the new item and counts it as dropped under its key), and one thread, ``edge-recorder``, writes
them in the order they were offered. A slow or stalled disk therefore costs drops, counted and
reported, never a blocked pipeline; what is written keeps its order (dropping the newest, not
the oldest, keeps the written stream a prefix-in-order of each key with counted holes). A write
that fails (disk full, I/O error) ends the writing; everything offered after it is counted as
dropped and the error is kept for the report.

``RingTap`` lets the same thread record a sensor's ``SampleRing`` in full: each pull copies the
samples that arrived since the previous one, in chunks that start at a recorded gap, so a
replay can write the very same samples, stamps and gaps into a ring of its own. The ring is the
buffer here: samples are lost to the recording only if the writer falls behind by more than the
ring holds (``ring_s`` of the profile), and then they are counted.

Nothing here knows the file format (``app.recording`` writes MCAP).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from edge.errors import ConfigError, DataOverwrittenError
from edge.ringbuffer import SampleRing

T = TypeVar("T")


@dataclass(frozen=True)
class SampleChunk:
    """Consecutive ring samples ``first_index`` .. ``first_index + len(t_ns) - 1``.

    ``lost_before``/``gap_t_ns``: the gap the sensor's driver recorded just before the first
    sample (``SampleRing.mark_gap``), 0 when none.
    """

    first_index: int
    data: np.ndarray
    t_ns: np.ndarray
    lost_before: int = 0
    gap_t_ns: int = 0


class RingTap:
    """Reads every sample of ``ring`` once, from index ``start``, in chunks of at most
    ``max_chunk`` samples. Called from one thread (the writer's); never blocks."""

    def __init__(self, ring: SampleRing, *, start: int = 0, max_chunk: int = 50) -> None:
        if max_chunk < 1:
            raise ConfigError(f"max_chunk = {max_chunk}; allowed: >= 1 samples")
        self.ring = ring
        self.next_index = start
        self.max_chunk = max_chunk
        self.overwritten = 0  # samples the ring dropped before this tap read them

    def pull(self) -> list[SampleChunk]:
        """The chunks that arrived since the last pull (empty when nothing did)."""
        ring = self.ring
        head = ring.head
        out: list[SampleChunk] = []
        if head > self.next_index and self.next_index < ring.oldest:
            # The writer fell behind by more than the ring holds.
            self.overwritten += ring.oldest - self.next_index
            self.next_index = ring.oldest
        gaps = {g.index: g for g in ring.gaps(since=self.next_index) if g.index < head}
        while self.next_index < head:
            start = self.next_index
            # Cut at the next gap after the first sample, so each gap opens a chunk.
            later = [i for i in gaps if start < i < head]
            end = min([head, start + self.max_chunk, *later])
            try:
                win = ring.read(start, end - start)
            except DataOverwrittenError:
                continue  # overtaken between the check and the read: counted on the next turn
            gap = gaps.get(start)
            out.append(SampleChunk(start, win.data, win.t_ns,
                                   gap.lost if gap else 0, gap.t_ns if gap else 0))
            self.next_index = end
        return out


class BackgroundWriter(Generic[T]):
    """``write(item)`` on a thread of its own for every item ``offer``ed, in order.

    ``capacity`` bounds the items waiting (memory, and how long a stalled disk can be bridged);
    ``limits`` bounds the items of one key below that (large items: camera frames).
    ``poll()``, when given, is called by the writer after each item and every ``poll_s`` while
    idle; what it returns is written too (a ``RingTap``'s chunks). ``finish()`` runs once on
    the writer thread after the last item at ``close`` (the file's summary and index).
    """

    def __init__(self, write: Callable[[T], None], *, capacity: int,
                 limits: Mapping[Hashable, int] | None = None,
                 poll: Callable[[], list[T]] | None = None,
                 finish: Callable[[], None] | None = None, poll_s: float = 0.05,
                 name: str = "edge-recorder") -> None:
        if capacity < 1:
            raise ConfigError(f"recording queue capacity = {capacity}; allowed: >= 1 items")
        self._write = write
        self._poll = poll
        self._finish = finish
        self.capacity = capacity
        self.poll_s = poll_s
        self._items: deque[tuple[Hashable, T]] = deque()
        self.limits = dict(limits or {})
        self._queued: Counter[Hashable] = Counter()
        self._cond = threading.Condition(threading.Lock())
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.dropped: Counter[Hashable] = Counter()
        self.written: Counter[Hashable] = Counter()
        self.error: BaseException | None = None
        self.finished = False

    def start(self) -> None:
        self._thread.start()

    def offer(self, item: T, key: Hashable = "") -> bool:
        """Queue ``item`` for writing; False (and counted under ``key``) when the queue is full,
        the writer failed or it is closing. Never blocks beyond a short lock."""
        with self._cond:
            if (len(self._items) >= self.capacity or self.error is not None or self._closing
                    or self._queued[key] >= self.limits.get(key, self.capacity)):
                self.dropped[key] += 1
                return False
            self._items.append((key, item))
            self._queued[key] += 1
            self._cond.notify()
            return True

    def close(self, timeout_s: float) -> bool:
        """Write what is queued, then ``finish``; blocks at most ``timeout_s``.

        Returns whether the writer finished in time (False: the disk is stalled; the thread
        goes on and the file may lack its summary if the process exits first).
        """
        with self._cond:
            self._closing = True
            self._cond.notify()
        if self._thread.ident is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def _take(self) -> tuple[Hashable, T] | None:
        with self._cond:
            if not self._items and not self._closing:
                self._cond.wait(self.poll_s)
            if not self._items:
                return None
            key, item = self._items.popleft()
            self._queued[key] -= 1
            return key, item

    def _put(self, key: Hashable, item: T) -> None:
        if self.error is not None:
            self.dropped[key] += 1
            return
        try:
            self._write(item)
        except Exception as exc:  # kept for the report; the runtime must go on without it
            self.error = exc
            self.dropped[key] += 1
            return
        self.written[key] += 1

    def _run(self) -> None:
        last_poll = 0.0
        while True:
            taken = self._take()
            if taken is not None:
                self._put(*taken)
            with self._cond:
                done = self._closing and not self._items
            # Polled every poll_s, not after each item: fewer, larger chunks.
            now = time.monotonic()
            if (self._poll is not None and self.error is None
                    and (done or now - last_poll >= self.poll_s)):
                last_poll = now
                for chunk in self._poll():
                    self._put("poll", chunk)
            if done:
                break
        if self.error is not None:
            return  # not finished: the owner reports the error
        if self._finish is not None:
            try:
                self._finish()
            except Exception as exc:  # reported by the owner
                self.error = exc
                return
        self.finished = True
