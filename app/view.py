"""``edge-run --view [PORT]``: the live view in Rerun's web viewer (issue 15, part 1).

The runtime serves Rerun's web viewer (bundled in the ``rerun-sdk`` wheel, the ``view`` extra)
over HTTP on PORT and the recording over gRPC on a free port, from this process; a browser on
the same network opens ``http://DEVICE:PORT/?url=rerun%2Bhttp://DEVICE:GRPC/proxy`` and needs
nothing installed. What it shows:

- ``emg``: the EMG channels as time series (every sample the ring holds, on the arrival
  stamps), the last ``HISTORY_S`` seconds; ``emg_window``: the window the newest decision was
  made on (the ``window`` samples up to its newest sample's stamp, which is the decision's
  time), one trace per channel, logged once per flush (a live view's "current window", and
  the window under the time cursor when scrubbing back);
- ``camera``: the camera frame, downscaled and rate-limited, with the hand's landmarks;
  ``mhi``: the motion-history image of an MHI recogniser, rate-limited alike;
- ``recognition/probabilities``: the class probabilities of every decision;
- ``decisions``: a line per decision that commands, is refused or changes the gesture;
- ``latency``: the time between the pipeline's stages of every decision, in ms;
- ``robots``: the UR3's joint positions as the ROS node takes them on demand (no callback per
  message is added) and the gripper's last goal and result.

It costs the pipeline one non-blocking queue put per decision: ``ViewSink`` sits beside the
ROS sink (it wraps it), and everything else happens on the view's own thread (``edge-view``),
which batches what came in the last ``FLUSH_S`` into one columnar send per entity. The queue is
bounded and drops the oldest decision when the view falls behind (``stats.dropped``).
Rerun's own threads (the batcher, the gRPC and HTTP servers) run beside it.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge.commands import UR3_JOINTS
from edge.decision import Decision
from edge.errors import ConfigError, DataOverwrittenError, SafetyError
from edge.frames import LatestFrame
from edge.pipeline import STAGES, DropOldestQueue
from edge.ringbuffer import SampleRing

#: The web viewer's HTTP port when ``--view`` names none (Rerun's own default).
DEFAULT_PORT = 9090
# Decisions waiting for the view thread: 64 is 1.6 s at 40 decisions a second. A view that falls
# further behind drops the oldest (counted): the pipeline must never wait for a viewer.
QUEUE_DEPTH = 64
# One columnar send per entity per 100 ms, not one log call per decision or sample: the SDK's
# per-call cost in Python is what the view would otherwise spend most of its CPU on.
FLUSH_S = 0.1
# Camera and MHI images at most 5 a second, at most 320 px wide: 1.2 MB/s of raw RGB into the
# gRPC buffer, where a 640x480 frame at 30 Hz would be 27 MB/s. Raw, not JPEG: Rerun's web
# viewer left JPEG images (EncodedImage) undecoded in headless chromium here.
FRAME_HZ = 5.0
FRAME_WIDTH = 320
# Joint states taken from the node at most 10 times a second (each take is 0.1-0.3 ms).
JOINTS_HZ = 10.0
# At most 2 s of EMG per flush: after a stall of the view thread, older samples are skipped
# (counted) rather than sent in one burst.
EMG_BACKLOG_S = 2.0
# The gRPC server keeps the recording so that a viewer that connects late sees it all; on a Pi
# with 2-4 GB this bounds its memory (Rerun drops the oldest data beyond it).
SERVER_MEMORY_LIMIT = "64MiB"
# The time-series views show this much history.
HISTORY_S = 10.0
# How often the view counts the viewers connected to its gRPC port (/proc/net/tcp).
VIEWERS_EVERY_S = 1.0
# Raw Myo EMG is int8 (-128..127): traces 128 apart overlap only near full scale.
EMG_TRACE_SPACING = 128.0
TIMELINE = "time"  # seconds since edge-run started (time.monotonic_ns)
# The 21 hand landmarks (MediaPipe's order) drawn as the wrist-to-tip chains of the five
# fingers and the palm's outline.
HAND_CHAINS = ((0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16),
               (0, 17, 18, 19, 20), (5, 9, 13, 17))
LATENCIES = (*(f"{a}->{b}" for a, b in zip(STAGES, STAGES[1:], strict=False)), "total")


class ViewLogger(Protocol):
    """Where the view's data goes: Rerun (``RerunLogger``), or a recording fake in tests.

    Every method is called from the view thread only and should return within milliseconds.
    ``t_s`` are seconds on the view's timeline.
    """

    def series(self, path: str, t_s: np.ndarray, values: np.ndarray) -> None:
        """Scalars ``values`` (n, k) at times ``t_s`` (n,): k series of one entity."""
        ...

    def window(self, path: str, t_s: float, data: np.ndarray, rate_hz: float) -> None:
        """One model window ``data`` (W, C) at time ``t_s``, drawn as C traces."""
        ...

    def text(self, path: str, t_s: float, text: str, level: str) -> None: ...

    def image(self, path: str, t_s: float, image: np.ndarray) -> None:
        """An RGB (h, w, 3) or grey (h, w) uint8 image."""
        ...

    def hand(self, path: str, t_s: float, points: np.ndarray | None) -> None:
        """The 21 landmarks (21, 2) in the logged image's pixels; None clears them."""
        ...

    def flush(self) -> None: ...


@dataclasses.dataclass
class ViewSources:
    """What the view thread reads besides the decisions (all optional, all read-only).

    ``ring`` the EMG sample ring (``channels`` names its columns), ``frames`` a camera's
    latest-frame slot, ``recogniser`` the runtime's recogniser (a hand recogniser's
    ``last_hand`` and an MHI recogniser's ``history.image`` are shown), ``joints`` and
    ``gripper`` the ROS node's on-demand readers (``EdgeRosNode.joint_positions``,
    ``gripper_status``), ``joint_names`` the arm's joints.
    """

    labels: tuple[str, ...]
    window: int = 0
    rate_hz: float = 0.0
    ring: SampleRing | None = None
    channels: tuple[str, ...] = ()
    frames: LatestFrame | None = None
    recogniser: Any = None
    joints: Callable[[], Sequence[float] | None] | None = None
    gripper: Callable[[], dict[str, Any]] | None = None
    joint_names: tuple[str, ...] = ()


@dataclasses.dataclass
class ViewStats:
    """The view's counters (written by the view thread; read at any time)."""

    offered: int = 0
    logged: int = 0
    dropped: int = 0
    emg_samples: int = 0
    emg_skipped: int = 0
    images: int = 0
    joint_reads: int = 0
    viewers: int = 0
    viewers_max: int = 0
    errors: int = 0
    first_error: str = ""


class LiveView:
    """The view thread: takes decisions from a bounded queue and logs them with their context.

    ``offer`` never blocks. ``start`` returns at once; ``stop(timeout_s)`` logs what is queued
    and joins the thread, at most ``timeout_s``. ``clock`` and ``viewers`` are injectable for
    tests (``viewers()`` returns how many viewers are connected, or None if unknown).
    """

    def __init__(self, logger: ViewLogger, sources: ViewSources, t0_ns: int, *,
                 queue_depth: int = QUEUE_DEPTH, flush_s: float = FLUSH_S,
                 frame_hz: float = FRAME_HZ, joints_hz: float = JOINTS_HZ,
                 clock: Callable[[], int] = time.monotonic_ns,
                 viewers: Callable[[], int | None] | None = None,
                 on_viewers: Callable[[int], None] | None = None) -> None:
        self.logger = logger
        self.sources = sources
        self.t0_ns = t0_ns
        self.flush_s = flush_s
        self.frame_period_ns = int(1e9 / frame_hz)
        self.joints_period_ns = int(1e9 / joints_hz)
        self.clock = clock
        self.viewers = viewers
        self.on_viewers = on_viewers
        self.queue: DropOldestQueue[tuple[Decision, str | None]] = DropOldestQueue(queue_depth)
        self.stats = ViewStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        ring = sources.ring
        self._emg_next = ring.head if ring is not None else 0
        # The newest EMG samples read (a window and the backlog), for the decisions' windows.
        self._tail = (np.zeros((0, ring.channels) if ring is not None else (0, 0)),
                      np.zeros(0, np.int64))
        self._last_frame_ns: int | None = None
        self._last_joints_ns: int | None = None
        self._last_viewers_ns: int | None = None
        self._last_gesture: str | None = None
        self._last_gripper: dict[str, Any] = {}

    # ---- the pipeline's side ---------------------------------------------------------------

    def offer(self, decision: Decision, refused: str | None = None) -> None:
        """Queue one decision for the view (``refused``: why the sink refused its command).
        Never blocks; the oldest waiting decision is dropped when the queue is full."""
        self.stats.offered += 1
        if not self.queue.put((decision, refused)):
            self.stats.dropped = self.queue.dropped

    # ---- life cycle --------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("LiveView.start called twice; make a new LiveView")
        self._thread = threading.Thread(target=self._run, name="edge-view", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Log what is still queued and end the thread; False if it did not end in time."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def describe(self) -> str:
        s = self.stats
        text = (f"{s.logged} decisions logged, {s.dropped} dropped, {s.emg_samples} EMG samples"
                f" ({s.emg_skipped} skipped), {s.images} images, {s.joint_reads} joint reads,"
                f" viewers connected now {s.viewers}, most at once {s.viewers_max}")
        if s.errors:
            text += f", {s.errors} logging errors (first: {s.first_error})"
        return text

    # ---- the view thread ---------------------------------------------------------------------

    def _run(self) -> None:
        pending: list[tuple[Decision, str | None]] = []
        next_flush = time.monotonic() + self.flush_s
        while True:
            stopping = self._stop.is_set()
            item = self.queue.get(0.0 if stopping else max(0.0, next_flush - time.monotonic()))
            if item is not None:
                pending.append(item)
                if stopping:
                    continue  # drain the queue first, then one last flush
            if not stopping and time.monotonic() < next_flush:
                continue
            next_flush = time.monotonic() + self.flush_s
            try:
                self.flush(pending)
            except Exception as exc:  # a viewer problem must never stop the robots' run
                self.stats.errors += 1
                if not self.stats.first_error:
                    self.stats.first_error = f"{type(exc).__name__}: {exc}"
                    print(f"edge-run: view: logging failed ({self.stats.first_error}); the"
                          " run goes on, the view may miss data", file=sys.stderr)
            pending = []
            if stopping:
                return

    def flush(self, pending: list[tuple[Decision, str | None]]) -> None:
        """Log ``pending`` decisions and what the sources hold now (the view thread's work)."""
        now = self.clock()
        self._log_emg()
        if pending:
            self._log_decisions(pending)
            self._log_window(pending[-1][0])
        if self._due(now, "_last_frame_ns", self.frame_period_ns):
            self._log_image(now)
        if self._due(now, "_last_joints_ns", self.joints_period_ns):
            self._log_robots(now)
        if self.viewers is not None and self._due(now, "_last_viewers_ns",
                                                  int(VIEWERS_EVERY_S * 1e9)):
            n = self.viewers()
            if n is not None and n != self.stats.viewers:
                self.stats.viewers = n
                self.stats.viewers_max = max(self.stats.viewers_max, n)
                if self.on_viewers is not None:
                    self.on_viewers(n)
        self.logger.flush()

    def _due(self, now: int, attr: str, period_ns: int) -> bool:
        last = getattr(self, attr)
        if last is not None and now - last < period_ns:
            return False
        setattr(self, attr, now)
        return True

    def _t(self, t_ns: int | np.ndarray) -> Any:
        return (np.asarray(t_ns, np.int64) - self.t0_ns) / 1e9

    def _log_decisions(self, pending: list[tuple[Decision, str | None]]) -> None:
        t = self._t(np.array([d.t_ns for d, _ in pending], np.int64))
        probs = [(i, d.probabilities) for i, (d, _) in enumerate(pending)
                 if d.probabilities is not None
                 and len(d.probabilities) == len(self.sources.labels)]
        if probs:
            idx = [i for i, _ in probs]
            self.logger.series("recognition/probabilities", t[idx],
                               np.stack([np.asarray(p, np.float64) for _, p in probs]))
        latency = np.full((len(pending), len(LATENCIES)), np.nan)
        for i, (d, _) in enumerate(pending):
            lat = d.latencies_ns()
            for j, name in enumerate(LATENCIES):
                if name in lat:
                    latency[i, j] = lat[name] / 1e6
        self.logger.series("latency", t, latency)
        for (d, refused), t_s in zip(pending, t, strict=True):
            line = self._decision_line(d, refused)
            if line is not None:
                self.logger.text("decisions", float(t_s), *line)
        self.stats.logged += len(pending)

    def _decision_line(self, d: Decision, refused: str | None) -> tuple[str, str] | None:
        """The decision's text line and level, or None for one that says nothing new."""
        changed = d.gesture != self._last_gesture
        self._last_gesture = d.gesture
        if d.command is None and refused is None and not changed:
            return None
        text = f"{d.gesture} {d.confidence:.2f} ({d.reason})"
        if d.command is not None:
            text += f" -> {d.command}"
        if refused is not None:
            return f"{text} REFUSED: {refused}", "WARN"
        return text, "INFO" if d.command is not None else "DEBUG"

    def _log_emg(self) -> None:
        ring = self.sources.ring
        if ring is None:
            return
        head = ring.head
        start = max(self._emg_next, head - int(EMG_BACKLOG_S * self.sources.rate_hz))
        if start > self._emg_next:
            self.stats.emg_skipped += start - self._emg_next
        if head <= start:
            return
        try:
            window = ring.read(start, head - start)
        except DataOverwrittenError:  # the view thread stalled for longer than the ring holds
            oldest = ring.oldest
            self.stats.emg_skipped += oldest - start
            start = oldest
            window = ring.read(start, head - start)
        self.logger.series("emg", self._t(window.t_ns), window.data.astype(np.float64))
        self._emg_next = head
        self.stats.emg_samples += head - start
        # The newest decision may be some flushes older than the newest sample (the view lags
        # the pipeline by up to a queue): keep its window and the backlog the view allows.
        keep = self.sources.window + int(EMG_BACKLOG_S * self.sources.rate_hz)
        self._tail = (np.concatenate([self._tail[0], window.data])[-keep:],
                      np.concatenate([self._tail[1], window.t_ns])[-keep:])

    def _log_window(self, decision: Decision) -> None:
        """The window ``decision`` was made on: the samples up to its stamp, if still held."""
        data, t_ns = self._tail
        w = self.sources.window
        n = int(np.searchsorted(t_ns, decision.t_ns, side="right"))
        if self.sources.ring is None or w < 1 or n < w:
            return  # a camera, or a window the view has not read whole (it started later)
        self.logger.window("emg_window", float(self._t(decision.t_ns)), data[n - w:n],
                           self.sources.rate_hz)

    def _log_image(self, now: int) -> None:
        src = self.sources
        if has_mhi(src.recogniser):
            history = src.recogniser.history
            # An MHI recogniser: the motion-history image (read while the recognition thread
            # may update it: a torn image is possible and harmless for a view).
            self._send_image("mhi", now, np.array(history.image), None)
        pair = getattr(src.recogniser, "last_hand", None)
        if pair is not None:
            frame, hand = pair  # the frame and the hand found in it, as one pair
            landmarks = None if hand is None else np.asarray(hand.landmarks)[:, :2]
            self._send_image("camera/image", now, frame, landmarks)
        elif src.frames is not None and (newest := src.frames.newest()) is not None:
            self._send_image("camera/image", newest.t_ns, newest.image, None)

    def _send_image(self, path: str, t_ns: int, image: np.ndarray,
                    landmarks: np.ndarray | None) -> None:
        import cv2

        h, w = image.shape[:2]
        scale = min(1.0, FRAME_WIDTH / w)
        if scale < 1.0:
            image = cv2.resize(image, (round(w * scale), round(h * scale)),
                               interpolation=cv2.INTER_AREA)
        t_s = float(self._t(t_ns))
        self.logger.image(path, t_s, np.ascontiguousarray(image, np.uint8))
        if path == "camera/image":
            self.logger.hand("camera/hand", t_s, None if landmarks is None else landmarks * scale)
        self.stats.images += 1

    def _log_robots(self, now: int) -> None:
        src = self.sources
        t = self._t(np.array([now]))
        if src.joints is not None:
            joints = src.joints()
            self.stats.joint_reads += 1
            if joints is not None:
                self.logger.series("robots/arm_joints_rad", t,
                                   np.asarray(joints, np.float64)[None, :])
        if src.gripper is not None:
            status = src.gripper()
            if status and status != self._last_gripper:
                self._last_gripper = status
                result = status.get("result") or {}
                values = [status.get("position", np.nan), result.get("position", np.nan)]
                self.logger.series("robots/gripper_m", t,
                                   np.array([[np.nan if v is None else float(v)
                                              for v in values]]))


class ViewSink:
    """``CommandSink`` beside the ROS sink: sends every decision on to ``inner``, then offers
    it to the view (a non-blocking queue put). A refusal by ``inner`` is shown and re-raised."""

    def __init__(self, inner: Any, view: LiveView) -> None:
        self.inner = inner
        self.view = view

    def send(self, decision: Decision) -> None:
        try:
            self.inner.send(decision)
        except SafetyError as exc:
            self.view.offer(decision, refused=str(exc))
            raise
        self.view.offer(decision)


# ---- Rerun -------------------------------------------------------------------------------


class RerunLogger:
    """The view's data into a Rerun recording, served to browsers from this process.

    ``RerunLogger(sources, web_port)`` starts the gRPC server (a free port) and the web viewer's
    HTTP server on ``web_port``, and returns at once (both run on Rerun's own threads). Raises
    ``ConfigError`` when rerun-sdk is missing or the port is taken.
    """

    def __init__(self, sources: ViewSources, web_port: int, *, camera: bool,
                 mhi: bool = False, application_id: str = "gesture-edge") -> None:
        if not 0 < web_port < 65536:
            raise ConfigError(f"--view {web_port}: name a TCP port from 1 to 65535, e.g."
                              f" --view {DEFAULT_PORT}")
        try:
            import rerun as rr
            import rerun.blueprint as rrb
        except ImportError as exc:
            raise ConfigError(f"--view needs rerun-sdk ({exc}); install the view extra:"
                              " pip install '.[view]'") from None
        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        blueprint = _blueprint(rrb, sources, camera, mhi)
        self.grpc_uri = self.rec.serve_grpc(grpc_port=0, default_blueprint=blueprint,
                                            server_memory_limit=SERVER_MEMORY_LIMIT)
        self.grpc_port = int(self.grpc_uri.rsplit(":", 1)[1].split("/", 1)[0])
        try:
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.grpc_uri)
        except RuntimeError as exc:
            self.rec.disconnect()
            raise ConfigError(f"--view {web_port}: the web viewer cannot listen there ({exc});"
                              " pass another port, e.g. --view 9091") from None
        self.web_port = web_port
        self._static(sources)

    def url(self, host: str = "127.0.0.1") -> str:
        """The page a browser opens. ``manifest_url`` gives the viewer's list of examples
        inline (empty) instead of fetching it from app.rerun.io."""
        grpc = self.grpc_uri.replace("127.0.0.1", host).replace("+", "%2B", 1)
        return (f"http://{host}:{self.web_port}/?url={grpc}"
                "&manifest_url=data:application/json,%5B%5D")

    def _static(self, src: ViewSources) -> None:
        rr, rec = self.rr, self.rec
        if src.channels:
            rec.log("emg", rr.SeriesLines(names=list(src.channels)), static=True)
        rec.log("recognition/probabilities", rr.SeriesLines(names=list(src.labels)), static=True)
        rec.log("latency", rr.SeriesLines(names=[f"{n} (ms)" for n in LATENCIES]), static=True)
        if src.joint_names:
            rec.log("robots/arm_joints_rad", rr.SeriesLines(names=list(src.joint_names)),
                    static=True)
        rec.log("robots/gripper_m", rr.SeriesLines(names=["goal", "result"]), static=True)

    def series(self, path: str, t_s: np.ndarray, values: np.ndarray) -> None:
        n, k = values.shape
        rr = self.rr
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t_s)],
                              columns=rr.Scalars.columns(scalars=values.ravel())
                              .partition(lengths=[k] * n))

    def window(self, path: str, t_s: float, data: np.ndarray, rate_hz: float) -> None:
        rr = self.rr
        w, c = data.shape
        # The window is drawn as wide as its C traces are tall, first sample on the left.
        x = np.arange(w) * (c * EMG_TRACE_SPACING / max(1, w - 1))
        # Channel c is drawn around y = c * EMG_TRACE_SPACING, upwards (image y points down).
        strips = [np.column_stack([x, ch * EMG_TRACE_SPACING - data[:, ch]]) for ch in range(c)]
        self.rec.set_time(TIMELINE, duration=t_s)
        self.rec.log(path, rr.LineStrips2D(strips, labels=[f"ch{ch + 1}" for ch in range(c)],
                                           radii=rr.Radius.ui_points(1.0)))

    def text(self, path: str, t_s: float, text: str, level: str) -> None:
        self.rec.set_time(TIMELINE, duration=t_s)
        self.rec.log(path, self.rr.TextLog(text, level=level))

    def image(self, path: str, t_s: float, image: np.ndarray) -> None:
        self.rec.set_time(TIMELINE, duration=t_s)
        model = "RGB" if image.ndim == 3 else "L"
        self.rec.log(path, self.rr.Image(image, color_model=model))

    def hand(self, path: str, t_s: float, points: np.ndarray | None) -> None:
        rr = self.rr
        self.rec.set_time(TIMELINE, duration=t_s)
        if points is None:
            self.rec.log(path, rr.Clear(recursive=False))
            return
        self.rec.log(path, rr.Points2D(points, radii=2.0),
                     rr.LineStrips2D([points[list(chain)] for chain in HAND_CHAINS]))

    def flush(self) -> None:
        return None  # Rerun's batcher sends on its own thread; nothing to wait for here

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush what is logged and stop serving; blocks at most ``timeout_s`` for the flush."""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        finally:
            self.rec.disconnect()


def _blueprint(rrb: Any, src: ViewSources, camera: bool, mhi: bool) -> Any:
    """The layout: EMG and camera on the left, probabilities, latency, robots, decisions right."""
    def last(seconds: float) -> Any:
        cursor = rrb.TimeRangeBoundary.cursor_relative
        return [rrb.VisibleTimeRange(TIMELINE, start=cursor(seconds=-seconds), end=cursor())]

    left: list[Any] = []
    if src.ring is not None:
        window_ms = round(1000 * src.window / src.rate_hz) if src.rate_hz else 0
        left += [rrb.TimeSeriesView(origin="emg", name=f"EMG (last {HISTORY_S:g} s)",
                                    time_ranges=last(HISTORY_S)),
                 rrb.Spatial2DView(origin="emg_window", name=f"the newest decision's window"
                                   f" ({window_ms} ms)")]
    if camera:
        left.append(rrb.Spatial2DView(origin="camera", name="camera"))
    if mhi:
        left.append(rrb.Spatial2DView(origin="mhi", name="motion-history image"))
    right = [
        rrb.TimeSeriesView(origin="recognition/probabilities", name="class probabilities",
                           time_ranges=last(HISTORY_S)),
        rrb.TimeSeriesView(origin="latency", name="latency per stage (ms)",
                           time_ranges=last(HISTORY_S)),
    ]
    if src.joints is not None:
        right.append(rrb.TimeSeriesView(origin="robots", name="robots",
                                        time_ranges=last(HISTORY_S)))
    right.append(rrb.TextLogView(origin="decisions", name="decisions and commands"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right)),
                         collapse_panels=True)


def has_mhi(recogniser: Any) -> bool:
    """Whether ``recogniser`` keeps a motion-history image (``edge.mhi.MhiRecogniser``)."""
    return hasattr(getattr(recogniser, "history", None), "image")


def viewer_connections(port: int, proc: Path = Path("/proc/net")) -> int | None:
    """How many TCP connections to local ``port`` are established (IPv4 and IPv6), from
    /proc/net/tcp{,6}; None where the kernel has no such files. Reads two small files."""
    count = 0
    seen = False
    for name in ("tcp", "tcp6"):
        try:
            lines = (proc / name).read_text().splitlines()[1:]
        except OSError:
            continue
        seen = True
        for line in lines:
            fields = line.split()
            # local_address is HEXIP:HEXPORT; state 01 is ESTABLISHED.
            if len(fields) > 3 and fields[3] == "01" and \
                    int(fields[1].rsplit(":", 1)[1], 16) == port:
                count += 1
    return count if seen else None


def start_view(web_port: int, *, labels: Sequence[str], window: int, rate_hz: float,
               ring: SampleRing | None, frames: LatestFrame | None, recogniser: Any,
               node: Any, t0_ns: int) -> tuple[LiveView, RerunLogger]:
    """``edge-run --view``: serve the viewer on ``web_port`` and start the view thread.

    ``node`` is the ROS node (None without robots); its joints and gripper are read on demand.
    Prints the page's address on stdout. Returns once both servers listen (well under a
    second). Raises ``ConfigError`` as ``RerunLogger`` does.
    """
    arm = node is not None and bool(node.config.arm)
    sources = ViewSources(
        labels=tuple(labels), window=window, rate_hz=rate_hz, ring=ring,
        channels=tuple(f"ch{i + 1}" for i in range(ring.channels)) if ring is not None else (),
        frames=frames, recogniser=recogniser,
        joints=(lambda: node.joint_positions) if arm else None,
        gripper=node.gripper_status if node is not None and node.config.gripper else None,
        joint_names=UR3_JOINTS if arm else (),
    )
    logger = RerunLogger(sources, web_port, camera=frames is not None,
                         mhi=has_mhi(recogniser))

    def on_viewers(n: int) -> None:
        print(f"edge-run: view: {n} viewer{'s' if n != 1 else ''} connected", file=sys.stderr)

    view = LiveView(logger, sources, t0_ns,
                    viewers=lambda: viewer_connections(logger.grpc_port),
                    on_viewers=on_viewers)
    view.start()
    print(f"view: {logger.url()} (from another machine: this device's address for"
          " 127.0.0.1)", flush=True)
    return view, logger


def stop_view(view: LiveView, logger: RerunLogger, timeout_s: float = 2.0) -> bool:
    """End the view thread, then the servers; False (servers left running until the process
    ends) if the thread did not end within ``timeout_s``, which is still using the logger."""
    if not view.stop(timeout_s):
        return False
    logger.close(timeout_s)
    return True
