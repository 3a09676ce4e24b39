"""``edge-run --record FILE.mcap``: the run as a rosbag2-compatible MCAP file.

What goes in (docs/recording.md has the full description):

- ``/gesture_edge/emg`` (``gesture_edge_msgs/msg/EmgSamples``, a definition of this package,
  ``EMG_DEFINITION``): every raw sample of the armband's ring with its arrival stamp and the
  driver's gaps, in chunks, read from the ring by the writer thread (``edge.recorder.RingTap``);
- ``/gesture_edge/camera/compressed`` (``sensor_msgs/msg/CompressedImage``, JPEG) for a camera:
  every frame put into its latest-frame slot (``LatestFrame.listeners``), stamped with its
  capture time, JPEG-encoded on the writer thread; the MCAP sequence is the frame counter;
- ``/gesture_edge/decisions`` (``std_msgs/msg/String``, one JSON object per pipeline decision,
  as the sink beside the ROS sink saw it);
- every message the ROS node published (trajectories, twists, gripper goals, events,
  diagnostics) on its own topic with the real ``ros2msg`` definition of its type
  (``drivers.ros.msgdefs``), CDR-serialised by rclpy as it went on the wire.

Everything is written by one thread (``edge.recorder.BackgroundWriter``) from a bounded queue:
the pipeline, the ROS node and the executor only queue, a slow disk costs counted drops, and
``close`` writes the summary and index (MCAP's footer) so the file opens after SIGINT/SIGTERM.

Times: MCAP's ``log_time`` is nanoseconds since the Unix epoch (what rosbag2 and Foxglove
expect). The runtime stamps with ``time.monotonic_ns``; the recording maps them with one offset
measured when it opens (``clock_offset_ns`` in the ``gesture_edge`` metadata), so the file's
times keep the monotonic clock's order and spacing, and the monotonic stamps themselves are in
the messages (``t_ns``) for replay.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from app.report import decision_json
from edge.decision import Decision
from edge.errors import ConfigError
from edge.frames import Frame, LatestFrame
from edge.recorder import BackgroundWriter, RingTap, SampleChunk
from edge.ringbuffer import SampleRing

EMG_TOPIC = "/gesture_edge/emg"
CAMERA_TOPIC = "/gesture_edge/camera/compressed"
IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
# JPEG quality of recorded frames: 90 keeps a hand's edges (the landmark networks look at them)
# at a few milliseconds per 640x480 frame on these CPUs.
JPEG_QUALITY = 90
# Camera frames waiting for the disk, at most: 2 s at 15 fps, 28 MB of 640x480 RGB (a frame is
# queued raw and encoded by the writer); beyond that the newest are dropped and counted.
FRAME_ITEMS = 30
# The ring is read this often: bigger chunks, fewer messages (the ring holds 10 s).
RING_POLL_S = 0.05
DECISIONS_TOPIC = "/gesture_edge/decisions"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
# The writer thread's name (its CPU is in the diagnostics as cpu.<name>).
RECORDER_THREAD = "edge-recorder"
EMG_TYPE = "gesture_edge_msgs/msg/EmgSamples"
STRING_TYPE = "std_msgs/msg/String"
METADATA = "gesture_edge"  # the run's settings, written when the file opens
STATS_METADATA = "gesture_edge_stats"  # counts and drops, written when it closes
# Samples per EMG message at most: 50 at 200 Hz is 250 ms, short enough to plot as it streams.
EMG_CHUNK = 50
# Items waiting for the disk: about 20 s of decisions, ROS messages and diagnostics at the
# demo's rates (40 decisions and about 45 messages a second); beyond that the newest are
# dropped and counted. The EMG does not wait here: the sensor's ring is its buffer.
QUEUE_ITEMS = 2048
# How long close() waits for the writer to write the queue and the footer before giving up
# (a stalled disk must not keep the robots' process from exiting).
CLOSE_TIMEOUT_S = 10.0

EMG_DEFINITION = """\
# Raw samples of one EMG sensor (a Myo armband) as they arrived, in ring order.
# gesture-edge recording (docs/recording.md); not a ROS package of its own.
# header.stamp: arrival of the newest sample in this message, Unix time (the recording's
# clock: t_ns + clock_offset_ns of the file's gesture_edge metadata); frame_id: sensor kind.
std_msgs/Header header
# Ring index of the first sample (0 is the first sample since the sensor started).
uint64 first_index
# Samples the driver found lost just before the first one (0: none), and when it saw it.
uint32 lost_before
int64 gap_t_ns
uint16 channels
# Arrival stamp of each sample, time.monotonic_ns (CLOCK_MONOTONIC) of the recording process.
int64[] t_ns
# The samples, row-major: sample i, channel c is data[i * channels + c] (raw int8 EMG values,
# or uint16 in the armband's smoothed mode).
int32[] data
================================================================================
MSG: std_msgs/msg/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/msg/Time
int32 sec
uint32 nanosec
"""


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def decision_record(decision: Decision) -> dict[str, Any]:
    """What the recording keeps of one decision: the ``--events`` record with the exact
    confidence (not rounded) and the accepted gesture, for the replay's comparison."""
    return {**decision_json(decision), "confidence": float(decision.confidence),
            "accepted": decision.accepted}


@dataclass
class _Emg:
    chunk: SampleChunk


@dataclass
class _Json:
    topic: str
    record: dict[str, Any]
    t_ns: int


@dataclass
class _Ros:
    topic: str
    message: Any
    t_ns: int
    qos: Any


@dataclass
class RecordingStats:
    """What a recording wrote and lost (counts of messages per kind)."""

    path: Path
    written: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    emg_samples: int = 0
    emg_overwritten: int = 0
    closed: bool = False
    error: str | None = None

    def line(self) -> str:
        written = ", ".join(f"{k} {v}" for k, v in sorted(self.written.items())) or "nothing"
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "none"
        text = f"{self.path}: {written} messages, dropped {dropped}"
        if self.emg_samples or self.emg_overwritten:
            text += (f"; {self.emg_samples} EMG samples, lost to the recording"
                     f" {self.emg_overwritten}")
        if not self.closed:
            text += "; NOT closed cleanly (no summary: readers must scan it)"
        if self.error:
            text += f"; write failed: {self.error}"
        return text


class McapRecorder:
    """Writes one run into an MCAP file; a ``CommandSink`` beside the ROS sink.

    ``McapRecorder(path, metadata, ring=None, slot=None, output=None, ...)``: ``metadata`` (str
    values) describes the run (profile, model, window, stride, ...); ``ring`` is the sensor's
    sample ring, recorded in full; ``slot`` a camera's latest-frame slot (``rgb``: the frames'
    channel order); ``output`` replaces the file (tests: a slow disk).
    ``start`` opens the file (``ConfigError`` naming the path when it cannot) and the writer
    thread. ``send`` and ``on_published`` only queue: they never block and never raise.
    """

    def __init__(self, path: Path, metadata: dict[str, str], *, ring: SampleRing | None = None,
                 slot: LatestFrame | None = None, rgb: bool = True,
                 output: IO[bytes] | None = None, chunk_size: int = 1024 * 1024,
                 queue_items: int = QUEUE_ITEMS, frame_id: str = "myo") -> None:
        self.path = Path(path)
        self.metadata = dict(metadata)
        self.ring = ring
        self.frame_id = frame_id
        self.rgb = rgb
        self._output = output
        self._chunk_size = chunk_size
        self._tap = RingTap(ring, max_chunk=EMG_CHUNK) if ring is not None else None
        self.slot = slot
        self._writer: BackgroundWriter[Any] = BackgroundWriter(
            self._write, capacity=queue_items, limits={"frames": FRAME_ITEMS},
            poll=self._pull if self._tap is not None else None, finish=self._finish,
            poll_s=RING_POLL_S, name=RECORDER_THREAD)
        self._file: IO[bytes] | None = None
        self._mcap: Any = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._encoders: dict[str, Any] = {}
        self.emg_samples = 0
        # Unix time = monotonic + offset, measured once: the file keeps the monotonic order.
        self.clock_offset_ns = time.time_ns() - time.monotonic_ns()
        self._closed = False
        # Set by the owner before close: the run's own counters (pipeline drops, skipped
        # windows), so a replay can tell a difference the live run caused from the model's.
        self.final_stats: dict[str, Any] = {}

    # ---- the runtime's side (any thread; queue only) --------------------------------------

    def start(self) -> None:
        """Open the file, write its header and the run's metadata, start the writer thread."""
        from mcap.writer import CompressionType, Writer

        if self._output is None:
            try:
                self._file = open(self.path, "wb")  # noqa: SIM115 (closed by the writer thread)
            except OSError as exc:
                raise ConfigError(f"--record {self.path}: {exc.strerror}; give a writable path"
                                  " ending in .mcap") from None
        out = self._output if self._output is not None else self._file
        assert out is not None
        self._mcap = Writer(out, chunk_size=self._chunk_size, compression=CompressionType.ZSTD)
        # rosbag2's MCAP storage reads files of the "ros2" profile (ros2msg schemas, cdr).
        self._mcap.start(profile="ros2", library="gesture-edge")
        self._mcap.add_metadata(METADATA, {**self.metadata,
                                           "clock_offset_ns": str(self.clock_offset_ns)})
        self._writer.start()
        if self.slot is not None:
            self.slot.listeners.append(self.on_frame)

    def send(self, decision: Decision) -> None:
        """Record one decision (the pipeline's transmission thread). Never blocks."""
        self._writer.offer(_Json(DECISIONS_TOPIC, decision_record(decision),
                                 time.monotonic_ns()), "decisions")

    def on_frame(self, frame: Frame) -> None:
        """Record one camera frame (the camera reader's thread). Never blocks."""
        self._writer.offer(frame, "frames")

    def on_published(self, topic: str, message: Any, qos: Any = None) -> None:
        """Record one message the ROS node published with ``qos`` (any thread). Never blocks;
        the message is serialised later on the writer thread (the node never reuses a sent
        message)."""
        self._writer.offer(_Ros(topic, message, time.monotonic_ns(), qos), topic)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> RecordingStats:
        """Write what is queued and the rest of the ring, the counts, the summary and index;
        close the file. Blocks at most ``timeout_s``. Safe to call twice."""
        if not self._closed:
            self._closed = True
            if self.slot is not None and self.on_frame in self.slot.listeners:
                self.slot.listeners.remove(self.on_frame)
            ended = self._writer.close(timeout_s)
            if ended and self._writer.error is not None and self._file is not None:
                # The write error is what gets reported; closing may fail the same way.
                with contextlib.suppress(OSError):
                    self._file.close()
        return self.stats()

    def stats(self) -> RecordingStats:
        w = self._writer
        return RecordingStats(
            self.path, {("emg" if k == "poll" else str(k)): v for k, v in w.written.items()},
            {("emg" if k == "poll" else str(k)): v for k, v in w.dropped.items()},
            self.emg_samples, self._tap.overwritten if self._tap else 0, w.finished,
            None if w.error is None else f"{type(w.error).__name__}: {w.error}")

    # ---- the writer thread ----------------------------------------------------------------

    def _pull(self) -> list[Any]:
        assert self._tap is not None
        return [_Emg(c) for c in self._tap.pull()]

    def _channel(self, topic: str, type_name: str, definition: str, qos: Any = None) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise ConfigError(f"topic {topic} carries {known[1]} and {type_name}; one type"
                                  " per topic")
            return known[0]
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self._mcap.register_schema(type_name, "ros2msg", definition.encode())
            self._schemas[type_name] = schema
        from drivers.ros.msgdefs import offered_qos_yaml

        # rosbag2's MCAP profile: the QoS the topic was offered with (ros2 bag play uses it).
        channel = self._mcap.register_channel(
            topic, "cdr", schema, metadata={"offered_qos_profiles": offered_qos_yaml(qos)})
        self._channels[topic] = (channel, type_name)
        return channel

    def _encoder(self, type_name: str, definition: str) -> Any:
        enc = self._encoders.get(type_name)
        if enc is None:
            from mcap_ros2._dynamic import serialize_dynamic

            enc = self._encoders[type_name] = serialize_dynamic(type_name, definition)[type_name]
        return enc

    def _add(self, channel: int, t_ns: int, data: bytes) -> None:
        seq = self._sequence.get(channel, 0)
        self._sequence[channel] = seq + 1
        log = t_ns + self.clock_offset_ns
        self._mcap.add_message(channel, log_time=log, data=data, publish_time=log, sequence=seq)

    def _write(self, item: Any) -> None:
        if isinstance(item, _Emg):
            c = item.chunk
            t_last = int(c.t_ns[-1])
            msg = {"header": {"stamp": _stamp(t_last + self.clock_offset_ns),
                              "frame_id": self.frame_id},
                   "first_index": c.first_index, "lost_before": c.lost_before,
                   "gap_t_ns": c.gap_t_ns, "channels": c.data.shape[1],
                   "t_ns": [int(t) for t in c.t_ns],
                   "data": [int(v) for v in c.data.reshape(-1)]}
            channel = self._channel(EMG_TOPIC, EMG_TYPE, EMG_DEFINITION)
            self._add(channel, t_last, self._encoder(EMG_TYPE, EMG_DEFINITION)(msg))
            self.emg_samples += len(c.t_ns)
        elif isinstance(item, Frame):
            self._write_frame(item)
        elif isinstance(item, _Json):
            from drivers.ros.msgdefs import message_definition

            definition = message_definition(STRING_TYPE)
            channel = self._channel(item.topic, STRING_TYPE, definition)
            self._add(channel, item.t_ns,
                      self._encoder(STRING_TYPE, definition)({"data": json.dumps(item.record)}))
        else:
            from rclpy.serialization import serialize_message

            from drivers.ros.msgdefs import message_definition, type_name

            name = type_name(item.message)
            channel = self._channel(item.topic, name, message_definition(name), item.qos)
            self._add(channel, item.t_ns, serialize_message(item.message))

    def _write_frame(self, frame: Frame) -> None:
        import cv2

        from drivers.ros.msgdefs import message_definition

        image = frame.image
        if self.rgb and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # JPEG's encoder takes BGR
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise ConfigError(f"frame {frame.index} ({frame.image.shape}) cannot be JPEG-encoded")
        pixels = "mono8" if image.ndim == 2 else ("rgb8" if self.rgb else "bgr8")
        definition = message_definition(IMAGE_TYPE)
        channel = self._channel(CAMERA_TOPIC, IMAGE_TYPE, definition)
        msg = {"header": {"stamp": _stamp(frame.t_ns + self.clock_offset_ns),
                          "frame_id": self.frame_id},
               # compressed_image_transport's format: original pixels; codec, its pixels.
               "format": f"{pixels}; jpeg compressed {'mono8' if image.ndim == 2 else 'bgr8'}",
               "data": jpeg.tobytes()}
        log = frame.t_ns + self.clock_offset_ns
        self._mcap.add_message(channel, log_time=log, publish_time=log, sequence=frame.index,
                               data=self._encoder(IMAGE_TYPE, definition)(msg))

    def _finish(self) -> None:
        s = self.stats()
        self._mcap.add_metadata(STATS_METADATA, {
            "written": json.dumps(s.written), "dropped": json.dumps(s.dropped),
            "emg_samples": str(s.emg_samples), "emg_overwritten": str(s.emg_overwritten),
            **{k: str(v) for k, v in self.final_stats.items()},
        })
        self._mcap.finish()
        if self._file is not None:
            self._file.close()


def run_metadata(profile: Any, *, model: str, window: int, labels: tuple[str, ...],
                 argv: list[str]) -> dict[str, str]:
    """The ``gesture_edge`` metadata of a run: what ``edge-replay`` needs to run it again."""
    path = Path(profile.path).resolve()
    sensor = profile.sensor
    return {
        "format": "gesture-edge recording 1",
        "profile": str(path),
        "profile_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "model": model,
        "manifest": str(profile.manifest_path.resolve()),
        "variant": profile.model.variant,
        "labels": json.dumps(list(labels)),
        "window": str(window),
        "stride": str(profile.pipeline.stride),
        "sensor_kind": str(sensor.kind),
        "rate_hz": str(getattr(sensor, "rate_hz", "")),
        "channels": str(getattr(sensor, "channels", "")),
        "argv": json.dumps(argv),
    }
