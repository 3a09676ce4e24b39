"""The envelope of the armband's 50 Hz "smoothed" mode, computed from 200 Hz raw EMG.

One implementation, used by the simulated armband (``firmware_sim.myo``, which sends these
values on the FV characteristic 0x0104) and by training (``edge-export --mode smoothed``,
which derives smoothed-mode windows from the raw recordings because no real smoothed
recordings exist here). A model trained on these values therefore sees exactly what the
simulator streams; how close they are to a real armband's firmware envelope is unmeasured
(Thalmic never documented the filter, only the rate and the ``<8H B`` layout).

How: each 200 Hz raw sample is rectified (|x|) and fed to a first-order low-pass
``y[n] = y[n-1] + alpha * (|x[n]| - y[n-1])`` with ``alpha = 1 - exp(-2 pi fc / 200)``,
``fc = 4 Hz`` (a time constant of about 40 ms). Every 4th sample (the last of each group of
four) the envelope is output, scaled by ``SCALE`` = 100 (hundredths of an int8 count, so
127 -> 12700) and rounded, as uint16.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.myo.protocol import EMG_CHANNELS, EMG_RATE_HZ, FV_RATE_HZ


class SmoothedEnvelope:
    """The smoothed-mode filter, stateful across calls (a stream fed in blocks gives the same
    values as the whole stream at once)."""

    CUTOFF_HZ = 4.0
    SCALE = 100.0
    #: 200 Hz in, 50 Hz out.
    DECIMATION = EMG_RATE_HZ // FV_RATE_HZ

    def __init__(self, channels: int = EMG_CHANNELS) -> None:
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.CUTOFF_HZ / EMG_RATE_HZ)
        self._y = np.zeros(channels)
        self._phase = 0

    def __call__(self, block: np.ndarray) -> list[np.ndarray]:
        """Feed raw samples ``(n, channels)``; return the 50 Hz rows (uint16) they complete.

        Pure computation, no blocking: a Python step per raw sample (about 3 us)."""
        out: list[np.ndarray] = []
        for x in np.abs(np.asarray(block).astype(np.float64)):
            self._y = self._y + self._alpha * (x - self._y)
            self._phase += 1
            if self._phase == self.DECIMATION:
                self._phase = 0
                out.append(np.clip(np.rint(self._y * self.SCALE), 0, 65535).astype(np.uint16))
        return out


def smoothed_stream(raw: np.ndarray) -> np.ndarray:
    """The whole smoothed stream of the raw recording ``raw`` ``(n, C)``, from a filter at
    rest: ``(n // 4, C)`` uint16, what the simulated armband sends for that recording."""
    arr = np.asarray(raw)
    if arr.ndim != 2:
        raise ValueError(f"expected raw EMG of shape (n, channels), got {arr.shape}")
    rows = SmoothedEnvelope(arr.shape[1])(arr)
    return np.array(rows, dtype=np.uint16).reshape(-1, arr.shape[1])
