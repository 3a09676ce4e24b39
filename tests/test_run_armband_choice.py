"""``edge-run`` with ``source = "sim"`` connects to the armband its profile names: two simulated
armbands advertise on one link, and ``sensor.name`` / ``sensor.address`` pick one of them."""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fake_models import write_model_folder

from app.launch import sim_myo_argv
from drivers.myo.config import MyoSensorConfig

pytest.importorskip("bumble")
from bumble.link import LocalLink  # noqa: E402

from firmware_sim.myo.peripheral import MyoSimulator, SimConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
A = ("Myo-A", "C4:EF:50:00:00:0A")
B = ("Myo-B", "C4:EF:50:00:00:0B")


class TwoArmbands:
    """Armbands A and B on one link, served as one HCI port; their own event loop thread."""

    def __init__(self) -> None:
        self.sims: dict[str, MyoSimulator] = {}
        self.hci = ""
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            link = LocalLink()
            for name, address in (A, B):
                sim = MyoSimulator(SimConfig(replay="synthetic", loop=True, name=name,
                                             address=address), link=link)
                await sim.power_on()
                self.sims[name] = sim
            served = await self.sims[A[0]].serve_hci("tcp-server:127.0.0.1:0")
            self.hci = served.replace("tcp-server:", "tcp-client:", 1)
        except BaseException as exc:  # raised in the test by start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stop.wait()
        for sim in self.sims.values():
            await sim.close()

    def start(self) -> None:
        self._thread.start()
        if not self._ready.wait(20.0):
            pytest.fail("the two simulated armbands did not come up within 20 s")
        if self._error is not None:
            raise self._error

    def stats(self, name: str) -> dict[str, Any]:
        return self.sims[name].stats_dict()

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)


@pytest.fixture
def armbands() -> Iterator[TwoArmbands]:
    both = TwoArmbands()
    both.start()
    try:
        yield both
    finally:
        both.stop()


def run_choosing(tmp_path: Path, hci: str, choice: str) -> subprocess.CompletedProcess[str]:
    manifest = write_model_folder(tmp_path / "m")
    profile = tmp_path / "p.toml"
    profile.write_text(f'[model]\nmanifest = "{manifest}"\nvariant = "fp32"\n'
                       f'[sensor]\nsource = "sim"\n{choice}\n')
    return subprocess.run(
        [sys.executable, "-m", "app.run", "--profile", str(profile), "--no-robots", "--quiet",
         "--duration", "1.5", "--sim-hci", hci],
        capture_output=True, text=True, timeout=120, cwd=REPO)


@pytest.mark.parametrize("choice, chosen, other", [
    (f'name = "{B[0]}"', B, A),
    (f'address = "{A[1]}"', A, B),
])
def test_edge_run_connects_to_the_armband_the_profile_names(
        tmp_path: Path, armbands: TwoArmbands, choice: str, chosen: tuple[str, str],
        other: tuple[str, str]) -> None:
    proc = run_choosing(tmp_path, armbands.hci, choice)
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = re.search(r"sensor (\d+) samples.*address (\S+)", proc.stdout)
    assert found, proc.stdout[-2000:]
    assert int(found.group(1)) > 0 and found.group(2).upper() == chosen[1]
    assert armbands.stats(chosen[0])["connections"] >= 1
    assert armbands.stats(chosen[0])["samples_streamed"] > 0
    assert armbands.stats(other[0])["connections"] == 0


def test_the_launched_simulator_advertises_the_profile_name_and_address() -> None:
    argv = sim_myo_argv(MyoSensorConfig(name=B[0], address=B[1]), Path("demo.toml"), ["--loop"])
    assert argv[argv.index("--name") + 1] == B[0]
    assert argv[argv.index("--address") + 1] == B[1]
    assert argv[-1] == "--loop"
    assert "--name" not in sim_myo_argv(MyoSensorConfig(), Path("demo.toml"), [])
