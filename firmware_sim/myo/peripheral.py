"""The simulated Myo armband: a bumble GATT peripheral that streams like a real one.

:class:`MyoSimulator` owns a bumble ``LocalLink`` with the armband's virtual controller on it.
Centrals reach it either

- across processes: :meth:`MyoSimulator.serve_hci` puts a second controller on the link and
  serves it as HCI over a bumble transport (``tcp-server:127.0.0.1:PORT``), which a driver in
  another process opens as ``tcp-client:127.0.0.1:PORT`` exactly as it would a USB dongle; or
- in one process: :class:`SimulatorThread` runs the simulator and its HCI server on an
  event loop in a background thread (what ``edge-record --source sim`` and tests use).

The GATT table keeps a real armband's attribute order, so handles match what open clients that
hard-code them expect (EMG0..3 values at 0x2b/0x2e/0x31/0x34, IMU at 0x1c, command at 0x19).

Pacing: the stream runs on absolute deadlines ``t0 + k * 10 ms`` on the monotonic clock (the
event loop's clock), so lateness never accumulates: a ten-minute stream ends within one tick of
ten minutes. Each tick reads two raw samples; raw/filtered modes send one EMG notification on
EMG0..3 in turn, smoothed mode sends an FV value every second tick, IMU mode every second tick.
The signal timeline starts with the first ``set_mode`` and keeps running while no central is
connected (samples of an outage are lost, as with a real armband); a new link starts with
streaming off until the central sets the modes again. Smoothed values are the raw signal
rectified and low-passed (see :mod:`drivers.myo.envelope`); filtered values
are high-passed at 2 Hz (:class:`firmware_sim.myo.sources.FilteredEmg`).

GATT behaviour: each characteristic's ATT permissions follow its declared properties, and the
server answers as a GATT server must: a read of an attribute without READ (the Command
characteristic 0x0401, EMG0..3, IMU data, ...) gets ATT error 0x02 Read Not Permitted, a write
to one without WRITE (firmware info 0x0101, firmware version 0x0201, battery level 0x2A19,
device name 0x2A00, EMG0..3, ...) gets 0x03 Write Not Permitted, at once, with the link and the
streams left as they were; Command takes write requests only, and a write command (without
response) to it is ignored (counted in ``att_refused``). ``imu_mode`` 4 (send_raw) streams the
IMU data characteristic in the header's one IMU layout, as ``imu_mode`` 1 does.

Byte order: ``myohw.h`` says "all values are big-endian"; that does not hold. The armband sends
every multi-byte value little-endian, every open client decodes it so, and so does this
simulator (``drivers.myo.protocol`` packs and parses with ``<``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
import socket
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import asdict, dataclass, field
from typing import Any, NoReturn

from bumble import att, hci
from bumble.controller import Controller
from bumble.core import UUID, AdvertisingData
from bumble.device import Connection, Device, DeviceConfiguration
from bumble.gatt import Characteristic, CharacteristicValue, Service
from bumble.host import Host
from bumble.link import LocalLink
from bumble.transport import open_transport
from bumble.transport.common import AsyncPipeSink, Transport
from bumble.transport.tcp_server import open_tcp_server_transport_with_socket

from drivers.myo import protocol as p
from edge.errors import ConfigError, DeviceTimeoutError, ProtocolError
from firmware_sim.myo.sources import FilteredEmg, SmoothedEmg, Source, StillImu, load_source

logger = logging.getLogger(__name__)

TICK_S = 0.010  # one EMG notification (two 200 Hz samples) per tick
# Legacy advertising data is 31 bytes: flags (3) and the 128-bit control service (18) leave 10,
# 2 of them the name's header.
MAX_NAME_BYTES = 8
SERVICE_CHANGED = "00002a05-0000-1000-8000-00805f9b34fb"

# imu_mode values that stream 0x0402. send_raw (4) is "Send raw IMU data streams" in myohw.h,
# which defines one IMU data layout (myohw_imu_data_t) and no other, so raw mode streams that
# layout at 50 Hz like send_data (the simulated arm's values have no calibration to undo).
_IMU_STREAMING = (p.ImuMode.DATA, p.ImuMode.ALL, p.ImuMode.RAW)

# Pose ids a classifier event reports for script labels (the dataset's gesture names).
_LABEL_POSES = {
    "rest": p.Pose.REST, "neutral": p.Pose.REST, "hand close": p.Pose.FIST, "fist": p.Pose.FIST,
    "wrist flexion": p.Pose.WAVE_IN, "wave in": p.Pose.WAVE_IN,
    "wrist extension": p.Pose.WAVE_OUT, "wave out": p.Pose.WAVE_OUT,
    "hand open": p.Pose.FINGERS_SPREAD, "fingers spread": p.Pose.FINGERS_SPREAD,
}


@dataclass
class SimConfig:
    """What the simulated armband plays and which faults it injects.

    ``drop`` is the fraction of notifications (EMG, FV and IMU alike) silently not sent;
    ``disconnect_after_s`` drops the link once, that long after streaming started;
    ``jitter_ms`` delays each tick by a uniform 0..jitter ms (order is kept);
    ``stall_after_s`` stops all notifications and command handling that long after streaming
    started, with the link left up ("stops responding"); ``sleep_after_s`` is how long the
    armband stays awake without motion unless told never-sleep (a real one: about 30 s);
    ``move_after_s`` makes the still arm start moving that long after power-on: an armband
    asleep from stillness wakes on it and advertises again (not one sent to deep sleep);
    ``unlock_timed_s`` how long an ``unlock`` of type timed lasts before it locks again.
    """

    replay: str | None = None
    loop: bool = False
    seed: int = 0
    drop: float = 0.0
    disconnect_after_s: float | None = None
    jitter_ms: float = 0.0
    stall_after_s: float | None = None
    sleep_after_s: float = 30.0
    move_after_s: float | None = None
    # How long an unlock(timed) lasts before the armband locks again. The protocol leaves it to
    # the firmware; Thalmic's SDK describes it as a short fixed period, taken here as 2 s.
    unlock_timed_s: float = 2.0
    name: str = "Myo"
    address: str = "C4:EF:50:4D:79:6F"
    battery: int = 87
    firmware: tuple[int, int, int, int] = (1, 5, 1970, 2)

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop < 1.0:
            raise ConfigError(f"drop is a fraction of notifications in [0, 1), got {self.drop}")
        if self.jitter_ms < 0:
            raise ConfigError(f"jitter_ms must be >= 0, got {self.jitter_ms}")
        if self.unlock_timed_s <= 0:
            raise ConfigError(f"unlock_timed_s must be a positive number of seconds, got"
                              f" {self.unlock_timed_s}")
        for name in ("disconnect_after_s", "stall_after_s", "move_after_s"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"{name} must be a positive number of seconds, got {value}")
        if not 0 < len(self.name.encode()) <= MAX_NAME_BYTES:
            raise ConfigError(
                f"name {self.name!r} is {len(self.name.encode())} bytes; the simulated armband"
                f" advertises its name beside the control service in 31 bytes, which leaves"
                f" 1..{MAX_NAME_BYTES}: choose a shorter name"
            )
        if not 0 <= self.battery <= 100:
            raise ConfigError(f"battery must be 0..100 %, got {self.battery}")


@dataclass
class SimStats:
    """Counters the simulator reports (the ``STREAM-END``/``STATS`` JSON lines)."""

    sent: int = 0
    sent_emg: int = 0
    sent_fv: int = 0
    sent_imu: int = 0
    dropped: int = 0
    dropped_emg: int = 0
    dropped_fv: int = 0
    dropped_imu: int = 0
    # What a client can detect, on one link, of the drops of one stream (EMG0..3 together,
    # FV, IMU): the characteristic order shows a run of EMG drops modulo 4 at the next
    # notification sent; the rest (whole rounds of EMG0..3, every FV or IMU drop) shows only
    # in arrival timing, which needs one more notification after that one to tell a loss
    # from a late arrival (see drivers.myo.driver.ArrivalTracker). Drops before a link's
    # first notification of their stream, or not yet followed as that needs, are
    # "undetectable", counted apart so tests compare exactly.
    dropped_detectable: int = 0
    dropped_detectable_emg: int = 0
    dropped_detectable_fv: int = 0
    dropped_detectable_imu: int = 0
    dropped_head: int = 0  # before a link's first notification of their stream
    dropped_tail: int = 0  # not followed as detection needs before their link closed
    dropped_undetectable: int = 0  # head + tail + those not yet followed (so far)
    samples_streamed: int = 0
    connections: int = 0
    disconnections_forced: int = 0
    commands: list[str] = field(default_factory=list)
    bad_commands: int = 0
    att_refused: int = 0  # reads/writes answered Read/Write Not Permitted, or ignored
    emg_mode: int = 0
    imu_mode: int = 0
    sleep_mode: int = 0
    locked: bool = True  # an armband starts locked; unlock/lock commands change it
    lock_events: list[str] = field(default_factory=list)  # "locked"/"unlocked", in order
    vibrations: int = 0  # vibrate and vibrate2 commands carried out
    asleep: bool = False
    deep_sleep: bool = False  # asleep by the deep_sleep command: only a charger wakes it
    wakes: int = 0  # times it woke from sleep on motion
    stalled: bool = False
    stream_ended: bool = False
    max_lateness_ms: float = 0.0
    max_jitter_ms: float = 0.0  # the largest delay the jitter fault added to a tick


class _GattCharacteristic(Characteristic[Any]):
    """A characteristic whose ATT permissions follow its properties, answered as a GATT
    server does: a read where READ is not declared gets ATT error 0x02 (Read Not Permitted), a
    write where neither WRITE nor WRITE_WITHOUT_RESPONSE is, 0x03 (Write Not Permitted).
    bumble checks neither: it keeps the bytes of any write and leaves a read of a value
    without a read function unanswered."""

    refused: Callable[[], None] | None = None  # counts an ATT error answered

    def __init__(self, uuid: str, props: Characteristic.Properties, value: Any) -> None:
        perms = Characteristic.Permissions(0)
        if props & Characteristic.Properties.READ:
            perms |= Characteristic.Permissions.READABLE
        if props & (Characteristic.Properties.WRITE
                    | Characteristic.Properties.WRITE_WITHOUT_RESPONSE):
            perms |= Characteristic.Permissions.WRITEABLE
        super().__init__(uuid, props, perms, value)

    def _refuse(self, code: att.ErrorCode) -> NoReturn:
        if self.refused is not None:
            self.refused()
        raise att.ATT_Error(error_code=code, att_handle=self.handle)

    async def read_value(self, bearer: att.Bearer) -> bytes:
        if not self.permissions & Characteristic.Permissions.READABLE:
            self._refuse(att.ErrorCode.READ_NOT_PERMITTED)
        return await super().read_value(bearer)

    async def write_value(self, bearer: att.Bearer, value: bytes) -> None:
        if not self.permissions & Characteristic.Permissions.WRITEABLE:
            self._refuse(att.ErrorCode.WRITE_NOT_PERMITTED)
        await super().write_value(bearer, value)


class MyoSimulator:
    """One simulated armband on its own ``LocalLink``. All methods run on one event loop.

    ``link`` puts it on another armband's link instead (several armbands in range of one
    central, as a test of choosing one by name or address needs).
    """

    def __init__(self, config: SimConfig, source: Source | None = None,
                 link: LocalLink | None = None) -> None:
        self.config = config
        self.source = source if source is not None else load_source(
            config.replay, loop=config.loop, seed=config.seed
        )
        self.stats = SimStats()
        self.link = link if link is not None else LocalLink()
        self._rng = random.Random(config.seed)
        self._jitter_rng = random.Random(config.seed + 1)
        self._controller = Controller("myo", link=self.link, public_address=config.address)
        dev_config = DeviceConfiguration(
            name=config.name,
            address=hci.Address(config.address),
            gap_service_enabled=False,  # added by hand below, in the armband's order
            gatt_service_enabled=False,
        )
        self.device = Device(
            config=dev_config,
            host=Host(self._controller, AsyncPipeSink(self._controller)),
        )
        self._chars: dict[str, Characteristic[Any]] = {}
        self.device.add_services(self._services())
        # bumble's server carries out a write command (write without response) on any
        # attribute; a GATT server only does so where the properties allow it.
        self._server_write_command = self.device.gatt_server.on_att_write_command
        self.device.gatt_server.on_att_write_command = (  # type: ignore[method-assign]
            self._on_att_write_command)
        self._connection: Connection | None = None
        self._subscribed: set[str] = set()
        self._central_controllers: list[Controller] = []
        self._transports: list[Transport] = []
        self._stream_task: asyncio.Task[None] | None = None
        self._sleep_task: asyncio.Task[None] | None = None
        self._stream_t0: float | None = None
        self._classifier = 0
        self._smoother = SmoothedEmg()
        self._filter = FilteredEmg()
        self._imu = StillImu(None if config.move_after_s is None
                             else time.monotonic() + config.move_after_s)
        self._last_label: str | None = None
        self._pending: set[asyncio.Task[None]] = set()
        self._sent_kinds: set[str] = set()  # streams with a notification sent on this link
        self._pending_drops: dict[str, int] = {}  # per stream: drops since its last one sent
        self._awaiting: dict[str, int] = {}  # per stream: timing-only drops shown, unconfirmed
        self.on_stream_end: Callable[[SimStats], None] | None = None
        self._advertising = False
        self._last_activity = time.monotonic()  # for the sleep-after-stillness timer
        self._relock: asyncio.TimerHandle | None = None  # pending end of a timed unlock

    # ----------------------------------------------------------------- GATT table

    def _char(self, uuid: str, props: Characteristic.Properties, value: Any
              ) -> Characteristic[Any]:
        char = _GattCharacteristic(uuid, props, value)
        char.refused = self._count_refused
        self._chars[uuid] = char
        if props & (Characteristic.Properties.NOTIFY | Characteristic.Properties.INDICATE):
            char.on(char.EVENT_SUBSCRIPTION,
                    lambda _bearer, notify, indicate, u=uuid: self._on_subscription(
                        u, notify or indicate))
        return char

    def _count_refused(self) -> None:
        self.stats.att_refused += 1

    def _services(self) -> list[Service]:
        """The armband's services in its attribute order (handles in the comments)."""
        props = Characteristic.Properties
        read, notify, indicate = props.READ, props.NOTIFY, props.INDICATE
        cfg = self.config
        # The serial is the address reversed (least significant byte first), which is the
        # byte order bumble keeps an address in.
        serial = hci.Address(cfg.address).address_bytes
        info = p.FirmwareInfo(serial, unlock_pose=p.Pose.DOUBLE_TAP, active_classifier_type=0,
                              active_classifier_index=0, has_custom_classifier=False,
                              stream_indicating=False, sku=1)
        version = p.FirmwareVersion(*cfg.firmware)
        return [
            Service("1800", [  # 0x01 GAP
                self._char(p.DEVICE_NAME, read, cfg.name.encode()),  # 0x02/0x03
                self._char(p.sig_uuid(0x2A01), read, bytes(2)),  # 0x04/0x05 appearance
                self._char(p.sig_uuid(0x2A04), read, bytes.fromhex("0600060000006400")),  # PPCP
            ]),
            Service("1801", [  # 0x08 GATT
                self._char(SERVICE_CHANGED, indicate, bytes(4)),  # 0x09/0x0a, CCCD 0x0b
            ]),
            # 0x0c: the armband has a one-characteristic service here; a Device Information
            # manufacturer name stands in for it so the handles after it line up.
            Service("180A", [
                self._char(p.sig_uuid(0x2A29), read, b"Thalmic Labs"),  # 0x0d/0x0e
            ]),
            Service(p.BATTERY_SERVICE, [  # 0x0f
                self._char(p.BATTERY_LEVEL, read | notify, p.encode_battery(cfg.battery)),
            ]),
            Service(p.CONTROL_SERVICE, [  # 0x13
                self._char(p.FIRMWARE_INFO, read, p.encode_firmware_info(info)),  # 0x15
                self._char(p.FIRMWARE_VERSION, read, p.encode_firmware_version(version)),  # 0x17
                # write with response only, as on the armband: a write command (without
                # response) to it is ignored (see _on_att_write_command)
                self._char(p.COMMAND, props.WRITE,  # 0x19
                           CharacteristicValue(write=self._on_command_write)),
            ]),
            Service(p.IMU_SERVICE, [  # 0x1a
                self._char(p.IMU_DATA, notify, bytes(20)),  # 0x1c, CCCD 0x1d
                self._char(p.MOTION_EVENT, indicate, bytes(3)),  # 0x1f, CCCD 0x20
            ]),
            Service(p.CLASSIFIER_SERVICE, [  # 0x21
                self._char(p.CLASSIFIER_EVENT, indicate, bytes(6)),  # 0x23, CCCD 0x24
            ]),
            Service(p.FV_SERVICE, [  # 0x25
                self._char(p.EMG_FV, notify, bytes(17)),  # 0x27, CCCD 0x28
            ]),
            Service(p.EMG_SERVICE, [  # 0x29
                self._char(uuid, notify, bytes(16)) for uuid in p.EMG_DATA  # 0x2b .. 0x34
            ]),
        ]

    # ----------------------------------------------------------------- lifecycle

    async def power_on(self) -> None:
        """Start the host stack and advertise the control service. Returns within ~10 ms."""
        self.device.on(self.device.EVENT_CONNECTION, self._on_connection)
        await self.device.power_on()
        await self._advertise()
        self._sleep_task = asyncio.create_task(self._sleep_watch())

    async def _advertise(self) -> None:
        if self.stats.asleep or self._advertising:
            return
        adv = bytes(AdvertisingData([
            (AdvertisingData.FLAGS, bytes([0x06])),
            (AdvertisingData.COMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
             UUID(p.CONTROL_SERVICE).to_bytes()),
            # A real armband sends its name in the scan response only; bumble's virtual
            # controller answers a scan with the advertising data again, so without the name
            # here no central could choose this armband by name.
            (AdvertisingData.COMPLETE_LOCAL_NAME, self.config.name.encode()),
        ]))
        scan_response = bytes(AdvertisingData([
            (AdvertisingData.COMPLETE_LOCAL_NAME, self.config.name.encode()),
        ]))
        await self.device.start_advertising(
            advertising_data=adv, scan_response_data=scan_response,
            advertising_interval_min=20.0, advertising_interval_max=20.0,
        )
        self._advertising = True

    async def add_central(self) -> Controller:
        """A controller on this armband's link for a central in the same event loop."""
        controller = Controller(f"central{len(self._central_controllers)}", link=self.link)
        self._central_controllers.append(controller)
        return controller

    async def serve_hci(self, spec: str) -> str:
        """Serve a central controller as HCI over ``spec`` (e.g. ``tcp-server:127.0.0.1:0``).

        Returns the spec actually served (port 0 is replaced by the chosen port). Returns as
        soon as the socket listens; the central may connect any time after.
        """
        if spec.startswith("tcp-server:"):
            host, port = spec[len("tcp-server:"):].rsplit(":", 1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # Without this every ATT request/response waits out Nagle + delayed ACK (~40 ms)
            # on the accepted socket; Linux copies the option from the listening socket.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.bind((host, int(port)))
            transport = await open_tcp_server_transport_with_socket(sock)
            spec = f"tcp-server:{host}:{sock.getsockname()[1]}"
        else:
            transport = await open_transport(spec)
        self._transports.append(transport)
        controller = Controller(
            f"central{len(self._central_controllers)}",
            host_source=transport.source,
            host_sink=transport.sink,
            link=self.link,
        )
        self._central_controllers.append(controller)
        return spec

    async def close(self) -> None:
        """Stop streaming and close the HCI servers. Returns within ~100 ms."""
        for task in (self._stream_task, self._sleep_task):
            if task is not None:
                task.cancel()
        if self._relock is not None:
            self._relock.cancel()
        if self._pending:
            await asyncio.wait(set(self._pending), timeout=1.0)
        for transport in self._transports:
            await transport.close()
            # bumble's TCP server transport closes neither its listening socket nor the
            # accepted connection; close both so nothing leaks into the caller's process.
            connection = getattr(transport.sink, "transport", None)
            if connection is not None:
                connection.close()
            server = getattr(transport, "server", None)
            if server is not None:
                server.close()
                await asyncio.wait_for(server.wait_closed(), 2.0)

    def stats_dict(self) -> dict[str, Any]:
        """The counters as a JSON-ready dict (what ``STREAM-END``/``STATS`` print)."""
        self.stats.dropped_undetectable = (self.stats.dropped_head + self.stats.dropped_tail
                                           + sum(self._pending_drops.values())
                                           + sum(self._awaiting.values()))
        return asdict(self.stats)

    # ----------------------------------------------------------------- events

    def _on_connection(self, connection: Connection) -> None:
        self._connection = connection
        self._advertising = False
        self.stats.connections += 1
        self._last_activity = time.monotonic()
        connection.on(connection.EVENT_DISCONNECTION, self._on_disconnection)

    def _on_disconnection(self, _reason: int) -> None:
        self._connection = None
        self._subscribed.clear()
        # drops after the last notification of their stream on this link stay unseen
        self.stats.dropped_tail += (sum(self._pending_drops.values())
                                    + sum(self._awaiting.values()))
        self._pending_drops.clear()
        self._awaiting.clear()
        self._sent_kinds.clear()
        # Like an armband, a new link starts with streaming off and the default sleep mode:
        # a central sets them again after connecting (the timeline itself keeps running).
        self.stats.emg_mode = self.stats.imu_mode = self._classifier = 0
        self.stats.sleep_mode = p.SleepMode.NORMAL
        self._set_lock(p.UnlockType.LOCK, announce=False)
        # A real armband goes back to advertising unless it went to sleep.
        self._background(self._advertise())

    def _on_att_write_command(self, bearer: Any, request: att.ATT_Write_Command) -> None:
        attribute = self.device.gatt_server.get_attribute(request.attribute_handle)
        if (isinstance(attribute, Characteristic) and not attribute.properties
                & Characteristic.Properties.WRITE_WITHOUT_RESPONSE):
            # A write command has no response to carry an error: it is dropped, and counted.
            self.stats.att_refused += 1
            logger.info("ignored write command to 0x%04x (%s): its properties do not allow"
                        " write without response", request.attribute_handle, attribute.uuid)
            return
        self._server_write_command(bearer, request)

    def _on_subscription(self, uuid: str, enabled: bool) -> None:
        if enabled:
            self._subscribed.add(uuid)
        else:
            self._subscribed.discard(uuid)

    def _on_command_write(self, _connection: Connection, value: bytes) -> None:
        if self.stats.stalled:
            return  # not responding: commands are ignored like everything else
        try:
            cmd = p.parse_command(bytes(value))
        except ProtocolError as exc:
            self.stats.bad_commands += 1
            logger.warning("ignored command write %s: %s", bytes(value).hex(), exc)
            return
        self.stats.commands.append(f"{cmd.command.name.lower()}:{cmd.payload.hex()}")
        self._last_activity = time.monotonic()
        if cmd.command == p.Command.SET_MODE:
            self.stats.emg_mode, self.stats.imu_mode, self._classifier = cmd.payload
            if (self.stats.emg_mode or self.stats.imu_mode) and self._stream_task is None:
                self._stream_task = asyncio.get_running_loop().create_task(self._stream())
            if self._classifier:
                self._indicate(p.CLASSIFIER_EVENT,
                               p.encode_classifier_event(p.ClassifierEventType.ARM_SYNCED,
                                                         bytes([1, 1])))
        elif cmd.command == p.Command.SET_SLEEP_MODE:
            self.stats.sleep_mode = cmd.payload[0]
        elif cmd.command == p.Command.DEEP_SLEEP:
            self.stats.deep_sleep = True
            self._background(self._sleep("deep_sleep command"))
        elif cmd.command == p.Command.UNLOCK:
            if cmd.payload[0] not in tuple(p.UnlockType):
                self.stats.bad_commands += 1
                logger.warning("ignored unlock type %d; the armband knows 0 lock, 1 timed,"
                               " 2 hold", cmd.payload[0])
                return
            self._set_lock(cmd.payload[0])
        elif cmd.command in (p.Command.VIBRATE, p.Command.VIBRATE2):
            # The motor buzzes; nothing of it reaches a client, so it is counted.
            if cmd.command == p.Command.VIBRATE2 or cmd.payload[0] != p.VibrationType.NONE:
                self.stats.vibrations += 1
        # LED and user_action have no visible effect here beyond stats.commands.

    def _set_lock(self, kind: int, *, announce: bool = True) -> None:
        """unlock command: 0 lock now; 1 unlock, locking again after ``unlock_timed_s``;
        2 unlock until told otherwise. Each change is indicated on the classifier event
        characteristic (``unlocked``/``locked``) to a subscribed central with the classifier on.
        """
        if self._relock is not None:
            self._relock.cancel()
            self._relock = None
        locked = kind == p.UnlockType.LOCK
        if kind == p.UnlockType.TIMED:
            self._relock = asyncio.get_running_loop().call_later(
                self.config.unlock_timed_s, self._set_lock, p.UnlockType.LOCK)
        if locked == self.stats.locked:
            return
        self.stats.locked = locked
        if not announce:
            return
        self.stats.lock_events.append("locked" if locked else "unlocked")
        if self._classifier:
            self._indicate(p.CLASSIFIER_EVENT, p.encode_classifier_event(
                p.ClassifierEventType.LOCKED if locked else p.ClassifierEventType.UNLOCKED))

    def _background(self, coro: Coroutine[Any, Any, None]) -> None:
        """Run ``coro`` as a task that close() lets finish (HCI commands must not be cut off:
        a reply arriving for a cancelled command trips bumble's host)."""
        task = asyncio.get_running_loop().create_task(coro)
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    def _indicate(self, uuid: str, value: bytes) -> None:
        if uuid not in self._subscribed:
            return
        self._background(self.device.indicate_subscribers(self._chars[uuid], value))

    async def _sleep(self, why: str) -> None:
        logger.info("armband going to sleep (%s)", why)
        self.stats.asleep = True
        if self._advertising:
            await self.device.stop_advertising()
            self._advertising = False
        if self._connection is not None:
            await self._connection.disconnect()

    async def _sleep_watch(self) -> None:
        """Sleep after ``sleep_after_s`` without motion unless never-sleep was set; wake on
        motion again (advertising), unless deep sleep was commanded."""
        self._last_activity = time.monotonic()
        while True:
            await asyncio.sleep(0.25)
            if self.stats.deep_sleep:
                return  # only a charger would wake it
            still = not self._imu.moving
            if self.stats.asleep:
                if not still:
                    logger.info("armband woke up on motion")
                    self.stats.asleep = False
                    self.stats.wakes += 1
                    self._last_activity = time.monotonic()
                    await self._advertise()
            elif self.stats.sleep_mode == p.SleepMode.NEVER_SLEEP or not still:
                self._last_activity = time.monotonic()
            elif time.monotonic() - self._last_activity > self.config.sleep_after_s:
                await self._sleep(f"{self.config.sleep_after_s:g} s without motion")

    # ----------------------------------------------------------------- streaming

    async def _notify(self, uuid: str, value: bytes, kind: str) -> None:
        if uuid not in self._subscribed or self._connection is None:
            return  # nobody listens: not a notification at all, so not a drop either
        if self.config.drop and self._rng.random() < self.config.drop:
            self.stats.dropped += 1
            setattr(self.stats, f"dropped_{kind}", getattr(self.stats, f"dropped_{kind}") + 1)
            # detectable only once a later notification of the stream is sent (SimStats)
            self._pending_drops[kind] = self._pending_drops.get(kind, 0) + 1
            return
        await self.device.notify_subscribers(self._chars[uuid], value)
        self._count_detectable(kind)
        self.stats.sent += 1
        setattr(self.stats, f"sent_{kind}", getattr(self.stats, f"sent_{kind}") + 1)

    def _count_detectable(self, kind: str) -> None:
        """A notification of ``kind`` was sent: settle what its stream's drops became."""
        pending = self._pending_drops.pop(kind, 0)
        detectable = self._awaiting.pop(kind, 0)  # a second notification confirms them
        if kind not in self._sent_kinds:
            self.stats.dropped_head += pending  # before the link's first: no trace at all
            self._sent_kinds.add(kind)
        else:
            by_order = pending % len(p.EMG_DATA) if kind == "emg" else 0
            detectable += by_order
            if pending - by_order:
                self._awaiting[kind] = pending - by_order
        if detectable:
            self.stats.dropped_detectable += detectable
            name = f"dropped_detectable_{kind}"
            setattr(self.stats, name, getattr(self.stats, name) + detectable)

    async def _stream(self) -> None:
        """Tick every 10 ms against absolute deadlines until the source ends."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        self._stream_t0 = t0
        cfg = self.config
        k = 0
        emg_char = 0
        jitter_floor = t0
        disconnected = False
        while True:
            deadline = t0 + k * TICK_S
            if cfg.jitter_ms:
                # jitter delays a tick, never reorders: a tick waits at least for the previous
                jitter_floor = max(jitter_floor,
                                   deadline + self._jitter_rng.uniform(0, cfg.jitter_ms) / 1e3)
                self.stats.max_jitter_ms = max(self.stats.max_jitter_ms,
                                               (jitter_floor - deadline) * 1e3)
                deadline = jitter_floor
            delay = deadline - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                self.stats.max_lateness_ms = max(self.stats.max_lateness_ms, -delay * 1e3)
            elapsed = loop.time() - t0
            if (cfg.stall_after_s is not None and elapsed >= cfg.stall_after_s
                    and not self.stats.stalled):
                logger.info("armband stops responding (stall fault)")
                self.stats.stalled = True
            if (cfg.disconnect_after_s is not None and not disconnected
                    and elapsed >= cfg.disconnect_after_s and self._connection is not None):
                disconnected = True
                self.stats.disconnections_forced += 1
                logger.info("dropping the link (disconnect fault)")
                await self._connection.disconnect()
            block = self.source.read(2)
            if block.shape[0] < 2:
                break  # a replay ends at its last complete pair
            first_index = self.source.position - 2
            self.stats.samples_streamed += 2
            if self.stats.stalled or self.stats.asleep:
                k += 1
                continue
            self._maybe_classify(first_index)
            mode = self.stats.emg_mode
            if mode in (p.EmgMode.RAW, p.EmgMode.FILTERED):
                if mode == p.EmgMode.FILTERED:
                    block = self._filter(block)
                await self._notify(p.EMG_DATA[emg_char],
                                   p.encode_emg(block[0].tolist(), block[1].tolist()), "emg")
                emg_char = (emg_char + 1) % 4
            elif mode == p.EmgMode.SMOOTHED:
                for row in self._smoother(block):
                    await self._notify(p.EMG_FV, p.encode_smoothed(row.tolist(),
                                                                   int(self._imu.moving)), "fv")
            if self.stats.imu_mode in _IMU_STREAMING and k % 2 == 0:
                quat, acc, gyro = self._imu.next()
                await self._notify(p.IMU_DATA, p.encode_imu(quat, acc, gyro), "imu")
            k += 1
        self.stats.stream_ended = True
        logger.info("replay ended after %d samples", self.stats.samples_streamed)
        if self.on_stream_end is not None:
            self.on_stream_end(self.stats)

    def _maybe_classify(self, index: int) -> None:
        if not self._classifier:
            return
        label = self.source.label_at(index)
        if label != self._last_label:
            self._last_label = label
            if label is not None:
                pose = _LABEL_POSES.get(label.lower(), p.Pose.UNKNOWN)
                self._indicate(p.CLASSIFIER_EVENT, p.encode_classifier_event(
                    p.ClassifierEventType.POSE, int(pose).to_bytes(2, "little")))


class SimulatorThread:
    """A simulator on its own event loop in a background thread, served over local TCP HCI.

    ``with SimulatorThread(SimConfig(replay=...)) as sim:`` then
    ``make_transport("bumble", hci=sim.hci)``. ``start()`` blocks until the HCI server
    listens (at most ``timeout_s``); ``stop()`` blocks until the thread ends (at most 5 s).
    """

    def __init__(self, config: SimConfig, hci_spec: str = "tcp-server:127.0.0.1:0") -> None:
        self.config = config
        self._spec = hci_spec
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.sim: MyoSimulator | None = None
        self.served: str = ""
        self.stream_ended = threading.Event()

    @property
    def hci(self) -> str:
        """The client-side transport spec a central opens (``tcp-client:HOST:PORT``)."""
        return self.served.replace("tcp-server:", "tcp-client:", 1)

    def start(self, timeout_s: float = 10.0) -> SimulatorThread:
        self._thread = threading.Thread(target=self._run, name="myo-sim", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise DeviceTimeoutError(f"simulated armband did not come up within {timeout_s} s")
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            self.sim = MyoSimulator(self.config)
            self.sim.on_stream_end = lambda _stats: self.stream_ended.set()
            await self.sim.power_on()
            self.served = await self.sim.serve_hci(self._spec)
        except BaseException as exc:  # handed to start(), which raises it in the caller
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stop.wait()
        await self.sim.close()

    def stats(self) -> dict[str, Any]:
        """A snapshot of the simulator's counters (read across threads; ints are atomic)."""
        return self.sim.stats_dict() if self.sim is not None else {}

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(5.0)

    def __enter__(self) -> SimulatorThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stats_json(stats: dict[str, Any]) -> str:
    """One-line JSON for the stdout contract (``STREAM-END {...}``, ``STATS {...}``)."""
    return json.dumps(stats, sort_keys=True, default=lambda o: list(o) if isinstance(
        o, (set, tuple)) else str(o))
