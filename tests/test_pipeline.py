"""The pipeline (four threads or one) with a fake recogniser and a recording sink (no BLE,
ONNX or ROS)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge.acquisition import LatestFrames, RingWindows
from edge.commands import GripperCommand, JointJog
from edge.decision import Decision, DecisionConfig, DecisionLayer
from edge.errors import ConfigError, ModelError, SafetyError
from edge.frames import Frame, LatestFrame
from edge.mapping import DEFAULT_MAPS, SHARED7_LABELS, DriveLimits, GestureMapper
from edge.pipeline import STAGES, DropOldestQueue, Pipeline, RecordingSink
from edge.ringbuffer import SampleRing

W, S = 10, 5
PERIOD_NS = 5_000_000  # 200 Hz
RESET_AFTER_NS = 260_000_000  # the Myo's silence time: one 52-sample window at 200 Hz
WAIT_S = 10.0  # generous upper bound for a thread to catch up; never a speed assertion


class LabelRecogniser:
    """Reads the class index from channel 0 of the newest sample; confident one-hot output."""

    def __init__(self, n: int = len(SHARED7_LABELS), gate: threading.Event | None = None) -> None:
        self.n = n
        self.gate = gate
        self.calls = 0

    def predict(self, window: np.ndarray) -> np.ndarray:
        assert window.shape == (W, 2)
        if self.gate is not None:
            self.gate.wait(WAIT_S)
        self.calls += 1
        p = np.full(self.n, 0.01)
        p[int(window[-1, 0])] = 1.0 - 0.01 * (self.n - 1)
        return p


def make(
    recogniser: object | None = None,
    sink: object | None = None,
    ring: SampleRing | None = None,
    **kw: object,
) -> tuple[Pipeline, SampleRing, RecordingSink]:
    ring = ring or SampleRing(4096, 2)
    cfg = DecisionConfig(labels=SHARED7_LABELS, rest=("neutral",), vote_window=3,
                         ci_counter=True, repeat_s=0.0, refractory_s=0.1)
    rec_sink = sink if sink is not None else RecordingSink()
    p = Pipeline(
        RingWindows(ring, window=W, stride=S, reset_after_ns=RESET_AFTER_NS),
        recogniser or LabelRecogniser(), DecisionLayer(cfg),  # type: ignore[arg-type]
        GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()), rec_sink,  # type: ignore[arg-type]
        **kw,  # type: ignore[arg-type]
    )
    return p, ring, rec_sink  # type: ignore[return-value]


@pytest.fixture(params=[4, 1], ids=["4 threads", "1 thread"])
def threads(request: pytest.FixtureRequest) -> int:
    """The pipeline's two forms (a thread per stage, or the stages in turn on one) behave alike."""
    return int(request.param)


def wait_until(cond: object, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():  # type: ignore[operator]
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.001)


def feed(p: Pipeline, ring: SampleRing, labels: list[int], *, lockstep: bool = True,
         real_time: bool = False, until: str = "decisions") -> None:
    """Write one sample per label, a stride at a time; in lockstep, wait until each window has
    been decided (``until="decisions"``: not only cut, since a decision thread that a loaded
    machine wakes late must not find two windows queued, or the drop-oldest queue drops one),
    or only cut (``until="windows"``, for a recogniser that is held on purpose)."""
    for start in range(0, len(labels), S):
        chunk = labels[start:start + S]
        data = np.array([[g, 0] for g in chunk], dtype=np.int16)
        if real_time:
            t = np.full(len(chunk), time.monotonic_ns(), dtype=np.int64)
        else:
            t = (ring.head + np.arange(len(chunk), dtype=np.int64)) * PERIOD_NS
        ring.write(data, t)
        if lockstep and ring.head >= W:
            expected = (ring.head - W) // S + 1
            wait_until(lambda e=expected: getattr(p.stats, until) >= e, f"{until} {expected}")


def script(*segments: tuple[str, float]) -> list[int]:
    out: list[int] = []
    for name, seconds in segments:
        out += [SHARED7_LABELS.index(name)] * round(seconds * 200)
    return out


def test_gestures_become_commands_and_rest_commands_nothing(threads: int) -> None:
    p, ring, sink = make(threads=threads)
    p.start()
    feed(p, ring, script(("neutral", 1), ("hand_close", 1), ("neutral", 1), ("hand_open", 1),
                         ("neutral", 1), ("wrist_flexion", 1), ("neutral", 1)))
    assert p.stop() == []
    assert p.failure is None
    assert sink.commands == [
        GripperCommand(1.0), GripperCommand(0.0), JointJog("shoulder_pan_joint",
                                                           DEFAULT_MAPS["shared7"][
                                                               "wrist_flexion"].delta_rad),  # type: ignore[union-attr]
    ]
    # Each decision names its window's first sample (sample i is stamped i periods).
    assert [d.index for d in sink.decisions] == [
        d.t_ns // PERIOD_NS - (W - 1) for d in sink.decisions]
    assert [d.index for d in sink.decisions[:3]] == [0, S, 2 * S]
    # Every window became a decision: nothing was dropped in lockstep.
    assert p.stats.windows == p.stats.recognised == p.stats.decisions == len(sink.decisions)
    assert sum(p.stats.dropped.values()) == 0 and p.stats.skipped_windows == 0
    # Nothing is commanded while the script is at rest.
    for d in sink.decisions:
        if d.gesture == "neutral":
            assert d.command is None


def test_every_decision_carries_stage_stamps_in_order(threads: int) -> None:
    p, ring, sink = make(threads=threads)
    p.start()
    feed(p, ring, script(("neutral", 0.5), ("hand_close", 0.5)), real_time=True)
    p.stop()
    assert sink.decisions
    for d in sink.decisions:
        assert tuple(d.stage_ns) == STAGES
        values = list(d.stage_ns.values())
        assert values == sorted(values)
        assert d.t_ns == d.stage_ns["sample"]
        assert d.latencies_ns()["total"] >= 0


def test_back_pressure_drops_oldest_and_never_blocks_acquisition() -> None:
    gate = threading.Event()
    p, ring, sink = make(recogniser=LabelRecogniser(gate=gate), queue_depth=2)
    p.start()
    # The recogniser is stuck; acquisition must still take every window as it arrives.
    feed(p, ring, script(("neutral", 1.0)), until="windows")
    assert p.stats.windows == (ring.head - W) // S + 1
    gate.set()
    p.stop()
    dropped = p.stats.dropped
    assert dropped["recognition"] > 0
    # Conservation: every window was recognised or counted as dropped.
    assert p.stats.windows == p.stats.recognised + dropped["recognition"]
    assert p.stats.recognised == (
        len(sink.decisions) + dropped["decision"] + dropped["transmission"]
    )
    # The oldest were dropped: the last window made it through.
    assert sink.decisions[-1].t_ns == (ring.head - 1) * PERIOD_NS


def test_starved_acquisition_skips_to_the_newest_window(threads: int) -> None:
    p, ring, sink = make(threads=threads)
    p.start()
    feed(p, ring, script(("neutral", 0.2)))
    before = p.stats.windows
    # 100 samples at once: acquisition finds itself 19 windows behind and jumps ahead.
    ring.write(np.zeros((100, 2), dtype=np.int16),
               (ring.head + np.arange(100, dtype=np.int64)) * PERIOD_NS)
    wait_until(lambda: p.stats.windows > before, "the next window")
    p.stop()
    assert p.stats.skipped_windows == 19
    assert sink.decisions[-1].t_ns == (ring.head - 1) * PERIOD_NS


def test_gap_in_a_window_is_counted(threads: int) -> None:
    p, ring, _ = make(threads=threads)
    p.start()
    feed(p, ring, script(("neutral", 0.1)))
    ring.mark_gap(3, 0)
    feed(p, ring, script(("neutral", 0.1)))
    p.stop()
    assert p.stats.gap_windows >= 1


def test_drop_oldest_queue() -> None:
    q: DropOldestQueue[int] = DropOldestQueue(2)
    assert q.put(1) and q.put(2)
    assert not q.put(3)
    assert q.dropped == 1 and len(q) == 2
    assert q.get(0.0) == 2 and q.get(0.0) == 3
    assert q.get(0.01) is None


def test_drop_oldest_queue_close_wakes_a_waiting_get() -> None:
    q: DropOldestQueue[int] = DropOldestQueue(2)
    got: list[int | None] = []
    t = threading.Thread(target=lambda: got.append(q.get(None)))  # no timeout at all
    t.start()
    q.close()
    t.join(WAIT_S)
    assert not t.is_alive() and got == [None]
    q.put(5)  # what is left after a close is still handed out, then None at once
    assert q.get(None) == 5 and q.get(None) is None


@pytest.mark.parametrize("drain", [True, False])
def test_stages_blocked_in_their_waits_end_on_stop(drain: bool, threads: int) -> None:
    """No stage polls: with a poll period of an hour, only stop's wake-ups can end them."""
    p, ring, sink = make(threads=threads, poll_s=3600.0, join_timeout_s=WAIT_S)
    p.start()
    feed(p, ring, script(("neutral", W / 200)))  # one window through every stage
    wait_until(lambda: len(sink.decisions) == 1, "the first decision")
    # acquisition now waits in the ring for the next window; the others on empty queues
    assert p.stop(drain=drain) == []
    assert not p.running and p.failure is None


def test_stop_is_bounded_and_names_a_stuck_thread() -> None:
    gate = threading.Event()
    p, ring, _ = make(recogniser=LabelRecogniser(gate=gate), join_timeout_s=0.05)
    p.start()
    feed(p, ring, script(("neutral", W / 200)), until="windows")  # exactly one window
    wait_until(lambda: len(p.queues["recognition"]) == 0, "the recogniser to take a window")
    try:
        alive = p.stop(drain=False)
        assert alive == ["edge-recognition"]
    finally:
        gate.set()
    wait_until(lambda: not p.running, "the recogniser to end")


def test_recogniser_failure_stops_the_pipeline(threads: int) -> None:
    class Broken:
        def predict(self, window: np.ndarray) -> np.ndarray:
            raise ModelError("input shape mismatch")

    p, ring, _ = make(threads=threads, recogniser=Broken())
    p.start()
    feed(p, ring, script(("neutral", 0.1)), lockstep=False)
    assert p.wait(WAIT_S)
    p.stop()
    assert isinstance(p.failure, ModelError)


def test_refused_commands_are_counted_and_the_pipeline_goes_on(threads: int) -> None:
    class Refusing(RecordingSink):
        def send(self, decision: Decision) -> None:
            if decision.command is not None:
                raise SafetyError("beyond reach")
            super().send(decision)

    refused: list[str] = []
    sink = Refusing()
    p, ring, _ = make(threads=threads, sink=sink, on_refused=lambda d, e: refused.append(str(e)))
    p.start()
    feed(p, ring, script(("neutral", 0.5), ("hand_close", 0.5), ("neutral", 0.5)))
    p.stop()
    assert p.failure is None
    assert refused == ["beyond reach"] and p.stats.refused == 1
    assert p.stats.decisions == p.stats.windows


def test_on_decision_sees_every_decision_after_sending(threads: int) -> None:
    seen: list[Decision] = []
    p, ring, sink = make(threads=threads, on_decision=seen.append)
    p.start()
    feed(p, ring, script(("neutral", 0.3)))
    p.stop()
    assert seen == sink.decisions
    assert all("sent" in d.stage_ns for d in seen)


def test_a_sensor_silence_resets_the_decision_history(threads: int) -> None:
    p, ring, sink = make(threads=threads)
    p.start()
    feed(p, ring, script(("hand_close", 0.5)))
    assert p.decision.holding == "hand_close"
    # 2 s without samples, then the same gesture again: it must be recognised afresh.
    t_resume = ring.head + 400
    data = np.array([[SHARED7_LABELS.index("hand_close"), 0]] * S, dtype=np.int16)
    ring.write(data, (t_resume + np.arange(S, dtype=np.int64)) * PERIOD_NS)
    wait_until(lambda: p.stats.decision_resets == 1, "the reset")
    p.stop()
    assert p.stats.decision_resets == 1
    assert sink.decisions[-1].command is None and sink.decisions[-1].reason.startswith(
        ("no majority", "counting"))


class FrameLabelRecogniser:
    """Reads the class index from the frame's first pixel; confident one-hot output."""

    def predict(self, image: np.ndarray) -> np.ndarray:
        p = np.full(len(SHARED7_LABELS), 0.01)
        p[int(image[0, 0, 0])] = 1.0 - 0.01 * (len(SHARED7_LABELS) - 1)
        return p


@pytest.mark.parametrize("drain", [True, False])
def test_camera_stages_wake_on_a_frame_and_end_on_stop(drain: bool, threads: int) -> None:
    """A camera source polls nothing either: with a poll period of an hour, only the slot's
    put wakes the acquisition thread, and only stop's interrupt ends its wait."""
    slot = LatestFrame()
    cfg = DecisionConfig(labels=SHARED7_LABELS, rest=("neutral",), vote_window=1,
                         ci_counter=False, repeat_s=0.0, refractory_s=0.0)
    sink = RecordingSink()
    p = Pipeline(
        LatestFrames(slot, max_age_ms=1e12, reset_after_ns=RESET_AFTER_NS),
        FrameLabelRecogniser(), DecisionLayer(cfg),  # type: ignore[arg-type]
        GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()), sink,  # type: ignore[arg-type]
        poll_s=3600.0, join_timeout_s=WAIT_S, threads=threads,
    )
    p.start()
    image = np.zeros((4, 4, 3), np.uint8)
    for index in range(2):
        now = time.monotonic_ns()
        slot.put(Frame(image, index, now, now))
        wait_until(lambda n=index + 1: len(sink.decisions) == n, f"decision {index + 1}")
    # acquisition now waits in the slot for the next frame; the others on empty queues
    assert p.stop(drain=drain) == []
    assert not p.running and p.failure is None


def test_one_thread_runs_every_stage_on_it_and_a_slow_window_skips_instead_of_dropping(
) -> None:
    gate = threading.Event()
    p, ring, sink = make(recogniser=LabelRecogniser(gate=gate), threads=1)
    p.start()
    assert [t.name for t in p._threads] == ["edge-stages"]
    feed(p, ring, script(("neutral", W / 200)), until="windows")  # one window, held
    # 0.5 s more arrives while the recogniser holds the only thread: no queue fills, the
    # source skips to the newest window when the thread comes back.
    ring.write(np.zeros((100, 2), dtype=np.int16),
               (ring.head + np.arange(100, dtype=np.int64)) * PERIOD_NS)
    gate.set()
    wait_until(lambda: p.stats.decisions == 2, "the newest window's decision")
    p.stop()
    assert p.stats.skipped_windows == 19 and sum(p.stats.dropped.values()) == 0
    assert [d.t_ns for d in sink.decisions] == [(W - 1) * PERIOD_NS, (ring.head - 1) * PERIOD_NS]


def test_threads_other_than_four_or_one_are_refused() -> None:
    with pytest.raises(ConfigError, match="threads must be 4 .* or 1 .*got 2"):
        make(threads=2)
