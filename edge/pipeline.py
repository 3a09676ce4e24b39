"""The four-stage runtime: acquisition, recognition, decision, transmission, a thread each.

With ``threads=1`` the same four stages run in turn on one thread instead, each window through
all of them before the next is read: for light per-window work (the EMG CRNN's 0.2-1 ms every
25 ms), where the three hand-offs between threads cost more CPU than they overlap
(profiles/reports/dev-2core-cpu.md). The four threads are for work that should overlap the
sensor, such as a camera's CNN. Otherwise the two behave alike: the same stamps, the same
decisions; with one thread a slow window makes the source skip (and count) windows instead of a
queue dropping them.

In the four-thread form stages are connected by bounded ``DropOldestQueue``s: when a stage
falls behind, the oldest waiting item is dropped and counted (a robot wants the newest gesture,
not a backlog), and acquisition never blocks on a slow consumer. Every item carries the
``time.monotonic_ns`` stamp of each stage it passed, starting with the arrival stamp of the
window's newest sample as the ring recorded it (``sample``), then ``acquired``,
``recognised``, ``decided`` and ``sent``.

``Pipeline`` knows nothing of BLE, ONNX or ROS: it reads an ``edge.acquisition.Acquisition``
(sliding windows over a ``SampleRing``, or the newest frame of a latest-value slot), calls a
``Recogniser`` (``edge.inference.Classifier`` is one), the decision layer and a
``GestureMapper``, and hands each ``Decision`` to a ``CommandSink`` (the ROS node implements it;
tests inject a recording sink).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np

from edge.acquisition import Acquisition
from edge.decision import Decision, DecisionLayer
from edge.errors import ConfigError, SafetyError
from edge.mapping import GestureMapper

T = TypeVar("T")
STAGES = ("sample", "acquired", "recognised", "decided", "sent")


class Recogniser(Protocol):
    """Anything that turns one acquired input (a raw window, a frame) into class probabilities."""

    def predict(self, window: np.ndarray) -> np.ndarray:
        """Probabilities (n_classes,) for one input as acquired (a (W, C) window of raw samples
        for EMG); blocks for one inference (about a millisecond on the target CPUs).

        A recogniser may also define ``predict_indexed(input, index)``, which the pipeline then
        calls instead, with the input's sensor index (a camera frame's number): one that keeps
        state across inputs learns from it how many were lost in between."""
        ...


class CommandSink(Protocol):
    """Where decisions go: the ROS node, or a recording sink in tests.

    ``send`` is called from the transmission thread for every decision, with or without a
    command (a decision without a command still proves the recogniser is alive, which is what
    the node's watchdog needs). It should return within a few milliseconds: a slow sink makes
    the transmission queue drop its oldest decisions. Raising ``SafetyError`` refuses that one
    command (counted, the pipeline goes on); any other exception stops the pipeline.
    """

    def send(self, decision: Decision) -> None: ...


class DropOldestQueue(Generic[T]):
    """A bounded FIFO whose ``put`` never blocks: when full it drops (and counts) the oldest.

    ``get`` waits on a condition the next ``put`` signals, so a consumer wakes only when there
    is an item (or ``close`` is called), never on a timer.
    """

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ConfigError(f"queue size must be at least 1, got {maxsize}")
        self._items: deque[T] = deque()
        self._maxsize = maxsize
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Append ``item``; returns False when the oldest item had to be dropped for it."""
        with self._cond:
            dropped = len(self._items) >= self._maxsize
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()
            return not dropped

    def get(self, timeout_s: float | None) -> T | None:
        """The oldest item, waiting at most ``timeout_s`` seconds (None: until an item comes or
        the queue is closed); None if none came, or at once when closed and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items) or self._closed,
                                       timeout=timeout_s):
                return None
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """Wake every ``get`` waiting now or later: they return the items left, then None.
        For stopping a consumer that waits without a timeout; ``put`` still works."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class _Item:
    first_index: int
    window: np.ndarray
    stage_ns: dict[str, int]
    gap: bool = False
    probabilities: np.ndarray | None = None
    decision: Decision | None = None


class _End:
    """Sentinel that drains the stages in order on a graceful stop."""


_END = _End()


@dataclass
class PipelineStats:
    """Counters of one run (each written by one thread only; read them after ``stop``)."""

    windows: int = 0
    skipped_windows: int = 0
    gap_windows: int = 0
    recognised: int = 0
    decisions: int = 0
    commands: int = 0
    refused: int = 0
    decision_resets: int = 0
    dropped: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {
            "windows": self.windows, "skipped_windows": self.skipped_windows,
            "gap_windows": self.gap_windows, "recognised": self.recognised,
            "decisions": self.decisions, "commands": self.commands, "refused": self.refused,
            "decision_resets": self.decision_resets,
            "dropped": dict(self.dropped),
        }


class Pipeline:
    """Acquisition -> recognition -> decision -> transmission, each on its own thread
    (``threads=4``, the default) or all four in turn on one (``threads=1``).

    ``source`` is where inputs come from (``edge.acquisition.RingWindows`` for EMG,
    ``LatestFrames`` for a camera); its ``reset_after_ns`` is the silence after which the
    decision layer starts afresh. Each stage blocks until it has work: the acquisition in
    the source's wait (woken by ``interrupt()`` on stop when the source has one, else it
    looks at the stop flag every ``poll_s``), the others on their input queue, which ``stop``
    closes. ``on_decision`` (optional) is called from the
    transmission thread after each ``sink.send``; ``on_refused(decision, error)`` when the sink
    refused a command. ``clock`` is injectable for tests (default ``time.monotonic_ns``).
    """

    def __init__(
        self,
        source: Acquisition,
        recogniser: Recogniser,
        decision: DecisionLayer,
        mapper: GestureMapper,
        sink: CommandSink,
        *,
        queue_depth: int = 4,
        threads: int = 4,
        join_timeout_s: float = 2.0,
        poll_s: float = 0.05,
        on_decision: Callable[[Decision], None] | None = None,
        on_refused: Callable[[Decision, SafetyError], None] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if threads not in (1, 4):
            raise ConfigError(f"pipeline threads must be 4 (a thread per stage) or 1 (every "
                              f"stage in turn on one thread), got {threads!r}")
        self.threads = threads
        self.source = source
        self.recogniser = recogniser
        self.decision = decision
        self.mapper = mapper
        self.sink = sink
        self.join_timeout_s = join_timeout_s
        self.poll_s = poll_s
        self.on_decision = on_decision
        self.on_refused = on_refused
        self.clock = clock
        self.queues: dict[str, DropOldestQueue[_Item | _End]] = {
            "recognition": DropOldestQueue(queue_depth),
            "decision": DropOldestQueue(queue_depth),
            "transmission": DropOldestQueue(queue_depth),
        }
        # A recogniser that counts inputs (the MHI's: a lost camera frame is time it must
        # decay for) takes each one's sensor index too.
        self._predict_indexed: Callable[[np.ndarray, int], np.ndarray] | None = getattr(
            recogniser, "predict_indexed", None)
        self.stats = PipelineStats()
        self.failure: BaseException | None = None
        self._last_sample_ns: int | None = None  # the decision stage's previous window
        self._acq_stop = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ---- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        """Start the stage threads (four, or one with ``threads=1``); returns at once."""
        if self._threads:
            raise RuntimeError("Pipeline.start called twice; make a new Pipeline")
        targets: tuple[tuple[str, Callable[[], None]], ...] = (
            ("acquisition", self._acquisition),
            ("recognition", self._recognition),
            ("decision", self._decision),
            ("transmission", self._transmission),
        ) if self.threads == 4 else (("stages", self._inline),)
        for name, target in targets:
            t = threading.Thread(target=self._guard, args=(target,), name=f"edge-{name}",
                                 daemon=True)
            self._threads.append(t)
            t.start()

    @property
    def running(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def stop(self, *, drain: bool = True) -> list[str]:
        """Stop all stages; returns the names of threads that did not end in time.

        With ``drain`` the windows already acquired pass through every stage first. Blocks at
        most about ``join_timeout_s`` per thread.
        """
        self._acq_stop.set()
        self._interrupt_source()
        alive: list[str] = []
        acq = self._threads[0] if self._threads else None
        if acq is not None:
            acq.join(self.join_timeout_s)
        if drain and acq is not None and not acq.is_alive():
            if self.threads == 4:
                self.queues["recognition"].put(_END)
        else:
            self._halt()
        for t in self._threads:
            t.join(self.join_timeout_s)
            if t.is_alive():
                alive.append(t.name)
        self._halt()
        self.stats.dropped = {k: q.dropped for k, q in self.queues.items()}
        return alive

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the pipeline failed or stopped, at most ``timeout_s``; True if it did."""
        return self._stop.wait(timeout_s)

    def _guard(self, target: Callable[[], None]) -> None:
        try:
            target()
        except BaseException as exc:  # recorded and re-raised by the owner (edge-run)
            if self.failure is None:
                self.failure = exc
            self._acq_stop.set()
            self._interrupt_source()
            self._halt()

    def _interrupt_source(self) -> None:
        interrupt = getattr(self.source, "interrupt", None)
        if interrupt is not None:
            interrupt()

    def _halt(self) -> None:
        """Every stage ends now: set the flag, then wake the stages blocked on a queue."""
        self._stop.set()
        for q in self.queues.values():
            q.close()

    # ---- stages -------------------------------------------------------------------------

    def _acquisition(self) -> None:
        out = self.queues["recognition"]
        for item in self._acquired():
            out.put(item)

    def _acquired(self) -> Iterator[_Item]:
        """Each window (or frame) the source gives, stamped, until stop."""
        src = self.source
        src.begin()  # start with the newest data, not a backlog
        # A source that can be interrupted waits for its data alone; stop() wakes it.
        timeout_s = None if hasattr(src, "interrupt") else self.poll_s
        while not self._acq_stop.is_set():
            got = src.next(timeout_s)
            self.stats.skipped_windows = src.skipped
            if got is None:
                continue
            stamps = {"sample": got.t_ns, "acquired": self.clock()}
            self.stats.gap_windows += got.gap
            self.stats.windows += 1
            yield _Item(got.first_index, got.data, stamps, got.gap)

    def _inline(self) -> None:
        """``threads=1``: each window passes recognition, decision and transmission on the
        acquisition's thread before the next is read (no hand-off, no queue to drop from)."""
        for item in self._acquired():
            self._recognise(item)
            self._decide(item)
            self._transmit(item)

    def _next(self, name: str) -> _Item | _End | None:
        # No timeout: a put or stop()'s close wakes it, nothing else.
        return self.queues[name].get(None)

    def _stage(self, name: str, work: Callable[[_Item], None], after: str | None) -> None:
        """One stage's thread: take from its queue, ``work`` on it, pass it on; the end
        marker goes on too, so a graceful stop drains the stages in order."""
        out = self.queues[after] if after is not None else None
        while not self._stop.is_set():
            item = self._next(name)
            if item is None:
                continue
            if not isinstance(item, _End):
                work(item)
            if out is not None:
                out.put(item)
            if isinstance(item, _End):
                return

    def _recognition(self) -> None:
        self._stage("recognition", self._recognise, "decision")

    def _decision(self) -> None:
        self._stage("decision", self._decide, "transmission")

    def _transmission(self) -> None:
        self._stage("transmission", self._transmit, None)

    def _recognise(self, item: _Item) -> None:
        if self._predict_indexed is not None:
            probs = self._predict_indexed(item.window, item.first_index)
        else:
            probs = self.recogniser.predict(item.window)
        item.probabilities = np.asarray(probs)
        item.stage_ns["recognised"] = self.clock()
        self.stats.recognised += 1

    def _decide(self, item: _Item) -> None:
        assert item.probabilities is not None
        t = item.stage_ns["sample"]
        last_t = self._last_sample_ns
        if last_t is not None and t - last_t > self.source.reset_after_ns:
            # The sensor stalled or reconnected: the votes, counter and hold describe
            # the arm before the silence, not now. Start afresh.
            self.decision.reset()
            self.stats.decision_resets += 1
        self._last_sample_ns = t
        verdict = self.decision.update(t, item.probabilities)
        command = (self.mapper.command(verdict.fire, t, repeat=verdict.reason == "repeat")
                   if verdict.fire else None)
        item.stage_ns["decided"] = self.clock()
        item.decision = Decision(t, verdict.label, verdict.confidence, command,
                                 item.stage_ns, verdict.reason, verdict.accepted,
                                 item.probabilities, item.first_index)

    def _transmit(self, item: _Item) -> None:
        dec = item.decision
        assert dec is not None
        try:
            self.sink.send(dec)
        except SafetyError as exc:
            self.stats.refused += 1
            if self.on_refused is not None:
                self.on_refused(dec, exc)
        else:
            self.stats.commands += dec.command is not None
        dec.stage_ns["sent"] = self.clock()
        self.stats.decisions += 1
        if self.on_decision is not None:
            self.on_decision(dec)


class NullSink:
    """A sink that drops every decision (``edge-run --no-robots``: they are only printed)."""

    def send(self, decision: Decision) -> None:
        return None


class RecordingSink:
    """A sink that keeps every decision it was sent (for tests and dry runs). Never blocks."""

    def __init__(self) -> None:
        self.decisions: list[Decision] = []
        self._lock = threading.Lock()

    def send(self, decision: Decision) -> None:
        with self._lock:
            self.decisions.append(decision)

    @property
    def commands(self) -> list[object]:
        with self._lock:
            return [d.command for d in self.decisions if d.command is not None]
