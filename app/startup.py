"""Where ``edge-run``'s start-up goes: monotonic stamps of its phases, from the process's start.

``StartupTrace`` starts at the moment the kernel started this process (``/proc/self/stat``
field 22, in clock ticks since boot, turned into ``time.monotonic_ns`` time), so interpreter
start and imports are counted, and keeps one stamp per phase (``mark``). ``edge-run`` marks
each phase as it ends and, with ``--startup-trace FILE``, writes the whole trace there as
JSON when the first decision is made; its summary names the phases either way.
All stamps are ``time.monotonic_ns`` values, so they compare with every other stamp of the
run (the decisions' ``stage_ns``, the simulated robots' receipts) and with a launcher's own
``time.monotonic_ns()`` taken before it started the process.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

CLOCK_TICK_NS = 1_000_000_000 // os.sysconf("SC_CLK_TCK")


def process_start_ns(stat_path: Path = Path("/proc/self/stat")) -> int | None:
    """The ``time.monotonic_ns`` time this process started, to one clock tick (10 ms); None
    where there is no ``/proc`` (the kernel counts it on the boot-time clock, which equals the
    monotonic clock plus the time spent suspended, read here at the same moment)."""
    try:
        text = stat_path.read_text()
    except OSError:
        return None
    ticks = int(text[text.rfind(")") + 2:].split()[19])  # field 22: starttime
    suspended_ns = time.clock_gettime_ns(time.CLOCK_BOOTTIME) - time.monotonic_ns()
    return ticks * CLOCK_TICK_NS - suspended_ns


class StartupTrace:
    """Stamps of named phases in order; ``mark`` from any thread, the first mark of a name
    wins. ``clock`` is injectable for tests; ``start_ns`` defaults to the process's start
    (or the trace's creation where ``/proc`` is missing)."""

    def __init__(self, start_ns: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self._clock = clock
        self.start_ns = start_ns if start_ns is not None else (process_start_ns() or clock())
        self.marks_ns: dict[str, int] = {}
        self._lock = threading.Lock()

    def mark(self, phase: str) -> int:
        """Stamp the end of ``phase`` now (once: a phase marked again keeps its first time)."""
        now = self._clock()
        with self._lock:
            return self.marks_ns.setdefault(phase, now)

    def phases_s(self) -> dict[str, float]:
        """Each phase's own duration in seconds (from the previous mark, the first from the
        process's start), in the order marked."""
        with self._lock:
            items = sorted(self.marks_ns.items(), key=lambda kv: kv[1])
        out: dict[str, float] = {}
        last = self.start_ns
        for name, t in items:
            out[name] = round((t - last) / 1e9, 3)
            last = t
        return out

    def since_start_s(self, phase: str) -> float | None:
        t = self.marks_ns.get(phase)
        return None if t is None else round((t - self.start_ns) / 1e9, 3)

    def record(self) -> dict[str, Any]:
        """``{"start_ns", "marks_ns": {phase: ns}, "phases_s": {phase: s}}``, JSON-ready."""
        with self._lock:
            marks = dict(self.marks_ns)
        return {"start_ns": self.start_ns, "marks_ns": marks, "phases_s": self.phases_s()}

    def write(self, path: Path) -> None:
        """Write ``record()`` to ``path`` as JSON (a failure is reported on stderr, never
        raised: the trace must not stop a run)."""
        try:
            path.write_text(json.dumps(self.record(), indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            print(f"edge-run: --startup-trace {path}: {exc.strerror}", file=sys.stderr)

    def describe(self, last: str) -> str:
        """One line for the summary: the time to ``last`` and the phases before it."""
        total = self.since_start_s(last)
        if total is None:
            return f"never reached {last}"
        parts = ", ".join(f"{k} {v:.2f}" for k, v in self.phases_s().items())
        return f"{last} {total:.2f} s after the process started ({parts} s)"
