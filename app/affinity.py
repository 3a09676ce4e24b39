"""Where the runtime may run: CPU affinity, a cgroup v2 CPU quota, and busy processes as load.

``edge-run --cores`` and ``edge-profile --cores`` pin with ``pin_to_cores``; a profile's
``device.realtime_priority`` puts the runtime's threads under SCHED_FIFO (``use_realtime``);
``edge-profile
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


#: ``device.realtime_priority`` bounds: SCHED_FIFO's priorities on Linux.
RT_PRIORITY_MAX = 99


def use_realtime(priority: int) -> int:
    """Put every thread of this process under ``SCHED_FIFO`` at ``priority`` (1..99); the
    threads it starts later inherit it, processes it started before keep theirs. Returns how
    many threads were moved. ``ConfigError`` saying how to allow it when this process may
    not (no CAP_SYS_NICE and an RLIMIT_RTPRIO below ``priority``); nothing is changed then.

    A SCHED_FIFO thread runs whenever it is ready, ahead of every normal process on its
    cores: the sensor, recognition and publishing threads then meet their 25 ms deadlines
    however busy the device is. The kernel's RT throttling
    (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) keeps the rest alive if one
    of them ever spins."""
    if not 1 <= priority <= RT_PRIORITY_MAX:
        raise ConfigError(f"device.realtime_priority: {priority} is not in 1..{RT_PRIORITY_MAX}"
                          f" (0 keeps normal scheduling)")
    param = os.sched_param(priority)
    moved = 0
    for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:
            continue   # the thread ended meanwhile
        except PermissionError:
            if moved:
                _undo_realtime()
            raise ConfigError(
                f"device.realtime_priority = {priority}: this process may not use real-time "
                f"scheduling (it needs CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least "
                f"{priority}); run it as root, grant it with `sudo setcap cap_sys_nice+ep "
                f"$(readlink -f .venv/bin/python)`, raise `rtprio` for this user in "
                f"/etc/security/limits.conf, or set device.realtime_priority = 0") from None
        moved += 1
    return moved


def _undo_realtime() -> None:
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def scheduling() -> str:
    """This thread's scheduling, for reports: ``SCHED_FIFO priority 10`` or ``normal``."""
    policy = os.sched_getscheduler(0)
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
        return f"{name} priority {os.sched_getparam(0).sched_priority}"
    return "normal (SCHED_OTHER)"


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
