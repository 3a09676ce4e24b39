"""The simulated armband in one process, the driver in this one, over bumble HCI on local TCP.

Every stream scenario starts at once from one module fixture (they run side by side, so the
module takes about as long as its longest stream, ~12 s); each test then checks one result.
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bumble import hci
from bumble.core import UUID
from bumble.device import Device, Peer
from bumble.host import Host
from bumble.transport.common import AsyncPipeSink

from drivers.myo import protocol as p
from drivers.myo.driver import MyoDriver
from drivers.myo.transport import make_transport
from edge.errors import ConfigError, DatasetError
from edge.ringbuffer import Gap
from firmware_sim.myo import (
    MyoSimulator,
    SimConfig,
    SimulatorThread,
    load_source,
    smooth_reference,
)
from firmware_sim.myo.sources import FilteredEmg

REPO = Path(__file__).resolve().parents[1]
PERSON = "Male0/training0"
SCRIPT_SEGMENTS = [("classe_0.dat", 2.0, "rest"), ("classe_5.dat", 6.0, "hand close"),
                   ("classe_6.dat", 2.0, "hand open")]  # 10 s; hand close loops its file


def read_dat(path: Path) -> np.ndarray:
    return np.fromfile(path, "<i2").reshape(-1, 8)


def expected_script(root: Path) -> np.ndarray:
    """The stream a script should produce, computed here independently of the simulator."""
    parts = []
    for name, seconds, _ in SCRIPT_SEGMENTS:
        data = read_dat(root / PERSON / name)
        n = int(seconds * 200)
        parts.append(np.concatenate([data] * (n // len(data) + 1))[:n])
    return np.concatenate(parts)


class SimProcess:
    """``edge-sim-myo`` in a child process; reads its stdout contract line by line."""

    def __init__(self, args: list[str], log: Path, console_script: bool = False) -> None:
        exe = [str(Path(sys.executable).parent / "edge-sim-myo")] if console_script else [
            sys.executable, "-m", "firmware_sim.myo"]
        self.log = log
        self._stderr = log.open("w")
        self.proc = subprocess.Popen(
            [*exe, "--hci", "tcp-server:127.0.0.1:0", *args], cwd=REPO, text=True,
            stdout=subprocess.PIPE, stderr=self._stderr,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        ready = self.expect("READY", 30.0)
        served = ready.split()[1]
        assert served.startswith("tcp-server:127.0.0.1:")
        self.hci = served.replace("tcp-server:", "tcp-client:", 1)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"simulator printed no {prefix} line in {timeout_s} s; "
                                     f"stderr: {self.log.read_text()[-2000:]}") from None
            if line.startswith(prefix):
                return line

    def json_line(self, prefix: str, timeout_s: float) -> dict[str, Any]:
        return json.loads(self.expect(prefix, timeout_s).split(" ", 1)[1])

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGTERM)
        stats = self.json_line("STATS", 10.0)
        self.proc.wait(10)
        self._stderr.close()
        assert self.proc.stdout is not None
        self.proc.stdout.close()
        return stats


@dataclass
class Run:
    """What a driver received from one simulator run."""

    emg: np.ndarray
    t_ns: np.ndarray
    gaps: list[Gap]
    imu: np.ndarray
    imu_t_ns: np.ndarray
    stats: dict[str, Any]
    sim_end: dict[str, Any]
    sim_exit: dict[str, Any]
    states: list[tuple[float, str, str]] = field(default_factory=list)


def drive(sim: SimProcess, *, run_s: float | None = None, **driver_kw: Any) -> Run:
    """Stream from a started simulator until its replay ends (or ``run_s``), stop both."""
    states: list[tuple[float, str, str]] = []
    driver = MyoDriver(make_transport("bumble", hci=sim.hci), ring_seconds=30, **driver_kw)
    driver.add_state_listener(lambda old, new: states.append((time.monotonic(), old, new)))
    sim_end: dict[str, Any] = {}
    try:
        driver.start(timeout_s=20)
        if run_s is None:
            sim_end = sim.json_line("STREAM-END", 40.0)
            # the driver settles what it still suspects once the silence is noticed
            assert driver.wait_for_state("stalled", 5.0), driver.stats()
        else:
            time.sleep(run_s)
        stats = driver.stats()
        emg = driver.emg_ring.read(0, driver.emg_ring.head)
        imu = driver.imu_ring.read(0, driver.imu_ring.head)
        gaps = driver.emg_ring.gaps()
    finally:
        driver.stop()
        sim_exit = sim.stop()
    return Run(emg.data, emg.t_ns, gaps, imu.data, imu.t_ns, stats, sim_end, sim_exit, states)


@pytest.fixture(scope="module")
def runs(myo_root: Path, tmp_path_factory: pytest.TempPathFactory
         ) -> Iterator[dict[str, Future[Any]]]:
    tmp = tmp_path_factory.mktemp("myo")
    script = tmp / "script.toml"
    script.write_text(f'root = "{myo_root}"\n' + "".join(
        f'[[segment]]\nfile = "{PERSON}/{name}"\nseconds = {seconds}\nlabel = "{label}"\n'
        for name, seconds, label in SCRIPT_SEGMENTS), encoding="utf-8")
    rec_file = myo_root / PERSON / "classe_0.dat"
    record_cmd = [str(Path(sys.executable).parent / "edge-record"), "--source", "sim",
                  "--replay", str(rec_file), "--seconds", "3", "--out", str(tmp / "rec.npz")]
    gesture_cmd = [str(Path(sys.executable).parent / "edge-record"), "--source", "sim",
                   "--gesture", "rest,fist", "--cycles", "2", "--seconds", "0.5",
                   "--countdown", "0", "--rest", "0", "--person", "Me", "--out",
                   str(tmp / "mine")]
    scenarios: dict[str, tuple[list[str], dict[str, Any]]] = {
        "exact": (["--replay", str(script)], {}),
        "drop": (["--replay", str(script), "--drop", "0.05", "--seed", "11"], {}),
        "disconnect": (["--replay", str(rec_file), "--disconnect-after", "2", "--jitter-ms", "1"],
                       {}),
        "smoothed": (["--replay", str(myo_root / PERSON / "classe_5.dat")],
                     {"emg_mode": "smoothed", "imu": False}),
        "stall": (["--stall-after", "1"],
                  {"run_s": 4.0, "stall_timeout_s": 0.3, "stall_reconnect_s": 1.0}),
    }
    timing = ("exact", "drop")  # the 10 s streams whose timing is judged run side by side
    with ThreadPoolExecutor(max_workers=8) as pool:
        # Every simulator starts first, so their start-up (imports: about a CPU second each)
        # is over before any stream begins; the other scenarios and the recorder (two more
        # processes with their own simulators) only start once the timed streams are done,
        # so that a 2-core machine is not saturated while arrival spacing is being judged.
        sims = dict(zip(scenarios, pool.map(
            lambda item: SimProcess(item[1][0], tmp / f"{item[0]}.log",
                                    console_script=item[0] == "exact"),
            scenarios.items()), strict=True))
        futures: dict[str, Future[Any]] = {
            name: pool.submit(drive, sims[name], **scenarios[name][1]) for name in timing
        }

        def after_timed(fn: Any, *args: Any, **kw: Any) -> Any:
            for name in timing:
                futures[name].exception()  # wait, without raising here
            return fn(*args, **kw)

        for name, (_, kw) in scenarios.items():
            if name not in timing:
                futures[name] = pool.submit(after_timed, drive, sims[name], **kw)
        futures["record"] = pool.submit(after_timed, subprocess.run, record_cmd,
                                        capture_output=True, text=True, timeout=60, cwd=REPO)

        def two_gesture_runs() -> tuple[Any, dict[str, bytes], Any]:
            first = subprocess.run(gesture_cmd, capture_output=True, text=True, timeout=60,
                                   cwd=REPO)
            folder = tmp / "mine" / "Me" / "training0"
            snapshot = {f.name: f.read_bytes() for f in folder.glob("classe_*.dat")}
            more = [*gesture_cmd[:gesture_cmd.index("--gesture")], "--gesture", "open",
                    "--cycles", "1", *gesture_cmd[gesture_cmd.index("--seconds"):]]
            second = subprocess.run(more, capture_output=True, text=True, timeout=60, cwd=REPO)
            return first, snapshot, second

        futures["gesture"] = pool.submit(after_timed, two_gesture_runs)
        futures["tmp"] = Future()
        futures["tmp"].set_result(tmp)
        yield futures


def test_replayed_recording_arrives_bit_exact_in_order_at_200_hz(
        runs: dict[str, Future[Any]], myo_root: Path) -> None:
    run: Run = runs["exact"].result()
    expected = expected_script(myo_root)
    assert run.emg.shape == expected.shape == (2000, 8)
    assert np.array_equal(run.emg, expected)
    assert run.sim_end["dropped"] == 0 and run.sim_end["samples_streamed"] == 2000
    assert run.stats["lost_notifications"] == 0 and run.stats["malformed"] == 0
    assert run.gaps == []
    assert np.all(np.diff(run.t_ns) >= 0)  # stamped in order of arrival
    span_s = (run.t_ns[-1] - run.t_ns[0]) / 1e9
    rate = (len(run.t_ns) - 1) / span_s
    print(f"\nraw stream: {len(run.t_ns)} samples over {span_s:.3f} s = {rate:.2f} Hz")
    assert abs(rate - 200) / 200 < 0.01
    assert run.stats["battery"] == 87 and run.stats["firmware"] == "1.5.1970 RevD"
    assert "set_sleep_mode:01" in run.sim_end["commands"]  # never-sleep set by the driver


def test_imu_arrives_at_50_hz_as_unit_quaternions(runs: dict[str, Future[Any]]) -> None:
    run: Run = runs["exact"].result()
    assert run.imu.shape[1] == 10
    assert abs(len(run.imu) - 500) <= 2  # 10 s at 50 Hz
    rate = (len(run.imu_t_ns) - 1) / ((run.imu_t_ns[-1] - run.imu_t_ns[0]) / 1e9)
    print(f"\nIMU: {len(run.imu)} samples at {rate:.2f} Hz")
    assert abs(rate - 50) / 50 < 0.02
    norms = np.linalg.norm(run.imu[:, :4], axis=1)
    assert np.all(np.abs(norms - 1) < 1e-3)
    assert np.allclose(run.imu[:, 4:7], [0, 0, 1])  # at rest: 1 g on z
    assert run.stats["lost_imu_notifications"] == 0


def test_lost_notification_count_equals_the_simulators_dropped_count(
        runs: dict[str, Future[Any]]) -> None:
    run: Run = runs["drop"].result()
    end = run.sim_end
    print(f"\n5 % drop: simulator dropped {end['dropped']} ({end['dropped_emg']} EMG, "
          f"{end['dropped_imu']} IMU, {end['dropped_undetectable']} before the first or after "
          f"the last delivered); driver counted {run.stats['lost_notifications']}")
    assert end["dropped"] > 40  # about 5 % of 1500 notifications
    # a drop before a stream's first or after its last delivered notification is invisible
    # to any client; with this seed there are none, so the counts must match exactly
    assert end["dropped_undetectable"] == 0
    assert run.stats["lost_notifications"] == end["dropped"]
    assert run.stats["lost_emg_notifications"] == end["dropped_emg"]
    assert run.stats["lost_imu_notifications"] == end["dropped_imu"]
    # every lost EMG notification is a 2-sample gap; everything that arrived is in the ring
    assert sum(g.lost for g in run.gaps) == 2 * end["dropped_emg"]
    assert len(run.emg) + 2 * end["dropped_emg"] == end["samples_streamed"]


def test_driver_streams_again_within_2_s_of_a_forced_disconnect_with_the_gap_recorded(
        runs: dict[str, Future[Any]], myo_root: Path) -> None:
    run: Run = runs["disconnect"].result()
    assert run.sim_end["disconnections_forced"] == 1
    downs = [t for t, old, new in run.states if old == "streaming" and new == "disconnected"]
    assert len(downs) == 1
    back = [t for t, _, new in run.states if new == "streaming" and t > downs[0]]
    assert back, f"never streaming again: {run.states}"
    reconnect_s = back[0] - downs[0]
    print(f"\nreconnected and streaming {reconnect_s * 1e3:.0f} ms after the link dropped; "
          f"gaps {run.gaps}")
    assert reconnect_s < 2.0
    assert run.stats["reconnects"] == 1
    assert len(run.gaps) == 1
    gap = run.gaps[0]
    ref = read_dat(myo_root / PERSON / "classe_0.dat")
    # before the gap the recording is exact; after it, it resumes exactly where the armband
    # was, and the recorded gap is the number of samples missed (arrival-time estimate)
    assert np.array_equal(run.emg[: gap.index], ref[: gap.index])
    after = run.emg[gap.index:]
    resumed_at = next(i for i in range(gap.index, len(ref) - 20)
                      if np.array_equal(ref[i: i + 20], after[:20]))
    assert np.array_equal(after, ref[resumed_at: resumed_at + len(after)])
    assert abs(gap.lost - (resumed_at - gap.index)) <= 2
    assert run.stats["lost_notifications"] == 0  # the outage is a gap, not lost notifications
    assert run.stats["disconnect_gap_samples"] == gap.lost


def test_smoothed_mode_delivers_about_50_hz_of_8H_B_values(
        runs: dict[str, Future[Any]], myo_root: Path) -> None:
    run: Run = runs["smoothed"].result()
    raw = read_dat(myo_root / PERSON / "classe_5.dat")
    expected = smooth_reference(raw[: len(raw) // 2 * 2])
    assert run.emg.dtype == np.uint16 and run.emg.shape == expected.shape
    assert np.array_equal(run.emg, expected)  # rectified + low-passed, as documented
    assert run.stats["malformed"] == 0  # every payload parsed as 17-byte <8H B
    assert run.emg.max() > 1000  # hand close: the envelope is well above rest
    rate = (len(run.t_ns) - 1) / ((run.t_ns[-1] - run.t_ns[0]) / 1e9)
    print(f"\nsmoothed: {len(run.emg)} values at {rate:.2f} Hz")
    assert abs(rate - 50) / 50 < 0.02
    assert run.sim_end["sent_fv"] == len(expected) and run.sim_end["sent_emg"] == 0


def test_a_silent_armband_is_reported_stalled_then_reconnected(
        runs: dict[str, Future[Any]]) -> None:
    run: Run = runs["stall"].result()
    sequence = [(old, new) for _, old, new in run.states]
    assert ("streaming", "stalled") in sequence
    stalled_at = next(t for t, old, new in run.states if new == "stalled")
    assert ("stalled", "disconnected") in sequence  # gave up on the silent link ...
    assert sequence.index(("stalled", "disconnected")) < len(sequence) - 1  # ... and retried
    assert run.stats["reconnects"] >= 1 and run.stats["stalls"] >= 1
    assert run.sim_exit["stalled"] is True
    first_state_t = run.states[0][0]
    assert 0.9 < stalled_at - first_state_t < 3.0  # stall after 1 s + 0.3 s timeout


def test_edge_record_against_the_simulator_writes_the_npz(
        runs: dict[str, Future[Any]], myo_root: Path) -> None:
    proc: subprocess.CompletedProcess[str] = runs["record"].result()
    assert proc.returncode == 0, proc.stderr
    tmp: Path = runs["tmp"].result()
    rec = np.load(tmp / "rec.npz")
    assert {"emg", "t_ns", "rate_hz", "mode", "dropped"} <= set(rec.files)
    emg, t_ns = rec["emg"], rec["t_ns"]
    assert emg.dtype == np.int16 and emg.shape[1] == 8 and t_ns.dtype == np.int64
    assert 590 <= len(emg) <= 610 and len(t_ns) == len(emg)  # 3 s at 200 Hz
    assert np.array_equal(emg, read_dat(myo_root / PERSON / "classe_0.dat")[: len(emg)])
    assert float(rec["rate_hz"]) == 200.0 and str(rec["mode"]) == "raw"
    assert int(rec["dropped"]) == 0
    assert "wrote" in proc.stderr and "samples at" in proc.stderr


def test_edge_record_gesture_mode_writes_a_labelled_dataset_folder(
        runs: dict[str, Future[Any]]) -> None:
    first, snapshot, second = runs["gesture"].result()
    assert first.returncode == 0, first.stderr
    assert sorted(snapshot) == [f"classe_{i}.dat" for i in range(4)]
    for data in snapshot.values():
        assert len(data) == 100 * 8 * 2  # 0.5 s at 200 Hz, int16 LE interleaved
    assert "gesture 'fist'" in first.stderr and "get ready" not in first.stderr  # countdown 0
    # a second run adds a gesture: the set grows and files keep the dataset layout
    assert second.returncode == 0, second.stderr
    folder: Path = runs["tmp"].result() / "mine" / "Me" / "training0"
    sidecar = json.loads((folder / "classes.json").read_text())
    assert sidecar["classes"] == ["rest", "fist", "open"]
    files = sorted(folder.glob("classe_*.dat"), key=lambda f: int(f.stem[7:]))
    assert [f.name for f in files] == [f"classe_{i}.dat" for i in range(5)]
    # file i is gesture i % 3, cycle i // 3; earlier files were renamed, not re-recorded
    layout = {name: (r["gesture"], r["cycle"]) for name, r in sidecar["files"].items()}
    assert layout == {"classe_0.dat": ("rest", 0), "classe_1.dat": ("fist", 0),
                      "classe_2.dat": ("open", 0), "classe_3.dat": ("rest", 1),
                      "classe_4.dat": ("fist", 1)}
    assert (folder / "classe_3.dat").read_bytes() == snapshot["classe_2.dat"]  # rest, cycle 1
    assert (folder / "classe_4.dat").read_bytes() == snapshot["classe_3.dat"]  # fist, cycle 1
    assert read_dat(folder / "classe_2.dat").shape == (100, 8)
    # the export side reads the same class names from it
    from export.data import find_classes

    assert find_classes(folder.parent.parent) == ("rest", "fist", "open")


# --------------------------------------------------------------------------- in-process


def test_gatt_table_keeps_the_armband_attribute_order() -> None:
    """Single-process LocalLink: a central controller on the simulator's own link."""

    async def scenario() -> tuple[dict[str, int], bytes]:
        sim = MyoSimulator(SimConfig())
        await sim.power_on()
        controller = await sim.add_central()
        central = Device(address=hci.Address("F0:F1:F2:F3:F4:F5"),
                         host=Host(controller, AsyncPipeSink(controller)))
        await central.power_on()
        connection = await central.connect(hci.Address(sim.config.address))
        peer = Peer(connection)
        await peer.discover_services()
        for service in peer.services:
            await service.discover_characteristics()
        chars = [c for s in peer.services for c in s.characteristics]
        wanted = [p.FIRMWARE_VERSION, p.COMMAND, p.IMU_DATA, p.CLASSIFIER_EVENT, p.EMG_FV,
                  *p.EMG_DATA, p.BATTERY_LEVEL, p.DEVICE_NAME]
        handles = {u: next(c.handle for c in chars if c.uuid == UUID(u)) for u in wanted}
        name_char = next(c for c in chars if c.uuid == UUID(p.DEVICE_NAME))
        name = await name_char.read_value()
        await connection.disconnect()
        await sim.close()
        return handles, bytes(name)

    handles, name = asyncio.run(scenario())
    # value handles that open clients hard-code (myo_raw, pyomyo; dl-myo's are these minus 1)
    assert handles[p.BATTERY_LEVEL] == 0x11
    assert handles[p.FIRMWARE_VERSION] == 0x17
    assert handles[p.COMMAND] == 0x19
    assert handles[p.IMU_DATA] == 0x1C
    assert handles[p.CLASSIFIER_EVENT] == 0x23
    assert handles[p.EMG_FV] == 0x27
    assert [handles[u] for u in p.EMG_DATA] == [0x2B, 0x2E, 0x31, 0x34]
    assert handles[p.DEVICE_NAME] == 0x03 and name == b"Myo"


def test_script_and_file_sources(myo_root: Path, tmp_path: Path) -> None:
    script = tmp_path / "s.toml"
    script.write_text(f'root = "{myo_root}"\n[[segment]]\nfile = "{PERSON}/classe_0.dat"\n'
                      'seconds = 1.5\nlabel = "rest"\n', encoding="utf-8")
    src = load_source(script)
    ref = read_dat(myo_root / PERSON / "classe_0.dat")
    assert np.array_equal(src.read(1000), ref[:300])  # 1.5 s, then the script ends
    assert src.read(2).shape == (0, 8)
    looped = load_source(myo_root / PERSON / "classe_0.dat", loop=True)
    assert np.array_equal(looped.read(len(ref) + 5)[-5:], ref[:5])
    synthetic = load_source("synthetic", seed=3)
    block = synthetic.read(400)
    assert block.shape == (400, 8) and block.min() >= -128 and block.max() <= 127
    assert np.array_equal(block, load_source(None, seed=3).read(400))  # seeded


@pytest.mark.parametrize("body,message", [
    ('[[segment]]\nfile = "x.dat"\nseconds = 1\n', "'root'"),
    ('root = "."\n', "at least one"),
    ('root = "."\n[[segment]]\nfile = "x.dat"\nseconds = -1\n', "'seconds' must be a positive"),
    ('root = "."\n[[segment]]\nseconds = 1\n', "'file' must be"),
    ('root = "."\n[[segment]]\nfile = "nope.dat"\nseconds = 1\n', "does not exist"),
    ('root = ', "cannot be read"),
])
def test_bad_scripts_name_the_field(tmp_path: Path, body: str, message: str) -> None:
    script = tmp_path / "bad.toml"
    script.write_text(body, encoding="utf-8")
    with pytest.raises((ConfigError, DatasetError), match=message):
        load_source(script)


def test_sim_config_rejects_impossible_faults() -> None:
    with pytest.raises(ConfigError, match="drop"):
        SimConfig(drop=1.5)
    with pytest.raises(ConfigError, match="disconnect_after_s"):
        SimConfig(disconnect_after_s=0)


def test_edge_record_errors_say_what_to_fix(tmp_path: Path) -> None:
    from drivers.myo.record import main

    assert main(["--source", "sim", "--seconds", "1", "--out", str(tmp_path / "x.txt")]) == 2
    assert main(["--source", "ble", "--replay", "x.dat", "--seconds", "1",
                 "--out", str(tmp_path / "x.npz")]) == 2


@pytest.mark.hardware
def test_a_real_armband_streams_through_bleak() -> None:
    """Needs a Myo in range (run with --hardware; MYO_NAME picks one among several)."""
    driver = MyoDriver(make_transport("bleak", name=os.environ.get("MYO_NAME")))
    driver.start(timeout_s=30)
    try:
        first = driver.emg_ring.head
        assert driver.emg_ring.wait_for(first + 400, 5.0)
        window = driver.emg_ring.read(first, 400)
        rate = 399 / ((window.t_ns[-1] - window.t_ns[0]) / 1e9)
        assert 190 < rate < 210
        assert driver.stats()["firmware"] is not None
    finally:
        driver.stop()


def test_in_process_simulator_sleeps_unless_never_sleep_and_paces_on_deadlines(
        myo_root: Path) -> None:
    """SimulatorThread (what edge-record --source sim uses): sleep, commands, pacing."""
    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), loop=True,
                       sleep_after_s=1.0)
    with SimulatorThread(config) as sim:
        awake = MyoDriver(make_transport("bumble", hci=sim.hci), never_sleep=True)
        awake.start(timeout_s=10)
        t0 = time.monotonic()
        awake.vibrate(p.VibrationType.MEDIUM)
        awake.send_command(p.encode_unlock(p.UnlockType.HOLD))
        time.sleep(2.0)  # twice the sleep timeout
        assert awake.state == "streaming" and not sim.stats()["asleep"]
        streamed, received = sim.stats()["samples_streamed"], awake.emg_ring.head
        assert "vibrate:02" in sim.stats()["commands"] and "unlock:02" in sim.stats()["commands"]
        awake.stop()
        assert awake.state == "disconnected"
        # everything streamed arrived (looping the file), at 200 Hz since streaming began
        assert abs(streamed - received) <= 4
        span_s = time.monotonic() - t0
        assert abs(received - 200 * span_s) < 200 * 0.5
        awake.start(timeout_s=10)  # a stopped driver starts again on the same transport
        awake.send_command(p.encode_deep_sleep())
        assert awake.wait_for_state("disconnected", 5.0)  # deep sleep drops the link
        assert sim.stats()["asleep"]
        awake.stop()
    with SimulatorThread(config) as sim:
        sleepy = MyoDriver(make_transport("bumble", hci=sim.hci), never_sleep=False,
                           backoff_max_s=0.5, connect_timeout_s=0.5)
        sleepy.start(timeout_s=10)
        assert sleepy.wait_for_state("disconnected", 5.0)  # it fell asleep and dropped us
        assert sim.stats()["asleep"] and "set_sleep_mode:00" in sim.stats()["commands"]
        time.sleep(1.5)
        assert sleepy.state != "streaming" and sleepy.stats()["connect_failures"] >= 1
        sleepy.stop()


def test_classifier_events_follow_the_script_labels(myo_root: Path, tmp_path: Path) -> None:
    script = tmp_path / "poses.toml"
    script.write_text(f'root = "{myo_root}"\n'
                      f'[[segment]]\nfile = "{PERSON}/classe_0.dat"\nseconds = 0.5\n'
                      'label = "rest"\n'
                      f'[[segment]]\nfile = "{PERSON}/classe_5.dat"\nseconds = 1.0\n'
                      'label = "hand close"\n', encoding="utf-8")
    with SimulatorThread(SimConfig(replay=str(script))) as sim:
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), classifier=True, imu=False)
        driver.start(timeout_s=10)
        try:
            assert sim.stream_ended.wait(5.0)
            event = driver.last_classifier_event
            assert event is not None and event.pose == p.Pose.FIST
        finally:
            driver.stop()


def test_filtered_mode_is_the_documented_high_pass_of_the_raw_signal(myo_root: Path) -> None:
    raw = read_dat(myo_root / PERSON / "classe_5.dat")
    with SimulatorThread(SimConfig(replay=str(myo_root / PERSON / "classe_5.dat"))) as sim:
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), emg_mode="filtered", imu=False)
        driver.start(timeout_s=10)
        try:
            assert driver.emg_ring.wait_for(199, 5.0)
            got = driver.emg_ring.read(0, 200).data
        finally:
            driver.stop()
    expected = FilteredEmg()(raw[:200])
    assert np.array_equal(got, expected)
    assert got.min() < 0  # not rectified
