"""``edge-replay``: a recorded run's sensor stream through the pipeline again, decisions compared.

    edge-replay FILE.mcap [--fast] [--profile profiles/NAME.toml] [--json OUT.json] [--quiet]

Reads an ``edge-run --record`` file (``app.recording``; docs/recording.md) and runs the same
pipeline ``edge-run`` runs (acquisition -> recogniser -> decision layer -> mapper; no sensor,
no robots) with the recorded profile, or ``--profile``'s, on the recorded sensor stream:

- EMG: the raw samples, with their recorded arrival stamps and gaps, written into a sample
  ring of its own, read by ``RingWindows``;
- camera: the JPEG frames, decoded, put into a latest-frame slot of its own (stamped as
  recorded plus one shift, so ``max_age_ms`` sees them fresh), read by ``LatestFrames``.

On their original timing (the recorded spacing: inputs may be skipped under load, as they may
be live) or, with ``--fast``, as fast as the pipeline takes them, one input in flight at a
time and exactly the inputs the live run judged (the exact check; ``Feeder``).

The replayed decisions are matched to the recorded ones by the stamp of their input (the
window's newest sample, the frame) and compared in gesture, confidence (not for JPEG frames:
reported), command, reason and accepted gesture. It prints each difference and a summary, and
the live run's CPU from the diagnostics in the file; ``--json`` writes the comparison.

Exit status: 0 when the decisions are the same, 1 when they differ (as ``cmp``), 2 when the
replay could not run (a bad file, profile or model, a pipeline that failed or stalled), 130
after SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import statistics
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.profile import Profile, load_profile
from app.recording import (
    CAMERA_TOPIC,
    DECISIONS_TOPIC,
    DIAGNOSTICS_TYPE,
    EMG_TOPIC,
    METADATA,
    RECORDER_THREAD,
    STATS_METADATA,
    decision_record,
)
from app.run import EXIT_SIGNAL, EXIT_USER, load_model
from app.signals import Interrupted, signals_raise
from edge.acquisition import Acquired, Acquisition, LatestFrames, RingWindows
from edge.decision import DecisionLayer
from edge.errors import (
    ConfigError,
    DatasetError,
    DeviceTimeoutError,
    GestureEdgeError,
    ModelError,
)
from edge.frames import Frame, LatestFrame
from edge.pipeline import Pipeline, RecordingSink
from edge.recorder import SampleChunk
from edge.ringbuffer import SampleRing

EXIT_SAME, EXIT_DIFFER = 0, 1
# What is compared of each decision (the stage stamps are this run's own and always differ).
FIELDS = ("gesture", "confidence", "command", "reason", "accepted")
# Confidences are the model's float32 probabilities: the same model on the same machine gives
# the same bits. A difference below this is reported as none (another CPU may round otherwise).
CONFIDENCE_TOLERANCE = 1e-6
# --fast: the pipeline gets this long to judge one window before the replay gives up (a model
# takes milliseconds; a loaded 2-core machine seconds at worst).
WINDOW_TIMEOUT_S = 30.0
# After the last sample on original timing, the windows in flight get this long (as edge-run).
END_TAIL_S = 0.5
# How many differences are printed (all go into --json).
PRINT_DIFFERENCES = 20


@dataclass(frozen=True)
class RecordedFrame:
    """One recorded camera frame: its counter, its capture stamp (``time.monotonic_ns`` of
    the recording process) and its JPEG bytes."""

    index: int
    t_ns: int
    jpeg: bytes


@dataclass
class Recording:
    """What ``edge-replay`` needs of a file: the run's settings, its samples, its decisions."""

    path: Path
    metadata: dict[str, str]
    stats: dict[str, str]
    chunks: list[SampleChunk]
    decisions: list[dict[str, Any]]
    frames: list[RecordedFrame] = field(default_factory=list)
    #: Per second of the live run, from its diagnostics: (process %, edge-recorder thread %)
    #: of one core.
    cpu: list[tuple[float, float]] = field(default_factory=list)

    @property
    def samples(self) -> int:
        return sum(len(c.t_ns) for c in self.chunks)

    @property
    def stream(self) -> str:
        """What the sensor stream is, for the summary."""
        if self.frames:
            return f"{len(self.frames)} camera frames"
        return f"{self.samples} samples"

    def missing(self) -> int:
        """Samples the recording lost (index jumps between its chunks)."""
        lost, expected = 0, None
        for c in self.chunks:
            if expected is not None and c.first_index > expected:
                lost += c.first_index - expected
            expected = c.first_index + len(c.t_ns)
        return lost


def read_recording(path: Path) -> Recording:
    """Read an ``edge-run --record`` file; ``DatasetError`` saying what is wrong with it.

    Reads the whole file (a minute of EMG and decisions is about a megabyte of messages).
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    try:
        f = open(path, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise DatasetError(f"{path}: {exc.strerror}; give an edge-run --record file") from None
    with f:
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            metadata: dict[str, dict[str, str]] = {
                m.name: dict(m.metadata) for m in reader.iter_metadata()}
            offset = int(metadata.get(METADATA, {}).get("clock_offset_ns", 0))
            chunks: list[SampleChunk] = []
            decisions: list[dict[str, Any]] = []
            frames: list[RecordedFrame] = []
            cpu: list[tuple[float, float]] = []
            summary = reader.get_summary()
            # The diagnostics' topic is the profile's: found by its type.
            diagnostics = [] if summary is None else [
                c.topic for c in summary.channels.values()
                if summary.schemas[c.schema_id].name == DIAGNOSTICS_TYPE]
            for _, channel, raw, msg in reader.iter_decoded_messages(
                    topics=[EMG_TOPIC, DECISIONS_TOPIC, CAMERA_TOPIC, *diagnostics],
                    log_time_order=False):
                if channel.topic in diagnostics:
                    cpu += _cpu_of(msg)
                elif channel.topic == CAMERA_TOPIC:
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    frames.append(RecordedFrame(int(raw.sequence), stamp - offset,
                                                bytes(msg.data)))
                elif channel.topic == EMG_TOPIC:
                    t = np.asarray(msg.t_ns, dtype=np.int64)
                    data = np.asarray(msg.data, dtype=np.int64).reshape(len(t), msg.channels)
                    chunks.append(SampleChunk(int(msg.first_index), data, t,
                                              int(msg.lost_before), int(msg.gap_t_ns)))
                else:
                    decisions.append(json.loads(msg.data))
        except McapError as exc:
            raise DatasetError(f"{path} is not a readable MCAP file ({exc})") from None
    if METADATA not in metadata:
        raise DatasetError(f"{path} has no {METADATA!r} metadata: it was not written by"
                           " edge-run --record")
    if not chunks and not frames:
        raise DatasetError(f"{path} holds no sensor stream (neither {EMG_TOPIC} nor"
                           f" {CAMERA_TOPIC}); nothing to replay")
    chunks.sort(key=lambda c: c.first_index)
    frames.sort(key=lambda f: f.index)
    decisions.sort(key=lambda d: d["t_ns"])
    return Recording(path, metadata[METADATA], metadata.get(STATS_METADATA, {}), chunks,
                     decisions, frames, cpu)


def _cpu_of(diagnostics: Any) -> list[tuple[float, float]]:
    """(process %, recorder thread %) from one DiagnosticArray of the runtime, if it has them
    (``EdgeRosNode.publish_diagnostics``: ``cpu.process_percent``, ``cpu.<thread>``; a thread
    that used no CPU in that second is left out, so it counts 0)."""
    for status in diagnostics.status:
        values = {kv.key: kv.value for kv in status.values}
        if "cpu.process_percent" in values:
            return [(float(values["cpu.process_percent"]),
                     float(values.get(f"cpu.{RECORDER_THREAD}", 0.0)))]
    return []


class _Begun:
    """An ``Acquisition`` that tells the feeder when the pipeline's acquisition has begun
    (the live run's window grid starts at the ring's head then: sample 0)."""

    def __init__(self, inner: Acquisition) -> None:
        self.inner = inner
        self.reset_after_ns = inner.reset_after_ns
        self.begun = threading.Event()

    @property
    def skipped(self) -> int:
        return self.inner.skipped

    @skipped.setter
    def skipped(self, value: int) -> None:
        self.inner.skipped = value

    def begin(self) -> None:
        self.inner.begin()
        self.begun.set()

    def next(self, timeout_s: float) -> Acquired | None:
        return self.inner.next(timeout_s)


class _Lockstep:
    """Counts the pipeline's decisions, so a fast feeder can wait for each one."""

    def __init__(self) -> None:
        self._decided = 0
        self._cond = threading.Condition()
        self.stop = threading.Event()

    def on_decision(self, _decision: Any) -> None:
        """The pipeline's ``on_decision`` (transmission thread): one more input judged."""
        with self._cond:
            self._decided += 1
            self._cond.notify_all()

    def wait_judged(self, n: int, what: str) -> None:
        """Block until ``n`` inputs were judged; ``DeviceTimeoutError`` after
        ``WINDOW_TIMEOUT_S`` without progress."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._decided >= n, timeout=WINDOW_TIMEOUT_S):
                raise DeviceTimeoutError(f"the pipeline judged no {what} within"
                                         f" {WINDOW_TIMEOUT_S:g} s (recognition stalled or"
                                         " failed)")


def _begun(begun: threading.Event) -> None:
    if not begun.wait(WINDOW_TIMEOUT_S):
        raise DeviceTimeoutError(f"the pipeline's acquisition did not begin within"
                                 f" {WINDOW_TIMEOUT_S:g} s")


def _sleep_until(start_ns: int, offset_ns: int) -> None:
    wait = start_ns + offset_ns - time.monotonic_ns()
    if wait > 0:
        time.sleep(wait / 1e9)


class Feeder(_Lockstep):
    """Writes a recording's samples into ``ring``: on their original timing, or (``fast``)
    window by window, each after the pipeline judged the one before.

    With ``fast``, the windows are the ones the live run judged (its decisions' stamps, on
    this window and stride's grid): writing on to the next of them makes ``RingWindows`` skip
    the windows between exactly as the starved live reader did, so the decision layer sees the
    same sequence. When the recorded stamps do not fall on the grid (another window or stride)
    every window of the grid is judged (``grid_note`` says so).
    """

    def __init__(self, recording: Recording, ring: SampleRing, *, window: int, stride: int,
                 fast: bool, dtype: np.dtype) -> None:
        super().__init__()
        self.data = np.concatenate([c.data for c in recording.chunks]).astype(dtype)
        self.t_ns = np.concatenate([c.t_ns for c in recording.chunks])
        # Gaps by their position in the stream: (position, lost, t_ns).
        self.gaps: dict[int, tuple[int, int]] = {}
        pos = 0
        for c in recording.chunks:
            if c.lost_before:
                self.gaps[pos] = (c.lost_before, c.gap_t_ns)
            pos += len(c.t_ns)
        self.ring = ring
        self.window = window
        self.stride = stride
        self.fast = fast
        self.written = 0
        self.grid_note: str | None = None
        self.ends = self._judged_ends(recording) if fast else None

    def _judged_ends(self, recording: Recording) -> list[int] | None:
        """The sample counts at which the live run's judged windows ended, in order."""
        if not recording.decisions:
            return None
        ends: list[int] = []
        for d in recording.decisions:
            t = int(d["t_ns"])
            lo = int(np.searchsorted(self.t_ns, t, side="left"))
            hi = int(np.searchsorted(self.t_ns, t, side="right"))
            # The newest sample of a window ending at e is e - 1; equal stamps (a catch-up
            # burst) are told apart by the grid, which skips move by whole strides.
            grid = [p + 1 for p in range(lo, hi) if p + 1 >= self.window
                    and (p + 1 - self.window) % self.stride == 0
                    and (not ends or p + 1 > ends[-1])]
            if not grid:
                self.grid_note = (f"the recorded decision at t_ns {t} ends no window of this"
                                  f" window ({self.window}) and stride ({self.stride}); every"
                                  " window is judged instead of the live run's")
                return None
            ends.append(grid[0])
        return ends

    def _write_to(self, end: int) -> None:
        """Write samples ``written`` .. ``end - 1``, each recorded gap just before its sample."""
        while self.written < end:
            start = self.written
            if start in self.gaps:
                lost, t_gap = self.gaps[start]
                self.ring.mark_gap(lost, t_gap)
            later = [p for p in self.gaps if start < p < end]
            stop = min([end, *later])
            self.ring.write(self.data[start:stop], self.t_ns[start:stop])
            self.written = stop

    def run(self, begun: threading.Event) -> None:
        """Feed everything; blocks until the last sample is written (``--fast``: judged).

        ``DeviceTimeoutError`` when the pipeline judges no window for ``WINDOW_TIMEOUT_S``.
        """
        _begun(begun)
        n = len(self.t_ns)
        if self.fast:
            ends = self.ends if self.ends is not None else range(self.window, n + 1, self.stride)
            for k, end in enumerate(ends, start=1):
                if self.stop.is_set():
                    return
                self._write_to(end)
                self.wait_judged(k, f"window ending at sample {end}")
            self._write_to(n)
            return
        t_first = int(self.t_ns[0])
        start = time.monotonic_ns()
        while self.written < n and not self.stop.is_set():
            _sleep_until(start, int(self.t_ns[self.written]) - t_first)
            now_rec = t_first + time.monotonic_ns() - start
            # Everything that had arrived by now, in one write (as the driver's pairs do).
            self._write_to(max(self.written + 1,
                               int(np.searchsorted(self.t_ns, now_rec, side="right"))))


class FrameFeeder(_Lockstep):
    """Puts a recording's camera frames into ``slot``, stamped ``shift_ns`` later than
    recorded (the acquisition refuses frames older than ``max_age_ms`` by the clock, so they
    must look fresh): on their original spacing, or (``fast``) one at a time, each after the
    pipeline judged the one before, and then only the frames the live run judged (its
    decisions' stamps), so the decision layer sees the same sequence."""

    def __init__(self, recording: Recording, slot: LatestFrame, *, fast: bool,
                 rgb: bool) -> None:
        super().__init__()
        judged = {int(d["t_ns"]) for d in recording.decisions}
        frames = recording.frames
        if fast and judged:
            frames = [f for f in frames if f.t_ns in judged]
        self.frames = frames
        self.slot = slot
        self.fast = fast
        self.rgb = rgb
        self.shift_ns = 0

    def _image(self, frame: RecordedFrame) -> np.ndarray:
        import cv2

        image = cv2.imdecode(np.frombuffer(frame.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"recorded frame {frame.index} is not a decodable JPEG")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if self.rgb else image

    def run(self, begun: threading.Event) -> None:
        """Feed every frame; blocks until the last is put (``--fast``: judged)."""
        _begun(begun)
        if not self.frames:
            return
        t_first = self.frames[0].t_ns
        start = time.monotonic_ns()
        self.shift_ns = start - t_first
        for k, f in enumerate(self.frames, start=1):
            if self.stop.is_set():
                return
            image = self._image(f)  # decoded before its time comes, as a camera delivers it
            if not self.fast:
                _sleep_until(start, f.t_ns - t_first)
            t = f.t_ns + self.shift_ns
            self.slot.put(Frame(image, f.index, t, t))
            if self.fast:
                self.wait_judged(k, f"camera frame {f.index}")


@dataclass
class Difference:
    """One decision that differs: ``recorded`` or ``replayed`` is None when only one has it."""

    t_ns: int
    fields: list[str]
    recorded: dict[str, Any] | None
    replayed: dict[str, Any] | None


@dataclass
class Comparison:
    recorded: int
    replayed: int
    differences: list[Difference] = field(default_factory=list)
    #: The largest |confidence difference| over the matched decisions.
    max_confidence_delta: float = 0.0

    def by_field(self) -> dict[str, int]:
        counts: Counter[str] = Counter()
        for d in self.differences:
            counts.update(d.fields)
        return dict(counts)


def _same(name: str, a: Any, b: Any) -> bool:
    if name == "confidence":
        return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=CONFIDENCE_TOLERANCE)
    return bool(a == b)


def compare(recorded: list[dict[str, Any]], replayed: list[dict[str, Any]],
            fields: tuple[str, ...] = FIELDS) -> Comparison:
    """Match decisions by the stamp of their window's newest sample (in order among equal
    stamps) and compare ``fields``; a decision only one side has is a difference too."""
    def by_stamp(records: list[dict[str, Any]]) -> dict[int, list[dict[str, Any]]]:
        out: dict[int, list[dict[str, Any]]] = defaultdict(list)
        for r in records:
            out[int(r["t_ns"])].append(r)
        return out

    rec, rep = by_stamp(recorded), by_stamp(replayed)
    result = Comparison(len(recorded), len(replayed))
    for t in sorted(set(rec) | set(rep)):
        a, b = rec.get(t, []), rep.get(t, [])
        for i in range(max(len(a), len(b))):
            ra = a[i] if i < len(a) else None
            rb = b[i] if i < len(b) else None
            if ra is None or rb is None:
                result.differences.append(Difference(t, ["missing"], ra, rb))
                continue
            delta = abs(float(ra["confidence"]) - float(rb["confidence"]))
            result.max_confidence_delta = max(result.max_confidence_delta, delta)
            differ = [f for f in fields if not _same(f, ra.get(f), rb.get(f))]
            if differ:
                result.differences.append(Difference(t, differ, ra, rb))
    return result


def replay(recording: Recording, profile: Profile, *,
           fast: bool) -> tuple[list[dict[str, Any]], dict[str, Any], str | None]:
    """Run the recording's samples through ``profile``'s pipeline: the decisions' records,
    the pipeline's counters (``PipelineStats.as_dict``) and a note on the windows judged.

    Blocks for the recording's length on original timing; with ``fast`` about a millisecond
    or two per window.
    """
    model = load_model(profile)
    sensor = profile.sensor
    reset_after_ns = sensor.silence_reset_ms * 1_000_000
    feeder: Feeder | FrameFeeder
    if recording.frames:
        if not hasattr(sensor, "max_age_ms"):
            raise ConfigError(f"{recording.path} holds camera frames; the profile"
                              f" {profile.path.name} reads sensor kind {sensor.kind!r}")
        slot = LatestFrame()
        acquisition = _Begun(LatestFrames(slot, max_age_ms=sensor.max_age_ms,
                                          reset_after_ns=reset_after_ns))
        feeder = FrameFeeder(recording, slot, fast=fast,
                             rgb=getattr(sensor, "color", "rgb") == "rgb")
    else:
        channels = recording.chunks[0].data.shape[1]
        if int(getattr(sensor, "channels", -1)) != channels:
            raise ConfigError(f"{recording.path} holds {channels}-channel samples; the profile"
                              f" {profile.path.name} reads sensor kind {sensor.kind!r}"
                              f" ({getattr(sensor, 'channels', 'no')} channels)")
        stride = profile.pipeline.stride
        ring = SampleRing(max(int(profile.pipeline.ring_s * sensor.rate_hz),
                              model.window + stride), channels, sensor.dtype)
        acquisition = _Begun(RingWindows(ring, window=model.window, stride=stride,
                                         reset_after_ns=reset_after_ns))
        feeder = Feeder(recording, ring, window=model.window, stride=stride, fast=fast,
                        dtype=np.dtype(sensor.dtype))
    sink = RecordingSink()
    pipeline = Pipeline(
        acquisition, model.classifier, DecisionLayer(profile.decision_config(model.labels)),
        profile.mapper(stops_only=profile.signs_only), sink,
        queue_depth=profile.pipeline.queue_depth, threads=profile.pipeline.threads,
        join_timeout_s=profile.pipeline.join_timeout_s,
        on_decision=feeder.on_decision,
    )
    pipeline.start()
    try:
        feeder.run(acquisition.begun)
        if not fast:
            time.sleep(END_TAIL_S)
    finally:
        feeder.stop.set()
        alive = pipeline.stop(drain=True)
    if pipeline.failure is not None:
        raise ModelError(f"the pipeline failed while replaying: {type(pipeline.failure).__name__}:"
                         f" {pipeline.failure}")
    if alive:
        raise DeviceTimeoutError(f"pipeline threads did not stop: {alive}")
    shift = feeder.shift_ns if isinstance(feeder, FrameFeeder) else 0
    # Back on the recording's stamps, so the decisions match by them.
    records = [{**decision_record(d), "t_ns": d.t_ns - shift} for d in sink.decisions]
    note = feeder.grid_note if isinstance(feeder, Feeder) else None
    return records, pipeline.stats.as_dict(), note


def _describe(record: dict[str, Any] | None) -> str:
    if record is None:
        return "(none)"
    command = record.get("command")
    text = "-" if not command else (
        f"{command.get('type')}("
        + ", ".join(f"{k}={v}" for k, v in command.items() if k != "type") + ")")
    return (f"{record.get('gesture')} {float(record.get('confidence', math.nan)):.4f}"
            f" {text} ({record.get('reason')}; accepted {record.get('accepted')})")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="edge-replay",
        description="Replay an edge-run --record file through the pipeline and compare the"
                    " decisions with the recorded ones.")
    ap.add_argument("recording", type=Path, help="FILE.mcap from edge-run --record")
    ap.add_argument("--fast", action="store_true",
                    help="as fast as the pipeline takes the windows (every window judged)")
    ap.add_argument("--profile", type=Path,
                    help="run with this profile instead of the recorded one")
    ap.add_argument("--json", type=Path, help="write the comparison here")
    ap.add_argument("--quiet", action="store_true", help="print only the summary")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-replay``; returns the exit status (see the module docstring)."""
    args = _parser().parse_args(argv)
    try:
        with signals_raise():
            return _main(args)
    except Interrupted as exc:
        print(f"edge-replay: stopped by {exc}", file=sys.stderr)
        return EXIT_SIGNAL
    except ImportError as exc:
        print(f"edge-replay: needs the mcap packages ({exc}); install the record extra:"
              " pip install '.[record]'", file=sys.stderr)
        return EXIT_USER
    except GestureEdgeError as exc:
        print(f"edge-replay: {exc}", file=sys.stderr)
        return EXIT_USER


def _main(args: argparse.Namespace) -> int:
    recording = read_recording(args.recording)
    meta = recording.metadata
    if args.profile is not None:
        profile_path = args.profile
    else:
        profile_path = Path(meta.get("profile", ""))
        if not profile_path.is_file():
            raise ConfigError(f"the recorded profile {profile_path} is not there; pass"
                              " --profile profiles/NAME.toml")
        if hashlib.sha256(profile_path.read_bytes()).hexdigest() != meta.get("profile_sha256"):
            print(f"edge-replay: note: {profile_path} changed since the recording",
                  file=sys.stderr)
    profile = load_profile(profile_path)
    replayed, stats, note = replay(recording, profile, fast=args.fast)
    if note:
        print(f"edge-replay: note: {note}")
    # Windows after the live run's last decision were never judged live (it was stopping):
    # they are counted, not compared.
    last = recording.decisions[-1]["t_ns"] if recording.decisions else None
    after_end = [r for r in replayed if last is not None and r["t_ns"] > last]
    # JPEG frames are not the frames the model saw live: their confidences differ a little,
    # so for a camera the decisions are compared and the confidence is reported beside them.
    fields = tuple(f for f in FIELDS if f != "confidence") if recording.frames else FIELDS
    result = compare(recording.decisions,
                     [r for r in replayed if last is None or r["t_ns"] <= last], fields)
    t0 = recording.frames[0].t_ns if recording.frames else int(recording.chunks[0].t_ns[0])
    if not args.quiet:
        for d in result.differences[:PRINT_DIFFERENCES]:
            print(f"{(d.t_ns - t0) / 1e9:8.3f} s  {','.join(d.fields)}: recorded"
                  f" {_describe(d.recorded)} | replayed {_describe(d.replayed)}")
        if len(result.differences) > PRINT_DIFFERENCES:
            print(f"... {len(result.differences) - PRINT_DIFFERENCES} more (--json has all)")
    live = json.loads(recording.stats.get("pipeline", "{}") or "{}")
    mode = "fast" if args.fast else "original timing"
    if recording.cpu:
        process = statistics.median(c[0] for c in recording.cpu)
        writer = statistics.median(c[1] for c in recording.cpu)
        print(f"edge-replay: the live run's CPU (its diagnostics, median of"
              f" {len(recording.cpu)} s): process {process:.1f} %, {RECORDER_THREAD} thread"
              f" {writer:.1f} % of one core")
    print(f"edge-replay: {recording.path}: {recording.stream}, {result.recorded}"
          f" recorded decisions ({meta.get('model')}), {result.replayed} replayed ({mode},"
          f" profile {profile.path}, model {profile.manifest_path.parent.name}/"
          f"{profile.model.variant})")
    if after_end:
        print(f"edge-replay: note: {len(after_end)} windows after the live run's last decision"
              " (it was stopping) are not compared")
    missing = recording.missing()
    skipped_live, dropped_live = live.get("skipped_windows", 0), live.get("dropped") or {}
    if skipped_live or any(dropped_live.values()):
        print(f"edge-replay: note: the live run skipped {skipped_live} windows (its machine fell"
              f" behind) and its queues dropped {dropped_live};"
              + (" --fast judged the windows it judged" if args.fast and note is None else
                 " decisions around them may differ (--fast judges the same windows)"))
    if missing:
        print(f"edge-replay: note: the recording lost {missing} samples (its writer fell"
              " behind); decisions around them may differ")
    if not args.fast and (stats["skipped_windows"] or any(stats["dropped"].values())):
        print(f"edge-replay: note: this replay skipped {stats['skipped_windows']} windows and"
              f" dropped {stats['dropped']} (this machine fell behind the original timing;"
              " --fast judges the live run's windows)")
    if recording.frames:
        print(f"edge-replay: note: the frames are JPEG (lossy), so confidences are not"
              f" compared; the largest difference is {result.max_confidence_delta:.4f}")
    if result.differences:
        print(f"edge-replay: {len(result.differences)} decisions differ"
              f" (by field: {result.by_field()})")
    else:
        print("edge-replay: no differences")
    if args.json is not None:
        doc = {"recording": str(recording.path), "profile": str(profile.path), "mode": mode,
               "recorded": result.recorded, "replayed": result.replayed,
               "by_field": result.by_field(), "recording_missing_samples": missing,
               "after_end": len(after_end), "compared": list(fields),
               "max_confidence_delta": result.max_confidence_delta,
               "differences": [d.__dict__ for d in result.differences]}
        args.json.write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")
    return EXIT_DIFFER if result.differences else EXIT_SAME


if __name__ == "__main__":
    sys.exit(main())
