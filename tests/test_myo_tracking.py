"""Loss inference from characteristic order and arrival spacing, and the driver's callbacks
fed malformed payloads through a fake transport (no radio, no simulator)."""

from __future__ import annotations

import asyncio
import random
import threading
import time
from typing import Any

import numpy as np
import pytest

from drivers.myo import protocol as p
from drivers.myo.driver import EMG_PERIOD_NS, IMU_PERIOD_NS, ArrivalTracker, MyoDriver
from drivers.myo.transport import NotificationCallback, Transport, make_transport
from edge.errors import ConfigError

MS = 1_000_000


def feed(tracker: ArrivalTracker, arrivals: list[tuple[int, int]]) -> int:
    """Total lost, including what the end of the stream settles (as the driver's watchdog)."""
    return sum(tracker.arrive(char, t) for char, t in arrivals) + tracker.flush()


def stream(n: int, period: int, n_chars: int, *, lost: set[int] = frozenset(),  # type: ignore[assignment]
           jitter_ns: int = 0, seed: int = 0, delays: dict[int, int] | None = None,
           ppm: float = 0.0) -> list[tuple[int, int]]:
    """Arrivals of notifications 0..n-1 minus ``lost``; ``delays`` holds an extra delay of
    notification i, which (as on a real link) also holds back the ones queued behind it."""
    rng = random.Random(seed)
    out: list[tuple[int, int]] = []
    hold = 0
    for i in range(n):
        t = int(i * period * (1 + ppm * 1e-6)) + 1_000_000_000 + rng.randint(0, jitter_ns)
        if delays and i in delays:
            hold = max(hold, t + delays[i])
        t = max(t, hold)  # in-order delivery: nothing overtakes a delayed notification
        if i not in lost:
            out.append((i % n_chars, t))
    return out


def test_regular_stream_loses_nothing() -> None:
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), stream(400, EMG_PERIOD_NS, 4,
                                                         jitter_ns=3 * MS)) == 0


@pytest.mark.parametrize("lost", [{5}, {5, 6}, {5, 6, 7}, {10, 11, 12, 13}, {20, 21, 22, 23, 24},
                                  set(range(30, 39)), {3, 50, 51, 52, 53, 54, 55, 56, 57}])
def test_order_and_spacing_count_every_lost_emg_notification(lost: set[int]) -> None:
    arrivals = stream(200, EMG_PERIOD_NS, 4, lost=lost, jitter_ns=2 * MS, seed=len(lost))
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), arrivals) == len(lost)


@pytest.mark.parametrize("delay_ms", [15, 30, 45, 80, 150, 400])
def test_a_delay_with_a_catch_up_burst_is_not_a_loss(delay_ms: int) -> None:
    arrivals = stream(300, EMG_PERIOD_NS, 4, delays={100: delay_ms * MS}, jitter_ns=1 * MS)
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), arrivals) == 0
    imu = stream(200, IMU_PERIOD_NS, 1, delays={50: delay_ms * MS}, jitter_ns=1 * MS)
    assert feed(ArrivalTracker(IMU_PERIOD_NS, 1), imu) == 0


@pytest.mark.parametrize("seed", range(6))
def test_random_five_percent_loss_is_counted_exactly(seed: int) -> None:
    rng = random.Random(seed)
    # the first and the last two always arrive (a loss right before the very last arrival of
    # a one-characteristic stream is indistinguishable from a delay)
    lost = {i for i in range(1, 2997) if rng.random() < 0.05}
    emg = stream(3000, EMG_PERIOD_NS, 4, lost=lost, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), emg) == len(lost)
    imu = stream(3000, IMU_PERIOD_NS, 1, lost=lost, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(IMU_PERIOD_NS, 1), imu) == len(lost)


@pytest.mark.parametrize("seed", range(8))
def test_every_detectable_loss_is_counted_at_20_percent_with_3_ms_jitter(seed: int) -> None:
    """What a client can detect (and the simulator counts as detectable): a loss followed by
    two later arrivals of its stream (one shows it late, the next confirms it was not a late
    burst), or, on EMG0..3, followed by one (the characteristic order shows it)."""
    rng = random.Random(100 + seed)
    n = 1500
    lost = {i for i in range(1, n - 2) if rng.random() < 0.2} | {n - 3}
    emg = stream(n, EMG_PERIOD_NS, 4, lost=lost, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), emg) == len(lost)
    imu = stream(n, IMU_PERIOD_NS, 1, lost=lost, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(IMU_PERIOD_NS, 1), imu) == len(lost)
    # the last but one lost: only the very last arrival, late by a round, comes after it
    early = lost - {n - 3}
    imu = stream(n, IMU_PERIOD_NS, 1, lost=early | {n - 2}, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(IMU_PERIOD_NS, 1), imu) == len(early)  # not told from a delay
    emg = stream(n, EMG_PERIOD_NS, 4, lost=early | {n - 2}, jitter_ns=3 * MS, seed=seed)
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), emg) == len(early) + 1  # order shows it


def test_a_slowly_drifting_armband_clock_is_not_taken_for_loss() -> None:
    # 200 ppm slow over ten minutes: 120 ms behind the host clock by the end
    arrivals = stream(60_000, EMG_PERIOD_NS, 4, jitter_ns=2 * MS, ppm=200)
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), arrivals) == 0


def test_tracker_rejects_nonsense() -> None:
    with pytest.raises(ConfigError):
        ArrivalTracker(0, 4)


# --------------------------------------------------------------------------- fake transport


class FakeTransport(Transport):
    """Answers reads like an armband and lets the test deliver any bytes as notifications."""

    def __init__(self) -> None:
        super().__init__()
        self.subscriptions: dict[str, NotificationCallback] = {}
        self.writes: list[tuple[str, bytes]] = []
        self._up = False

    @property
    def is_connected(self) -> bool:
        return self._up

    @property
    def address(self) -> str | None:
        return "FA:4E:00:00:00:01"

    async def connect(self, timeout_s: float = 10.0) -> None:
        self._up = True

    async def disconnect(self) -> None:
        if self._up:
            self._up = False
            self._fire_disconnected()

    async def read(self, uuid: str) -> bytes:
        return {p.FIRMWARE_VERSION: bytes.fromhex("01000500b2070200"),
                p.BATTERY_LEVEL: b"\x50"}[uuid]

    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
        self.writes.append((uuid, data))

    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        self.subscriptions[uuid] = callback


def test_malformed_and_short_payloads_are_counted_and_skipped() -> None:
    fake = FakeTransport()
    driver = MyoDriver(fake, emg_mode="raw", imu=True)
    states: list[tuple[str, str]] = []
    driver.add_state_listener(lambda old, new: states.append((old, new)))

    async def scenario() -> None:
        task = asyncio.create_task(driver.run())
        while len(fake.writes) < 2:
            await asyncio.sleep(0.001)
        sub = fake.subscriptions
        good = p.encode_emg(range(8), range(-8, 0))
        sub[p.EMG_DATA[0]](good)
        sub[p.EMG_DATA[1]](b"\x01\x02\x03")  # short
        sub[p.EMG_DATA[2]](bytes(17))  # long
        sub[p.EMG_DATA[3]](good)
        sub[p.IMU_DATA](bytes(3))
        sub[p.IMU_DATA](p.encode_imu((1, 0, 0, 0), (0, 0, 1), (0, 0, 0)))
        sub[p.BATTERY_LEVEL](b"")
        sub[p.BATTERY_LEVEL](b"\x2a")
        assert driver.state == "streaming"
        driver.request_stop()
        await task

    asyncio.run(scenario())
    stats = driver.stats()
    assert stats["malformed"] == 4
    assert stats["notifications"] == 6  # data notifications; battery is not stream data
    assert stats["samples"] == 4 and stats["imu_samples"] == 1
    assert stats["lost_notifications"] == 0  # malformed ones arrived: not lost
    assert stats["battery"] == 42 and stats["firmware"] == "1.5.1970 RevD"
    # the malformed notifications' samples are gaps where they were
    assert [(g.index, g.lost) for g in driver.emg_ring.gaps()] == [(2, 2), (2, 2)]
    window = driver.emg_ring.read(0, 4)
    assert window.data[0].tolist() == list(range(8)) and window.data[1].tolist() == list(
        range(-8, 0))
    # the second sample of a pair is 5 ms after the first; the newer one carries the arrival
    assert window.t_ns[1] - window.t_ns[0] == 5 * MS
    # these arrived back to back (a catch-up burst): times are clamped, never backwards
    assert np.all(np.diff(window.t_ns) >= 0)
    # subscriptions before set_mode, never-sleep set, modes raw + IMU data
    assert set(fake.subscriptions) >= {*p.EMG_DATA, p.IMU_DATA, p.BATTERY_LEVEL}
    assert [w for _, w in fake.writes] == [p.encode_set_sleep_mode(1),
                                           p.encode_set_mode(3, 1, 0)]
    assert ("connecting", "streaming") in states and states[-1][1] == "disconnected"


def test_smoothed_mode_subscribes_fv_and_uses_a_uint16_ring() -> None:
    fake = FakeTransport()
    driver = MyoDriver(fake, emg_mode="smoothed", imu=False, never_sleep=False)

    async def scenario() -> None:
        task = asyncio.create_task(driver.run())
        while len(fake.writes) < 2:
            await asyncio.sleep(0.001)
        fake.subscriptions[p.EMG_FV](p.encode_smoothed([1000] * 8, 0))
        driver.request_stop()
        await task

    asyncio.run(scenario())
    assert p.EMG_FV in fake.subscriptions and p.EMG_DATA[0] not in fake.subscriptions
    assert driver.emg_ring.dtype == np.uint16 and driver.rate_hz == 50
    assert driver.emg_ring.read(0, 1).data.tolist() == [[1000] * 8]
    assert [w for _, w in fake.writes] == [p.encode_set_sleep_mode(0),
                                           p.encode_set_mode(1, 0, 0)]


def test_transports_are_built_by_name_without_touching_a_radio() -> None:
    bleak = make_transport("bleak", name="Myo Left")
    assert type(bleak).__name__ == "BleakTransport" and bleak.address is None
    assert not bleak.is_connected
    bumble = make_transport("bumble", hci="tcp-client:127.0.0.1:1", name="Myo")
    assert type(bumble).__name__ == "BumbleTransport" and not bumble.is_connected
    with pytest.raises(ConfigError, match="address or its name, not both"):
        make_transport("bleak", address="C4:EF:50:4D:79:6F", name="Myo")


def test_unknown_transport_and_mode_names_say_what_is_allowed() -> None:
    with pytest.raises(ConfigError, match="bleak, bumble"):
        make_transport("serial")
    with pytest.raises(ConfigError, match="raw"):
        MyoDriver(FakeTransport(), emg_mode="fast")


def test_latency_spikes_shorter_than_the_confirmation_are_not_taken_for_loss() -> None:
    """A busy host: every 250 ms up to 200 ms of 5-60 ms extra latency, delivered in order."""
    rng = random.Random(5)
    arrivals = []
    hold = 0
    for i in range(3000):
        t = 1_000_000_000 + i * EMG_PERIOD_NS + rng.randint(0, 4 * MS)
        phase = i % 25
        if phase == 0:
            spike_len, extra = rng.randint(0, 20), rng.randint(5, 60) * MS
        if phase < spike_len:
            t += extra
        hold = max(hold, t)
        arrivals.append((i % 4, hold))
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), arrivals) == 0
    imu = [(0, t) for _, t in arrivals[::2]]
    assert feed(ArrivalTracker(IMU_PERIOD_NS, 1), imu) == 0


def test_a_stream_that_ends_inside_a_late_burst_loses_nothing() -> None:
    arrivals = stream(300, EMG_PERIOD_NS, 4, jitter_ns=1 * MS)
    # the last 30 notifications are held back 60 ms and then arrive back to back
    late_from = arrivals[270][1] + 60 * MS
    arrivals = arrivals[:270] + [(c, late_from + k * 1000) for k, (c, _) in
                                 enumerate(arrivals[270:])]
    assert feed(ArrivalTracker(EMG_PERIOD_NS, 4), arrivals) == 0


def test_a_round_lost_just_before_the_stream_ends_is_still_counted() -> None:
    arrivals = stream(300, IMU_PERIOD_NS, 1, lost={290}, jitter_ns=1 * MS)
    tracker = ArrivalTracker(IMU_PERIOD_NS, 1)
    assert sum(tracker.arrive(c, t) for c, t in arrivals) == 0  # not yet: too recent
    assert tracker.flush() == 1


def test_stop_after_the_driver_loop_has_ended_is_harmless() -> None:
    """The runtime stops the driver on every exit path, including after run() has ended."""
    fake = FakeTransport()
    driver = MyoDriver(fake, emg_mode="raw", imu=False)

    async def scenario() -> None:
        task = asyncio.create_task(driver.run())
        while len(fake.writes) < 2:
            await asyncio.sleep(0.001)
        driver.request_stop()
        await task

    asyncio.run(scenario())  # the loop is closed now
    driver.request_stop()
    driver.stop()
    assert driver.state == "disconnected"


class FlakyTransport(FakeTransport):
    """Fails the first ``failures`` connection attempts, noting when each attempt came."""

    def __init__(self, failures: int) -> None:
        super().__init__()
        self.failures = failures
        self.attempts: list[float] = []

    async def connect(self, timeout_s: float = 10.0) -> None:
        self.attempts.append(asyncio.get_running_loop().time())
        if len(self.attempts) <= self.failures:
            from edge.errors import DeviceNotFoundError

            raise DeviceNotFoundError("no armband advertising the Myo service (test)")
        await super().connect(timeout_s)


def test_reconnect_backs_off_doubling_to_its_cap_and_reports_every_state() -> None:
    fake = FlakyTransport(failures=5)
    driver = MyoDriver(fake, emg_mode="raw", imu=False, backoff_initial_s=0.05,
                       backoff_max_s=0.1)
    states: list[tuple[str, str]] = []
    driver.add_state_listener(lambda old, new: states.append((old, new)))
    pair = p.encode_emg([1] * 8, [2] * 8)

    async def scenario() -> None:
        task = asyncio.create_task(driver.run())
        try:
            while p.EMG_DATA[0] not in fake.subscriptions or not driver._configured:
                await asyncio.sleep(0.005)
            fake.subscriptions[p.EMG_DATA[0]](pair)
            assert driver.state == "streaming"
            await fake.disconnect()  # the link drops: the driver comes back by itself
            while len(fake.attempts) < 7 or not driver._configured:
                await asyncio.sleep(0.005)
            fake.subscriptions[p.EMG_DATA[1]](pair)
        finally:
            driver.request_stop()
            await task

    asyncio.run(scenario())
    gaps = np.diff(fake.attempts)
    print("\nattempt spacing (s):", np.round(gaps, 3).tolist())
    # 0.05, 0.1, then capped at 0.1 (doubling on would be 0.2, 0.4, 0.8 s)
    assert gaps[0] >= 0.05 - 1e-3 and gaps[1] >= 0.1 - 1e-3
    assert sum(gaps[2:5]) >= 0.3 - 3e-3 and sum(gaps[2:5]) < 0.7
    stats = driver.stats()
    assert stats["connect_failures"] == 5 and "no armband advertising" in stats["last_error"]
    assert stats["reconnects"] == 1 and stats["samples"] == 4
    assert states[:2] == [("disconnected", "connecting"), ("connecting", "disconnected")]
    assert states.count(("connecting", "disconnected")) == 5
    assert ("connecting", "streaming") in states and ("streaming", "disconnected") in states
    assert states[-1][1] == "disconnected" and states[-2] == ("connecting", "streaming")


def test_bleak_backend_chooses_one_armband_among_several(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """Scan results as BlueZ reports them (no radio): by name, by address, or a clear error."""
    from bleak.backends.device import BLEDevice
    from bleak.backends.scanner import AdvertisementData

    from drivers.myo import bleak_backend
    from edge.errors import DeviceNotFoundError

    def seen(address: str, name: str, uuids: list[str]) -> tuple[BLEDevice, AdvertisementData]:
        adv = AdvertisementData(local_name=name, manufacturer_data={}, service_data={},
                                service_uuids=uuids, tx_power=None, rssi=-60, platform_data=())
        return BLEDevice(address, name, None), adv

    found = dict((d.address, (d, a)) for d, a in (
        seen("C4:EF:50:4D:79:01", "Myo Left", [p.CONTROL_SERVICE]),
        seen("C4:EF:50:4D:79:02", "Myo Right", [p.CONTROL_SERVICE.upper()]),
        seen("AA:BB:CC:DD:EE:FF", "Myo Right", []),  # same name, not an armband
    ))

    async def discover(**_kw: object) -> dict[str, tuple[BLEDevice, AdvertisementData]]:
        return found

    monkeypatch.setattr(bleak_backend.BleakScanner, "discover", staticmethod(discover))

    def pick(**choice: str) -> str:
        return asyncio.run(bleak_backend.BleakTransport(**choice)._find(1.0)).address

    assert pick(name="Myo Right") == "C4:EF:50:4D:79:02"
    assert pick(address="c4:ef:50:4d:79:01") == "C4:EF:50:4D:79:01"
    with pytest.raises(DeviceNotFoundError, match="2 armbands in range.*--address or --name"):
        pick()
    with pytest.raises(DeviceNotFoundError, match="named 'Myo Middle'.*Myo Left"):
        pick(name="Myo Middle")


class FakeBlueZ:
    """bleak's scanner and client as BlueZ drives them, with an adapter that can be dropped
    (its device objects then vanish: a BLEDevice found before can never connect again)."""

    def __init__(self) -> None:
        self.adapter_up = True
        self.generation = 0  # bumped when the adapter comes back: new D-Bus objects
        self.scans = 0
        self.connects: list[int] = []  # generation of the device each connect was given
        self.clients: list[Any] = []

    def device(self) -> Any:
        from bleak.backends.device import BLEDevice

        return BLEDevice("C4:EF:50:4D:79:6F", "Myo", {"path": f"/gen{self.generation}"})

    async def discover(self, **_kw: object) -> dict[str, Any]:
        from bleak.backends.scanner import AdvertisementData
        from bleak.exc import BleakError

        self.scans += 1
        if not self.adapter_up:
            raise BleakError("No Bluetooth adapters found.")
        adv = AdvertisementData(local_name="Myo", manufacturer_data={}, service_data={},
                                service_uuids=[p.CONTROL_SERVICE], tx_power=None, rssi=-60,
                                platform_data=())
        dev = self.device()
        return {dev.address: (dev, adv)}

    def drop_adapter(self, *, callback: bool) -> None:
        self.adapter_up = False
        for client in self.clients:
            client.connected = False
            if callback:
                client.on_disconnect(client)
        self.clients.clear()

    def restore_adapter(self) -> None:
        self.generation += 1
        self.adapter_up = True

    def client_class(self) -> type:
        from bleak.exc import BleakError

        bluez = self

        class Client:
            def __init__(self, device: Any, disconnected_callback: Any, **_kw: object) -> None:
                self.device, self.on_disconnect = device, disconnected_callback
                self.connected = False
                self.notify: dict[str, Any] = {}

            @property
            def is_connected(self) -> bool:
                return self.connected

            async def connect(self) -> None:
                bluez.connects.append(int(self.device.details["path"][4:]))
                if not bluez.adapter_up or self.device.details["path"] != f"/gen{bluez.generation}":
                    raise BleakError(f"Device with address {self.device.address} was not found.")
                self.connected = True
                bluez.clients.append(self)

            async def disconnect(self) -> None:
                if not bluez.adapter_up:
                    raise BleakError("org.freedesktop.DBus.Error.UnknownObject")
                self.connected = False
                self.on_disconnect(self)

            async def read_gatt_char(self, uuid: str) -> bytearray:
                return bytearray({p.FIRMWARE_VERSION: bytes.fromhex("01000500b2070200"),
                                  p.BATTERY_LEVEL: b"\x50"}[uuid])

            async def write_gatt_char(self, uuid: str, data: bytes, response: bool) -> None:
                pass

            async def start_notify(self, uuid: str, callback: Any) -> None:
                self.notify[uuid] = callback

        return Client


@pytest.mark.parametrize("callback", [True, False], ids=["bluez-reports-it", "silent"])
def test_bleak_backend_reconnects_after_bluez_drops_the_adapter(
        monkeypatch: pytest.MonkeyPatch, callback: bool) -> None:
    """The adapter goes away (with or without BlueZ reporting the link down) and comes back
    with new device objects: the driver retries with its backoff, scans again instead of
    reusing the vanished device, and streams again; stop() ends promptly throughout."""
    from drivers.myo import bleak_backend

    bluez = FakeBlueZ()
    monkeypatch.setattr(bleak_backend.BleakScanner, "discover", staticmethod(bluez.discover))
    monkeypatch.setattr(bleak_backend, "BleakClient", bluez.client_class())
    transport = bleak_backend.BleakTransport()
    driver = MyoDriver(transport, emg_mode="raw", imu=False, backoff_initial_s=0.02,
                       backoff_max_s=0.05, stall_timeout_s=0.1, stall_reconnect_s=0.2)
    pair = bytearray(p.encode_emg([1] * 8, [2] * 8))

    async def until(condition: Any, timeout_s: float = 5.0) -> None:
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not condition():
            assert asyncio.get_running_loop().time() < deadline, driver.stats()
            await asyncio.sleep(0.005)

    async def scenario() -> None:
        task = asyncio.create_task(driver.run())
        try:
            await until(lambda: driver._configured and bluez.clients)
            bluez.clients[0].notify[p.EMG_DATA[0]](None, pair)
            assert driver.state == "streaming"
            bluez.drop_adapter(callback=callback)
            await until(lambda: driver.state == "disconnected")
            await until(lambda: driver.stats()["connect_failures"] >= 3)
            assert not transport.is_connected
            bluez.restore_adapter()
            await until(lambda: driver._configured and bluez.clients)
            bluez.clients[0].notify[p.EMG_DATA[1]](None, pair)
            assert driver.state == "streaming"
        finally:
            driver.request_stop()
            await asyncio.wait_for(task, 2.0)

    asyncio.run(scenario())
    stats = driver.stats()
    assert stats["reconnects"] == 1 and stats["samples"] == 4
    assert "No Bluetooth adapters found" in stats["last_error"]
    assert bluez.connects[-1] == 1  # connected with the device found after the adapter came back
    assert bluez.scans >= 4  # every failed attempt scanned again
    assert driver.state == "disconnected"


def test_send_command_times_out_with_a_device_timeout_error() -> None:
    """An unacknowledged command raises DeviceTimeoutError after its timeout (on Python 3.10
    concurrent.futures.TimeoutError is not the builtin TimeoutError: both are caught)."""
    from edge.errors import DeviceTimeoutError

    class SilentCommands(FakeTransport):
        async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None:
            await super().write(uuid, data, response=response)
            if len(self.writes) > 2:  # the two set-up writes are answered, later ones never
                await asyncio.Event().wait()

    driver = MyoDriver(SilentCommands(), emg_mode="raw", imu=False)
    runner = threading.Thread(target=lambda: asyncio.run(driver.run()), daemon=True)
    runner.start()
    try:
        deadline = time.monotonic() + 5.0
        while not driver._configured_ns:
            assert time.monotonic() < deadline, driver.stats()
            time.sleep(0.005)
        with pytest.raises(DeviceTimeoutError, match="did not acknowledge command 0301"):
            driver.send_command(p.encode_vibrate(p.VibrationType.SHORT), timeout_s=0.2)
    finally:
        driver.request_stop()
        runner.join(5.0)
    assert not runner.is_alive()
