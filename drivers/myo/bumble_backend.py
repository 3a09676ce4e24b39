"""Transport backend on bumble's host stack, over any bumble HCI transport.

With the simulator (``edge-sim-myo``) the HCI transport is ``tcp-client:127.0.0.1:PORT``: the
controller lives in the simulator's process on the same virtual link as the armband, exactly
as a USB dongle's controller would be reached over HCI. The same class drives a real dongle
through ``usb:0`` or ``hci-socket:0`` if bumble supports it.
"""

from __future__ import annotations

import asyncio
import logging

from bumble import hci
from bumble.core import UUID, AdvertisingData
from bumble.device import Advertisement, Connection, Device, Peer
from bumble.gatt_client import CharacteristicProxy
from bumble.transport import open_transport
from bumble.transport.common import Transport as HciTransport

from drivers.myo import protocol
from drivers.myo.transport import NotificationCallback, Transport
from edge.errors import ConfigError, DeviceError, DeviceNotFoundError, DeviceTimeoutError

logger = logging.getLogger(__name__)

_CENTRAL_ADDRESS = "F0:F1:F2:F3:F4:F5"


class BumbleTransport(Transport):
    """A Myo link through bumble. ``hci`` is a bumble transport spec; ``address`` or ``name``
    choose one armband, else the first advertising the Myo control service is taken."""

    def __init__(self, hci: str, address: str | None = None, name: str | None = None) -> None:
        super().__init__()
        if not hci:
            raise ConfigError("bumble transport needs an HCI spec, e.g. tcp-client:127.0.0.1:PORT")
        self.hci_spec = hci
        self._address = address
        self.name = name
        self._hci: HciTransport | None = None
        self._device: Device | None = None
        self._connection: Connection | None = None
        self._peer: Peer | None = None
        self._chars: list[CharacteristicProxy[bytes]] = []

    @property
    def is_connected(self) -> bool:
        return self._connection is not None

    @property
    def address(self) -> str | None:
        return self._address

    async def _open(self) -> Device:
        if self._device is not None:
            return self._device
        try:
            self._hci = await open_transport(self.hci_spec)
        except (OSError, ValueError) as exc:
            raise DeviceError(
                f"cannot open HCI transport {self.hci_spec!r}: {exc}; is edge-sim-myo (or the"
                " dongle) running and printing READY on that port?"
            ) from exc
        device = Device.with_hci("gesture-edge", hci.Address(_CENTRAL_ADDRESS),
                                 self._hci.source, self._hci.sink)
        await device.power_on()
        self._device = device
        return device

    async def _scan(self, device: Device, timeout_s: float) -> str:
        """Find the address of a matching armband by its advertised control service."""
        found: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        names: dict[str, str] = {}
        myo: set[str] = set()
        control = UUID(protocol.CONTROL_SERVICE)

        def on_advertisement(adv: Advertisement) -> None:
            addr = str(adv.address).split("/")[0]
            for uuids in adv.data.get_all(
                AdvertisingData.Type.COMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS
            ) + adv.data.get_all(
                AdvertisingData.Type.INCOMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS
            ):
                if control in uuids:
                    myo.add(addr)
            for local_name in adv.data.get_all(AdvertisingData.Type.COMPLETE_LOCAL_NAME):
                names[addr] = local_name
            if addr in myo and not found.done() and (
                    (self._address is None or addr == self._address.upper())
                    and (self.name is None or names.get(addr) == self.name)):
                found.set_result(addr)

        device.on(device.EVENT_ADVERTISEMENT, on_advertisement)
        await device.start_scanning(filter_duplicates=False)
        try:
            return await asyncio.wait_for(found, timeout_s)
        except asyncio.TimeoutError:
            seen = ", ".join(f"{a} ({names.get(a, '?')})" for a in sorted(myo)) or "none"
            want = (f"with address {self._address}" if self._address else
                    f"named {self.name!r}" if self.name else "advertising the Myo service")
            raise DeviceNotFoundError(
                f"no armband {want} found after {timeout_s:g} s via {self.hci_spec}; armbands"
                f" seen: {seen}. Is it awake (not asleep) and not connected to another host?"
            ) from None
        finally:
            device.remove_listener(device.EVENT_ADVERTISEMENT, on_advertisement)
            await device.stop_scanning()

    async def connect(self, timeout_s: float = 10.0) -> None:
        device = await self._open()
        # Scan even when the address is known: only an advertising armband can be connected,
        # and bumble's virtual controller never completes a cancelled connection attempt to
        # one that is not advertising (asleep), which would wedge every later attempt.
        self._address = await self._scan(device, timeout_s)
        try:
            connection = await device.connect(
                hci.Address(self._address), timeout=timeout_s
            )
        except (asyncio.TimeoutError, TimeoutError) as exc:
            raise DeviceTimeoutError(
                f"armband {self._address} did not accept a connection within {timeout_s:g} s;"
                " is it awake and in range?"
            ) from exc
        except Exception as exc:  # bumble raises its own ConnectionError/HCI errors here
            raise DeviceError(f"connecting to armband {self._address} failed: {exc}") from exc
        connection.on(connection.EVENT_DISCONNECTION, self._on_disconnection)
        self._connection = connection
        peer = Peer(connection)
        await peer.discover_services()
        for service in peer.services:
            await service.discover_characteristics()
        # bumble's UUID compares 16-bit and 128-bit forms alike, so keep a flat list
        self._chars = [char for service in peer.services for char in service.characteristics]
        self._peer = peer

    def _on_disconnection(self, _reason: int) -> None:
        self._connection = None
        self._peer = None
        self._fire_disconnected()

    def _char(self, uuid: str) -> CharacteristicProxy[bytes]:
        if self._connection is None:
            raise DeviceError(f"armband {self._address} is not connected; connect() first")
        want = UUID(uuid)
        for char in self._chars:
            if char.uuid == want:
                return char
        raise DeviceError(
            f"armband {self._address} has no characteristic {uuid}; is it a Myo armband?"
        )

    async def read(self, uuid: str) -> bytes:
        return bytes(await self._char(uuid).read_value())

    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
        await self._char(uuid).write_value(data, with_response=response)

    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        await self._char(uuid).subscribe(callback)

    async def disconnect(self) -> None:
        connection = self._connection
        if connection is not None:
            try:
                await connection.disconnect()
            except Exception as exc:  # the link may already be gone; the event still fires
                logger.debug("disconnect of %s: %s", self._address, exc)

    async def close(self) -> None:
        await self.disconnect()
        if self._hci is not None:
            await self._hci.close()
            self._hci = None
            self._device = None
