"""What ``edge-profile`` computes from stamps: per-stage percentiles, robot receipts, deadlines.

Pure functions over ``time.monotonic_ns`` stamps (the pipeline's ``stage_ns`` of each decision
and the robots' receipt stamps, all on CLOCK_MONOTONIC, which Linux shares between processes),
so the same code measures the real system and a synthetic pipeline in the tests.

Stages, from the arrival stamp of the window's newest sample (``edge.pipeline.STAGES``):

- ``window_ready``: sample arrived -> window cut (``sample`` -> ``acquired``);
- ``inference``: window -> class probabilities (``acquired`` -> ``recognised``);
- ``decision``: probabilities -> decision and command (``recognised`` -> ``decided``);
- ``publish``: decision -> handed to ROS 2 (``decided`` -> ``sent``);
- ``window_to_publish``: window ready -> published (``acquired`` -> ``sent``), the runtime's
  own latency;
- ``sample_to_publish``: sample arrived -> published (includes the armband's batching);
- ``window_to_receive``: window ready -> the robot's subscriber stamped the command in its own
  process (commands only: decisions without a command publish nothing to a robot).

Percentiles come from an HDR histogram (``hdrhistogram``, 1 us resolution, 3 significant
figures) when it is installed, else from numpy's exact percentiles of the samples;
``PERCENTILE_SOURCE`` says which.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

STAGE_SPANS: tuple[tuple[str, str, str], ...] = (
    ("window_ready", "sample", "acquired"),
    ("inference", "acquired", "recognised"),
    ("decision", "recognised", "decided"),
    ("publish", "decided", "sent"),
    ("window_to_publish", "acquired", "sent"),
    ("sample_to_publish", "sample", "sent"),
)

try:
    from hdrh.histogram import HdrHistogram

    PERCENTILE_SOURCE = "HDR histogram (hdrhistogram, 1 us resolution, 3 significant figures)"
except ImportError:  # the dev extra is not installed: exact percentiles of the samples
    HdrHistogram = None
    PERCENTILE_SOURCE = "numpy percentiles of the samples (hdrhistogram not installed)"


@dataclass(frozen=True)
class Percentiles:
    """Percentiles of one series in microseconds, and how many samples it has."""

    p50: float
    p90: float
    p95: float
    p99: float
    p999: float
    max: float
    count: int

    @classmethod
    def from_ns(cls, values_ns: Sequence[int]) -> Percentiles:
        """From nanosecond values; all zeros with ``count`` 0 for an empty series."""
        if len(values_ns) == 0:
            return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        us = np.asarray(values_ns, dtype=np.float64) / 1000.0
        qs = (50.0, 90.0, 95.0, 99.0, 99.9)
        if HdrHistogram is not None:
            hist = HdrHistogram(1, 600_000_000, 3)  # 1 us .. 10 min
            for v in us:
                hist.record_value(max(1, round(float(v))))
            got = [float(hist.get_value_at_percentile(q)) for q in qs]
            top = float(hist.get_max_value())
        else:
            got = [float(x) for x in np.percentile(us, qs)]
            top = float(us.max())
        return cls(*got, max=top, count=len(us))

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def stage_series(stage_ns: Iterable[Mapping[str, int]]) -> dict[str, list[int]]:
    """``{span name: [ns, ...]}`` over the decisions' stage stamps (spans they all have)."""
    out: dict[str, list[int]] = {name: [] for name, _, _ in STAGE_SPANS}
    for stamps in stage_ns:
        for name, start, end in STAGE_SPANS:
            if start in stamps and end in stamps:
                out[name].append(int(stamps[end]) - int(stamps[start]))
    return out


def match_receipts(commands: Sequence[Mapping[str, int]], receipts_ns: Iterable[int]
                   ) -> tuple[list[int], int]:
    """Window -> received (ns) for each robot receipt, and how many receipts matched nothing.

    ``commands`` are the stage stamps of decisions that published a command, in order. A
    receipt belongs to the newest command decided at or before it (its ``sent`` stamp is taken
    after the publish returns, which can be after the subscriber already has it); each command
    is matched at most once, so a receipt with no unmatched command before it is unmatched.
    """
    decided = [int(c["decided"]) for c in commands]
    used = [False] * len(commands)
    out: list[int] = []
    unmatched = 0
    for r in sorted(receipts_ns):
        i = int(np.searchsorted(decided, r, side="right")) - 1
        if i < 0 or used[i]:
            unmatched += 1
            continue
        used[i] = True
        out.append(r - int(commands[i]["acquired"]))
    return out, unmatched


def missed_deadlines(stage_ns: Sequence[Mapping[str, int]], period_ns: int,
                     lost_ns: Sequence[int] = ()) -> dict[str, Any]:
    """Windows not handled before the next one was due, and when they happened.

    A window is due every ``period_ns`` (stride / rate); it is late when it was published more
    than one period after its newest sample arrived, because by then the next window waits.
    Lost windows (``lost_ns``, their due stamps, from ``lost_windows``) count as missed too.
    ``times_ns`` holds the stamp of every missed window, for the timeline plot.
    """
    late = [int(s["sample"]) for s in stage_ns
            if "sent" in s and int(s["sent"]) - int(s["sample"]) > period_ns]
    total = len(stage_ns) + len(lost_ns)
    missed = len(late) + len(lost_ns)
    return {
        "count": missed, "late": len(late), "lost_windows": len(lost_ns), "windows": total,
        "missed_pct": round(100.0 * missed / total, 4) if total else 0.0,
        "period_us": period_ns / 1000.0, "times_ns": sorted([*late, *lost_ns]),
    }


def lost_windows(stage_ns: Sequence[Mapping[str, int]], period_ns: int) -> list[int]:
    """Windows that never became a decision, found in the gaps between decided windows.

    A gap of k periods (rounded) between two consecutive sample stamps means k - 1 windows
    were lost (a queue drop, a skipped window or samples the sensor lost); each is returned as
    the stamp where it was due. The armband's two-sample notifications jitter a window's stamp
    by 5 ms, far below the rounding.
    """
    t = sorted(int(s["sample"]) for s in stage_ns)
    out: list[int] = []
    for a, b in zip(t, t[1:], strict=False):
        out += [a + k * period_ns for k in range(1, round((b - a) / period_ns))]
    return out


def latency_table(stage_ns: Sequence[Mapping[str, int]], command_ns: Sequence[Mapping[str, int]],
                  receipts_ns: Iterable[int]) -> tuple[dict[str, Percentiles], int]:
    """Percentiles of every span plus ``window_to_receive``, and the unmatched receipts."""
    series = stage_series(stage_ns)
    received, unmatched = match_receipts(command_ns, receipts_ns)
    series["window_to_receive"] = received
    return {k: Percentiles.from_ns(v) for k, v in series.items()}, unmatched
