"""The Myo armband's profile section: ``[sensor]`` with ``kind = "myo"`` (the default kind).

Fields (all optional): ``kind`` myo, ``source`` sim|ble, ``mode`` raw|filtered|smoothed,
``replay`` (simulator script), ``data_subdir`` (where the script's recordings lie under
``edge-run --data ROOT``), ``address``, ``name``, ``connect_timeout_s``, ``stall_ms``,
``silence_reset_ms``, ``imu``. With ``source = "ble"`` a non-empty ``address`` or ``name`` picks the
armband; with ``source = "sim"`` they are what the simulated armband advertises, and the
driver connects to it by them, exactly as to a real one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from drivers.myo import protocol as p
from edge.config import require


@dataclass(frozen=True)
class MyoSensorConfig:
    kind: Literal["myo"] = "myo"
    source: Literal["sim", "ble"] = "sim"
    mode: Literal["raw", "filtered", "smoothed"] = "raw"
    replay: str = ""
    data_subdir: str = "myo-armband-dataset/PreTrainingDataset"
    address: str = ""
    name: str = ""
    # The armband normally connects within a few seconds; longer means it is asleep or taken.
    connect_timeout_s: float = 15.0
    # No sample for this long counts as a stalled sensor (40 samples at 200 Hz).
    stall_ms: int = 200
    # Two windows further apart than this mean the armband went quiet (a stall, a reconnect):
    # the decision layer forgets the votes from before. One 52-sample window at 200 Hz: a gap
    # longer than the window leaves no sample in common between the windows either side.
    silence_reset_ms: int = 260
    # The armband's IMU stream (50 Hz, into the driver's own ring). The runtime's models read
    # EMG only, so it is off: on would add a third to the notifications the BLE loop handles
    # (150/s instead of 100/s) and to the armband's radio use, for data nobody reads.
    imu: bool = False

    def __post_init__(self) -> None:
        require("sensor.connect_timeout_s", self.connect_timeout_s > 0, self.connect_timeout_s,
                "seconds > 0")
        require("sensor.stall_ms", self.stall_ms > 0, self.stall_ms, "milliseconds > 0")
        require("sensor.silence_reset_ms", self.silence_reset_ms > 0, self.silence_reset_ms,
                "milliseconds > 0")

    @property
    def rate_hz(self) -> int:
        """Samples per second in this mode (the FV characteristic is slower)."""
        return p.FV_RATE_HZ if self.mode == "smoothed" else p.EMG_RATE_HZ

    @property
    def channels(self) -> int:
        return p.EMG_CHANNELS

    @property
    def dtype(self) -> np.dtype:
        """The ring's sample type: int8 values as int16, or the uint16 smoothed magnitudes."""
        return np.dtype(np.uint16 if self.mode == "smoothed" else np.int16)
