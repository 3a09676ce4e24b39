"""Helper processes of ``edge-run``: the simulated armband and robots, started and ended.

``Subprocess`` runs one helper with its stdout lines read by a thread (``READY``,
``STREAM-END``, ``STATS`` are what the simulators print) and ends it on ``close``; on Linux a
helper also gets SIGTERM when ``edge-run`` dies, even by SIGKILL.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

from app.profile import Profile
from drivers.myo.config import MyoSensorConfig
from edge.config import read_toml
from edge.errors import ConfigError, DatasetError, DeviceError, DeviceTimeoutError


def prepare_script(script: Path, data_root: Path | None, subdir: str, tmp: Path) -> Path:
    """Check a replay script's recordings exist; with ``data_root`` rewrite its root.

    Returns the script to hand to the simulator. Raises ``DatasetError`` naming a missing file
    and ``ConfigError`` for a script that is not the simulator's format.
    """
    table = read_toml(script, "replay script")
    segments = table.get("segment")
    if not isinstance(segments, list) or not segments:
        raise ConfigError(f"replay script {script} has no [[segment]] tables")
    if data_root is not None:
        root = (data_root / subdir).resolve()
    else:
        root = (script.parent / str(table.get("root", "."))).resolve()
    if not root.is_dir():
        raise DatasetError(
            f"recordings folder {root} not found (replay {script.name}"
            + (f", --data {data_root}" if data_root is not None else "")
            + "); pass --data with the folder that holds myo-armband-dataset"
        )
    for i, seg in enumerate(segments):
        f = root / str(seg.get("file", ""))
        if not f.is_file():
            raise DatasetError(f"replay {script.name} segment {i + 1}: recording {f} not found")
    if data_root is None:
        return script
    lines = [f"root = {json.dumps(str(root))}", ""]
    for seg in segments:
        lines.append("[[segment]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in seg.items()]
        lines.append("")
    out = tmp / script.name
    out.write_text("\n".join(lines), encoding="utf-8")
    return out


def _death_signal_hook() -> Any:
    """A pre-exec hook that SIGTERMs the child if edge-run dies, even by SIGKILL (Linux).

    Without it a crashed edge-run leaves simulated robots running, answering the next run's
    goals as a second action server. libc is loaded here, in the parent: importing in the
    forked child of a threaded process could deadlock on the import lock.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    pr_set_pdeathsig = 1
    sigterm = int(signal.SIGTERM)

    def hook() -> None:
        prctl(pr_set_pdeathsig, sigterm)

    return hook


# edge-sim-robots starts one process per robot, each importing rclpy (1-3 s on 2 cores).
ROBOTS_READY_TIMEOUT_S = 40.0
# After a helper ended its output readers are at end of file within milliseconds; a grandchild
# that holds the pipes open keeps them reading, and is not waited for longer than this.
READERS_JOIN_S = 1.0


class Subprocess:
    """A helper process whose stdout lines are read by a thread; terminated on ``close``."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.stderr_tail: list[str] = []
        try:
            self.proc = subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                start_new_session=True,  # a Ctrl-C at the terminal reaches edge-run only
                preexec_fn=_death_signal_hook(),
            )
        except OSError as exc:
            raise DeviceError(f"cannot start {name} ({' '.join(argv)}): {exc}") from None
        self._readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True,
                             name=f"{name}-stdout"),
            threading.Thread(target=self._read, args=(self.proc.stderr, False), daemon=True,
                             name=f"{name}-stderr"),
        ]
        for reader in self._readers:
            reader.start()

    def _read(self, stream: IO[str] | None, is_stdout: bool) -> None:
        assert stream is not None
        for line in stream:
            if is_stdout:
                self.lines.put(line.rstrip("\n"))
            else:
                self.stderr_tail = [*self.stderr_tail[-19:], line.rstrip("\n")]
        if is_stdout:
            self.lines.put(None)

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        """Block until a stdout line starting with ``prefix`` (at most ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeoutError(f"{self.name} did not print {prefix} within"
                                         f" {timeout_s:g} s{self._tail()}")
            try:
                line = self.lines.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            if line is None:
                time.sleep(0.1)  # let the stderr reader finish for the message
                raise DeviceError(f"{self.name} exited (status {self.proc.poll()}) before"
                                  f" {prefix}{self._tail()}")
            if line.startswith(prefix):
                return line[len(prefix):].strip()

    def poll_line(self, prefix: str) -> str | None:
        """A waiting stdout line starting with ``prefix``, if any; never blocks."""
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return None
            if line is None:
                return None
            if line.startswith(prefix):
                return line[len(prefix):].strip()

    def stderr_text(self) -> str:
        """The end of the helper's stderr, formatted for an error message ("" if empty)."""
        return self._tail()

    def _tail(self) -> str:
        return ("; its stderr ends:\n  " + "\n  ".join(self.stderr_tail[-5:])
                if self.stderr_tail else "")

    def close(self, timeout_s: float = 3.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout_s``, then the pipes closed once their readers
        are done; blocks at most about 2 x ``timeout_s`` + ``READERS_JOIN_S``."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        # The readers end at the pipes' end of file (a grandchild holding them open keeps them
        # going: they are daemons, and the pipes are then left to them).
        deadline = time.monotonic() + READERS_JOIN_S
        for reader in self._readers:
            reader.join(max(0.0, deadline - time.monotonic()))
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None and not any(r.is_alive() for r in self._readers):
                stream.close()


def describe_sim_robots(stats: Path) -> str:
    """One line on where the simulated robots ended, from ``edge-sim-robots --stats``."""
    try:
        data = json.loads(stats.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return f"no final state ({stats}: {exc})"
    parts = []
    ur3 = data.get("ur3") or {}
    if "positions" in ur3:
        q = ur3["positions"]
        parts.append("UR3 joints " + ", ".join(f"{math.degrees(v):.1f}" for v in q) + " deg")
    grip = data.get("robotiq") or {}
    if "position_rad" in grip:
        goals = [h.get("goal_rad") for h in grip.get("history", [])]
        parts.append(f"gripper at {grip['position_rad']:.3f} rad after {len(goals)} goal(s)")
    base = data.get("base") or {}
    if "pose" in base:
        parts.append(f"base pose {base['pose']} distance {base.get('distance')} m")
    parts.append(f"limit violations {data.get('violations')}")
    return "; ".join(parts)


def sim_robots_argv(profile: Profile, stats: Path | None) -> list[str]:
    """Command line of ``edge-sim-robots`` for the profile's robots, interfaces and topics."""
    r, t = profile.robots, profile.topics
    names = {"ur3": "ur3", "gripper": "robotiq", "base": "base"}
    argv = [
        sys.executable, "-m", "firmware_sim.robots",
        "--robots", ",".join(names[n] for n in r.targets),
        "--trajectory-topic", t.trajectory, "--joint-states-topic", t.joint_states,
        "--program-running-topic", t.program_running,
        "--gripper-action", t.gripper_action,
        "--gripper-interface", r.gripper_interface_name,
        "--base-twist", r.base_twist,
        "--base-topic", t.base_cmd, "--odom-topic", t.odom,
    ]
    if stats is not None:
        argv += ["--stats", str(stats)]
    return argv


def sim_myo_argv(sensor: MyoSensorConfig, script: Path, extra: list[str]) -> list[str]:
    """Command line of ``edge-sim-myo`` replaying ``script`` as the profile's armband.

    The simulator advertises ``sensor.name`` / ``sensor.address`` when the profile sets them,
    so the driver finds it by them as it would find a real armband.
    """
    argv = [
        sys.executable, "-m", "firmware_sim.myo", "--replay", str(script),
        # No --exit-at-end: edge-run stops the driver while the link is still up
        # (a clean disconnect), then ends the simulator.
        "--hci", "tcp-server:127.0.0.1:0",
    ]
    if sensor.name:
        argv += ["--name", sensor.name]
    if sensor.address:
        argv += ["--address", sensor.address]
    return argv + list(extra)
