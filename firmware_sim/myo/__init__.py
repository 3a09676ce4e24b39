"""Simulated Myo armband: a real bumble GATT peripheral with replayable signals and faults.

- :class:`MyoSimulator` (async, one event loop) and :class:`SimulatorThread` (in-process,
  background thread, HCI over local TCP) in :mod:`firmware_sim.myo.peripheral`;
- signal sources and the on-board filters in :mod:`firmware_sim.myo.sources`;
- ``edge-sim-myo`` (:mod:`firmware_sim.myo.__main__`) for a separate process.
"""

from firmware_sim.myo.peripheral import MyoSimulator, SimConfig, SimStats, SimulatorThread
from firmware_sim.myo.sources import load_source, smooth_reference

__all__ = [
    "MyoSimulator",
    "SimConfig",
    "SimStats",
    "SimulatorThread",
    "load_source",
    "smooth_reference",
]
