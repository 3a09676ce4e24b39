"""One real-system run for ``edge-profile``: ``edge-run`` and its simulators, measured outside.

``run_system`` starts ``edge-run`` (through this module's ``__main__``, which only adds a thread
that writes the runtime's Python thread names to a file, so the kernel's per-thread CPU can be
labelled) with the simulated armband looping its replay at the true rate and the simulated
robots in their own processes. It waits for the first decision, lets ``warmup_s`` pass, then
measures for ``seconds``: CPU per thread of the runtime and per process of each simulator (from
``/proc``), resident memory, a CPU timeline once a second; afterwards it reads every decision's
stage stamps (``edge-run --events``), the robots' receipt stamps (``--sim-robot-stats``) and the
pipeline's drop counters (the summary ``edge-run`` prints).

    python -m app.benchrun NAMES.json edge-run-args...   (what ``run_system`` starts)
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.affinity import CpuQuota
from edge.cputime import (
    CpuReport,
    ThreadTime,
    compare,
    machine_busy_percent,
    machine_busy_ticks,
    machine_load,
    read_thread_times,
)
from edge.errors import DeviceError, DeviceTimeoutError

# Starting edge-run imports onnxruntime, rclpy and bumble and waits for the simulated robots
# (up to 40 s by itself on a loaded 2-core machine); the first decision comes after that.
FIRST_DECISION_TIMEOUT_S = 120.0
# After the measured window edge-run ends by its --duration; this much later it is interrupted.
END_GRACE_S = 30.0
# The CPU timeline's step: fine enough to see a burst, coarse against the 10 ms clock tick.
TIMELINE_STEP_S = 1.0
NAMES_EVERY_S = 0.5


@dataclass
class SystemRun:
    """What one run measured; stamps are ``time.monotonic_ns``."""

    started_ns: int
    window_ns: tuple[int, int]
    stage_ns: list[dict[str, int]]          # every decision of the window
    command_ns: list[dict[str, int]]        # the decisions that published a command
    receipts_ns: list[int]                  # robot receipts inside the window (+ one period)
    first_decision_ns: int | None
    first_command_ns: int | None            # the first published command (sent stamp)
    first_receipt_ns: int | None            # the first robot receipt at or after it
    runtime_cpu: CpuReport
    simulators_cpu: dict[str, float]        # process label -> % of one core
    timeline: list[dict[str, float]]        # t_s, runtime_pct, simulators_pct
    rss_mb: float
    peak_rss_mb: float
    simulators_rss_mb: float
    counters: dict[str, int]
    load_before: list[float]
    load_after: list[float]
    machine_busy_pct: float | None
    exit_status: int | None
    notes: list[str] = field(default_factory=list)


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from each process's parent in ``/proc/<pid>/stat``)."""
    parents: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            text = Path(entry.path, "stat").read_text()
        except OSError:
            continue  # ended meanwhile
        parents[int(entry.name)] = int(text[text.rfind(")") + 2:].split()[1])
    out: list[int] = []
    frontier = [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, parent in parents.items() if parent == p]
        out += kids
        frontier += kids
    return out


def _label(pid: int) -> str:
    """A readable name for a simulator process: its ``-m`` module and robot, or its comm."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return str(pid)
    name = argv[argv.index("-m") + 1] if "-m" in argv[:-1] else Path(argv[0]).name
    if "--child" in argv[:-1]:
        name += ":" + argv[argv.index("--child") + 1]
    return name


def _status_kb(pid: int, key: str) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1])
    except OSError:
        pass  # the process ended: it holds no memory
    return 0.0


def _cpu_s(times: dict[int, ThreadTime]) -> float:
    return sum(t.cpu_s for t in times.values())


def _read_names(path: Path) -> dict[int, str]:
    try:
        return {int(k): v for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError):
        return {}  # not written yet: the kernel's names stand


def _read_events(path: Path) -> list[dict[str, Any]]:
    out = []
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.endswith("\n"):
                    out.append(json.loads(line))
    except FileNotFoundError:
        pass  # no decision yet
    return out


SUMMARY_RE = {
    "windows": re.compile(r"windows (\d+)\s+decisions"),
    "decisions": re.compile(r"decisions (\d+)\s+commands"),
    "dropped_recognition": re.compile(r"dropped .*?recognition (\d+)"),
    "dropped_decision": re.compile(r"dropped .*?decision (\d+)"),
    "dropped_transmission": re.compile(r"dropped .*?transmission (\d+)"),
    "skipped_windows": re.compile(r"skipped windows (\d+)"),
    "gap_windows": re.compile(r"windows with lost samples (\d+)"),
}


def parse_summary(text: str) -> dict[str, int]:
    """The pipeline counters from ``edge-run``'s summary (whole run); missing ones left out."""
    out = {}
    for key, pattern in SUMMARY_RE.items():
        m = pattern.search(text)
        if m:
            out[key] = int(m.group(1))
    return out


def run_system(edge_run_args: list[str], tmp: Path, warmup_s: float, seconds: float,
               quota: CpuQuota | None = None, label: str = "run") -> SystemRun:
    """Run ``edge-run`` with ``edge_run_args`` and measure it; blocks for the whole run.

    That is the start-up (tens of seconds on a loaded machine), ``warmup_s`` and ``seconds``,
    and the shutdown. ``DeviceError`` (with the end of edge-run's stderr) when it exits before
    its first decision or does not decide within ``FIRST_DECISION_TIMEOUT_S``.
    """
    tmp.mkdir(parents=True, exist_ok=True)
    events, robots, names = tmp / f"{label}-events.jsonl", tmp / f"{label}-robots.json", \
        tmp / f"{label}-threads.json"
    out_path, err_path = tmp / f"{label}-stdout.txt", tmp / f"{label}-stderr.txt"
    for p in (events, robots, names):
        p.unlink(missing_ok=True)
    argv = [sys.executable, "-m", "app.benchrun", str(names), *edge_run_args,
            "--events", str(events), "--sim-robot-stats", str(robots), "--quiet",
            "--loop", "--duration", f"{warmup_s + seconds + 3.0:g}"]
    started = time.monotonic_ns()
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True)
    try:
        if quota is not None:
            try:
                quota.add(proc.pid)
            except OSError as exc:
                raise DeviceError(f"cannot move edge-run into {quota.path}: {exc.strerror}")\
                    from None
        first = _wait_first_decision(proc, events, err_path)
        time.sleep(warmup_s)
        measured = _measure(proc.pid, names, seconds)
        try:
            status = proc.wait(END_GRACE_S + seconds)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)  # edge-run stops cleanly and prints its summary
            status = proc.wait(END_GRACE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    window = measured.pop("window_ns")
    every = _read_events(events)
    commands_all = [int(e["stage_ns"]["decided"]) for e in every
                    if e.get("command") is not None and e.get("refused") is None]
    decisions = [e for e in every
                 if window[0] <= int(e["stage_ns"]["sample"]) < window[1]]
    stage_ns = [{k: int(v) for k, v in e["stage_ns"].items()} for e in decisions]
    command_ns = [s for s, e in zip(stage_ns, decisions, strict=True)
                  if e.get("command") is not None and e.get("refused") is None]
    receipts_all = _receipts(robots)
    # A receipt belongs to the window when its command was decided inside it.
    receipts = [r for r in receipts_all if window[0] <= r < window[1] + 1_000_000_000]
    notes = []
    if not robots.is_file():
        notes.append(f"the simulated robots wrote no stats ({robots}); no receipt stamps")
    return SystemRun(
        started_ns=started, window_ns=window, stage_ns=stage_ns, command_ns=command_ns,
        receipts_ns=receipts, first_decision_ns=first,
        first_command_ns=commands_all[0] if commands_all else None,
        # Receipts before it answer the node's own start-up messages, not a gesture.
        first_receipt_ns=next((r for r in receipts_all if commands_all and r >= commands_all[0]),
                              None),
        counters=parse_summary(out_path.read_text()), exit_status=status, notes=notes,
        **measured,
    )


def _wait_first_decision(proc: subprocess.Popen[str], events: Path, err_path: Path) -> int:
    deadline = time.monotonic() + FIRST_DECISION_TIMEOUT_S
    while time.monotonic() < deadline:
        got = _read_events(events)
        if got:
            return int(got[0]["stage_ns"]["sent"])
        if proc.poll() is not None:
            tail = err_path.read_text().strip().splitlines()[-5:]
            raise DeviceError(f"edge-run exited (status {proc.returncode}) before its first"
                              " decision; its stderr ends:\n  " + "\n  ".join(tail))
        time.sleep(0.1)
    raise DeviceTimeoutError(f"edge-run made no decision within {FIRST_DECISION_TIMEOUT_S:g} s"
                             f" of starting; see {err_path}")


def _measure(pid: int, names: Path, seconds: float,
             until: Callable[[], bool] | None = None) -> dict[str, Any]:
    """CPU per thread (runtime) and per process (simulators), memory and load over ``seconds``.

    Blocks ``seconds`` and, when given, until ``until()`` is true too (checked once a second
    after that; the tests use it to wait for a known amount of work).
    """
    sims = {p: _label(p) for p in _children(pid)}

    def read_sims() -> dict[int, float]:
        out = {}
        for p in sims:
            try:
                out[p] = _cpu_s(read_thread_times(p))
            except DeviceError:
                out[p] = float("nan")  # ended inside the window
        return out

    load_before, busy_before = machine_load(), machine_busy_ticks()
    t0 = time.monotonic()
    window_start = time.monotonic_ns()
    runtime0 = read_thread_times(pid, _read_names(names))
    sims0 = read_sims()
    timeline = []
    last_rt, last_sim, last_t = _cpu_s(runtime0), sum(sims0.values()), t0
    while not (time.monotonic() - t0 >= seconds and (until is None or until())):
        left = seconds - (time.monotonic() - t0)
        time.sleep(min(TIMELINE_STEP_S, left) if left > 0 else TIMELINE_STEP_S)
        now = time.monotonic()
        rt, sim = _cpu_s(read_thread_times(pid)), sum(read_sims().values())
        timeline.append({"t_s": round(now - t0, 2),
                         "runtime_pct": round(100 * (rt - last_rt) / (now - last_t), 2),
                         "simulators_pct": round(100 * (sim - last_sim) / (now - last_t), 2)})
        last_rt, last_sim, last_t = rt, sim, now
    runtime1 = read_thread_times(pid, _read_names(names))
    sims1 = read_sims()
    wall = time.monotonic() - t0
    window_end = time.monotonic_ns()
    return {
        "window_ns": (window_start, window_end),
        "runtime_cpu": compare(runtime0, runtime1, wall),
        "simulators_cpu": _per_label(sims, sims0, sims1, wall),
        "timeline": timeline,
        "rss_mb": round(_status_kb(pid, "VmRSS") / 1024, 1),
        "peak_rss_mb": round(_status_kb(pid, "VmHWM") / 1024, 1),
        "simulators_rss_mb": round(sum(_status_kb(p, "VmRSS") for p in sims) / 1024, 1),
        "load_before": load_before["loadavg"], "load_after": machine_load()["loadavg"],
        "machine_busy_pct": machine_busy_percent(busy_before, machine_busy_ticks()),
    }


def _per_label(labels: dict[int, str], before: dict[int, float], after: dict[int, float],
               wall: float) -> dict[str, float]:
    out: dict[str, float] = {}
    for p, name in labels.items():
        delta = after.get(p, float("nan")) - before.get(p, float("nan"))
        if delta == delta:  # not NaN: the process lived through the window
            out[name] = round(out.get(name, 0.0) + 100 * delta / wall, 2)
    return out


def _receipts(stats: Path) -> list[int]:
    try:
        data = json.loads(stats.read_text())
    except (OSError, ValueError):
        return []
    out: list[int] = []
    for robot in data.values():
        if isinstance(robot, dict):
            out += [int(t) for t in robot.get("receipts_ns", [])]
    return sorted(out)


def _names_writer(path: Path) -> None:
    """Write ``{native id: Python thread name}`` whenever the set of threads changes."""
    last: dict[str, str] = {}
    while True:
        now = {str(t.native_id): t.name for t in threading.enumerate() if t.native_id}
        if now != last:
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(now))
            tmp.replace(path)  # atomic: the reader never sees half a file
            last = now
        time.sleep(NAMES_EVERY_S)


def _child(argv: list[str]) -> int:
    from app.run import main

    names, *args = argv
    threading.Thread(target=_names_writer, args=(Path(names),), name="bench-names",
                     daemon=True).start()
    return main(args)


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
