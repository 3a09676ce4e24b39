"""The Myo armband: GATT protocol, BLE transports, the driver and its profile section.

Importing the package registers sensor kind ``myo`` (``edge.sensor``) with its ``[sensor]``
section ``drivers.myo.config.MyoSensorConfig``; the driver itself is imported only when a
sensor is built.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from drivers.myo.config import MyoSensorConfig
from edge.ringbuffer import SampleRing
from edge.sensor import register_sensor

if TYPE_CHECKING:
    from drivers.myo.driver import MyoDriver
    from drivers.myo.transport import Transport


def open_myo(config: MyoSensorConfig, *, transport: Transport, ring: SampleRing) -> MyoDriver:
    """A reconnecting ``MyoDriver`` on ``transport`` streaming EMG into ``ring``; not started."""
    from drivers.myo.driver import MyoDriver

    return MyoDriver(
        transport, emg_mode=config.mode, emg_ring=ring, imu=config.imu,
        connect_timeout_s=config.connect_timeout_s,
        stall_timeout_s=config.stall_ms / 1000.0, reconnect=True,
    )


register_sensor("myo", open_myo, MyoSensorConfig)
