"""Where the runtime may run: CPU affinity, a cgroup v2 CPU quota, and busy processes as load.

``edge-run --cores`` and ``edge-profile --cores`` pin with ``pin_to_cores``; ``edge-profile
--stress N`` starts ``StressLoad`` on the same cores and ``--quota CPUS`` asks ``CpuQuota`` for
a cgroup with ``cpu.max`` set, which only works where this user may write the cgroup tree (a
container usually may not: ``CpuQuota.open`` then returns the reason, never raises).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

from edge.errors import ConfigError, DeviceError

CGROUP_ROOT = Path("/sys/fs/cgroup")
# cpu.max period: the kernel's default 100 ms; the quota is CPUS x this per period.
QUOTA_PERIOD_US = 100_000


def parse_cores(text: str) -> list[int]:
    """``"0,1"`` -> ``[0, 1]``; ``argparse.ArgumentTypeError`` naming what is wrong."""
    try:
        cores = sorted({int(part) for part in text.split(",") if part.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of core"
                                         " numbers, e.g. 0,1") from None
    if not cores or cores[0] < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give core numbers >= 0, e.g. 0,1")
    return cores


def pin_to_cores(cores: list[int]) -> None:
    """Restrict the calling thread, and every thread and process it starts later, to ``cores``.

    Call it before any other thread starts (threads that exist keep their affinity).
    ``ConfigError`` naming the cores this process may use when one of them is not among them.
    """
    allowed = sorted(os.sched_getaffinity(0))
    missing = [c for c in cores if c not in allowed]
    if missing:
        raise ConfigError(f"--cores {','.join(map(str, cores))}: core(s) {missing} are not"
                          f" available here; this process may use {allowed}")
    os.sched_setaffinity(0, cores)


# What each stress process runs: pin itself to the cores it is given, then spin for ever.
SPIN_CODE = ("import os, sys\n"
             "os.sched_setaffinity(0, [int(c) for c in sys.argv[1].split(',')])\n"
             "while True:\n    pass\n")


class StressLoad:
    """``n`` processes that each busy-loop on ``cores`` until ``stop`` (a loaded device).

    ``start`` returns at once; ``check`` raises ``DeviceError`` when one has ended (the load
    would be missing from the figures); ``stop`` terminates exactly these processes and waits
    for them (at most about a second each).
    """

    def __init__(self, n: int, cores: list[int]) -> None:
        if n < 0:
            raise ConfigError(f"--stress {n}: give the number of busy processes, 0 or more")
        self.n = n
        self.cores = list(cores)
        self._procs: list[subprocess.Popen[bytes]] = []

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def start(self) -> None:
        arg = ",".join(map(str, self.cores))
        for _ in range(self.n):
            self._procs.append(subprocess.Popen([sys.executable, "-c", SPIN_CODE, arg]))

    def check(self) -> None:
        ended = [(p.pid, p.returncode) for p in self._procs if p.poll() is not None]
        if ended:
            raise DeviceError(f"--stress: busy process(es) ended (pid, status) {ended}; the"
                              " figures would miss their load")

    def stop(self) -> None:
        for proc in self._procs:
            proc.terminate()
        for proc in self._procs:
            try:
                proc.wait(1.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(1.0)
        self._procs = []


@dataclass
class CpuQuota:
    """A cgroup v2 child group with ``cpu.max`` = ``cpus`` cores, or why there is none."""

    cpus: float
    path: Path | None
    reason: str

    @classmethod
    def open(cls, cpus: float, root: Path = CGROUP_ROOT) -> CpuQuota:
        """Make the group under this process's own cgroup; ``path`` None and ``reason`` when
        the machine does not allow it (no cgroup v2, no cpu controller, not writable)."""
        if not cpus > 0:
            raise ConfigError(f"--quota {cpus}: give the CPUs the runtime may use, e.g. 1.5")
        try:
            lines = Path("/proc/self/cgroup").read_text().splitlines()
        except OSError as exc:
            return cls(cpus, None, f"no /proc/self/cgroup ({exc.strerror})")
        unified = [ln[3:] for ln in lines if ln.startswith("0::")]
        parent = root / (unified[0].lstrip("/") if unified else "")
        controllers = parent / "cgroup.controllers"
        if not unified or not controllers.is_file():
            return cls(cpus, None, f"no cgroup v2 CPU controller here ({controllers} does not"
                                   " exist: cgroup v1 or a hybrid hierarchy)")
        try:
            if "cpu" not in controllers.read_text().split():
                return cls(cpus, None, f"the cpu controller is not enabled in {parent}")
            group = parent / f"edge-profile-{uuid.uuid4().hex[:8]}"
            group.mkdir()
            (group / "cpu.max").write_text(f"{round(cpus * QUOTA_PERIOD_US)} {QUOTA_PERIOD_US}")
        except OSError as exc:
            return cls(cpus, None, f"{parent} is not writable for this user ({exc.strerror});"
                                   " run where a cgroup may be delegated (systemd-run --user"
                                   " --scope -p CPUQuota=...)")
        return cls(cpus, group, f"cpu.max {round(cpus * QUOTA_PERIOD_US)} {QUOTA_PERIOD_US}")

    def add(self, pid: int) -> None:
        """Move ``pid`` into the group (its later children follow it)."""
        if self.path is not None:
            (self.path / "cgroup.procs").write_text(str(pid))

    def close(self) -> None:
        """Remove the group (its processes must have ended); a failure leaves it behind."""
        if self.path is not None:
            try:
                self.path.rmdir()
            except OSError:
                pass  # a process is still inside: the kernel removes nothing; nothing to do
