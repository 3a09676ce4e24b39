"""Recording (``edge-run --record``, ``app.recording``, ``edge.recorder``) and the replay's
comparison, without processes: message definitions, the ring tap, the bounded writer, a
stalled disk under a running pipeline, and ``edge-replay``'s matching of decisions."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.recording import DECISIONS_TOPIC, EMG_TOPIC, STATS_METADATA, McapRecorder
from app.replay import compare
from app.run import BesideSinks
from drivers.ros.msgdefs import SEPARATOR, field_types, message_definition
from edge.acquisition import RingWindows
from edge.decision import DecisionConfig, DecisionLayer
from edge.mapping import DEFAULT_MAPS, SHARED7_LABELS, DriveLimits, GestureMapper
from edge.pipeline import NullSink, Pipeline
from edge.recorder import BackgroundWriter, RingTap
from edge.ringbuffer import SampleRing

WAIT_S = 20.0  # an upper bound for a thread to catch up on a loaded machine; not a speed goal


def wait_until(cond: object, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():  # type: ignore[operator]
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.002)


# ---- message definitions -------------------------------------------------------------------


def test_complete_definition_lists_each_used_type_once_after_the_delimiter() -> None:
    text = message_definition("trajectory_msgs/msg/JointTrajectory")
    parts = text.split(SEPARATOR + "\n")
    assert parts[0].rstrip().endswith("JointTrajectoryPoint[] points")
    names = [p.splitlines()[0] for p in parts[1:]]
    assert names == ["MSG: std_msgs/msg/Header", "MSG: builtin_interfaces/msg/Time",
                     "MSG: trajectory_msgs/msg/JointTrajectoryPoint",
                     "MSG: builtin_interfaces/msg/Duration"]


def test_an_action_goal_is_the_first_section_of_the_action_file() -> None:
    text = message_definition("control_msgs/action/GripperCommand_Goal")
    assert text.splitlines()[0] == "GripperCommand command"
    assert "MSG: control_msgs/msg/GripperCommand" in text
    assert "reached_goal" not in text  # the result and feedback sections are not the goal


def test_field_types_skip_primitives_constants_and_bounds() -> None:
    text = ("# comment\nbyte OK=0\nstring<=8 name\nint32[4] a\nPoint[] pts  # same package\n"
            "std_msgs/Header header\nfloat64[<=3] b\n")
    assert field_types(text, "geometry_msgs") == ["geometry_msgs/msg/Point",
                                                  "std_msgs/msg/Header"]


def test_a_missing_definition_names_the_package_to_install() -> None:
    from edge.errors import ConfigError

    with pytest.raises(ConfigError, match="install the ROS 2 package no_such_msgs"):
        message_definition("no_such_msgs/msg/Thing")


# ---- ring tap and bounded writer -----------------------------------------------------------


def test_ring_tap_reads_every_sample_once_and_opens_a_chunk_at_each_gap() -> None:
    ring = SampleRing(64, 2)
    tap = RingTap(ring, max_chunk=4)
    ring.write(np.arange(12).reshape(6, 2), np.arange(6) * 10)
    ring.mark_gap(3, 55)
    ring.write(np.arange(4).reshape(2, 2), np.array([60, 70]))
    chunks = tap.pull()
    assert [(c.first_index, len(c.t_ns), c.lost_before) for c in chunks] == [
        (0, 4, 0), (4, 2, 0), (6, 2, 3)]
    assert chunks[2].gap_t_ns == 55
    assert tap.pull() == []
    ring.write(np.zeros((70, 2)), np.arange(70) + 100)  # 78 written, 64 held: 6 unread ones lost
    chunks = tap.pull()
    assert tap.overwritten == 6
    assert chunks[0].first_index == 14
    assert sum(len(c.t_ns) for c in chunks) == 64


def test_a_stalled_writer_drops_and_counts_and_keeps_the_order_of_what_it_wrote() -> None:
    release = threading.Event()
    written: list[int] = []

    def write(item: int) -> None:
        release.wait(WAIT_S)
        written.append(item)

    w: BackgroundWriter[int] = BackgroundWriter(write, capacity=5)
    w.start()
    accepted = [i for i in range(40) if w.offer(i, "n")]  # never blocks
    assert w.dropped["n"] == 40 - len(accepted) >= 34  # one in the writer, five queued
    release.set()
    assert w.close(WAIT_S)
    assert written == accepted == sorted(accepted)
    assert w.written["n"] == len(accepted)


def test_a_failing_write_is_kept_and_what_follows_is_counted_as_dropped() -> None:
    def write(item: int) -> None:
        raise OSError(28, "No space left on device")

    w: BackgroundWriter[int] = BackgroundWriter(write, capacity=8)
    w.start()
    w.offer(1, "n")
    wait_until(lambda: w.error is not None, "the write error")
    assert not w.offer(2, "n")
    assert w.close(WAIT_S) and not w.finished
    assert w.dropped["n"] == 2 and isinstance(w.error, OSError)


# ---- a stalled disk under a running pipeline -----------------------------------------------


class StallingFile(io.BytesIO):
    """A file whose writes block while ``stalled`` is clear (a disk that stops answering)."""

    def __init__(self) -> None:
        super().__init__()
        self.running = threading.Event()
        self.running.set()
        self.blocked = threading.Event()

    def write(self, b: object) -> int:  # type: ignore[override]
        if not self.running.is_set():
            self.blocked.set()
            self.running.wait(WAIT_S * 3)
        return super().write(b)  # type: ignore[arg-type]


class OneHot:
    """Class index from channel 0 of the newest sample, confident."""

    def predict(self, window: np.ndarray) -> np.ndarray:
        p = np.full(len(SHARED7_LABELS), 0.01)
        p[int(window[-1, 0]) % len(SHARED7_LABELS)] = 0.94
        return p


def test_a_stalled_disk_costs_counted_drops_never_a_blocked_pipeline(tmp_path: Path) -> None:
    ring = SampleRing(8192, 2)
    out = StallingFile()
    # Small chunks and queue: the stall reaches the file at once and the queue fills fast.
    recorder = McapRecorder(tmp_path / "x.mcap", {"format": "test"}, ring=ring, output=out,
                            chunk_size=512, queue_items=16)
    recorder.start()
    cfg = DecisionConfig(labels=SHARED7_LABELS, rest=("neutral",), vote_window=3)
    pipeline = Pipeline(
        RingWindows(ring, window=10, stride=5, reset_after_ns=260_000_000), OneHot(),
        DecisionLayer(cfg), GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()),
        BesideSinks(NullSink(), [recorder]))
    pipeline.start()
    t_ns = [0]

    def feed(windows: int) -> None:
        """Write a window's worth, then a stride at a time, each once the pipeline judged the
        one before (no window skipped: the test waits for the pipeline, not for a time)."""
        for _ in range(windows):
            done = pipeline.stats.decisions
            for _ in range(10 if ring.head == 0 else 5):
                t_ns[0] += 5_000_000
                ring.write(np.array([[0, 0]]), t_ns[0])
            wait_until(lambda done=done: pipeline.stats.decisions > done, "a decision")

    feed(20)
    out.running.clear()  # the disk stalls
    for _ in range(500):  # the writer blocks once its next chunk (512 bytes) is full
        if out.blocked.is_set():
            break
        feed(1)
    assert out.blocked.is_set(), "the writer never reached the stalled disk"
    blocked_at = pipeline.stats.decisions
    feed(120)  # 120 more windows while the disk is stalled: the pipeline goes on
    assert pipeline.stats.decisions >= blocked_at + 120
    stalled = recorder.stats()
    assert stalled.dropped.get("decisions", 0) > 0
    out.running.set()  # the disk answers again
    feed(10)
    pipeline.stop(drain=True)
    stats = recorder.close(WAIT_S)
    assert stats.closed, stats.line()
    assert stats.written["decisions"] + stats.dropped["decisions"] == pipeline.stats.decisions
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    reader = make_reader(io.BytesIO(out.getvalue()), decoder_factories=[DecoderFactory()])
    stamps = [json.loads(m.data)["t_ns"] for _, _, _, m in
              reader.iter_decoded_messages(topics=[DECISIONS_TOPIC], log_time_order=False)]
    assert len(stamps) == stats.written["decisions"]
    assert stamps == sorted(stamps)  # what was written kept its order
    samples = sum(len(m.t_ns) for _, _, _, m in reader.iter_decoded_messages(
        topics=[EMG_TOPIC], log_time_order=False))
    assert samples == ring.head  # the ring bridged the stall: no sample lost
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta[STATS_METADATA]["dropped"])["decisions"] == stats.dropped["decisions"]


# ---- the replay's comparison ---------------------------------------------------------------


def _record(t: int, gesture: str = "neutral", command: object = None) -> dict[str, object]:
    return {"t_ns": t, "gesture": gesture, "confidence": 0.9, "command": command,
            "reason": "rest", "accepted": "neutral"}


def test_compare_finds_nothing_in_equal_runs_and_each_kind_of_difference() -> None:
    recorded = [_record(1), _record(2), _record(2, "hand_close"), _record(3)]
    assert compare(recorded, [dict(r) for r in recorded]).differences == []
    replayed = [_record(1), _record(2), _record(2, "hand_open"), _record(4)]
    replayed[0]["confidence"] = 0.95
    diffs = compare(recorded, replayed).differences
    assert [(d.t_ns, d.fields) for d in diffs] == [
        (1, ["confidence"]), (2, ["gesture"]), (3, ["missing"]), (4, ["missing"])]
    assert diffs[2].replayed is None and diffs[3].recorded is None


def test_a_key_with_a_limit_is_dropped_below_the_queue_capacity() -> None:
    release = threading.Event()
    w: BackgroundWriter[int] = BackgroundWriter(lambda item: release.wait(WAIT_S),
                                                capacity=100, limits={"frames": 3})
    offered = [w.offer(i, "frames") for i in range(10)]
    assert offered == [True] * 3 + [False] * 7  # not started: nothing leaves the queue
    assert w.offer(0, "decisions")  # other keys still fit
    assert w.dropped == {"frames": 7}
    release.set()
    w.start()
    assert w.close(WAIT_S) and w.written == {"frames": 3, "decisions": 1}


def test_every_frame_put_into_the_slot_reaches_its_listeners() -> None:
    from edge.frames import Frame, LatestFrame

    slot = LatestFrame()
    seen: list[int] = []
    slot.listeners.append(lambda f: seen.append(f.index))
    image = np.zeros((2, 2, 3), np.uint8)
    for i in (0, 1, 2, 5):
        slot.put(Frame(image, i, i, i))
    assert slot.read(0.0) is not None  # the reader took only the newest
    assert seen == [0, 1, 2, 5]


def test_fast_replay_judges_exactly_the_windows_the_live_run_judged() -> None:
    from app.replay import Feeder, Recording, _Begun
    from edge.pipeline import RecordingSink
    from edge.recorder import SampleChunk

    t = 1_000_000_000 + np.arange(200, dtype=np.int64) * 5_000_000
    data = np.zeros((200, 2), dtype=np.int64)
    # The live reader was starved twice: windows ending at 20, 25 and at 40..55 were skipped.
    ends = [10, 15, 30, 35, 60, 65, 70]
    decisions = [{"t_ns": int(t[e - 1])} for e in ends]
    chunks = [SampleChunk(i, data[i:i + 50], t[i:i + 50]) for i in range(0, 200, 50)]
    recording = Recording(Path("x.mcap"), {}, {}, chunks, decisions)
    ring = SampleRing(1024, 2)
    feeder = Feeder(recording, ring, window=10, stride=5, fast=True, dtype=np.dtype(np.int16))
    assert feeder.ends == ends
    acquisition = _Begun(RingWindows(ring, window=10, stride=5, reset_after_ns=260_000_000))
    sink = RecordingSink()
    cfg = DecisionConfig(labels=SHARED7_LABELS, rest=("neutral",), vote_window=3)
    pipeline = Pipeline(acquisition, OneHot(), DecisionLayer(cfg),
                        GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()), sink,
                        on_decision=feeder.on_decision)
    pipeline.start()
    try:
        feeder.run(acquisition.begun)
    finally:
        pipeline.stop(drain=True)
    judged = [d.t_ns for d in sink.decisions]
    assert judged[:len(ends)] == [d["t_ns"] for d in decisions]
    assert pipeline.stats.skipped_windows >= 2 + 4
    # Stamps that end no window of this grid: every window is judged, and it says so.
    other = Feeder(recording, SampleRing(1024, 2), window=12, stride=5, fast=True,
                   dtype=np.dtype(np.int16))
    assert other.ends is None and other.grid_note is not None


def test_offered_qos_is_rosbag2s_string_form_of_the_profile() -> None:
    import yaml

    from drivers.ros import qos
    from drivers.ros.msgdefs import offered_qos_yaml

    (latched,) = yaml.safe_load(offered_qos_yaml(qos.ROBOT_STATUS_LATCHED))
    assert latched["history"] == "keep_last" and latched["depth"] == 1
    assert latched["reliability"] == "reliable"
    assert latched["durability"] == "transient_local"
    assert latched["deadline"] == {"sec": 0, "nsec": 0}
    (sensor,) = yaml.safe_load(offered_qos_yaml(qos.LATEST_STATE))
    assert sensor["reliability"] == "best_effort" and sensor["depth"] == 4
    (default,) = yaml.safe_load(offered_qos_yaml(None))
    assert (default["reliability"], default["depth"]) == ("reliable", 10)


def test_an_unwritable_record_path_stops_edge_run_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.run import EXIT_USER, main

    profile = Path(__file__).resolve().parents[1] / "profiles" / "dev-2core.toml"
    status = main(["--profile", str(profile), "--no-robots",
                   "--record", str(tmp_path / "missing" / "run.mcap")])
    assert status == EXIT_USER
    err = capsys.readouterr().err
    assert "--record" in err and "missing" in err and "writable" in err


@pytest.mark.parametrize("fast", [True, False])
def test_the_feeder_writes_every_sample_with_its_stamp_and_gap_in_either_mode(fast: bool) -> None:
    from app.replay import Feeder, Recording
    from edge.recorder import SampleChunk

    t = 5_000_000 * np.arange(1, 61, dtype=np.int64)  # 0.3 s at 200 Hz
    data = np.arange(120, dtype=np.int64).reshape(60, 2)
    chunks = [SampleChunk(0, data[:25], t[:25]),
              SampleChunk(25, data[25:], t[25:], lost_before=4, gap_t_ns=int(t[24]) + 1)]
    ring = SampleRing(256, 2)
    feeder = Feeder(Recording(Path("x.mcap"), {}, {}, chunks, []), ring, window=10, stride=5,
                    fast=fast, dtype=np.dtype(np.int16))
    begun = threading.Event()
    begun.set()
    if fast:
        # No pipeline here: count each window as judged once its samples are in the ring.
        judge = threading.Thread(target=lambda: [
            (ring.wait_for(e - 1, WAIT_S), feeder.on_decision(None))
            for e in range(10, 61, 5)], daemon=True)
        judge.start()
    feeder.run(begun)
    assert ring.head == 60
    got = ring.read(0, 60)
    assert got.t_ns.tolist() == t.tolist()
    assert got.data.tolist() == data.tolist()
    assert [(g.index, g.lost, g.t_ns) for g in ring.gaps()] == [(25, 4, int(t[24]) + 1)]
