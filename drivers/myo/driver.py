"""``MyoDriver``: modes, subscriptions, arrival stamps, loss detection and reconnect.

The driver talks to one armband through a :class:`drivers.myo.transport.Transport` (bleak for
a real armband, bumble for the simulator) and writes what arrives into
:class:`edge.ringbuffer.SampleRing` s:

- EMG (raw/filtered): int16 x 8 at 200 Hz, two samples per notification on EMG0..3 in turn;
  smoothed: uint16 x 8 at 50 Hz from the FV characteristic;
- IMU: float32 x 10 (quaternion w, x, y, z; acceleration x, y, z in g; gyro x, y, z in deg/s).

Every sample is stamped with ``time.monotonic_ns()`` first thing in the notification callback:
the newer sample of a pair gets the arrival time and the older one 5 ms less (clamped so times
never run backwards when a burst of late notifications catches up), so no sample carries a
time later than its arrival. The armband numbers nothing, so lost notifications are
inferred (:class:`ArrivalTracker`) from the characteristic order EMG0->1->2->3 and from arrival
spacing, counted, and recorded in the ring with ``mark_gap`` where they are noticed: at once for
losses the order shows, up to 0.5 s later for those only the timing shows (a whole round of
EMG0..3, or any IMU/FV loss), since a loss must first be told apart from a late burst.

The asyncio core is :meth:`MyoDriver.run`; :meth:`MyoDriver.start`/:meth:`MyoDriver.stop`
run it in a thread for the synchronous runtime, on uvloop's event loop when uvloop is installed
(the ``ble`` extra has it; asyncio's own loop otherwise). At 100 notifications a second the
loop's own work per wake-up is most of this thread: uvloop's, in C, cost about 0.5 points of a
core less than asyncio's here (profiles/reports/dev-2core-cpu.md).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import numpy as np

from drivers.myo import protocol as p
from drivers.myo.transport import Transport
from edge.errors import ConfigError, DeviceError, DeviceTimeoutError, ProtocolError
from edge.ringbuffer import SampleRing
from edge.sensor import Sensor, SensorState

logger = logging.getLogger(__name__)

State = SensorState  # the driver's states are the shared sensor states
_P = TypeVar("_P")  # what a payload parser returns
_R = TypeVar("_R")

_MS = 1_000_000
EMG_PERIOD_NS = 10 * _MS  # one EMG notification every 10 ms (all four characteristics)
FV_PERIOD_NS = 20 * _MS
IMU_PERIOD_NS = 20 * _MS
SAMPLE_NS = 5 * _MS  # 200 Hz
# One connection attempt may take the connect timeout (scan plus link) and then discovery,
# reads and subscriptions, each an ATT round trip of milliseconds; more than this is a hang.
SETUP_MARGIN_S = 15.0
# The stall watchdog: how often it looks while a link is being set up, and its shortest sleep
# (a stall is reported this much after the silence exceeds stall_timeout_s, at most). Once
# data streams it sleeps until the silence could first exceed the limit: a poll every 50 ms
# cost 0.4 % of a core on the idle loop (20 asyncio wake-ups a second).
WATCHDOG_POLL_S = 0.05
WATCHDOG_MIN_S = 0.005
# Closing the transport when run() ends: a healthy link closes in ~100 ms and a dead one is
# abandoned by the backend within 2 s; stop() (5 s by default) must not wait for more.
CLOSE_TIMEOUT_S = 3.0


class ArrivalTracker:
    """Infers how many notifications of one stream were lost before each arrival.

    The stream sends notification ``i`` at ``t0 + i * period`` on ``n_chars`` characteristics
    in turn. Order alone gives the losses modulo ``n_chars`` at once; whole rounds of
    ``n_chars`` lost notifications (every loss, for a one-characteristic stream such as the
    IMU) show only in the timing. Timing alone cannot tell "a round lost" from "a round late":
    a late notification is followed by a burst that catches up, a lost round never is. So the
    tracker counts k rounds lost only once the stream has stayed at least k rounds behind its
    slots without a break for ``confirm_ns`` (0.5 s); a stream that catches up before that was
    late, not lossy. Slots are measured against the earliest recent arrival offset (a sliding
    minimum over ``window_ns``, which follows a slow drift of the armband's clock), so an
    arrival is never early for its slot: k lost rounds make it k rounds late plus its own
    jitter, and it counts as k rounds behind from ``k - 1/4`` rounds late (not from
    ``k - 1/2``: a late host is then taken for loss only from 3/4 of a round on). A loss only
    the timing shows is therefore reported ``confirm_ns`` after it happened, and a host that
    falls behind by 3/4 of a round or more for longer than that is indistinguishable from
    loss.

    Not thread-safe: called from the notification callback (and the watchdog) only.
    """

    def __init__(self, period_ns: int, n_chars: int, window_ns: int = 10_000_000_000,
                 confirm_ns: int = 500_000_000) -> None:
        if period_ns <= 0 or n_chars < 1:
            raise ConfigError(f"tracker needs period > 0 and n_chars >= 1, got {period_ns}, "
                              f"{n_chars}")
        self.period = period_ns
        self.n = n_chars
        # Long enough that a run of open suspicions (at a few % loss they overlap) never
        # outlasts it, short enough that a 200 ppm clock drift moves the slots by only 2 ms.
        self.window = max(1, window_ns // period_ns)
        self.confirm_ns = confirm_ns
        self.reset()

    def reset(self) -> None:
        """Forget the stream (a new link starts a new stream)."""
        self._last_char: int | None = None
        self._index = 0
        self._last_t = 0
        # sliding minimum of arrival offsets: [index, t - index*period, t], min first
        self._offsets: deque[list[int]] = deque()
        # one entry per round the stream is behind: [since when, arrivals at normal spacing]
        self._behind: list[list[int]] = []

    def _push(self, index: int, t: int) -> None:
        off = t - index * self.period
        while self._offsets and self._offsets[-1][1] >= off:
            self._offsets.pop()
        self._offsets.append([index, off, t])
        while self._offsets[0][0] <= index - self.window:
            self._offsets.popleft()

    def _rounds_behind(self, t_ns: int) -> int:
        round_ns = self.n * self.period
        lateness = t_ns - (self._offsets[0][1] + self._index * self.period)
        return max(0, (lateness + round_ns // 4) // round_ns)

    def _take(self, rounds: int) -> int:
        """Count the first ``rounds`` open rounds as lost."""
        # Offsets recorded while a round was open were computed with an index short of it;
        # now that it is known lost, correct them, or once the window slides past the older
        # (right) ones such a too-late offset becomes the minimum and the stream looks ahead
        # of its slots by a round, hiding a loss still open.
        opened = [level[0] for level in self._behind[:rounds]]
        step = self.n * self.period
        for entry in self._offsets:
            k = sum(1 for since in opened if since <= entry[2])
            if k:
                entry[0] += k * self.n
                entry[1] -= k * step
        kept: deque[list[int]] = deque()
        for entry in reversed(self._offsets):  # keep it a sliding minimum: min first
            if not kept or entry[1] < kept[0][1]:
                kept.appendleft(entry)
        self._offsets = kept
        del self._behind[:rounds]
        self._index += rounds * self.n
        return rounds * self.n

    def flush(self) -> int:
        """The stream went silent or its link closed: settle what is still open. Returns the
        notifications lost.

        A round still behind counts as lost only if a normally spaced arrival (at least half
        a period after the one before) followed the arrival that showed it; a stream that ends
        inside a late burst was late, not lossy. So a loss that only the timing shows (any
        loss of a one-characteristic stream, a whole round of EMG0..3) is counted once two
        arrivals followed it: the very last arrival of a stream, late or after a loss, cannot
        be told from the host falling behind (a 100 ms scheduling stall on a loaded machine
        makes the last arrivals late by five IMU periods).
        """
        settled = 0
        while settled < len(self._behind) and self._behind[settled][1] >= 1:
            settled += 1
        lost = self._take(settled) if settled else 0
        self._behind.clear()
        return lost

    MIN_NORMAL = 3  # normally spaced arrivals a round must stay behind through to be lost

    def arrive(self, char: int, t_ns: int) -> int:
        """Account for a notification on characteristic ``char`` (0..n-1) at ``t_ns``.

        Returns the number of notifications newly known lost (usually 0).
        """
        if self._last_char is None:
            self._last_char, self._index, self._last_t = char, 0, t_ns
            self._push(0, t_ns)
            return 0
        lost = (char - self._last_char - 1) % self.n
        self._index += 1 + lost
        behind = self._rounds_behind(t_ns)
        del self._behind[behind:]  # caught up from the levels above: those were delays
        if t_ns - self._last_t >= self.period // 2:  # not part of a catch-up burst
            for level in self._behind:
                level[1] += 1
        while len(self._behind) < behind:
            self._behind.append([t_ns, 0])
        confirmed = 0
        while (confirmed < len(self._behind)
               and t_ns - self._behind[confirmed][0] >= self.confirm_ns
               and self._behind[confirmed][1] >= self.MIN_NORMAL):
            confirmed += 1
        if confirmed:
            lost += self._take(confirmed)
        self._last_char, self._last_t = char, t_ns
        self._push(self._index, t_ns)
        return lost


def run_loop(coro: Coroutine[Any, Any, _R]) -> _R:
    """Run ``coro`` to its end on a new event loop in this thread: uvloop's when installed,
    else asyncio's (``asyncio.run``)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


class MyoDriver(Sensor):
    """One armband, streaming into rings, reconnecting by itself (sensor kind ``myo``).

    ``emg_mode`` is ``"raw"``, ``"filtered"``, ``"smoothed"`` or ``"none"``. Rings are created
    when not given (``ring_seconds`` of data). ``stall_timeout_s`` without data turns
    ``streaming`` into ``stalled``; after ``stall_reconnect_s`` stalled (None: never) the
    driver drops the link and reconnects. Reconnect attempts back off from
    ``backoff_initial_s`` doubling up to ``backoff_max_s``.
    """

    kind = "myo"

    def __init__(
        self,
        transport: Transport,
        *,
        emg_mode: str = "raw",
        imu: bool = True,
        never_sleep: bool = True,
        reconnect: bool = True,
        emg_ring: SampleRing | None = None,
        imu_ring: SampleRing | None = None,
        classifier: bool = False,
        ring_seconds: float = 120.0,
        connect_timeout_s: float = 10.0,
        stall_timeout_s: float = 0.5,
        stall_reconnect_s: float | None = 5.0,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
    ) -> None:
        super().__init__()
        try:
            self.emg_mode = p.EmgMode.from_name(emg_mode)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.transport = transport
        self.imu = imu
        self.never_sleep = never_sleep
        self.reconnect = reconnect
        self.classifier = classifier
        self.connect_timeout_s = connect_timeout_s
        self.stall_timeout_s = stall_timeout_s
        self.stall_reconnect_s = stall_reconnect_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        smoothed = self.emg_mode == p.EmgMode.SMOOTHED
        self.rate_hz = p.FV_RATE_HZ if smoothed else p.EMG_RATE_HZ
        if emg_ring is None:
            emg_ring = SampleRing(int(ring_seconds * self.rate_hz), p.EMG_CHANNELS,
                                  np.uint16 if smoothed else np.int16)
        want = np.dtype(np.uint16 if smoothed else np.int16)
        if emg_ring.channels != p.EMG_CHANNELS or emg_ring.dtype != want:
            raise ConfigError(f"EMG ring must be {want} x 8 in {self.emg_mode.name.lower()} mode,"
                              f" got {emg_ring.dtype} x {emg_ring.channels}")
        self.emg_ring = emg_ring
        if imu_ring is None:
            imu_ring = SampleRing(int(ring_seconds * p.IMU_RATE_HZ), 10, np.float32)
        self.imu_ring = imu_ring

        self._emg_tracker = ArrivalTracker(FV_PERIOD_NS if smoothed else EMG_PERIOD_NS,
                                           1 if smoothed else 4)
        self._imu_tracker = ArrivalTracker(IMU_PERIOD_NS, 1)
        # preallocated rows the callbacks fill (the ring copies them): no array per notification
        self._pair = np.zeros((2, p.EMG_CHANNELS), np.int16)
        self._pair_t = np.zeros(2, np.int64)
        self._fv = np.zeros((1, p.EMG_CHANNELS), np.uint16)
        self._imu_row = np.zeros((1, 10), np.float32)
        self._counters: dict[str, int] = dict.fromkeys((
            "notifications", "samples", "imu_samples", "lost_notifications",
            "lost_emg_notifications", "lost_imu_notifications", "malformed", "reconnects",
            "stalls", "disconnect_gap_samples", "connect_failures"), 0)
        self.battery: int | None = None
        self.firmware: p.FirmwareVersion | None = None
        self.last_classifier_event: p.ClassifierEvent | None = None
        self.last_error: str | None = None
        self._configured = False
        self._last_arrival_ns = 0
        self._configured_ns = 0
        self._last_emg_ns: int | None = None
        self._resumed = False
        self._sessions = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self.event_loop: str | None = None  # whose loop run() is on: "uvloop" or "asyncio"
        self._stop: asyncio.Event | None = None
        self._link_down: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._thread_error: BaseException | None = None
        self._ever_streamed = threading.Event()
        transport.add_disconnect_callback(self._on_link_down)

    # ------------------------------------------------------------------ state

    def _set_state(self, new: State | str) -> None:
        new = SensorState(new)
        old = self._state
        if new == old:
            return
        with self._state_cond:
            self._state = new
            self._state_cond.notify_all()
        if new == "streaming":
            self._ever_streamed.set()
        elif new == "stalled":
            self._counters["stalls"] += 1
        logger.info("armband %s: %s -> %s", self.transport.address, old, new)
        for cb in list(self._listeners):
            try:
                cb(old, new)
            except Exception:  # a listener's bug must not stop the stream; it is logged
                logger.exception("state listener %r failed on %s -> %s", cb, old, new)

    def stats(self) -> dict[str, Any]:
        """Counters and link facts; safe to call from any thread."""
        out: dict[str, Any] = dict(self._counters)
        out.update(
            state=self._state,
            battery=self.battery,
            firmware=str(self.firmware) if self.firmware else None,
            address=self.transport.address,
            emg_mode=self.emg_mode.name.lower(),
            rate_hz=self.rate_hz,
            gaps=len(self.emg_ring.gaps()),
            last_error=self.last_error,
            event_loop=self.event_loop,
        )
        short = getattr(self.transport, "short_path_notifications", None)
        if short is not None:  # the transports that have a short path say how much took it
            out["short_path_notifications"] = short
        return out

    # ------------------------------------------------------------------ callbacks
    # These run on the event loop for every notification: stamp first, never raise.

    def _arrived(self, t: int) -> None:
        self._last_arrival_ns = t
        self._counters["notifications"] += 1
        if self._configured and self._state != "streaming":
            self._set_state("streaming")

    def _resume_gap(self, t: int, newest_offset_ns: int) -> None:
        """After a reconnect, mark the samples missed while the link was down."""
        self._resumed = False
        if self._last_emg_ns is None:
            return
        missed = round((t - newest_offset_ns - self._last_emg_ns) / (1e9 / self.rate_hz)) - 1
        if missed > 0:
            self.emg_ring.mark_gap(missed, t)
            self._counters["disconnect_gap_samples"] += missed

    def _lost_emg(self, lost: int, t: int) -> None:
        if lost:
            self.emg_ring.mark_gap(lost * (1 if self.emg_mode == p.EmgMode.SMOOTHED else 2), t)
            self._counters["lost_emg_notifications"] += lost
            self._counters["lost_notifications"] += lost

    def _lost_imu(self, lost: int, t: int) -> None:
        if lost:
            self.imu_ring.mark_gap(lost, t)
            self._counters["lost_imu_notifications"] += lost
            self._counters["lost_notifications"] += lost

    def _settle_trackers(self) -> None:
        """The stream went silent or the link dropped: settle open loss suspicions."""
        t = time.monotonic_ns()
        self._lost_emg(self._emg_tracker.flush(), t)
        self._lost_imu(self._imu_tracker.flush(), t)

    def _on_emg(self, char: int, data: bytes) -> None:
        t = time.monotonic_ns()
        self._arrived(t)
        if self._resumed:
            self._resume_gap(t, SAMPLE_NS)
        self._lost_emg(self._emg_tracker.arrive(char, t), t)
        try:
            p.parse_emg_into(data, self._pair)
        except ProtocolError as exc:  # its two samples are missing from the stream
            self._malformed(exc, "EMG notification", self.emg_ring, 2, t)
            return
        # older sample 5 ms before the newer, but never before the previous sample: in a
        # catch-up burst pairs arrive closer than 10 ms and times must not run backwards
        self._pair_t[0] = max(t - SAMPLE_NS, self._last_emg_ns or 0)
        self._pair_t[1] = t
        self.emg_ring.write(self._pair, self._pair_t)
        self._last_emg_ns = t
        self._counters["samples"] += 2

    def _on_fv(self, data: bytes) -> None:
        t = time.monotonic_ns()
        self._arrived(t)
        if self._resumed:
            self._resume_gap(t, 0)
        self._lost_emg(self._emg_tracker.arrive(0, t), t)
        fv = self._parsed(p.parse_smoothed, data, "FV notification", self.emg_ring, 1, t)
        if fv is None:
            return
        self._fv[0] = fv.values
        self.emg_ring.write(self._fv, t)
        self._last_emg_ns = t
        self._counters["samples"] += 1

    def _on_imu(self, data: bytes) -> None:
        t = time.monotonic_ns()
        self._arrived(t)
        self._lost_imu(self._imu_tracker.arrive(0, t), t)
        try:
            p.parse_imu_into(data, self._imu_row)
        except ProtocolError as exc:
            self._malformed(exc, "IMU notification", self.imu_ring, 1, t)
            return
        self.imu_ring.write(self._imu_row, t)
        self._counters["imu_samples"] += 1

    def _on_battery(self, data: bytes) -> None:
        battery = self._parsed(p.parse_battery, data, "battery notification")
        if battery is not None:
            self.battery = battery.percent

    def _on_classifier(self, data: bytes) -> None:
        event = self._parsed(p.parse_classifier_event, data, "classifier event")
        if event is not None:
            self.last_classifier_event = event

    def _parsed(self, parse: Callable[[bytes], _P], data: bytes, what: str,
                ring: SampleRing | None = None, lost: int = 0, t_ns: int = 0) -> _P | None:
        """``parse(data)``, or None for a malformed payload: counted, logged, and, for a
        stream, its ``lost`` samples marked as a gap in ``ring``."""
        try:
            return parse(data)
        except ProtocolError as exc:
            self._malformed(exc, what, ring, lost, t_ns)
            return None

    def _malformed(self, exc: ProtocolError, what: str, ring: SampleRing | None = None,
                   lost: int = 0, t_ns: int = 0) -> None:
        """Count and log a malformed payload; for a stream, mark its ``lost`` samples."""
        self._counters["malformed"] += 1
        if ring is not None:
            ring.mark_gap(lost, t_ns)
        logger.debug("skipped malformed %s: %s", what, exc)

    def _on_link_down(self) -> None:
        # Settle open loss suspicions: they lie before the link's last arrival, so they are
        # not part of the outage (which the first sample after reconnecting marks).
        self._settle_trackers()
        self._configured = False
        self._configured_ns = 0
        if self._link_down is not None:
            self._link_down.set()

    # ------------------------------------------------------------------ session

    async def _setup(self) -> None:
        """Connect, read facts, subscribe, set modes. Bounded by the transport's timeouts."""
        assert self._link_down is not None
        self._link_down.clear()
        self._configured_ns = 0
        started = time.monotonic()
        await self.transport.connect(self.connect_timeout_s)
        logger.debug("setup: connected in %.3f s", time.monotonic() - started)
        self.firmware = p.parse_firmware_version(await self.transport.read(p.FIRMWARE_VERSION))
        self.battery = p.parse_battery(await self.transport.read(p.BATTERY_LEVEL)).percent
        logger.debug("setup: facts read at %.3f s", time.monotonic() - started)
        self._emg_tracker.reset()
        self._imu_tracker.reset()
        # data of a new link after an earlier one: the first sample marks the outage's gap
        self._resumed = self._sessions > 0
        self._sessions += 1
        await self.transport.subscribe(p.BATTERY_LEVEL, self._on_battery)
        # subscribe before set_mode so the first notification of the stream is not missed
        if self.emg_mode == p.EmgMode.SMOOTHED:
            await self.transport.subscribe(p.EMG_FV, self._on_fv)
        elif self.emg_mode != p.EmgMode.NONE:
            for i, uuid in enumerate(p.EMG_DATA):
                await self.transport.subscribe(uuid, lambda d, i=i: self._on_emg(i, d))
        if self.imu:
            await self.transport.subscribe(p.IMU_DATA, self._on_imu)
        if self.classifier:
            await self.transport.subscribe(p.CLASSIFIER_EVENT, self._on_classifier)
        logger.debug("setup: subscribed at %.3f s", time.monotonic() - started)
        await self.transport.write(p.COMMAND, p.encode_set_sleep_mode(
            p.SleepMode.NEVER_SLEEP if self.never_sleep else p.SleepMode.NORMAL))
        self._configured = True
        await self.transport.write(p.COMMAND, p.encode_set_mode(
            self.emg_mode, p.ImuMode.DATA if self.imu else p.ImuMode.NONE,
            p.ClassifierMode.ENABLED if self.classifier else p.ClassifierMode.DISABLED))
        self._configured_ns = time.monotonic_ns()
        logger.debug("setup: modes set at %.3f s", time.monotonic() - started)

    def _watchdog_delay_s(self) -> float:
        """How long the watchdog may sleep: until the silence could first exceed the limit
        that applies now, so a streaming link wakes it about once per ``stall_timeout_s``,
        not every ``WATCHDOG_POLL_S``. At most ``stall_timeout_s`` (a link that resumes is
        watched again within that), at least ``WATCHDOG_MIN_S``."""
        if not self._configured or self._configured_ns == 0:
            return WATCHDOG_POLL_S  # connecting: nothing to time yet
        if self._state == "stalled":
            if self.stall_reconnect_s is None:
                return self.stall_timeout_s
            limit_s = self.stall_reconnect_s
        else:
            limit_s = self.stall_timeout_s
        since = max(self._last_arrival_ns, self._configured_ns)
        due_s = limit_s - (time.monotonic_ns() - since) / 1e9 + WATCHDOG_MIN_S
        return min(max(due_s, WATCHDOG_MIN_S), self.stall_timeout_s)

    async def _watchdog(self) -> None:
        """Turn silence into ``stalled``, and long silence into a reconnect."""
        while True:
            await asyncio.sleep(self._watchdog_delay_s())
            if not self._configured or self._configured_ns == 0:
                continue
            # silence since the last data, or since the modes were set if none came yet
            since = max(self._last_arrival_ns, self._configured_ns)
            silent_s = (time.monotonic_ns() - since) / 1e9
            if self._state in ("streaming", "connecting") and silent_s > self.stall_timeout_s:
                self._settle_trackers()
                self._set_state("stalled")
            elif (self._state == "stalled" and self.stall_reconnect_s is not None
                  and silent_s > self.stall_reconnect_s):
                logger.warning("armband %s silent for %.1f s; reconnecting",
                               self.transport.address, silent_s)
                self._configured = False
                await self.transport.disconnect()

    async def _sleep_or_stop(self, seconds: float) -> None:
        assert self._stop is not None
        try:
            await asyncio.wait_for(self._stop.wait(), seconds)
        except asyncio.TimeoutError:
            pass  # the usual case: the backoff passed without a stop request

    async def _unless_stopped(self, coro: Coroutine[Any, Any, None], timeout_s: float) -> bool:
        """Await ``coro`` (at most ``timeout_s``, then ``asyncio.TimeoutError``) unless a stop
        is requested first, which cancels it: returns False then, True when it finished."""
        assert self._stop is not None
        task = asyncio.ensure_future(asyncio.wait_for(coro, timeout_s))
        stop_wait = asyncio.ensure_future(self._stop.wait())
        try:
            await asyncio.wait({task, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop_wait.cancel()
        if task.done():
            task.result()  # raises what the attempt raised
            return True
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception) as exc:  # it was cancelled; only logged
            logger.debug("cancelled on stop: %s: %s", type(exc).__name__, exc)
        return False

    async def run(self) -> None:
        """Stream until :meth:`request_stop`; reconnect with backoff when the link drops.

        Raises the connection error only when ``reconnect`` is False.
        """
        self._loop = asyncio.get_running_loop()
        self.event_loop = type(self._loop).__module__.split(".")[0]  # "uvloop" or "asyncio"
        self._stop = asyncio.Event()
        self._link_down = asyncio.Event()
        watchdog = asyncio.create_task(self._watchdog())
        backoff = self.backoff_initial_s
        first = True
        try:
            while not self._stop.is_set():
                self._set_state("connecting")
                try:
                    if not await self._unless_stopped(self._setup(), self.connect_timeout_s
                                                      + SETUP_MARGIN_S):
                        break  # stop() asked during the attempt: it was cancelled
                except Exception as exc:  # any failure of one attempt: record it and retry
                    self._configured = False
                    self._counters["connect_failures"] += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    logger.warning("armband connection attempt failed: %s", self.last_error)
                    if self.transport.is_connected:
                        await self._unless_stopped(self.transport.disconnect(), CLOSE_TIMEOUT_S)
                    self._set_state("disconnected")
                    if not self.reconnect:
                        raise
                    await self._sleep_or_stop(backoff)
                    backoff = min(backoff * 2, self.backoff_max_s)
                    continue
                if not first:
                    self._counters["reconnects"] += 1
                first = False
                backoff = self.backoff_initial_s
                stop_wait = asyncio.create_task(self._stop.wait())
                down_wait = asyncio.create_task(self._link_down.wait())
                await asyncio.wait({stop_wait, down_wait}, return_when=asyncio.FIRST_COMPLETED)
                stop_wait.cancel()
                down_wait.cancel()
                self._configured = False
                if self._stop.is_set():
                    break
                self._set_state("disconnected")
                if not self.reconnect:
                    break
                await self._sleep_or_stop(backoff)
        finally:
            watchdog.cancel()
            self._configured = False
            self._settle_trackers()  # the stream ends here, whether the transport reports it
            try:
                await asyncio.wait_for(self.transport.close(), CLOSE_TIMEOUT_S)
            except Exception as exc:  # a transport that cannot close is abandoned, not waited on
                logger.warning("closing the armband transport failed: %s: %s",
                               type(exc).__name__, exc)
            finally:
                self._set_state("disconnected")

    def request_stop(self) -> None:
        """Ask :meth:`run` to finish; safe from any thread. Does not block."""
        loop, stop = self._loop, self._stop
        if loop is None or stop is None or loop.is_closed():
            return  # never started, or run() has already ended: nothing to stop
        try:
            loop.call_soon_threadsafe(stop.set)
        except RuntimeError:
            # The loop closed between the check and the call: run() has ended, as asked.
            pass

    def send_command(self, command: bytes, timeout_s: float = 2.0) -> None:
        """Write a command (see ``protocol.encode_*``, e.g. ``encode_vibrate(1)``) from any
        thread. Blocks until the armband acknowledged it, at most ``timeout_s``."""
        loop = self._loop
        if loop is None or not self._configured:
            raise DeviceError(f"armband is {self._state}; send commands while it streams")
        future = asyncio.run_coroutine_threadsafe(
            self.transport.write(p.COMMAND, command), loop)
        try:
            future.result(timeout_s)
        # Before Python 3.11 concurrent.futures.TimeoutError is its own class, not the
        # builtin TimeoutError (Jetson's Ubuntu 22.04 ships 3.10): catch both.
        except (concurrent.futures.TimeoutError, TimeoutError):
            future.cancel()
            raise DeviceTimeoutError(
                f"armband did not acknowledge command {command.hex()} within {timeout_s:g} s"
            ) from None

    def vibrate(self, kind: p.VibrationType | int = p.VibrationType.SHORT) -> None:
        """Buzz the armband (haptic feedback). Blocks for one acknowledged write."""
        self.send_command(p.encode_vibrate(kind))

    # ------------------------------------------------------------------ thread facade

    def start(self, timeout_s: float = 20.0) -> None:
        """Run the driver's event loop in a thread; return once data streams.

        Blocks up to ``timeout_s``; on timeout stops the thread and raises
        ``DeviceTimeoutError`` with the last connection error.
        """
        if self._thread is not None and self._thread.is_alive():
            raise DeviceError("MyoDriver.start() called twice; call stop() first")
        self._ever_streamed.clear()
        self._thread_error = None
        self._thread = threading.Thread(target=self._thread_main, name="myo-driver", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._ever_streamed.wait(0.05):
            if not self._thread.is_alive() or time.monotonic() > deadline:
                error = self._thread_error or self.last_error
                self.stop()
                if isinstance(error, BaseException):
                    raise DeviceError(f"armband driver failed: {error}") from error
                raise DeviceTimeoutError(
                    f"armband via {type(self.transport).__name__} not streaming after "
                    f"{timeout_s:g} s (last error: {error or 'none'}); is it awake and in range?"
                )

    def _thread_main(self) -> None:
        try:
            run_loop(self.run())
        except BaseException as exc:  # handed to start()/stop() callers via _thread_error
            self._thread_error = exc
            logger.error("armband driver ended: %s", exc)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop streaming and disconnect. Blocks up to ``timeout_s`` for the thread to end."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("armband driver thread did not end within %.1f s", timeout_s)
            self._thread = None

    def __enter__(self) -> MyoDriver:
        self.start()
        return self
