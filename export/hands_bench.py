"""Per-frame latency of the hand pipeline on real 640x480 photos (a report, never a test).

    taskset -c 0,1 python -m export.hands_bench --photos ../shared/data/hand-photos \
        --out models/hands/latency.md

Plays the longest run of consecutive frames of one session as a camera stream (RGB, already
converted, as the camera reader hands them on) and times, per frame, with
``time.perf_counter_ns``: tracking frames (landmark network on the ROI from the previous
frame's landmarks + the hand-shape classifier) and detection frames (palm detector +
landmarks + classifier, as on the first frame or after tracking is lost, forced here with
``static=True``), and each network alone, for 1 and 2 onnxruntime threads. Writes a Markdown
table with p50 / p90 / p99 in milliseconds. Run it on the device with the cores pinned as the
profile does; the committed figures name the machine they come from.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from edge.hand_models import LandmarkClassifier
from edge.hands import (
    MODELS_DIR,
    HandTracker,
    keypoint_features,
    letterbox_rect,
    warp_to_tensor,
)
from export.hands_data import load_photos

DEFAULT_MODEL = Path("models/hand-shape")


def consecutive_frames(root: Path, limit: int) -> list[np.ndarray]:
    """RGB frames of the longest session in ``root`` (by file-name prefix), in frame order."""
    photos = load_photos(root, one_hand_only=False)
    sessions: dict[str, list[str]] = {}
    for p in photos:
        if "_pic" in p.filename:
            sessions.setdefault(p.filename.split("_pic")[0], []).append(p.filename)
    names = sorted(max(sessions.values(), key=len))[:limit]
    return [cv2.cvtColor(cv2.imread(str(root / "images" / n)), cv2.COLOR_BGR2RGB) for n in names]


def percentiles(samples: Sequence[tuple[int, int]]) -> dict[str, float]:
    """p50 / p90 / p99 of wall time and p50 / p99 of this thread's CPU time, ms."""
    a = np.asarray(samples, dtype=np.float64).reshape(-1, 2) / 1e6
    return {"p50": float(np.percentile(a[:, 0], 50)), "p90": float(np.percentile(a[:, 0], 90)),
            "p99": float(np.percentile(a[:, 0], 99)), "cpu_p50": float(np.percentile(a[:, 1], 50)),
            "cpu_p99": float(np.percentile(a[:, 1], 99)), "n": int(len(a))}


def clocks() -> tuple[int, int]:
    # Wall time is the latency; the calling thread's CPU time excludes the time other
    # processes held the core, which on a shared machine is most of the tail. With one
    # onnxruntime thread the whole computation runs on the calling thread.
    return time.perf_counter_ns(), time.thread_time_ns()


def since(t: tuple[int, int]) -> tuple[int, int]:
    now = clocks()
    return now[0] - t[0], now[1] - t[1]


def timed(fn: Callable[[], object], n: int, warmup: int = 10) -> list[tuple[int, int]]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = clocks()
        fn()
        out.append(since(t0))
    return out


def bench(frames: Sequence[np.ndarray], model: Path, threads: int, repeats: int
          ) -> dict[str, dict[str, float]]:
    clf = LandmarkClassifier.from_manifest(model, threads=1)
    res: dict[str, list[tuple[int, int]]] = {"tracking": [], "detection": []}

    def frame_cost(tracker: HandTracker, img: np.ndarray) -> tuple[tuple[int, int], bool]:
        t0 = clocks()
        hand = tracker.process_one(img)
        if hand is not None:
            clf.predict_features(keypoint_features(hand.landmarks))
        return since(t0), hand is not None and hand.tracked

    tracker = HandTracker(threads=threads)
    static = HandTracker(static=True, threads=threads)
    trackers = {"tracking": tracker, "detection": static}
    int8_path = MODELS_DIR / "hand_landmark_full_int8.onnx"
    if int8_path.is_file():
        trackers["tracking, int8 landmarks"] = HandTracker(landmark_model=int8_path,
                                                           threads=threads)
        res["tracking, int8 landmarks"] = []
    for _ in range(2):  # warm-up pass
        for img in frames[:10]:
            for t in trackers.values():
                frame_cost(t, img)
    for _ in range(repeats):
        for name, t in trackers.items():
            t.reset()
            for img in frames:
                ns, tracked = frame_cost(t, img)
                if tracked or name == "detection":
                    res[name].append(ns)
    img = frames[0]
    rect, _ = letterbox_rect(img.shape[1], img.shape[0])
    palm_in, _ = warp_to_tensor(img, rect, 192, cv2.BORDER_CONSTANT)
    hand = static.process_one(img)
    assert hand is not None, "the first benchmark frame has no hand"
    lm_in, _ = warp_to_tensor(img, hand.roi, 224, cv2.BORDER_REPLICATE)
    d, lm = static.detector, static.landmarks
    n = len(frames) * repeats
    res["palm network alone"] = timed(
        lambda: d.session.run(None, {d.input_name: palm_in}), n)
    res["landmark network alone"] = timed(
        lambda: lm.session.run(None, {lm.input_name: lm_in}), n)
    if "tracking, int8 landmarks" in trackers:
        lm8 = trackers["tracking, int8 landmarks"].landmarks
        res["landmark network int8 alone"] = timed(
            lambda: lm8.session.run(None, {lm8.input_name: lm_in}), n)
    feats = keypoint_features(hand.landmarks)
    res["classifier alone"] = timed(lambda: clf.predict_features(feats), n)
    return {k: percentiles(v) for k, v in res.items()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.hands_bench",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--photos", required=True, type=Path, help="folder laid out as hand-photos")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, help="write the Markdown report here")
    args = ap.parse_args(argv)
    frames = consecutive_frames(args.photos, args.frames)
    cores = sorted(os.sched_getaffinity(0))
    lines = ["# Hand pipeline latency per frame", "",
             f"`taskset -c {','.join(map(str, cores))} python -m export.hands_bench --photos "
             f"{args.photos} --out {args.out}` on {platform.machine()} "
             f"({platform.processor() or 'cpu'}), {len(cores)} pinned core(s), "
             f"{len(frames)} consecutive 640x480 frames x {args.repeats}, "
             "onnxruntime spinning off. Milliseconds. Load average at the start "
             f"{os.getloadavg()[0]:.1f}, at the end {{load_end}} (other processes share these "
             "cores: on a loaded machine the tails are the machine's, not the pipeline's).", "",
             "Tracking frame: landmark network on the ROI from the previous landmarks + the "
             "hand-shape SVM. Detection frame: palm detector + landmark network + SVM (first "
             "frame, or tracking lost). CPU: the calling thread's CPU time (1 thread only: "
             "all of the work runs on it), which leaves out time other processes held the "
             "core.", ""]
    for threads in (1, 2):
        r = bench(frames, args.model, threads, args.repeats)
        lines += [f"## onnxruntime intra-op threads = {threads}", "",
                  "| stage | p50 | p90 | p99 | CPU p50 | CPU p99 | frames |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for k, v in r.items():
            cpu = (f"{v['cpu_p50']:.2f} | {v['cpu_p99']:.2f}" if threads == 1 else "- | -")
            lines.append(f"| {k} | {v['p50']:.2f} | {v['p90']:.2f} | {v['p99']:.2f} | {cpu} | "
                         f"{v['n']} |")
        lines.append("")
    text = "\n".join(lines).replace("{load_end}", f"{os.getloadavg()[0]:.1f}")
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
