"""Transport backend on bumble's host stack, over any bumble HCI transport.

With the simulator (``edge-sim-myo``) the HCI transport is ``tcp-client:127.0.0.1:PORT``: the
controller lives in the simulator's process on the same virtual link as the armband, exactly
as a USB dongle's controller would be reached over HCI. The same class drives a real dongle
through ``usb:0`` or ``hci-socket:0`` if bumble supports it.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from bumble import att, hci
from bumble.core import UUID, AdvertisingData, CommandTimeoutError
from bumble.device import Advertisement, Connection, Device, Peer
from bumble.gatt_client import CharacteristicProxy
from bumble.transport import open_transport
from bumble.transport.common import Transport as HciTransport
from bumble.transport.common import TransportLostError

from drivers.myo import protocol
from drivers.myo.transport import NotificationCallback, Transport
from edge.errors import ConfigError, DeviceError, DeviceNotFoundError, DeviceTimeoutError

logger = logging.getLogger(__name__)

_CENTRAL_ADDRESS = "F0:F1:F2:F3:F4:F5"
# How often a transport that cannot be opened (simulator restarting, dongle re-plugged) is
# tried again within one connect(): a local open is cheap, and this bounds how long an adapter
# that is back stays unused.
ADAPTER_POLL_S = 0.2
# A controller answers one HCI command in milliseconds; one silent for this long after a
# disconnect request is gone, and waiting longer would hold up stop() (bumble's own command
# timeout is open-ended). Used for the single disconnect command only: power-on is a sequence
# of about 25 commands, each a round trip through the controller's process, and is bounded by
# the connect timeout instead (see _open).
HCI_REPLY_TIMEOUT_S = 2.0

# The bytes of an HCI ACL packet that carries one whole ATT Handle Value Notification on the LE
# fixed ATT channel (Core spec Vol 4 Part A 2 for the H4 type, Vol 4 Part E 5.4.2 for the ACL
# header, Vol 3 Part A 3.1 for the L2CAP basic header, Vol 3 Part F 3.4.7.1 for the PDU):
#   [0] 0x02 ACL | [1:3] handle (12 bits), packet boundary (2), broadcast (2) | [3:5] length
#   [5:7] L2CAP length | [7:9] channel 0x0004 | [9] opcode 0x1B | [10:12] attribute handle
#   [12:] the value
_H4_ACL = 0x02
_PB_FIRST_FLUSHABLE = 0b10
_ATT_CID = 0x0004
_ATT_HANDLE_VALUE_NOTIFICATION = 0x1B
_NOTIFICATION_HEADER = 12


class NotificationFastPath:
    """Between the HCI transport's source and bumble's host: hands the notifications of the
    subscribed streams (EMG at 100 per second, IMU at 50) straight to their callbacks, and
    every other packet, unchanged and in order, to the host.

    bumble takes each notification through its packet classes, ACL reassembly, L2CAP, the
    GATT client and an event emitter, several hundred microseconds of Python a packet on an
    edge core; the stream's payload needs none of it. Only a packet that is one complete
    notification PDU on the current connection's ATT channel, for a handle registered with
    ``route``, takes the short path: a fragment, a packet for another link or channel,
    another ATT PDU or an unregistered handle go to bumble as before, so the protocol (and
    bumble's view of the link) is the same. ``on_packet`` runs in the loop that reads the
    transport, as bumble's own delivery does.
    """

    def __init__(self, host: Any) -> None:
        self.host = host
        self.connection_handle: int | None = None
        self._routes: dict[int, NotificationCallback] = {}
        self.delivered = 0  # notifications handed over on the short path

    def route(self, connection_handle: int, attribute_handle: int,
              callback: NotificationCallback) -> None:
        """Deliver notifications of ``attribute_handle`` on ``connection_handle`` to
        ``callback``; a new connection forgets the routes of the old one."""
        if connection_handle != self.connection_handle:
            self._routes.clear()
            self.connection_handle = connection_handle
        self._routes[attribute_handle] = callback

    def clear(self) -> None:
        """Forget every route (the link is gone); every packet goes to bumble."""
        self._routes.clear()
        self.connection_handle = None

    def on_packet(self, packet: bytes) -> None:
        routes = self._routes
        if routes and len(packet) >= _NOTIFICATION_HEADER and packet[0] == _H4_ACL:
            flags = packet[2] >> 4
            acl_length = packet[3] | packet[4] << 8
            callback = routes.get(packet[10] | packet[11] << 8)
            if (callback is not None and packet[9] == _ATT_HANDLE_VALUE_NOTIFICATION
                    and (packet[1] | (packet[2] & 0x0F) << 8) == self.connection_handle
                    and flags == _PB_FIRST_FLUSHABLE  # a first (whole) packet, no broadcast
                    and acl_length == len(packet) - 5
                    and (packet[5] | packet[6] << 8) == acl_length - 4  # the whole L2CAP PDU
                    and (packet[7] | packet[8] << 8) == _ATT_CID):
                self.delivered += 1
                callback(packet[_NOTIFICATION_HEADER:])
                return
        self.host.on_packet(packet)

    def on_transport_lost(self) -> None:
        self.clear()
        self.host.on_transport_lost()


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
        self._fast: NotificationFastPath | None = None
        self._short_path_before = 0  # delivered by the short paths of closed HCI transports

    @property
    def is_connected(self) -> bool:
        return self._connection is not None

    @property
    def address(self) -> str | None:
        return self._address

    @property
    def short_path_notifications(self) -> int:
        """Notifications that reached their callback on ``NotificationFastPath``, in all."""
        return self._short_path_before + (self._fast.delivered if self._fast else 0)

    def _hci_alive(self) -> bool:
        """Whether the HCI transport is open and its far end has not gone away."""
        return self._hci is not None and not self._hci.source.terminated.done()

    async def _open(self, timeout_s: float) -> Device:
        """The powered-on host device, (re)opening the HCI transport when it is not alive.

        A dead transport (the simulator's process or the dongle gone: bumble's source
        terminated) is closed first; opening is retried every ``ADAPTER_POLL_S`` for up to
        ``timeout_s``, so an adapter that comes back is in use within that poll period.
        """
        if self._device is not None and self._hci_alive():
            return self._device
        await self._release()
        deadline = asyncio.get_running_loop().time() + timeout_s
        while True:
            try:
                self._hci = await open_transport(self.hci_spec)
                break
            except (OSError, ValueError) as exc:
                if asyncio.get_running_loop().time() + ADAPTER_POLL_S > deadline:
                    raise DeviceError(
                        f"cannot open HCI transport {self.hci_spec!r} within {timeout_s:g} s:"
                        f" {exc}; is edge-sim-myo (or the dongle) running and printing READY"
                        " on that port?"
                    ) from exc
                await asyncio.sleep(ADAPTER_POLL_S)
        device = Device.with_hci("gesture-edge", hci.Address(_CENTRAL_ADDRESS),
                                 self._hci.source, self._hci.sink)
        # The stream's notifications skip bumble's stack (NotificationFastPath); the host
        # still gets every other packet, in order.
        self._fast = NotificationFastPath(device.host)
        self._hci.source.set_packet_sink(self._fast)
        started = asyncio.get_running_loop().time()
        try:
            # Bounded by the whole attempt's timeout, not by one command's: power-on is ~25
            # HCI round trips through the controller's process (the simulator's, busy with
            # its own loop), which on a loaded machine take seconds in all. Cutting it off
            # early is worse than slow: the replies still in flight then arrive on the next
            # connection to the same controller and trip that host's command matching
            # (bumble: "Exception in on_packet", a later command never answered), so every
            # retry fails again. A controller process that dies is seen at once
            # (TransportLostError), so only one that is alive and silent waits this long.
            await asyncio.wait_for(device.power_on(), timeout_s)
        except Exception as exc:  # a transport that opens but does not answer HCI commands
            await self._release()
            raise DeviceError(
                f"the controller behind {self.hci_spec!r} did not answer its power-on commands"
                f" within {timeout_s:g} s ({type(exc).__name__}: {exc}); is it a Bluetooth"
                " controller?"
            ) from exc
        logger.debug("HCI transport %s opened and powered on in %.3f s", self.hci_spec,
                     asyncio.get_running_loop().time() - started)
        self._device = device
        return device

    async def _release(self) -> None:
        """Close the HCI transport and forget the host device built on it; a link still
        recorded is reported down (a dead transport takes its links with it)."""
        hci_transport, self._hci, self._device = self._hci, None, None
        self._short_path_before = self.short_path_notifications
        self._fast = None
        if self._connection is not None:
            self._on_disconnection(0)
        if hci_transport is not None:
            try:
                await hci_transport.close()
            except Exception as exc:  # closing a dead socket may fail; it is gone either way
                logger.debug("closing HCI transport %s: %s", self.hci_spec, exc)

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
        """See :meth:`Transport.connect`. A dead HCI transport is reopened first (waiting up
        to ``timeout_s`` for it to come back, and up to ``timeout_s`` more for the controller
        to answer its power-on commands: milliseconds when idle, seconds through a loaded
        simulator process); a failure that shows the transport is dead
        (closed by its far end, or a command left unanswered) closes it, so the next call
        opens a fresh one."""
        try:
            await self._connect(timeout_s)
        except BaseException as exc:
            if not self._hci_alive() or isinstance(exc, (CommandTimeoutError, TransportLostError,
                                                         asyncio.CancelledError)):
                await self._release()
            if isinstance(exc, (CommandTimeoutError, TransportLostError)):
                raise DeviceError(
                    f"HCI transport {self.hci_spec!r} stopped answering ({type(exc).__name__}:"
                    f" {exc}); it was closed and will be reopened on the next attempt"
                ) from exc
            raise

    async def _connect(self, timeout_s: float) -> None:
        loop = asyncio.get_running_loop()
        started = loop.time()
        device = await self._open(timeout_s)
        # Scan even when the address is known: only an advertising armband can be connected,
        # and bumble's virtual controller never completes a cancelled connection attempt to
        # one that is not advertising (asleep), which would wedge every later attempt.
        self._address = await self._scan(device, timeout_s)
        logger.debug("armband %s found %.3f s into connect()", self._address,
                     loop.time() - started)
        try:
            connection = await device.connect(
                hci.Address(self._address), timeout=timeout_s
            )
        except (asyncio.TimeoutError, TimeoutError) as exc:
            raise DeviceTimeoutError(
                f"armband {self._address} did not accept a connection within {timeout_s:g} s;"
                " is it awake and in range?"
            ) from exc
        except (CommandTimeoutError, TransportLostError):
            raise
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
        logger.debug("armband %s connected and discovered %.3f s into connect()",
                     self._address, loop.time() - started)

    def _on_disconnection(self, _reason: int) -> None:
        if self._fast is not None:
            self._fast.clear()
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
        """See :meth:`Transport.read`; an ATT error answer raises ``DeviceError`` naming it."""
        try:
            return bytes(await self._char(uuid).read_value())
        except att.ATT_Error as exc:
            raise self._refused("reading", uuid, exc) from exc

    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
        """See :meth:`Transport.write`; an ATT error answer raises ``DeviceError`` naming it."""
        try:
            await self._char(uuid).write_value(data, with_response=response)
        except att.ATT_Error as exc:
            raise self._refused("writing", uuid, exc) from exc

    def _refused(self, what: str, uuid: str, exc: att.ATT_Error) -> DeviceError:
        try:
            name = att.ErrorCode(exc.error_code).name
        except ValueError:
            name = "unknown"
        return DeviceError(
            f"armband {self._address} refused {what} {uuid}: ATT error 0x{exc.error_code:02x}"
            f" ({name}); is this characteristic's access (read/write) the protocol's?"
        )

    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        """See :meth:`Transport.subscribe`. The notifications reach ``callback`` through
        ``NotificationFastPath`` (routed before the CCCD is written, so the first one takes
        the same path as the rest); bumble's own subscription stays registered too."""
        char = self._char(uuid)
        if self._fast is not None and self._connection is not None:
            self._fast.route(self._connection.handle, char.handle, callback)
        await char.subscribe(callback)

    async def disconnect(self) -> None:
        """See :meth:`Transport.disconnect`; at most ``HCI_REPLY_TIMEOUT_S`` (2 s): a
        controller that does not confirm by then is taken for dead and its transport closed."""
        connection = self._connection
        if connection is None:
            return
        if not self._hci_alive():
            await self._release()
            return
        try:
            await asyncio.wait_for(connection.disconnect(), HCI_REPLY_TIMEOUT_S)
        except (asyncio.TimeoutError, TimeoutError, CommandTimeoutError, TransportLostError
                ) as exc:
            logger.warning("armband %s: no answer to disconnect (%s); closing HCI transport %s",
                           self._address, type(exc).__name__, self.hci_spec)
            await self._release()
        except Exception as exc:  # the link may already be gone; the event still fires
            logger.debug("disconnect of %s: %s", self._address, exc)

    async def close(self) -> None:
        """Disconnect and close the HCI transport. At most about 2 s (see disconnect)."""
        await self.disconnect()
        await self._release()
