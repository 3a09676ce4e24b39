"""Transport backend for real armbands through bleak (BlueZ on Linux).

Choose one armband among several by ``address``, or by advertised ``name`` among those that
advertise the Myo control service (0x0001); with neither, exactly one armband must be in range.
"""

from __future__ import annotations

import asyncio
import logging

from bleak import BleakClient, BleakScanner
from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.device import BLEDevice
from bleak.exc import BleakError

from drivers.myo import protocol
from drivers.myo.transport import NotificationCallback, Transport
from edge.errors import ConfigError, DeviceError, DeviceNotFoundError, DeviceTimeoutError

logger = logging.getLogger(__name__)

# BlueZ confirms a disconnect in about 100 ms; one that takes longer has lost its adapter,
# and waiting on it would hold up the driver's reconnect and stop().
DISCONNECT_TIMEOUT_S = 2.0


class BleakTransport(Transport):
    """A Myo link through bleak. ``adapter`` picks a BlueZ adapter (e.g. ``"hci1"``), so an
    armband is not tied to one dongle."""

    def __init__(
        self, address: str | None = None, name: str | None = None, adapter: str | None = None
    ) -> None:
        super().__init__()
        if address is not None and name is not None:
            raise ConfigError("give the armband's address or its name, not both")
        self._address = address
        self.name = name
        self.adapter = adapter
        self._device: BLEDevice | None = None
        self._client: BleakClient | None = None

    @property
    def is_connected(self) -> bool:
        return self._client is not None and self._client.is_connected

    @property
    def address(self) -> str | None:
        return self._address

    def _bluez(self) -> dict[str, str]:
        return {"adapter": self.adapter} if self.adapter else {}

    async def _find(self, timeout_s: float) -> BLEDevice:
        """Scan for armbands advertising the control service; pick by address or name."""
        try:
            found = await BleakScanner.discover(
                timeout=timeout_s, return_adv=True, service_uuids=[protocol.CONTROL_SERVICE],
                bluez=self._bluez(),  # type: ignore[typeddict-item]
            )
        except (BleakError, OSError) as exc:  # no D-Bus socket, no adapter, BlueZ down
            adapter = self.adapter or "the default adapter"
            raise DeviceError(
                f"cannot scan with {adapter} ({type(exc).__name__}: {exc}); is bluetoothd"
                " running and a Bluetooth adapter present and powered (bluetoothctl show)?"
            ) from exc
        candidates = [
            (dev, adv) for dev, adv in found.values()
            if protocol.CONTROL_SERVICE in [u.lower() for u in adv.service_uuids]
        ]
        if self._address is not None:
            candidates = [c for c in candidates if c[0].address.upper() == self._address.upper()]
        elif self.name is not None:
            candidates = [c for c in candidates if (c[1].local_name or c[0].name) == self.name]
        seen = ", ".join(f"{d.address} ({a.local_name or d.name or '?'}, {a.rssi} dBm)"
                         for d, a in found.values()) or "none"
        if not candidates:
            want = (f"with address {self._address}" if self._address else
                    f"named {self.name!r}" if self.name else "advertising the Myo service")
            raise DeviceNotFoundError(
                f"no armband {want} found after {timeout_s:g} s; devices seen: {seen}. Is it"
                " charged, awake (move it) and not connected to another host?"
            )
        if len(candidates) > 1:
            raise DeviceNotFoundError(
                f"{len(candidates)} armbands in range ({seen}); choose one with --address or"
                " --name"
            )
        return candidates[0][0]

    async def connect(self, timeout_s: float = 10.0) -> None:
        """See :meth:`Transport.connect`. After a failed attempt the armband is scanned for
        again: when BlueZ dropped the adapter (reset, dongle re-plugged) the device object
        found before belongs to the adapter that went away and can never connect."""
        if self._device is None:
            self._device = await self._find(timeout_s)
            self._address = self._device.address
        client = BleakClient(self._device, disconnected_callback=self._on_disconnect,
                             timeout=timeout_s, bluez=self._bluez())  # type: ignore[typeddict-item]
        try:
            await client.connect()
        except (asyncio.TimeoutError, TimeoutError) as exc:
            self._device = None
            raise DeviceTimeoutError(
                f"armband {self._address} did not accept a connection within {timeout_s:g} s"
            ) from exc
        except (BleakError, OSError) as exc:  # OSError: D-Bus gone with the adapter
            self._device = None
            raise DeviceError(f"connecting to armband {self._address} failed: {exc}") from exc
        self._client = client

    def _on_disconnect(self, client: BleakClient) -> None:
        if client is not self._client:
            return  # a client given up on already (its link was reported down then)
        self._client = None
        self._fire_disconnected()

    def _connected(self) -> BleakClient:
        if self._client is None:
            raise DeviceError(f"armband {self._address} is not connected; connect() first")
        return self._client

    async def read(self, uuid: str) -> bytes:
        try:
            return bytes(await self._connected().read_gatt_char(uuid))
        except BleakError as exc:
            raise DeviceError(f"reading {uuid} from armband {self._address}: {exc}") from exc

    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
        try:
            await self._connected().write_gatt_char(uuid, data, response=response)
        except BleakError as exc:
            raise DeviceError(f"writing {uuid} to armband {self._address}: {exc}") from exc

    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        def on_notify(_char: BleakGATTCharacteristic, data: bytearray) -> None:
            callback(bytes(data))

        try:
            await self._connected().start_notify(uuid, on_notify)
        except BleakError as exc:
            raise DeviceError(f"subscribing to {uuid} on armband {self._address}: {exc}") from exc

    async def disconnect(self) -> None:
        """See :meth:`Transport.disconnect`; at most ``DISCONNECT_TIMEOUT_S``. When BlueZ
        does not confirm (its adapter is gone, so no disconnected callback will come) the link
        is reported down here, so the driver goes on to reconnect."""
        client = self._client
        if client is None:
            return
        try:
            await asyncio.wait_for(client.disconnect(), DISCONNECT_TIMEOUT_S)
        except (BleakError, OSError, asyncio.TimeoutError, TimeoutError) as exc:
            logger.debug("disconnect of %s: %s: %s", self._address, type(exc).__name__, exc)
        if self._client is client:  # no callback came: give the client up ourselves
            self._on_disconnect(client)
