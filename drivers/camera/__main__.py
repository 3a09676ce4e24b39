"""``python -m drivers.camera``: run a camera for a while and print what it delivered (JSON).

A timing report, not a test (as picamera2's ``tests/check_timestamps.py``): frame counts, loss,
the intervals between capture stamps and how late each frame reached the reader::

    python -m drivers.camera --replay profiles/camera-demo-script.toml --data ../shared/data
    python -m drivers.camera --backend opencv --device 0 --seconds 10
    python -m drivers.camera --backend picamera2 --seconds 10

Exits 0 after ``--seconds`` or at the end of a non-looping replay; 1 on a camera error.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

from drivers.camera.camera import CameraSensor
from drivers.camera.config import Backend, CameraConfig, CameraFaults
from edge.errors import DeviceTimeoutError, GestureEdgeError, StaleDataError


def _ms(values: list[int]) -> dict[str, float]:
    if not values:
        return {}
    a = np.asarray(values, dtype=np.float64) / 1e6
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def main(argv: list[str] | None = None) -> int:
    d = CameraConfig()
    ap = argparse.ArgumentParser(prog="python -m drivers.camera",
                                 description="Run a camera and print what it delivered (JSON).")
    ap.add_argument("--backend", default=None, help="picamera2|opencv|replay (replay if --replay)")
    ap.add_argument("--device", default=d.device, help="V4L2 index, device path or video file")
    ap.add_argument("--replay", type=Path, help="a camera replay script (.toml) or a video file")
    ap.add_argument("--data", type=Path,
                    help="data root: the script's root becomes DATA/hand-photos")
    ap.add_argument("--width", type=int, default=d.width)
    ap.add_argument("--height", type=int, default=d.height)
    ap.add_argument("--fps", type=float, default=d.fps)
    ap.add_argument("--max-age-ms", type=float, default=d.max_age_ms)
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--drop", type=float, default=0.0, help="replay fault: fraction dropped")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=None, help="stop after S s (default: the end)")
    args = ap.parse_args(argv)
    backend = args.backend or ("replay" if args.replay else d.backend.value)
    try:
        config = CameraConfig(backend=Backend(backend), device=args.device, width=args.width,
                              height=args.height, fps=args.fps, max_age_ms=args.max_age_ms,
                              replay=str(args.replay or ""), loop=args.loop,
                              faults=CameraFaults(drop=args.drop, seed=args.seed))
        sensor = CameraSensor(config, base_dir=Path.cwd(), data_root=args.data)
        sensor.start()
    except GestureEdgeError as exc:
        print(f"camera: {exc}", file=sys.stderr)
        return 1
    intervals: list[int] = []
    late: list[int] = []
    labels: collections.Counter[str | None] = collections.Counter()
    last = None
    end = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while not sensor.ended and (end is None or time.monotonic() < end):
            try:
                frame = sensor.read(timeout_s=0.5)
            except (DeviceTimeoutError, StaleDataError):
                continue
            late.append(frame.arrival_ns - frame.t_ns)
            if last is not None:
                intervals.append((frame.t_ns - last.t_ns) // (frame.index - last.index))
            labels[frame.label] += 1
            last = frame
    finally:
        sensor.stop()
    stats = sensor.stats()
    stats.update(read=len(late), interval_ms=_ms(intervals), arrival_after_stamp_ms=_ms(late),
                 labels=dict(labels))
    print(json.dumps(stats, sort_keys=True, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
