"""Latency of the image recognisers per crop and of a whole camera frame (a report, never a
test).

    taskset -c 0,1 python -m export.crops_bench --photos ../shared/data/hand-photos \
        --out models/hand-crops/latency.md

Plays the longest run of consecutive frames of one session as a camera stream
(``export.hands_bench.consecutive_frames``) through the tracker (int8 landmark network when it
is gated, else fp32), and times per crop: ``crop_hand``, the int8 and fp32 CNN, the contour
matcher; and per tracking frame: tracker + crop + every member of ``models/hand-fusion`` (all
three recognisers, whatever their weight); and per frame what ``edge-run`` runs
(``FrameRecogniser`` of ``models/hand-fusion``: fp32 landmarks, the fused members). Wall
time and the calling thread's CPU time (one onnxruntime thread: all the work runs on it), p50 /
p90 / p99 in milliseconds.
"""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Sequence
from pathlib import Path

from edge.crops import crop_hand
from edge.errors import ModelError
from edge.image_models import (
    CnnRecogniser,
    ContourRecogniser,
    FusedRecogniser,
    HandView,
    load_recogniser,
)
from edge.image_models import tracker_for as tracker_of
from edge.inference import load_recogniser as load_runtime_recogniser
from export.hands_bench import clocks, consecutive_frames, percentiles, since, timed


def bench(photos: Path, models: Path, frames_n: int, repeats: int) -> tuple[dict, str]:
    frames = consecutive_frames(photos, frames_n)
    fusion = load_recogniser(models / "hand-fusion")
    if not isinstance(fusion, FusedRecogniser):
        raise ModelError(f"{models / 'hand-fusion'} is not a fusion model")
    try:
        tracker = tracker_of(models / "hand-fusion", "int8", threads=1)
        lm = "int8"
    except ModelError:
        tracker = tracker_of(models / "hand-fusion", "fp32", threads=1)
        lm = "fp32"
    views = []
    frame_samples = []
    for r in range(repeats + 1):  # the first pass warms up
        tracker.reset()
        for img in frames:
            t0 = clocks()
            hand = tracker.process_one(img)
            if hand is not None:  # every recogniser, a zero fusion weight included
                view = HandView(img, hand)
                for member, _ in fusion.members:
                    member.predict_view(view)
            dt = since(t0)
            if hand is not None and hand.tracked and r > 0:
                frame_samples.append(dt)
            if hand is not None and r == 0:
                views.append(HandView(img, hand))
    if not views:
        raise ModelError(f"no hand found in the {len(frames)} frames of {photos}")
    res = {f"tracking frame: tracker ({lm} landmarks) + crop + landmark SVM, CNN int8, contour":
           frame_samples}
    # edge-run's own path: FrameRecogniser.predict (fp32 landmarks, as the held-out figures),
    # every frame but each pass's first, so a palm detection after a lost hand counts too.
    runtime = load_runtime_recogniser(models / "hand-fusion", "int8", threads=1)
    every, tracked = [], []
    for r in range(repeats + 1):
        runtime.tracker.reset()
        for k, img in enumerate(frames):
            t0 = clocks()
            runtime.predict(img)
            dt = since(t0)
            if r > 0 and k > 0:
                every.append(dt)
                if runtime.last_hand is not None and runtime.last_hand.tracked:
                    tracked.append(dt)
    what = "edge-run frame (FrameRecogniser, hand-fusion int8, fp32 landmarks, fusion)"
    res[f"{what}: tracked frames"] = tracked
    res[f"{what}: every frame but each pass's first (palm detections included)"] = every
    n = len(views) * repeats
    k = iter(range(10**9))

    def nth() -> HandView:
        return views[next(k) % len(views)]

    res["crop_hand (64x64)"] = timed(lambda: crop_hand(nth().frame_rgb, nth().hand.roi), n)
    crops = [v.crop for v in views]
    c = iter(range(10**9))
    for variant in ("int8", "fp32"):
        cnn = CnnRecogniser(models / "hand-crops", variant, threads=1, force=True)
        res[f"CNN {variant} per crop"] = timed(
            lambda cnn=cnn: cnn.predict_crops(crops[next(c) % len(crops)]), n)
    contour = ContourRecogniser(models / "hand-contour")
    res["contour matcher per crop"] = timed(
        lambda: contour.matcher.predict(crops[next(c) % len(crops)]), n)
    return {k: percentiles(v) for k, v in res.items()}, lm


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.crops_bench",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--photos", required=True, type=Path, help="folder laid out as hand-photos")
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    cores = sorted(os.sched_getaffinity(0))
    load0 = os.getloadavg()[0]
    r, _ = bench(args.photos, args.models, args.frames, args.repeats)
    lines = ["# Image recognisers: latency per crop and per camera frame", "",
             f"`taskset -c {','.join(map(str, cores))} python -m export.crops_bench --photos "
             f"{args.photos} --out {args.out}` on {platform.machine()} "
             f"({platform.processor() or 'cpu'}), {len(cores)} pinned core(s), "
             f"{args.frames} consecutive 640x480 frames x {args.repeats}, one onnxruntime "
             f"thread, spinning off. Milliseconds. Load average {load0:.1f} at the start, "
             f"{os.getloadavg()[0]:.1f} at the end: other processes share these cores, so wall "
             "tails are the machine's; CPU is the calling thread's CPU time.", "",
             "| stage | p50 | p90 | p99 | CPU p50 | CPU p99 | n |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for k, v in r.items():
        lines.append(f"| {k} | {v['p50']:.2f} | {v['p90']:.2f} | {v['p99']:.2f} | "
                     f"{v['cpu_p50']:.2f} | {v['cpu_p99']:.2f} | {v['n']} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
