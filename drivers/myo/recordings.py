"""The Myo recording layout: ``<root>/<person>/<session>/classe_<i>.dat``, read and checked.

This is the layout of the Myo armband dataset (Côté-Allard et al. 2019) and of the folders
``edge-record --gesture`` writes. A ``classe_<i>.dat`` file holds little-endian int16 samples
interleaved over the armband's 8 channels (``[s0c0 s0c1 ... s0c7 s1c0 ...]``); in raw and
filtered mode the armband sends int8 values, so every stored value is in -128..127.

The one reader of these files: the simulated armband's replay, ``export.data`` (training,
calibration, evaluation) and the profiler's real windows all call ``read_recording``. Pure
numpy and file reads; no device and no ROS.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from drivers.myo.protocol import EMG_CHANNELS
from edge.errors import DatasetError

#: ``classe_<i>.dat``: recording ``i`` of a session (its gesture is ``i % n_classes``).
RECORDING_NAME = re.compile(r"^classe_(\d+)\.dat$")
#: Where recordings sit below a dataset root: ``<person>/<session>/classe_<i>.dat``.
RECORDING_GLOB = "*/*/classe_*.dat"
RECORDING_DTYPE = np.dtype("<i2")
# Raw and filtered EMG are int8 on the wire (Myo BLE protocol); the dataset stores them as
# int16. A value outside this range cannot come from the armband: the file is something else
# (another dtype, another device, random bytes), and training on it would teach noise.
RAW_MIN, RAW_MAX = -128, 127


def recording_index(path: Path) -> int | None:
    """``i`` of a ``classe_<i>.dat`` path, None for any other file name."""
    m = RECORDING_NAME.match(path.name)
    return int(m.group(1)) if m else None


def read_recording(path: str | Path, channels: int = EMG_CHANNELS) -> np.ndarray:
    """Samples of one ``classe_<i>.dat`` file as ``(n, channels)`` int16 holding int8 values.

    Raises ``DatasetError`` naming the path and the fix when the file is missing, empty,
    truncated (an odd byte count, or not a whole number of ``channels``-value samples), or
    holds values outside -128..127 (not a raw Myo recording). Reads the whole file; blocks
    only on the file read.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"recording {path} does not exist or is not a file; check the path")
    size = path.stat().st_size
    if size % RECORDING_DTYPE.itemsize:
        raise DatasetError(
            f"recording {path} has {size} bytes, an odd number: it is truncated (each value"
            f" is 2 bytes); record it again or remove it from the folder"
        )
    raw = np.fromfile(path, dtype=RECORDING_DTYPE)
    if raw.size == 0 or raw.size % channels:
        raise DatasetError(
            f"recording {path} holds {raw.size} int16 values, not a non-empty multiple of"
            f" {channels} channels: it is truncated or not a Myo EMG .dat file; record it"
            f" again or remove it from the folder"
        )
    low, high = int(raw.min()), int(raw.max())
    if low < RAW_MIN or high > RAW_MAX:
        raise DatasetError(
            f"recording {path} holds values {low}..{high}, outside the armband's int8 range"
            f" {RAW_MIN}..{RAW_MAX}: it is not a raw or filtered Myo recording; use a file"
            f" written in raw mode (edge-record --mode raw) or from the Myo dataset"
        )
    return raw.reshape(-1, channels)


def find_recordings(root: str | Path) -> list[Path]:
    """Every ``<person>/<session>/classe_<i>.dat`` under ``root``, sorted by path."""
    return sorted(p for p in Path(root).glob(RECORDING_GLOB)
                  if p.is_file() and recording_index(p) is not None)
