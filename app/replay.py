"""``edge-replay``: a recorded run's sensor stream through the pipeline again, decisions compared.

    edge-replay FILE.mcap [--fast] [--profile profiles/NAME.toml] [--json OUT.json] [--quiet]

Reads an ``edge-run --record`` file (``app.recording``; docs/recording.md), writes its raw EMG
samples, with their recorded arrival stamps and gaps, into a sample ring of its own, and runs
the same pipeline ``edge-run`` runs (``RingWindows`` -> recogniser -> decision layer -> mapper;
no sensor, no robots) with the recorded profile, or ``--profile``'s. Samples are written on
their original timing (the recorded spacing of arrivals: windows may be skipped under load, as
they may be live) or, with ``--fast``, as fast as the pipeline takes them, one window in flight
at a time, so every window the live run's grid had is judged (the exact check).

The replayed decisions are matched to the recorded ones by the stamp of the window's newest
sample (the very stamps the recording holds) and compared in gesture, confidence, command,
reason and accepted gesture. It prints each difference and a summary; ``--json`` writes them.

Exit status: 0 when the decisions are the same, 1 when they differ (as ``cmp``), 2 for what the
user must fix (file, profile, model), 130 after SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.profile import Profile, load_profile
from app.recording import DECISIONS_TOPIC, EMG_TOPIC, METADATA, STATS_METADATA, decision_record
from app.run import EXIT_SIGNAL, EXIT_USER, load_model
from app.signals import Interrupted, signals_raise
from edge.acquisition import Acquired, RingWindows
from edge.decision import DecisionLayer
from edge.errors import (
    ConfigError,
    DatasetError,
    DeviceTimeoutError,
    GestureEdgeError,
    ModelError,
)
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


@dataclass
class Recording:
    """What ``edge-replay`` needs of a file: the run's settings, its samples, its decisions."""

    path: Path
    metadata: dict[str, str]
    stats: dict[str, str]
    chunks: list[SampleChunk]
    decisions: list[dict[str, Any]]

    @property
    def samples(self) -> int:
        return sum(len(c.t_ns) for c in self.chunks)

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
            chunks: list[SampleChunk] = []
            decisions: list[dict[str, Any]] = []
            for _, channel, _, msg in reader.iter_decoded_messages(
                    topics=[EMG_TOPIC, DECISIONS_TOPIC], log_time_order=False):
                if channel.topic == EMG_TOPIC:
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
    if not chunks:
        raise DatasetError(f"{path} holds no {EMG_TOPIC} samples; edge-replay replays EMG"
                           " recordings (a camera run's frames are not recorded yet)")
    chunks.sort(key=lambda c: c.first_index)
    decisions.sort(key=lambda d: d["t_ns"])
    return Recording(path, metadata[METADATA], metadata.get(STATS_METADATA, {}), chunks,
                     decisions)


class _Begun:
    """An ``Acquisition`` that tells the feeder when the pipeline's acquisition has begun
    (the live run's window grid starts at the ring's head then: sample 0)."""

    def __init__(self, inner: RingWindows) -> None:
        self.inner = inner
        self.begun = threading.Event()

    @property
    def reset_after_ns(self) -> int:
        return self.inner.reset_after_ns

    @property
    def skipped(self) -> int:
        return self.inner.skipped

    def begin(self) -> None:
        self.inner.begin()
        self.begun.set()

    def next(self, timeout_s: float) -> Acquired | None:
        return self.inner.next(timeout_s)


class Feeder:
    """Writes a recording's samples into ``ring``: on their original timing, or (``fast``)
    window by window, each after the pipeline judged the one before."""

    def __init__(self, recording: Recording, ring: SampleRing, *, window: int, stride: int,
                 fast: bool, dtype: np.dtype) -> None:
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
        self._decided = 0
        self._cond = threading.Condition()
        self.stop = threading.Event()

    def on_decision(self, _decision: Any) -> None:
        """The pipeline's ``on_decision`` (transmission thread): one more window judged."""
        with self._cond:
            self._decided += 1
            self._cond.notify_all()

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
        if not begun.wait(WINDOW_TIMEOUT_S):
            raise DeviceTimeoutError(f"the pipeline's acquisition did not begin within"
                                     f" {WINDOW_TIMEOUT_S:g} s")
        n = len(self.t_ns)
        if self.fast:
            k = 0
            end = self.window
            while end <= n and not self.stop.is_set():
                self._write_to(end)
                with self._cond:
                    if not self._cond.wait_for(lambda k=k: self._decided > k,
                                               timeout=WINDOW_TIMEOUT_S):
                        raise DeviceTimeoutError(
                            f"the pipeline judged no window ending at sample {end} within"
                            f" {WINDOW_TIMEOUT_S:g} s (recognition stalled or failed)")
                k += 1
                end += self.stride
            self._write_to(n)
            return
        t_first = int(self.t_ns[0])
        start = time.monotonic_ns()
        while self.written < n and not self.stop.is_set():
            due = start + int(self.t_ns[self.written]) - t_first
            wait = due - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            now_rec = t_first + time.monotonic_ns() - start
            # Everything that had arrived by now, in one write (as the driver's pairs do).
            self._write_to(max(self.written + 1,
                               int(np.searchsorted(self.t_ns, now_rec, side="right"))))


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

    def by_field(self) -> dict[str, int]:
        counts: Counter[str] = Counter()
        for d in self.differences:
            counts.update(d.fields)
        return dict(counts)


def _same(name: str, a: Any, b: Any) -> bool:
    if name == "confidence":
        return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=CONFIDENCE_TOLERANCE)
    return bool(a == b)


def compare(recorded: list[dict[str, Any]], replayed: list[dict[str, Any]]) -> Comparison:
    """Match decisions by the stamp of their window's newest sample (in order among equal
    stamps) and compare ``FIELDS``; a decision only one side has is a difference too."""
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
            fields = [f for f in FIELDS if not _same(f, ra.get(f), rb.get(f))]
            if fields:
                result.differences.append(Difference(t, fields, ra, rb))
    return result


def replay(recording: Recording, profile: Profile, *,
           fast: bool) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run the recording's samples through ``profile``'s pipeline: the decisions' records and
    the pipeline's counters (``PipelineStats.as_dict``).

    Blocks for the recording's length on original timing; with ``fast`` about a millisecond
    or two per window.
    """
    model = load_model(profile)
    sensor = profile.sensor
    channels = recording.chunks[0].data.shape[1]
    if int(sensor.channels) != channels:
        raise ConfigError(f"{recording.path} holds {channels}-channel samples; the profile"
                          f" {profile.path.name} reads {sensor.channels} channels")
    stride = profile.pipeline.stride
    ring = SampleRing(max(int(profile.pipeline.ring_s * sensor.rate_hz), model.window + stride),
                      channels, sensor.dtype)
    acquisition = _Begun(RingWindows(ring, window=model.window, stride=stride,
                                     reset_after_ns=sensor.silence_reset_ms * 1_000_000))
    feeder = Feeder(recording, ring, window=model.window, stride=stride, fast=fast,
                    dtype=np.dtype(sensor.dtype))
    sink = RecordingSink()
    pipeline = Pipeline(
        acquisition, model.classifier, DecisionLayer(profile.decision_config(model.labels)),
        profile.mapper(stops_only=profile.signs_only), sink,
        queue_depth=profile.pipeline.queue_depth, join_timeout_s=profile.pipeline.join_timeout_s,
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
    return [decision_record(d) for d in sink.decisions], pipeline.stats.as_dict()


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
    replayed, stats = replay(recording, profile, fast=args.fast)
    # Windows after the live run's last decision were never judged live (it was stopping):
    # they are counted, not compared.
    last = recording.decisions[-1]["t_ns"] if recording.decisions else None
    after_end = [r for r in replayed if last is not None and r["t_ns"] > last]
    result = compare(recording.decisions,
                     [r for r in replayed if last is None or r["t_ns"] <= last])
    t0 = int(recording.chunks[0].t_ns[0])
    if not args.quiet:
        for d in result.differences[:PRINT_DIFFERENCES]:
            print(f"{(d.t_ns - t0) / 1e9:8.3f} s  {','.join(d.fields)}: recorded"
                  f" {_describe(d.recorded)} | replayed {_describe(d.replayed)}")
        if len(result.differences) > PRINT_DIFFERENCES:
            print(f"... {len(result.differences) - PRINT_DIFFERENCES} more (--json has all)")
    live = json.loads(recording.stats.get("pipeline", "{}") or "{}")
    mode = "fast" if args.fast else "original timing"
    print(f"edge-replay: {recording.path}: {recording.samples} samples, {result.recorded}"
          f" recorded decisions ({meta.get('model')}), {result.replayed} replayed ({mode},"
          f" profile {profile.path}, model {profile.manifest_path.parent.name}/"
          f"{profile.model.variant})")
    if after_end:
        print(f"edge-replay: note: {len(after_end)} windows after the live run's last decision"
              " (it was stopping) are not compared")
    missing = recording.missing()
    if missing or live.get("skipped_windows") or any((live.get("dropped") or {}).values()):
        print(f"edge-replay: note: the live run skipped {live.get('skipped_windows', 0)} windows"
              f" and dropped {live.get('dropped', {})}; the recording lost {missing} samples:"
              " decisions there differ for that reason")
    if stats["skipped_windows"] or any(stats["dropped"].values()):
        print(f"edge-replay: note: this replay skipped {stats['skipped_windows']} windows and"
              f" dropped {stats['dropped']} (the machine fell behind the original timing;"
              " --fast judges every window)")
    if result.differences:
        print(f"edge-replay: {len(result.differences)} decisions differ"
              f" (by field: {result.by_field()})")
    else:
        print("edge-replay: no differences")
    if args.json is not None:
        doc = {"recording": str(recording.path), "profile": str(profile.path), "mode": mode,
               "recorded": result.recorded, "replayed": result.replayed,
               "by_field": result.by_field(), "recording_missing_samples": missing,
               "after_end": len(after_end),
               "differences": [d.__dict__ for d in result.differences]}
        args.json.write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")
    return EXIT_DIFFER if result.differences else EXIT_SAME


if __name__ == "__main__":
    sys.exit(main())
