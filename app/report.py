"""What ``edge-run`` prints and writes: decision lines, ``--events`` records and the summary."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import Counter, deque
from typing import IO, Any

import numpy as np

from edge.commands import Command, command_to_dict
from edge.decision import Decision
from edge.errors import SafetyError
from edge.sentences import SentenceEvent

# Latencies kept for the summary: the newest 100 000 decisions (about 40 minutes).
LATENCY_KEEP = 100_000


def decision_json(decision: Decision, refused: str | None = None) -> dict[str, Any]:
    """One ``--events`` record: t_ns, the sensor's index of the input (the window's first
    sample, or the frame's number), gesture, confidence, command, reason, stage latencies."""
    return {
        "t_ns": decision.t_ns,
        "index": decision.index,
        "gesture": decision.gesture,
        "confidence": round(float(decision.confidence), 4),
        "command": command_to_dict(decision.command),
        "reason": decision.reason,
        "refused": refused,
        "latency_ms": {k: round(v / 1e6, 3) for k, v in decision.latencies_ns().items()},
        "stage_ns": dict(decision.stage_ns),
    }


def format_command(command: Command | None) -> str:
    if command is None:
        return "-"
    fields = ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in dataclasses.asdict(command).items()
    )
    return f"{type(command).__name__}({fields})"


class Reporter:
    """Prints decision lines, writes the events file, and keeps what the summary needs.

    Called from the pipeline's transmission thread; the lock keeps lines whole.
    """

    def __init__(self, out: IO[str], events: IO[str] | None, quiet: bool, t0_ns: int) -> None:
        self.out = out
        self.events = events
        self.quiet = quiet
        self.t0_ns = t0_ns
        self.lock = threading.Lock()
        # Bounded: a day-long BLE session must not grow memory; percentiles cover the newest.
        self.latencies_ns: dict[str, deque[int]] = {}
        self.gestures: Counter[str] = Counter()
        self.commands: Counter[str] = Counter()
        self.refused: dict[int, str] = {}
        self.sentences: Counter[str] = Counter()

    def on_sensor_state(self, old: str, new: str) -> None:
        """A line for every change of the sensor link (the sensor's thread)."""
        now = time.monotonic_ns()
        with self.lock:
            self.out.write(f"{(now - self.t0_ns) / 1e9:8.3f} s  sensor link {old} -> {new}"
                           f" (t_ns {now})\n")

    def on_orientation(self, info: dict[str, Any]) -> None:
        """A line and an ``--events`` record (``type`` "orientation") when the armband
        orientation detector decides, changes its mind or settles (the pipeline's thread)."""
        now = time.monotonic_ns()
        label = info["orientation"]["label"]
        state = "settled" if info["settled"] else "decided"
        self._line_and_event(now, f"armband orientation {label} ({state} after "
                             f"{info['active_windows']} active windows, {info['changes']}"
                             f" changes)", "orientation", info)

    def on_adaptation(self, info: dict[str, Any]) -> None:
        """A line and an ``--events`` record (``type`` "adaptation") when the unlabelled
        adaptation has re-estimated the normalisation (the pipeline's thread)."""
        self._line_and_event(time.monotonic_ns(), f"adaptation {info['method']}: "
                             f"normalisation re-estimated on {info['collected_s']:.1f} s of "
                             f"the wearer's stream", "adaptation", info)

    def _line_and_event(self, now: int, text: str, kind: str, info: dict[str, Any]) -> None:
        with self.lock:
            self.out.write(f"{(now - self.t0_ns) / 1e9:8.3f} s  {text}\n")
            if self.events is not None:
                self.events.write(json.dumps({"type": kind, "t_ns": now, **info}) + "\n")

    def on_task(self, event: Any) -> None:
        """A line and an ``--events`` record (``type`` "task") per event of the fetch-and-deliver
        task (``edge.task.TaskEvent``), printed even with ``--quiet``: each moves or stops the
        arm."""
        record = event.to_json()
        info = {k: v for k, v in record.items() if k not in ("type", "t_ns")}
        self._line_and_event(event.t_ns, f"task {record['stage']} {record['kind']}:"
                             f" {record['detail']}", "task", info)

    def on_refused(self, decision: Decision, error: SafetyError) -> None:
        with self.lock:
            self.refused[id(decision)] = str(error)

    def on_decision(self, decision: Decision) -> None:
        lat = decision.latencies_ns()
        with self.lock:
            refused = self.refused.pop(id(decision), None)
            for k, v in lat.items():
                self.latencies_ns.setdefault(k, deque(maxlen=LATENCY_KEEP)).append(v)
            self.gestures[decision.gesture or "-"] += 1
            if decision.command is not None:
                self.commands[type(decision.command).__name__ + (" (refused)" if refused
                                                                 else "")] += 1
            if not self.quiet or decision.command is not None:
                t = (decision.t_ns - self.t0_ns) / 1e9
                note = f"  REFUSED: {refused}" if refused else ""
                self.out.write(
                    f"{t:8.3f} s  {decision.gesture or '-':<17} {decision.confidence:5.2f}  "
                    f"{format_command(decision.command):<48} {lat.get('total', 0) / 1e6:6.2f} ms"
                    f"{note}\n"
                )
            if self.events is not None:
                self.events.write(json.dumps(decision_json(decision, refused)) + "\n")

    def on_sentence(self, event: SentenceEvent) -> None:
        """A decision line and an ``--events`` record (``type`` "sentence") per sentence.

        Printed even with ``--quiet``: a sentence is what the person said to the robot.
        """
        with self.lock:
            self.sentences["repeat" if event.repeat else event.sentence or "-"] += 1
            t = (event.t_ns - self.t0_ns) / 1e9
            self.out.write(f"{t:8.3f} s  {event.line()}\n")
            if self.events is not None:
                self.events.write(json.dumps(event.to_json()) + "\n")

    def recent_latency_ms(self, n: int = 200) -> dict[str, float]:
        """p50/p99 of sample-to-sent over the last ``n`` decisions, for diagnostics."""
        with self.lock:
            values = list(self.latencies_ns.get("total", ()))[-n:]
        if not values:
            return {}
        p50, p99 = np.percentile(np.asarray(values) / 1e6, [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}

    def summary(self, stats: dict[str, Any], extra: dict[str, Any]) -> str:
        lines = ["", "summary"]
        n = int(stats.get("decisions", 0))
        lines.append(
            f"  windows {stats.get('windows', 0)}  decisions {n}  commands "
            f"{stats.get('commands', 0)}  refused {stats.get('refused', 0)}"
        )
        lines.append(
            "  dropped " + ", ".join(f"{k} {v}" for k, v in stats.get("dropped", {}).items())
            + f"; skipped windows {stats.get('skipped_windows', 0)}"
            + f"; windows with lost samples {stats.get('gap_windows', 0)}"
            + f"; decision resets after silence {stats.get('decision_resets', 0)}"
        )
        if self.gestures:
            lines.append("  gestures " + ", ".join(f"{g} {c}" for g, c in
                                                    self.gestures.most_common()))
        if self.commands:
            lines.append("  commands " + ", ".join(f"{g} {c}" for g, c in
                                                    self.commands.most_common()))
        if self.sentences:
            lines.append("  sentences " + ", ".join(f"{g} {c}" for g, c in
                                                     self.sentences.most_common()))
        for key in ["total", *[k for k in self.latencies_ns if k != "total"]]:
            values = self.latencies_ns.get(key)
            if values:
                p50, p90, p99 = np.percentile(np.asarray(values) / 1e6, [50, 90, 99])
                label = "sample->sent" if key == "total" else key
                lines.append(f"  latency {label:<24} p50 {p50:7.2f} ms  p90 {p90:7.2f} ms"
                             f"  p99 {p99:7.2f} ms  max {max(values) / 1e6:7.2f} ms")
        for k, v in extra.items():
            lines.append(f"  {k} {v}")
        return "\n".join(lines) + "\n"
