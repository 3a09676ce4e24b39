"""CPU time per thread from ``/proc``: where a process's share of a core goes.

Pure stdlib, Linux only. The kernel counts each thread's user and system time in clock ticks
(``utime`` and ``stime`` of ``/proc/<pid>/task/<tid>/stat``, usually 10 ms each); two readings
some seconds apart give each thread's share of one core over that interval. Python thread names
(``threading.Thread.name``) are not the kernel's (Python 3.11 leaves the OS name as the
process's), so inside the measured process ``python_thread_names`` maps native ids to them;
threads started by C libraries (Fast DDS, onnxruntime) keep the kernel's ``comm``.

Three ways to use it:

- ``ThreadCpuMeter`` in the measured process: ``meter.sample()`` gives the shares since the last
  call (the ROS node puts them in its diagnostics).
- ``python -m edge.cputime --pid PID --seconds 12``: another process, kernel names only.
- ``python -m edge.cputime --warmup 10 --seconds 12 -- edge-run --profile ...``: runs the
  console script in this interpreter and measures its threads with their Python names.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from edge.errors import ConfigError, DeviceError

CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class ThreadTime:
    """One thread's CPU time so far: user + system, in seconds (clock-tick resolution)."""

    tid: int
    name: str
    cpu_s: float


@dataclass(frozen=True)
class ThreadShare:
    """One thread's CPU over an interval, and that as a percentage of one core."""

    name: str
    tids: tuple[int, ...]
    cpu_s: float
    percent: float


@dataclass(frozen=True)
class CpuReport:
    """Per-thread shares over ``wall_s`` seconds, largest first; ``total_percent`` sums them.

    Threads with the same name (a pool, several Fast DDS threads) are summed into one row.
    A thread that ended inside the interval is missing, and so is its CPU.
    """

    wall_s: float
    total_percent: float
    threads: tuple[ThreadShare, ...]

    def by_name(self) -> dict[str, float]:
        """``{thread name: percent of one core}``, rounded to 0.1."""
        return {share.name: round(share.percent, 1) for share in self.threads}

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def table(self) -> str:
        """A Markdown table: thread, % of one core, CPU seconds."""
        lines = ["| thread | % of one core | CPU s |", "|---|---:|---:|"]
        lines += [f"| {s.name} | {s.percent:.1f} | {s.cpu_s:.2f} |" for s in self.threads]
        lines.append(f"| **process** | **{self.total_percent:.1f}** | over {self.wall_s:.1f} s |")
        return "\n".join(lines)


def python_thread_names() -> dict[int, str]:
    """``{native thread id: threading name}`` of this interpreter's live threads."""
    return {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}


def parse_stat(text: str) -> tuple[str, float]:
    """``(comm, utime + stime in seconds)`` from the text of a ``/proc/.../stat`` file.

    ``comm`` is in parentheses and may itself hold spaces or parentheses, so the fields are
    counted from the last ``)``: after it come state (field 3) ... utime (14), stime (15).
    """
    open_at, close_at = text.find("("), text.rfind(")")
    if open_at < 0 or close_at < open_at:
        raise ValueError(f"not a /proc stat line: {text[:80]!r}")
    fields = text[close_at + 2:].split()
    utime, stime = int(fields[11]), int(fields[12])
    return text[open_at + 1:close_at], (utime + stime) * CLOCK_TICK_S


def read_thread_times(
    pid: int | None = None, names: Mapping[int, str] | None = None
) -> dict[int, ThreadTime]:
    """Every thread of ``pid`` (default: this process) with its CPU time so far.

    ``names`` overrides the kernel's thread names (``python_thread_names()`` in-process). Reads
    one small file per thread; never blocks. Raises DeviceError if the process does not exist.
    """
    pid = os.getpid() if pid is None else pid
    task_dir = Path(f"/proc/{pid}/task")
    try:
        tids = [int(entry.name) for entry in os.scandir(task_dir)]
    except FileNotFoundError:
        raise DeviceError(f"no process {pid} (no {task_dir}); has it exited?") from None
    out: dict[int, ThreadTime] = {}
    for tid in tids:
        try:
            comm, cpu_s = parse_stat((task_dir / str(tid) / "stat").read_text())
        except FileNotFoundError:
            continue  # the thread ended between the listing and the read
        name = (names or {}).get(tid) or comm
        out[tid] = ThreadTime(tid, name, cpu_s)
    return out


def compare(
    before: Mapping[int, ThreadTime], after: Mapping[int, ThreadTime], wall_s: float
) -> CpuReport:
    """The shares of one core between two ``read_thread_times`` readings ``wall_s`` apart.

    A thread new in ``after`` counts from zero. Names are taken from ``after``.
    """
    if wall_s <= 0:
        raise ValueError(f"wall_s = {wall_s!r}; two readings must be some time apart")
    grouped: dict[str, tuple[list[int], float]] = {}
    for tid, now in after.items():
        then = before.get(tid)
        delta = now.cpu_s - (then.cpu_s if then is not None else 0.0)
        tids, total = grouped.get(now.name, ([], 0.0))
        grouped[now.name] = ([*tids, tid], total + max(delta, 0.0))
    shares = sorted(
        (ThreadShare(name, tuple(sorted(tids)), cpu, 100.0 * cpu / wall_s)
         for name, (tids, cpu) in grouped.items()),
        key=lambda s: (-s.cpu_s, s.name),
    )
    return CpuReport(wall_s, sum(s.percent for s in shares), tuple(shares))


class ThreadCpuMeter:
    """Per-thread CPU of a process between successive ``sample`` calls.

    ``ThreadCpuMeter(pid=None, names=python_thread_names, clock=time.monotonic)``: with the
    default pid and names it measures this process with Python thread names. Any thread; the
    first ``sample`` covers the time since construction. Each call reads ``/proc`` (about one
    file per thread, well under a millisecond) and never blocks.
    """

    def __init__(
        self,
        pid: int | None = None,
        names: Callable[[], Mapping[int, str]] | None = python_thread_names,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.pid = pid
        self._names = names
        self._clock = clock
        self._lock = threading.Lock()
        self._last = self._read()
        self._last_t = clock()

    def _read(self) -> dict[int, ThreadTime]:
        return read_thread_times(self.pid, self._names() if self._names else None)

    def sample(self) -> CpuReport | None:
        """Shares since the previous call; None when no clock time passed since then."""
        with self._lock:
            now, t = self._read(), self._clock()
            wall = t - self._last_t
            if wall <= 0:
                return None
            report = compare(self._last, now, wall)
            self._last, self._last_t = now, t
            return report


def machine_load() -> dict[str, object]:
    """What else runs: the 1/5/15-minute load averages and the number of CPUs."""
    load = Path("/proc/loadavg").read_text().split()
    return {"loadavg": [float(x) for x in load[:3]], "cpus": os.cpu_count()}


def machine_busy_ticks() -> tuple[int, int]:
    """(busy, total) ticks of all CPUs so far, from ``/proc/stat`` (busy = not idle/iowait)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return sum(fields) - idle, sum(fields)


def machine_busy_percent(before: tuple[int, int], after: tuple[int, int]) -> float | None:
    """Percent of all CPUs busy between two ``machine_busy_ticks`` readings (None if no tick)."""
    total = after[1] - before[1]
    return round(100.0 * (after[0] - before[0]) / total, 1) if total else None


def measure_window(
    pid: int | None, seconds: float, names: Callable[[], Mapping[int, str]] | None,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, object]:
    """Measure ``pid``'s threads over ``seconds`` (blocks that long); a JSON-ready report.

    The report has the per-thread table, the load averages before and after, and how busy the
    whole machine was over the same window (percent of all CPUs), so a figure can be read
    against what else was running.
    """
    meter = ThreadCpuMeter(pid, names)
    load_before, busy_before = machine_load(), machine_busy_ticks()
    sleep(seconds)
    report = meter.sample()
    machine = machine_busy_percent(busy_before, machine_busy_ticks())
    assert report is not None
    return {
        "pid": os.getpid() if pid is None else pid,
        "report": report.as_dict(),
        "table": report.table(),
        "load_before": load_before,
        "load_after": machine_load(),
        "machine_busy_percent_of_all_cpus": machine,
    }


def _run_entry_point(command: Sequence[str], warmup_s: float, seconds: float,
                     out: Path | None) -> int:
    (script, *args) = command
    found = importlib.metadata.entry_points(group="console_scripts", name=script)
    if not found:
        raise ConfigError(f"no console script {script!r} in this environment; give one of the "
                          "package's (edge-run, ...) or measure a running process with --pid")
    main = next(iter(found)).load()
    results: list[dict[str, object]] = []

    def measure() -> None:
        time.sleep(warmup_s)
        results.append(measure_window(None, seconds, python_thread_names))
        _emit(results[-1], out)

    # The sampler sleeps almost all the time; its own share shows up in the table.
    threading.Thread(target=measure, name="cputime-sampler", daemon=True).start()
    sys.argv = [script, *args]
    status = main()
    if not results:
        print(f"edge.cputime: {script} ended before the {warmup_s} + {seconds} s window closed; "
              "give a shorter --warmup/--seconds or a longer run", file=sys.stderr)
        return 2
    return int(status or 0)


def _emit(result: Mapping[str, object], out: Path | None) -> None:
    print(result["table"], file=sys.stderr)
    print(f"load {result['load_before']} -> {result['load_after']}; machine busy "
          f"{result['machine_busy_percent_of_all_cpus']} % of all CPUs", file=sys.stderr)
    if out is not None:
        out.write_text(json.dumps(result, indent=2) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m edge.cputime",
        description="Per-thread CPU of a process from /proc (utime + stime).",
    )
    parser.add_argument("--pid", type=int, help="measure this running process (kernel names)")
    parser.add_argument("--warmup", type=float, default=10.0,
                        help="seconds before the window opens (with a command)")
    parser.add_argument("--seconds", type=float, default=12.0, help="length of the window")
    parser.add_argument("--json", type=Path, help="also write the report here")
    parser.add_argument("command", nargs="*",
                        help="a console script and its arguments, after --")
    args = parser.parse_args(argv)
    if (args.pid is None) == (not args.command):
        parser.error("give either --pid PID or -- COMMAND ARGS...")
    if args.seconds <= 0 or args.warmup < 0:
        parser.error(f"--seconds {args.seconds} must be > 0 and --warmup {args.warmup} >= 0")
    if args.pid is not None:
        _emit(measure_window(args.pid, args.seconds, None), args.json)
        return 0
    return _run_entry_point(args.command, args.warmup, args.seconds, args.json)


if __name__ == "__main__":
    sys.exit(main())
