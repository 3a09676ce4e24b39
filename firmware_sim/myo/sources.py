"""Signal sources of the simulated armband and the on-board filters it applies.

A source yields 200 Hz samples of 8 channels as int16 holding int8 values, exactly as the shared
dataset stores them (``drivers.myo.recordings.read_recording``):

- :class:`ArraySource` plays an array once (or looping), used for a replayed ``.dat`` file and
  for a TOML script, which is flattened into one array up front;
- :class:`SyntheticSource` generates an endless seeded signal (noise with bursts of activity).

``load_source(path, loop)`` turns what ``--replay`` takes (a ``.dat`` file or a ``.toml``
script) into a source. A script is::

    root = "/path/to/PreTrainingDataset"
    [[segment]]
    file = "Male0/training0/classe_0.dat"   # relative to root
    seconds = 2.0
    label = "rest"                          # optional

and a segment plays its file from its first sample for ``seconds`` (looping the file if it is
shorter). Relative ``root`` values are taken relative to the script's folder.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.myo.envelope import SmoothedEnvelope, smoothed_stream
from drivers.myo.protocol import EMG_CHANNELS, EMG_RATE_HZ
from drivers.myo.recordings import read_recording
from edge.errors import ConfigError, DatasetError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10 only
    import tomli as tomllib

# The armband's raw EMG stream, as the driver's protocol module defines it (one home each).
RATE_HZ = EMG_RATE_HZ
CHANNELS = EMG_CHANNELS


@dataclass(frozen=True)
class Segment:
    """One scripted segment: samples ``start`` .. ``start + length - 1`` of the stream."""

    start: int
    length: int
    file: Path
    label: str | None


class ArraySource:
    """Plays ``data`` ((N, 8) int16 of int8 values) from its first sample, once or looping."""

    def __init__(self, data: np.ndarray, *, loop: bool = False, segments: tuple[Segment, ...] = ()
                 ) -> None:
        data = np.asarray(data)
        if data.ndim != 2 or data.shape[1] != CHANNELS or data.shape[0] == 0:
            raise DatasetError(f"a replay needs (N>0, 8) samples, got shape {data.shape}")
        if data.min() < -128 or data.max() > 127:
            raise DatasetError(
                f"raw Myo samples are int8; replay data spans {data.min()}..{data.max()}"
            )
        self.data = data.astype(np.int16, copy=False)
        self.loop = loop
        self.segments = segments
        self.position = 0  # index of the next sample in the stream (grows past len when looping)

    @property
    def length(self) -> int | None:
        """Samples in one pass, or None when the source never ends (looping)."""
        return None if self.loop else self.data.shape[0]

    def read(self, n: int) -> np.ndarray:
        """Up to ``n`` next samples; fewer (possibly 0) once a non-looping source has ended."""
        total = self.data.shape[0]
        if not self.loop:
            out = self.data[self.position : self.position + n]
            self.position += out.shape[0]
            return out
        idx = (np.arange(self.position, self.position + n)) % total
        self.position += n
        return self.data[idx]

    def label_at(self, index: int) -> str | None:
        """The script label of stream sample ``index`` (None outside labelled segments)."""
        total = self.data.shape[0]
        if self.loop:
            index %= total
        for seg in self.segments:
            if seg.start <= index < seg.start + seg.length:
                return seg.label
        return None


class SyntheticSource:
    """Endless seeded EMG-like signal: low noise at rest, bursts of activity every few seconds.

    Deterministic for a given ``seed``; values are int8 like a raw armband's.
    """

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self.position = 0
        self.loop = True
        self.segments: tuple[Segment, ...] = ()

    @property
    def length(self) -> int | None:
        return None

    def read(self, n: int) -> np.ndarray:
        t = (self.position + np.arange(n)) / RATE_HZ
        # activity envelope: 1.5 s bursts every 4 s, different gain per channel
        active = ((t % 4.0) > 2.5).astype(np.float64)
        gains = np.linspace(4.0, 30.0, CHANNELS)
        noise = self._rng.standard_normal((n, CHANNELS))
        x = noise * (2.0 + active[:, None] * gains[None, :])
        self.position += n
        return np.clip(np.rint(x), -128, 127).astype(np.int16)

    def label_at(self, index: int) -> str | None:
        return "active" if (index / RATE_HZ) % 4.0 > 2.5 else "rest"


Source = ArraySource | SyntheticSource


def load_script(path: Path) -> tuple[np.ndarray, tuple[Segment, ...]]:
    """Flatten a TOML script into one (N, 8) array and its segments; ConfigError names the field."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"replay script {path} cannot be read: {exc}") from exc
    root_value = doc.get("root")
    if not isinstance(root_value, str):
        raise ConfigError(f"replay script {path}: 'root' must be a folder path string")
    root = Path(root_value)
    if not root.is_absolute():
        root = path.parent / root
    segments_doc = doc.get("segment")
    if not isinstance(segments_doc, list) or not segments_doc:
        raise ConfigError(f"replay script {path}: needs at least one [[segment]] table")
    blocks: list[np.ndarray] = []
    segments: list[Segment] = []
    start = 0
    for i, seg in enumerate(segments_doc):
        file_value = seg.get("file")
        seconds = seg.get("seconds")
        label = seg.get("label")
        if not isinstance(file_value, str):
            raise ConfigError(f"replay script {path}: segment {i} 'file' must be a path string")
        if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or seconds <= 0:
            raise ConfigError(
                f"replay script {path}: segment {i} 'seconds' must be a positive number,"
                f" got {seconds!r}"
            )
        if label is not None and not isinstance(label, str):
            raise ConfigError(f"replay script {path}: segment {i} 'label' must be a string")
        data = read_recording(root / file_value)
        n = int(round(seconds * RATE_HZ))
        reps = math.ceil(n / data.shape[0])
        blocks.append(np.tile(data, (reps, 1))[:n])
        segments.append(Segment(start, n, root / file_value, label))
        start += n
    return np.concatenate(blocks), tuple(segments)


def load_source(replay: str | Path | None, *, loop: bool = False, seed: int = 0) -> Source:
    """A source for ``--replay``: a ``.dat`` file, a ``.toml`` script, or None/"synthetic"."""
    if replay is None or str(replay) == "synthetic":
        return SyntheticSource(seed)
    path = Path(replay)
    if path.suffix == ".toml":
        data, segments = load_script(path)
        return ArraySource(data, loop=loop, segments=segments)
    return ArraySource(read_recording(path), loop=loop)


# --------------------------------------------------------------------------- on-board filters


class FilteredEmg:
    """The "filtered" mode (200 Hz, not rectified): a first-order DC-removing high-pass.

    y[n] = a * (y[n-1] + x[n] - x[n-1]) with a = exp(-2*pi*fc/200), fc = 2 Hz, then rounded and
    clipped to int8. Stateful per channel across calls.
    """

    CUTOFF_HZ = 2.0

    def __init__(self) -> None:
        self._a = math.exp(-2.0 * math.pi * self.CUTOFF_HZ / RATE_HZ)
        self._x = np.zeros(CHANNELS)
        self._y = np.zeros(CHANNELS)

    def __call__(self, block: np.ndarray) -> np.ndarray:
        out = np.empty(block.shape, dtype=np.int16)
        for i, x in enumerate(block.astype(np.float64)):
            self._y = self._a * (self._y + x - self._x)
            self._x = x
            out[i] = np.clip(np.rint(self._y), -128, 127)
        return out


#: The "smoothed" mode (about 50 Hz, ``<8H B`` on 0x0104): rectified, low-passed (4 Hz) and
#: decimated raw signal. It lives in ``drivers.myo.envelope`` because training derives its
#: smoothed-mode data with the same function (``edge-export --mode smoothed``).
SmoothedEmg = SmoothedEnvelope


def smooth_reference(raw: np.ndarray) -> np.ndarray:
    """The whole smoothed stream of ``raw`` at once (what a test compares a recording with)."""
    return smoothed_stream(raw)


class StillImu:
    """IMU of an arm at rest: a slow turn about z (2 deg/s, below the motion threshold), 1 g on z.

    ``moving`` says whether the gyroscope exceeds ``MOTION_DEG_S``. With ``move_at`` (a
    ``time.monotonic()`` instant) the arm starts swinging about z at ``SWING_DEG_S`` then and
    keeps moving; without it the arm never moves, so an armband not told never-sleep falls
    asleep after its timeout and stays asleep.
    """

    RATE_DEG_S = 2.0
    SWING_DEG_S = 60.0
    MOTION_DEG_S = 10.0

    def __init__(self, move_at: float | None = None) -> None:
        self.index = 0
        self.move_at = move_at
        self._angle = 0.0

    def next(self) -> tuple[tuple[float, float, float, float], tuple[float, float, float],
                            tuple[float, float, float]]:
        self.index += 1
        rate = self.SWING_DEG_S if self.moving else self.RATE_DEG_S
        self._angle += rate / 50.0
        half = math.radians(self._angle) / 2.0
        quat = (math.cos(half), 0.0, 0.0, math.sin(half))
        return quat, (0.0, 0.0, 1.0), (0.0, 0.0, rate)

    @property
    def moving(self) -> bool:
        if self.move_at is not None and time.monotonic() >= self.move_at:
            return self.SWING_DEG_S > self.MOTION_DEG_S
        return self.RATE_DEG_S > self.MOTION_DEG_S
