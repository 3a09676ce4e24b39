"""The simulated armband in one process, the driver in this one, over bumble HCI on local TCP.

Every stream scenario starts at once from one module fixture (they run side by side, so the
module takes about as long as its longest stream, ~12 s); each test then checks one result.
"""

from __future__ import annotations

import asyncio
import importlib.util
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

    def kill(self) -> None:
        """SIGKILL: the process vanishes without closing anything (no STATS line)."""
        self.proc.kill()
        self.proc.wait(10)
        self._close()

    def _close(self) -> None:
        self._stderr.close()
        assert self.proc.stdout is not None
        self.proc.stdout.close()

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGTERM)
        stats = self.json_line("STATS", 10.0)
        self.proc.wait(10)
        self._close()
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
    # every EMG and IMU notification took the driver's short path past bumble's stack
    # (``notifications`` counts those two streams; the battery's are short-path too)
    assert run.stats["short_path_notifications"] >= run.stats["notifications"] > 1000
    assert run.gaps == []
    assert np.all(np.diff(run.t_ns) >= 0)  # stamped in order of arrival
    span_s = (run.t_ns[-1] - run.t_ns[0]) / 1e9
    rate = (len(run.t_ns) - 1) / span_s
    print(f"\nraw stream: {len(run.t_ns)} samples over {span_s:.3f} s = {rate:.2f} Hz")
    assert abs(rate - 200) / 200 < 0.01
    assert run.stats["battery"] == 87 and run.stats["firmware"] == "1.5.1970 RevD"
    assert "set_sleep_mode:01" in run.sim_end["commands"]  # never-sleep set by the driver
    # the driver's loop is uvloop's whenever uvloop is installed (the ble extra has it)
    assert run.stats["event_loop"] == (
        "uvloop" if importlib.util.find_spec("uvloop") is not None else "asyncio")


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
    # to any client; the others are counted exactly
    assert run.stats["lost_notifications"] == end["dropped_detectable"]
    assert run.stats["lost_emg_notifications"] == end["dropped_detectable_emg"]
    assert run.stats["lost_imu_notifications"] == end["dropped_detectable_imu"]
    # every lost EMG notification is a 2-sample gap; everything that arrived is in the ring
    assert sum(g.lost for g in run.gaps) == 2 * end["dropped_detectable_emg"]
    assert len(run.emg) + 2 * end["dropped_emg"] == end["samples_streamed"]


def test_driver_streams_again_within_2_s_of_a_forced_disconnect_with_the_gap_recorded(
        runs: dict[str, Future[Any]], myo_root: Path) -> None:
    run: Run = runs["disconnect"].result()
    assert run.sim_end["disconnections_forced"] == 1
    assert 0.0 < run.sim_end["max_jitter_ms"] <= 1.0  # the jitter fault was applied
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
    with pytest.raises(ConfigError, match="'Myo Right' is 9 bytes.*shorter name"):
        SimConfig(name="Myo Right")


def test_edge_record_errors_say_what_to_fix(tmp_path: Path) -> None:
    from app.record import main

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


def test_sleeping_armband_wakes_on_motion_and_the_driver_reconnects(myo_root: Path) -> None:
    """Asleep from stillness, the armband wakes when the arm moves and advertises again; the
    driver, still retrying, connects and streams. Deep sleep does not wake on motion."""
    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), loop=True,
                       sleep_after_s=1.0, move_after_s=3.0)
    with SimulatorThread(config) as sim:
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), never_sleep=False,
                           backoff_max_s=0.5, connect_timeout_s=0.5)
        driver.start(timeout_s=10)
        assert driver.wait_for_state("disconnected", 5.0)  # fell asleep: the arm is still
        assert sim.stats()["asleep"] and sim.stats()["wakes"] == 0
        assert driver.wait_for_state("streaming", 10.0)  # the arm moved: awake, reconnected
        stats = sim.stats()
        assert not stats["asleep"] and stats["wakes"] == 1 and stats["connections"] >= 2
        head = driver.emg_ring.head
        time.sleep(1.5)  # moving now, so it stays awake past its sleep timeout
        assert driver.state == "streaming" and driver.emg_ring.head > head + 200
        driver.send_command(p.encode_deep_sleep())
        assert driver.wait_for_state("disconnected", 5.0)
        time.sleep(1.0)  # the arm keeps moving, but deep sleep ignores motion
        stats = sim.stats()
        assert stats["asleep"] and stats["deep_sleep"] and stats["wakes"] == 1
        assert driver.state != "streaming"
        driver.stop()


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


def test_jitter_fault_spreads_arrivals_without_reordering_or_false_losses(
        myo_root: Path) -> None:
    """--jitter-ms delays notifications by up to that much: arrival spacing spreads, the data
    stays bit-exact and in order, and the driver does not take the jitter for loss."""
    ref = read_dat(myo_root / PERSON / "classe_0.dat")
    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), jitter_ms=8.0, seed=5)
    with SimulatorThread(config) as sim:
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), imu=False)
        driver.start(timeout_s=10)
        try:
            assert driver.emg_ring.wait_for(2 * 300 - 1, 10.0)  # 300 notifications, 3 s
            window = driver.emg_ring.read(0, 600)
            stats = driver.stats()
        finally:
            driver.stop()
        sim_stats = sim.stats()
    assert np.array_equal(window.data, ref[:600])
    assert stats["lost_notifications"] == 0
    assert 0.0 < sim_stats["max_jitter_ms"] <= 8.0
    arrivals = window.t_ns[1::2]  # the newer sample of each pair carries its arrival time
    spacing_ms = np.diff(arrivals) / 1e6
    off = float(np.mean(np.abs(spacing_ms - 10.0) > 2.0))
    print(f"\njitter 8 ms: {off:.0%} of arrival intervals off 10 ms by more than 2 ms; "
          f"max jitter applied {sim_stats['max_jitter_ms']:.2f} ms")
    # Uniform 0..8 ms delays move most intervals by more than 2 ms; an unjittered stream on
    # an idle host moves almost none (a loaded host only adds spread, so this cannot flake).
    assert off > 0.25


def test_unlock_and_vibrate_behave_as_on_the_armband(myo_root: Path) -> None:
    """unlock: hold stays unlocked, timed locks again by itself, lock locks; each change is
    indicated on the classifier characteristic. vibrate buzzes (counted); bad types refused."""
    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), loop=True,
                       unlock_timed_s=0.5)

    def wait_event(driver: MyoDriver, kind: p.ClassifierEventType, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            event = driver.last_classifier_event
            if event is not None and event.type == kind:
                return True
            time.sleep(0.01)
        return False

    with SimulatorThread(config) as sim:
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), classifier=True, imu=False)
        driver.start(timeout_s=10)
        try:
            assert sim.stats()["locked"]  # an armband starts locked
            driver.send_command(p.encode_unlock(p.UnlockType.HOLD))
            assert wait_event(driver, p.ClassifierEventType.UNLOCKED, 2.0)
            time.sleep(0.8)  # longer than a timed unlock: hold stays unlocked
            assert not sim.stats()["locked"]
            driver.send_command(p.encode_unlock(p.UnlockType.LOCK))
            assert wait_event(driver, p.ClassifierEventType.LOCKED, 2.0)
            assert sim.stats()["locked"]
            driver.send_command(p.encode_unlock(p.UnlockType.TIMED))
            assert wait_event(driver, p.ClassifierEventType.UNLOCKED, 2.0)
            assert wait_event(driver, p.ClassifierEventType.LOCKED, 3.0)  # by itself
            assert sim.stats()["locked"]
            driver.vibrate(p.VibrationType.LONG)
            driver.send_command(p.encode_vibrate(p.VibrationType.NONE))
            bad_before = sim.stats()["bad_commands"]
            driver.send_command(p.encode_unlock(7))
            stats = sim.stats()
        finally:
            driver.stop()
    assert stats["lock_events"] == ["unlocked", "locked", "unlocked", "locked"]
    assert stats["vibrations"] == 1  # vibrate "none" does not buzz
    assert stats["bad_commands"] == bad_before + 1 and stats["locked"]


def test_one_armband_among_several_is_chosen_by_name_or_address() -> None:
    """Two simulated armbands in range of one central (one LocalLink): the bumble transport
    connects to the one named or addressed, and says which ones it saw when none matches."""
    from bumble.link import LocalLink

    from edge.errors import DeviceNotFoundError

    left = SimConfig(name="Myo Left", address="C4:EF:50:4D:79:01")
    right = SimConfig(name="MyoRight", address="C4:EF:50:4D:79:02")
    specs: list[str] = []
    ready = threading.Event()
    loop_box: list[asyncio.AbstractEventLoop] = []
    stop_box: list[asyncio.Event] = []

    async def serve() -> None:
        loop_box.append(asyncio.get_running_loop())
        stop_box.append(asyncio.Event())
        link = LocalLink()
        sims = [MyoSimulator(left, link=link), MyoSimulator(right, link=link)]
        for sim in sims:
            await sim.power_on()
        for _ in range(3):  # one HCI server per central below
            specs.append((await sims[0].serve_hci("tcp-server:127.0.0.1:0"))
                         .replace("tcp-server:", "tcp-client:", 1))
        ready.set()
        await stop_box[0].wait()
        for sim in sims:
            await sim.close()

    server = threading.Thread(target=lambda: asyncio.run(serve()), daemon=True)
    server.start()
    assert ready.wait(10)

    async def pick(spec: str, timeout_s: float = 5.0, **choice: str
                   ) -> tuple[str | None, bytes]:
        transport = make_transport("bumble", hci=spec, **choice)
        try:
            await transport.connect(timeout_s)
            return transport.address, await transport.read(p.DEVICE_NAME)
        finally:
            await transport.close()

    try:
        assert asyncio.run(pick(specs[0], name="MyoRight")) == (right.address, b"MyoRight")
        assert asyncio.run(pick(specs[1], address=left.address)) == (left.address, b"Myo Left")
        with pytest.raises(DeviceNotFoundError, match="Myo Middle.*Myo Left.*MyoRight"):
            asyncio.run(pick(specs[2], 1.0, name="Myo Middle"))
    finally:
        loop_box[0].call_soon_threadsafe(stop_box[0].set)
        server.join(5)


def test_pacing_runs_on_absolute_deadlines_so_late_wake_ups_do_not_drift(
        myo_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every wake-up 4 ms late: a stream paced by relative sleeps would fall to ~140 ticks a
    second; on absolute deadlines it still streams 200 samples a second."""
    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), loop=True)
    real_sleep = asyncio.sleep

    async def late_sleep(delay: float, *args: Any) -> Any:
        return await real_sleep(delay + 0.004, *args)

    async def scenario() -> tuple[int, float]:
        sim = MyoSimulator(config)  # never powered on: no central, ticks run, nothing is sent
        sim.stats.emg_mode = p.EmgMode.RAW
        monkeypatch.setattr(asyncio, "sleep", late_sleep)
        try:
            loop = asyncio.get_running_loop()
            task = loop.create_task(sim._stream())
            t0 = loop.time()
            await real_sleep(2.0)
            task.cancel()
            elapsed = loop.time() - t0
        finally:
            monkeypatch.undo()
        return sim.stats.samples_streamed, elapsed

    streamed, elapsed = asyncio.run(scenario())
    print(f"\n{streamed} samples in {elapsed:.3f} s with every wake-up 4 ms late")
    assert abs(streamed - 200 * elapsed) <= 4  # within two ticks of the clock


def test_edge_record_plays_a_replay_once_to_its_end_or_loops_it(
        myo_root: Path, tmp_path: Path) -> None:
    """A replayed file streams once from its first sample and stops at its end, however long
    --seconds is; --loop repeats it from its first sample."""
    rec_file = myo_root / PERSON / "classe_6.dat"  # 1000 samples, 5 s
    ref = read_dat(rec_file)
    exe = str(Path(sys.executable).parent / "edge-record")
    base = [exe, "--source", "sim", "--replay", str(rec_file), "--no-imu"]
    t0 = time.monotonic()
    once = subprocess.Popen([*base, "--seconds", "60", "--out", str(tmp_path / "once.npz")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    looped = subprocess.Popen([*base, "--loop", "--seconds", "6.5",
                               "--out", str(tmp_path / "loop.npz")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    _, once_err = once.communicate(timeout=60)
    once_s = time.monotonic() - t0
    _, loop_err = looped.communicate(timeout=60)
    assert once.returncode == 0, once_err
    assert looped.returncode == 0, loop_err
    assert once_s < 30, f"the recorder ran {once_s:.0f} s; it should stop at the replay's end"
    rec = np.load(tmp_path / "once.npz")
    assert np.array_equal(rec["emg"], ref[: len(ref) // 2 * 2])  # every complete pair, once
    assert int(rec["dropped"]) == 0 and str(rec["mode"]) == "raw"
    rec = np.load(tmp_path / "loop.npz")
    emg = rec["emg"]
    assert len(emg) > len(ref) + 100  # went on past the end ...
    assert np.array_equal(emg[: len(ref)], ref)
    assert np.array_equal(emg[len(ref):], ref[: len(emg) - len(ref)])  # ... from the start


def test_gesture_recording_prompts_name_countdown_and_progress(tmp_path: Path) -> None:
    """What the person sees: the gesture's name, a countdown, then progress while it records."""
    import argparse
    import io
    from types import SimpleNamespace

    from app.record import record_gestures
    from edge.ringbuffer import SampleRing

    ring = SampleRing(2000, 8)
    driver = SimpleNamespace(emg_ring=ring, rate_hz=200, emg_mode=p.EmgMode.RAW,
                             state="streaming")
    done = threading.Event()

    def armband() -> None:  # 200 Hz in pairs, like the driver's callback
        pair = np.ones((2, 8), np.int16)
        while not done.wait(0.01):
            ring.write(pair, np.full(2, time.monotonic_ns(), np.int64))

    writer = threading.Thread(target=armband, daemon=True)
    writer.start()
    args = argparse.Namespace(gesture="fist", cycles=1, seconds=0.6, countdown=2.0, rest=0.0,
                              out=tmp_path, person="Me", session="s0")
    out = io.StringIO()
    try:
        folder = record_gestures(driver, args, out)  # type: ignore[arg-type]
    finally:
        done.set()
        writer.join(2)
    text = out.getvalue()
    assert "gesture 'fist' (repetition 1/1)" in text
    assert text.index("get ready: 2") < text.index("get ready: 1") < text.index("GO: hold 'fist'")
    assert "recording 'fist'" in text and "[#" in text  # progress bar while it records
    assert read_dat(folder / "classe_0.dat").shape == (120, 8)


# --------------------------------------------------------------------------- transport restart


def test_driver_recovers_when_the_simulator_process_is_killed_and_restarted(
        myo_root: Path, tmp_path: Path) -> None:
    """The armband's process (the HCI controller) dies and a new one comes up on the same
    TCP port, as a Bluetooth adapter reset or a re-plugged dongle: the driver closes the dead
    transport, reopens it and streams again; stop() ends within its timeout even while the
    adapter is gone."""
    rec = ["--replay", str(myo_root / PERSON / "classe_0.dat"), "--loop"]
    first = SimProcess(rec, tmp_path / "first.log")
    port = first.hci.rsplit(":", 1)[1]
    states: list[tuple[float, str, str]] = []
    driver = MyoDriver(make_transport("bumble", hci=first.hci), imu=True, ring_seconds=30)
    driver.add_state_listener(lambda old, new: states.append((time.monotonic(), old, new)))
    second: SimProcess | None = None
    try:
        driver.start(timeout_s=20)
        first.kill()  # no goodbye: the controller and its TCP server vanish
        assert driver.wait_for_state("disconnected", 10.0), driver.stats()
        head_before = driver.emg_ring.head
        second = SimProcess([*rec, "--hci", f"tcp-server:127.0.0.1:{port}"],
                            tmp_path / "second.log")
        ready_t = time.monotonic()
        assert driver.wait_for_state("streaming", 15.0), driver.stats()
        back_s = time.monotonic() - ready_t
        assert driver.emg_ring.wait_for(head_before + 200, 5.0)  # a second of new data
        stats = driver.stats()
        print(f"\nstreaming again {back_s * 1e3:.0f} ms after the restarted simulator printed"
              f" READY; {stats['connect_failures']} failed attempts while it was gone")
        assert stats["reconnects"] == 1
        second.kill()  # gone again, and stop() is asked while the driver retries
        assert driver.wait_for_state("disconnected", 10.0), driver.stats()
        thread = driver._thread
        assert thread is not None
        t0 = time.monotonic()
        driver.stop(timeout_s=5.0)
        print(f"stop() with the adapter gone took {(time.monotonic() - t0) * 1e3:.0f} ms")
        assert not thread.is_alive()
        assert driver.state == "disconnected"
    finally:
        driver.stop()
        for sim in (first, second):
            if sim is not None and sim.proc.poll() is None:
                sim.stop()


# --------------------------------------------------------------------------- GATT permissions


def test_gatt_server_refuses_reads_and_writes_its_properties_do_not_allow(
        myo_root: Path) -> None:
    """A central on its own host stack over HCI (no project transport): reading the write-only
    Command characteristic gets ATT error 0x02, writing each read-only characteristic 0x03,
    both at once; the values stay, the link stays up and the streams go on. A write command
    to Command (its properties do not declare write without response) is not carried out;
    imu_mode 4 (send_raw) streams IMU data like imu_mode 1."""
    from bumble.att import ATT_Error
    from bumble.transport import open_transport

    config = SimConfig(replay=str(myo_root / PERSON / "classe_0.dat"), loop=True)
    read_only = [p.FIRMWARE_INFO, p.FIRMWARE_VERSION, p.BATTERY_LEVEL, p.DEVICE_NAME,
                 p.EMG_DATA[0], p.IMU_DATA]

    async def central(hci_spec: str, sim: SimulatorThread) -> dict[str, Any]:
        hci_transport = await open_transport(hci_spec)
        device = Device.with_hci("strict-central", hci.Address("F0:F1:F2:F3:F4:F6"),
                                 hci_transport.source, hci_transport.sink)
        await device.power_on()
        connection = await device.connect(hci.Address(config.address), timeout=10)
        peer = Peer(connection)
        await peer.discover_services()
        for service in peer.services:
            await service.discover_characteristics()
        chars = {str(c.uuid).lower(): c for s in peer.services for c in s.characteristics}

        def char(uuid: str) -> Any:
            return next(c for c in chars.values() if c.uuid == UUID(uuid))

        counts = {"emg": 0, "imu": 0}
        await char(p.EMG_DATA[0]).subscribe(lambda _v: counts.__setitem__("emg",
                                                                          counts["emg"] + 1))
        await char(p.IMU_DATA).subscribe(lambda _v: counts.__setitem__("imu", counts["imu"] + 1))
        await char(p.COMMAND).write_value(
            p.encode_set_mode(p.EmgMode.RAW, p.ImuMode.RAW, p.ClassifierMode.DISABLED),
            with_response=True)

        async def grow(key: str, more: int) -> None:
            start = counts[key]
            while counts[key] < start + more:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(grow("imu", 10), 5.0)  # send_raw streams the IMU
        before = {u: bytes(await char(u).read_value()) for u in read_only
                  if u not in (p.EMG_DATA[0], p.IMU_DATA)}
        codes: dict[str, int] = {}
        worst_s = 0.0

        async def att_error(op: Any) -> int:
            nonlocal worst_s
            t0 = time.monotonic()
            try:
                await asyncio.wait_for(op, 1.0)  # an answer, not the 30 s ATT timeout
            except ATT_Error as exc:
                worst_s = max(worst_s, time.monotonic() - t0)
                return int(exc.error_code)
            raise AssertionError("the operation succeeded")

        codes["read command"] = await att_error(char(p.COMMAND).read_value())
        for uuid in read_only:
            if uuid in (p.EMG_DATA[0], p.IMU_DATA):
                codes[f"read {uuid[4:8]}"] = await att_error(char(uuid).read_value())
            codes[f"write {uuid[4:8]}"] = await att_error(
                char(uuid).write_value(b"\x00", with_response=True))
        after = {u: bytes(await char(u).read_value()) for u in before}
        vibrations = sim.stats()["vibrations"]
        await char(p.COMMAND).write_value(p.encode_vibrate(p.VibrationType.LONG),
                                          with_response=False)
        await char(p.COMMAND).write_value(p.encode_vibrate(p.VibrationType.SHORT),
                                          with_response=True)  # the answer orders the two
        await asyncio.wait_for(grow("emg", 25), 5.0)  # a second more of EMG0
        await asyncio.wait_for(grow("imu", 25), 5.0)
        result = {"codes": codes, "before": before, "after": after, "worst_s": worst_s,
                  "vibrations": sim.stats()["vibrations"] - vibrations,
                  "connected": connection.handle in device.connections,
                  "stats": sim.stats()}
        await connection.disconnect()
        await hci_transport.close()
        return result

    with SimulatorThread(config) as sim:
        result = asyncio.run(central(sim.hci, sim))
    print(f"\nATT errors {result['codes']}; slowest answer {result['worst_s'] * 1e3:.1f} ms")
    codes = result["codes"]
    assert codes.pop("read command") == 0x02
    assert codes.pop("read 0105") == 0x02 and codes.pop("read 0402") == 0x02
    assert set(codes.values()) == {0x03} and len(codes) == len(read_only)
    assert result["after"] == result["before"]  # nothing was overwritten
    assert result["after"][p.DEVICE_NAME] == b"Myo"
    assert result["connected"]
    assert result["vibrations"] == 1  # only the write request buzzed
    stats = result["stats"]
    assert stats["att_refused"] == 1 + 2 + len(read_only) + 1
    assert stats["imu_mode"] == p.ImuMode.RAW and stats["sent_imu"] > 25


def test_bumble_transport_names_an_att_error_answer() -> None:
    from edge.errors import DeviceError

    async def scenario(hci_spec: str) -> None:
        transport = make_transport("bumble", hci=hci_spec)
        try:
            await transport.connect(5.0)
            with pytest.raises(DeviceError, match=r"refused reading .*0401.*0x02 \(READ_NOT_P"):
                await transport.read(p.COMMAND)
            with pytest.raises(DeviceError, match=r"refused writing .*2a19.*0x03 \(WRITE_NOT_P"):
                await transport.write(p.BATTERY_LEVEL, b"\x01")
            assert await transport.read(p.BATTERY_LEVEL) == p.encode_battery(87)
        finally:
            await transport.close()

    with SimulatorThread(SimConfig()) as sim:
        asyncio.run(scenario(sim.hci))


# --------------------------------------------------------------------------- loss counts


LOSS_SEED = 3


def test_driver_and_edge_record_count_exactly_the_detectable_losses_at_20_percent_drop(
        runs: dict[str, Future[Any]], myo_root: Path, tmp_path: Path) -> None:
    """Across processes, 20 % of notifications withheld and 3 ms of jitter: the driver (raw
    EMG + IMU, smoothed EMG + IMU) and edge-record count exactly the losses the simulator
    counts as detectable (followed by a later notification of their stream), once the
    counters have settled: after the replay's end the driver reports the silence as stalled,
    which settles what is still open."""
    for future in runs.values():  # the module's streams run in the background: let them end
        future.exception()
    # 12 s: longer than the tracker's 10 s offset window, whose sliding past the stream's
    # first arrivals is where losses used to go uncounted
    script = tmp_path / "twelve.toml"
    script.write_text(f'root = "{myo_root}"\n' + "".join(
        f'[[segment]]\nfile = "{PERSON}/{name}"\nseconds = 6\nlabel = "{label}"\n'
        for name, label in (("classe_0.dat", "rest"), ("classe_5.dat", "hand close"))),
        encoding="utf-8")
    faults = ["--replay", str(script), "--drop", "0.2", "--jitter-ms", "3",
              "--seed", str(LOSS_SEED)]

    def run_driver(name: str, **kw: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        sim = SimProcess(faults, tmp_path / f"{name}.log")
        driver = MyoDriver(make_transport("bumble", hci=sim.hci), ring_seconds=30, **kw)
        try:
            driver.start(timeout_s=20)
            end = sim.json_line("STREAM-END", 40.0)
            assert driver.wait_for_state("stalled", 10.0), driver.stats()  # settled
            stats = driver.stats()
            stats["imu_t_ns"] = driver.imu_ring.read(0, driver.imu_ring.head).t_ns
            return stats, end
        finally:
            driver.stop()
            sim.stop()

    def run_record() -> tuple[dict[str, Any], dict[str, Any], Path]:
        sim = SimProcess(faults, tmp_path / "record.log")
        out = tmp_path / "rec.npz"
        try:
            # longer than the replay: the recording spans the stream's end and the silence
            proc = subprocess.run(
                [str(Path(sys.executable).parent / "edge-record"), "--source", "sim", "--hci",
                 sim.hci, "--seconds", "14", "--out", str(out)],
                capture_output=True, text=True, timeout=90, cwd=REPO)
            assert proc.returncode == 0, proc.stderr
            end = sim.json_line("STREAM-END", 10.0)
        finally:
            sim.stop()
        rec = np.load(out)
        stats = json.loads(str(rec["stats"]))
        stats["imu_t_ns"] = rec["imu_t_ns"]
        return stats, end, out

    # One stream at a time: on a 2-core machine parallel streams delay each other's arrival
    # stamps by tens of ms, host lag that timing cannot tell from loss (ArrivalTracker), and
    # not the jitter fault under test.
    results = {"raw": run_driver("raw", emg_mode="raw", imu=True),
               "smoothed": run_driver("smoothed", emg_mode="smoothed", imu=True)}
    rec_stats, rec_end, rec_path = run_record()
    results["edge-record"] = (rec_stats, rec_end)
    for name, (stats, end) in results.items():
        spacing_ms = np.diff(stats["imu_t_ns"]) / 1e6
        print(f"\n{name}: IMU arrival spacing min {spacing_ms.min():.1f} ms, "
              f"{int(np.sum(spacing_ms < 10))} under half a period")
        print(f"\n{name}: simulator dropped {end['dropped']} ({end['dropped_detectable']}"
              f" detectable: {end['dropped_detectable_emg']} EMG, {end['dropped_detectable_fv']}"
              f" FV, {end['dropped_detectable_imu']} IMU); driver counted"
              f" {stats['lost_emg_notifications']} EMG/FV, {stats['lost_imu_notifications']} IMU")
        # the faults were applied: about a fifth withheld, jitter up to 3 ms
        assert end["dropped"] > 0.15 * (end["sent"] + end["dropped"])
        assert 2.0 < end["max_jitter_ms"] <= 3.0
        assert stats["lost_emg_notifications"] == (end["dropped_detectable_emg"]
                                                   + end["dropped_detectable_fv"])
        assert stats["lost_imu_notifications"] == end["dropped_detectable_imu"]
        assert stats["lost_notifications"] == end["dropped_detectable"]
    rec = np.load(rec_path)
    assert int(rec["dropped"]) == rec_end["dropped_detectable"]
    assert int(rec["gaps"][:, 1].sum()) == 2 * rec_end["dropped_detectable_emg"]
    assert len(rec["emg"]) + 2 * rec_end["dropped_emg"] == rec_end["samples_streamed"]
