"""The live view's thread (``app.view.LiveView``) against a recording logger: what it logs,
that the pipeline's side never waits for it, and how it reads the ring, frames and robots."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.view import (
    FRAME_WIDTH,
    LATENCIES,
    LiveView,
    ViewSink,
    ViewSources,
    stop_view,
    viewer_connections,
)
from edge.commands import GripperCommand
from edge.decision import Decision
from edge.errors import SafetyError
from edge.frames import Frame, LatestFrame
from edge.ringbuffer import SampleRing

LABELS = ("neutral", "hand_close", "hand_open")
RATE_HZ = 200.0
WINDOW = 52
T0 = 1_000_000_000


class RecordingLogger:
    """Keeps every call; ``gate`` (when set) makes ``series`` wait, as a stalled viewer would."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, Any]] = []
        self.gate: threading.Event | None = None
        self.fail: Exception | None = None

    def series(self, path: str, t_s: np.ndarray, values: np.ndarray) -> None:
        if self.gate is not None:
            self.gate.wait(10)
        if self.fail is not None:
            raise self.fail
        assert values.ndim == 2 and len(t_s) == len(values)
        self.calls.append(("series", path, (np.array(t_s), np.array(values))))

    def window(self, path: str, t_s: float, data: np.ndarray, rate_hz: float) -> None:
        self.calls.append(("window", path, (t_s, np.array(data))))

    def text(self, path: str, t_s: float, text: str, level: str) -> None:
        self.calls.append(("text", path, (t_s, text, level)))

    def image(self, path: str, t_s: float, image: np.ndarray) -> None:
        self.calls.append(("image", path, (t_s, np.array(image))))

    def hand(self, path: str, t_s: float, points: np.ndarray | None) -> None:
        self.calls.append(("hand", path, (t_s, points)))

    def flush(self) -> None:
        return None

    def close(self, timeout_s: float = 2.0) -> None:
        self.calls.append(("close", "", timeout_s))

    def of(self, kind: str, path: str) -> list[Any]:
        return [c[2] for c in self.calls if c[0] == kind and c[1] == path]


def decision(t_ns: int, gesture: str = "neutral", command: Any = None,
             probs: np.ndarray | None = None) -> Decision:
    stages = {"sample": t_ns, "acquired": t_ns + 1_000_000, "recognised": t_ns + 2_000_000,
              "decided": t_ns + 2_500_000, "sent": t_ns + 3_000_000}
    if probs is None:
        probs = np.array([0.8, 0.15, 0.05], np.float32)
    return Decision(t_ns, gesture, float(probs.max()), command, stages, "accepted", gesture,
                    probs)


def run_view(view: LiveView) -> None:
    view.start()
    assert view.stop(timeout_s=10.0)


def test_it_logs_every_sample_the_decisions_and_the_decided_window() -> None:
    ring = SampleRing(2000, 8, np.int16)
    logger = RecordingLogger()
    sources = ViewSources(labels=LABELS, window=WINDOW, rate_hz=RATE_HZ, ring=ring,
                          channels=tuple(f"ch{i}" for i in range(8)))
    view = LiveView(logger, sources, T0)  # made before the samples: it shows what comes after
    data = (np.arange(400 * 8).reshape(400, 8) % 200 - 100).astype(np.int16)
    t_ns = T0 + np.arange(400, dtype=np.int64) * 5_000_000
    ring.write(data, t_ns)
    decided = [decision(int(t_ns[i])) for i in (100, 200)]
    decided.append(decision(int(t_ns[300]), "hand_close", GripperCommand(1.0),
                            np.array([0.05, 0.9, 0.05], np.float32)))
    for d in decided:
        view.offer(d)
    run_view(view)

    emg = logger.of("series", "emg")
    got = np.concatenate([v for _, v in emg])
    assert np.array_equal(got, data.astype(np.float64))
    assert np.allclose(np.concatenate([t for t, _ in emg]), (t_ns - T0) / 1e9)
    (t_p, probs), = logger.of("series", "recognition/probabilities")
    assert probs.shape == (3, 3) and np.allclose(probs[2], [0.05, 0.9, 0.05])
    assert np.allclose(t_p, [(d.t_ns - T0) / 1e9 for d in decided])
    (_, latency), = logger.of("series", "latency")
    assert latency.shape == (3, len(LATENCIES))
    assert np.allclose(latency[0], [1.0, 1.0, 0.5, 0.5, 3.0])
    # The window of the newest decision: its WINDOW samples up to its stamp, exactly.
    (t_w, window), = logger.of("window", "emg_window")
    assert t_w == pytest.approx((t_ns[300] - T0) / 1e9)
    assert np.array_equal(window, data[300 - WINDOW + 1:301])
    texts = [t for _, t, _ in logger.of("text", "decisions")]
    # The first decision, the change to hand_close with its command; not the repeat of neutral.
    assert len(texts) == 2 and "GripperCommand" in texts[1]
    assert view.stats.logged == 3 and view.stats.dropped == 0
    assert view.stats.emg_samples == 400


def test_offer_never_waits_for_a_stalled_view_and_counts_what_it_drops() -> None:
    logger = RecordingLogger()
    logger.gate = threading.Event()
    view = LiveView(logger, ViewSources(labels=LABELS), T0, queue_depth=4, flush_s=0.01)
    view.start()
    try:
        view.offer(decision(T0))
        # The view thread takes the first decision and waits in the logger.
        deadline = time.monotonic() + 10
        while len(view.queue) and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(20):
            view.offer(decision(T0 + (i + 1) * 25_000_000))  # returns at once: the gate is shut
        assert view.stats.dropped == 16  # 20 offered into a queue of 4 the view does not read
    finally:
        logger.gate.set()
        assert view.stop(timeout_s=10.0)
    assert view.stats.offered == 21
    assert view.stats.logged == 5  # the one taken before the stall and the newest four



def test_the_servers_stay_up_while_a_stuck_view_thread_still_uses_them() -> None:
    logger = RecordingLogger()
    logger.gate = threading.Event()
    view = LiveView(logger, ViewSources(labels=LABELS), T0, flush_s=0.01)
    view.start()
    view.offer(decision(T0))
    deadline = time.monotonic() + 10
    while len(view.queue) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not stop_view(view, logger, timeout_s=0.2)  # type: ignore[arg-type]
    assert not logger.of("close", "")
    logger.gate.set()
    assert stop_view(view, logger, timeout_s=10.0)  # type: ignore[arg-type]
    assert logger.of("close", "") == [10.0]

def test_a_logging_error_is_counted_and_the_view_goes_on(capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    logger = RecordingLogger()
    logger.fail = OSError("viewer gone")
    view = LiveView(logger, ViewSources(labels=LABELS), T0, flush_s=0.01)
    view.start()
    view.offer(decision(T0))
    deadline = time.monotonic() + 10
    while view.stats.errors == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    logger.fail = None
    view.offer(decision(T0 + 25_000_000))
    assert view.stop(timeout_s=10.0)
    assert view.stats.errors == 1 and "viewer gone" in view.stats.first_error
    assert "viewer gone" in capsys.readouterr().err
    assert logger.of("series", "latency")  # the later decision was logged
    assert "1 logging errors" in view.describe()


class Sink:
    def __init__(self, refuse: bool) -> None:
        self.refuse = refuse
        self.sent: list[Decision] = []

    def send(self, d: Decision) -> None:
        self.sent.append(d)
        if self.refuse:
            raise SafetyError("outside the workspace")


def test_view_sink_sends_on_and_shows_a_refusal() -> None:
    logger = RecordingLogger()
    view = LiveView(logger, ViewSources(labels=LABELS), T0)
    inner = Sink(refuse=True)
    d = decision(T0, "hand_close", GripperCommand(1.0))
    with pytest.raises(SafetyError):
        ViewSink(inner, view).send(d)
    assert inner.sent == [d]
    run_view(view)
    (_, text, level), = logger.of("text", "decisions")
    assert "REFUSED: outside the workspace" in text and level == "WARN"


class HandRecogniser:
    def __init__(self, frame: np.ndarray, landmarks: np.ndarray | None) -> None:
        hand = None if landmarks is None else type("Hand", (), {"landmarks": landmarks})()
        self.last_hand = (frame, hand)


def test_camera_frames_are_downscaled_rate_limited_and_carry_the_landmarks() -> None:
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[100:200, 100:300] = (255, 0, 0)
    landmarks = np.column_stack([np.linspace(10, 600, 21), np.linspace(20, 460, 21),
                                 np.zeros(21)])
    now = [T0]
    logger = RecordingLogger()
    view = LiveView(logger, ViewSources(labels=LABELS, recogniser=HandRecogniser(
        frame, landmarks)), T0, frame_hz=5.0, clock=lambda: now[0])
    view.flush([])
    now[0] += 100_000_000  # 100 ms later: within the 200 ms of 5 Hz, no new image
    view.flush([])
    now[0] += 150_000_000
    view.flush([])
    images = logger.of("image", "camera/image")
    assert len(images) == 2
    small = images[0][1]
    assert small.shape == (240, FRAME_WIDTH, 3) and small.dtype == np.uint8
    assert tuple(small[75, 100]) == (255, 0, 0)  # inside the red block, still RGB
    assert tuple(small[10, 10]) == (0, 0, 0)
    (_, points), _ = logger.of("hand", "camera/hand")
    assert np.allclose(points, landmarks[:, :2] * 0.5)


def test_without_a_hand_recogniser_the_newest_camera_frame_is_shown() -> None:
    slot = LatestFrame()
    slot.put(Frame(np.full((120, 160, 3), 128, np.uint8), 0, T0 + 5_000_000, T0 + 5_000_000))
    logger = RecordingLogger()
    LiveView(logger, ViewSources(labels=LABELS, frames=slot), T0).flush([])
    (t_s, image), = logger.of("image", "camera/image")
    assert t_s == pytest.approx(0.005)
    assert image.shape == (120, 160, 3)  # smaller than FRAME_WIDTH: as it is
    (_, points), = logger.of("hand", "camera/hand")
    assert points is None



class MhiRecogniser:
    def __init__(self, image: np.ndarray) -> None:
        self.history = type("History", (), {"image": image})()


def test_an_mhi_recogniser_shows_its_motion_history_image() -> None:
    mhi = np.zeros((48, 64), np.uint8)
    mhi[10:20, 30:40] = 255
    logger = RecordingLogger()
    LiveView(logger, ViewSources(labels=LABELS, recogniser=MhiRecogniser(mhi)), T0).flush([])
    (_, image), = logger.of("image", "mhi")
    assert np.array_equal(image, mhi)  # small already: as it is, grey
    assert not logger.of("image", "camera/image")

def test_robots_are_read_on_demand_at_the_joint_rate() -> None:
    now = [T0]
    reads: list[int] = []
    gripper = {"position": 0.8, "result": None}

    def joints() -> tuple[float, ...]:
        reads.append(now[0])
        return (0.1, -1.5, 1.5, -1.5, -1.5, 0.0)

    logger = RecordingLogger()
    view = LiveView(logger, ViewSources(labels=LABELS, joints=joints,
                                        gripper=lambda: dict(gripper)), T0, joints_hz=10.0,
                    clock=lambda: now[0])
    for _ in range(5):  # 5 flushes over 200 ms at 10 Hz: reads at 0, 100 and 200 ms
        view.flush([])
        now[0] += 50_000_000
    assert len(reads) == 3
    (_, joints_rad), *_ = logger.of("series", "robots/arm_joints_rad")
    assert joints_rad.shape == (1, 6)
    # The gripper's goal is logged once: it did not change.
    (_, goal), = logger.of("series", "robots/gripper_m")
    assert goal[0, 0] == pytest.approx(0.8) and np.isnan(goal[0, 1])


def test_viewer_connections_counts_established_connections_to_the_port(tmp_path: Path
                                                                      ) -> None:
    header = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt\n"
    (tmp_path / "tcp").write_text(
        header
        + "   0: 0100007F:1F90 00000000:0000 0A 00000000:00000000 00:00000000 00000000\n"
        + "   1: 0100007F:1F90 0100007F:C350 01 00000000:00000000 00:00000000 00000000\n"
        + "   2: 0100007F:1F91 0100007F:C351 01 00000000:00000000 00:00000000 00000000\n")
    (tmp_path / "tcp6").write_text(
        header + "   0: 00000000000000000000000001000000:1F90 "
        "00000000000000000000000001000000:C352 01 00000000:00000000 00:00000000 00000000\n")
    assert viewer_connections(0x1F90, tmp_path) == 2  # the listener (0A) is not a viewer
    assert viewer_connections(0x1F92, tmp_path) == 0
    assert viewer_connections(0x1F90, tmp_path / "absent") is None


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_rerun_logger_serves_the_bundled_viewer_and_takes_every_kind_of_data() -> None:
    """The real Rerun side without a browser: the page and the wasm come from the wheel on
    the port asked for, the gRPC server listens, and each logging call is accepted."""
    pytest.importorskip("rerun", reason="needs rerun-sdk (the view extra)")
    import urllib.request

    from app.view import RerunLogger

    ring = SampleRing(100, 8, np.int16)
    sources = ViewSources(labels=LABELS, window=WINDOW, rate_hz=RATE_HZ, ring=ring,
                          channels=tuple(f"ch{i}" for i in range(8)),
                          joints=lambda: None, joint_names=("a", "b"))
    port = free_port()
    logger = RerunLogger(sources, port, camera=True)
    try:
        url = logger.url()
        assert url.startswith(f"http://127.0.0.1:{port}/?url=rerun%2Bhttp://127.0.0.1:"
                              f"{logger.grpc_port}/proxy")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as r:
            assert "Rerun" in r.read().decode()
        req = urllib.request.Request(f"http://127.0.0.1:{port}/re_viewer_bg.wasm",
                                     method="HEAD")
        with urllib.request.urlopen(req, timeout=30) as r:
            assert r.headers["Content-Type"] == "application/wasm"
        import socket

        socket.create_connection(("127.0.0.1", logger.grpc_port), timeout=10).close()
        t = np.arange(4) * 0.005
        logger.series("emg", t, np.ones((4, 8)))
        logger.window("emg_window", 0.02, np.zeros((WINDOW, 8), np.int16), RATE_HZ)
        logger.text("decisions", 0.02, "hand_close 0.99", "INFO")
        logger.image("camera/image", 0.02, np.zeros((24, 32, 3), np.uint8))
        logger.image("mhi", 0.02, np.zeros((48, 64), np.uint8))
        logger.hand("camera/hand", 0.02, np.zeros((21, 2)))
        logger.hand("camera/hand", 0.03, None)
    finally:
        logger.close()


def test_a_port_that_is_taken_or_impossible_is_a_config_error() -> None:
    pytest.importorskip("rerun", reason="needs rerun-sdk (the view extra)")
    import socket

    from app.view import RerunLogger
    from edge.errors import ConfigError

    sources = ViewSources(labels=LABELS)
    with pytest.raises(ConfigError, match="--view 0: name a TCP port"):
        RerunLogger(sources, 0, camera=False)
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(ConfigError, match=f"--view {taken}: the web viewer cannot listen"):
            RerunLogger(sources, taken, camera=False)
