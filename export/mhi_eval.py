"""Evaluation of an MHI model on rendered clips (``edge-eval --pipeline mhi``), and its timing.

    python -m export.mhi_eval --model models/mhi --dataset DIR [--json]
    taskset -c 0,1 python -m export.mhi_eval --model models/mhi --bench 600

Every clip runs through the runtime's ``MhiRecogniser`` from a fresh state, frame by frame.
A clip of gesture g is *scored* when it gives exactly one command and it is g; a "none" clip
when it gives none. The JSON has the EMG evaluation's shape (per variant: ``per_person`` —
here per performing arm —, ``mean``, ``min``, ``windows`` — here clips —, ``confusion``,
``fit``; int8's ``agreement_with_fp32``) plus ``scored`` (the fraction of all clips scored)
and ``clips``, the per-clip outcomes.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import GestureEdgeError
from edge.mhi import NONE_LABEL, MhiRecogniser, gray_for_mhi
from export.metrics import scores
from export.render_gestures import read_clip, read_labels, render_clip

VARIANTS = ("fp32", "int8")


def run_clip(rec: MhiRecogniser, frames: Sequence[np.ndarray], lost: Sequence[int] = (),
             numbered: bool = True) -> list[str]:
    """The labels a clip fires, from a fresh recogniser state. Frames numbered in ``lost``
    never reach the recogniser (a camera that lost them); with ``numbered`` it is told each
    frame's number, as the runtime's pipeline tells it, else it is not."""
    rec.reset()
    fired = []
    gone = set(lost)
    for k, frame in enumerate(frames):
        if k in gone:
            continue
        r = rec.push(frame, k, index=k if numbered else None)
        if r is not None and r.label is not None:
            fired.append(r.label)
    return fired


def lost_frames(clip: str, frames: int, drop: float, seed: int = 0) -> list[int]:
    """The frames of ``clip`` a camera losing ``drop`` of them at random loses: decided by
    (seed, clip, frame number) alone, so every variant and every run loses the same ones."""
    return [k for k in range(frames) if random.Random(f"{seed}:{clip}:{k}").random() < drop]


def evaluate_mhi(model: str | Path, dataset: Path, variants: Sequence[str] = VARIANTS,
                 threads: int = 2, log: Any = print, drop: float = 0.0,
                 numbered: bool = True) -> dict[str, Any]:
    """Per-clip outcomes and scores of each variant on a rendered dataset (see module doc).
    ``drop``: the fraction of frames lost at random (``lost_frames``); ``numbered``: whether
    the recogniser is told the frame numbers (``run_clip``).

    Blocks for about a millisecond per frame and variant on this machine (reading PNGs
    included)."""
    infos = read_labels(dataset)
    recs = {v: MhiRecogniser.from_manifest(model, v, threads=threads, force=True, color="bgr")
            for v in variants}
    classes = recs[variants[0]].classes
    fired: dict[str, list[list[str]]] = {v: [] for v in variants}
    for info in infos:
        frames = read_clip(dataset, info)
        lost = lost_frames(info.clip, len(frames), drop) if drop else []
        for v in variants:
            fired[v].append(run_clip(recs[v], frames, lost, numbered))
    truth = np.array([classes.index(i.label) for i in infos])
    arms = [i.arm for i in infos]
    out: dict[str, Any] = {}
    outcome: dict[str, list[bool]] = {}
    for v in variants:
        ok = [(f == [i.label]) if i.label != NONE_LABEL else (f == [])
              for f, i in zip(fired[v], infos, strict=True)]
        outcome[v] = ok
        # The confusion matrix's "predicted" is the one command (none when silent); a clip
        # with several commands is counted at its first, and is never scored.
        pred = np.array([classes.index(f[0]) if f else classes.index(NONE_LABEL)
                         for f in fired[v]])
        s = scores(truth, pred, arms, len(classes))
        s["per_person"] = {a: float(np.mean([o for o, b in zip(ok, arms, strict=True) if b == a]))
                           for a in sorted(set(arms))}
        vals = list(s["per_person"].values())
        s.update(mean=float(np.mean(vals)), min=float(np.min(vals)), fit=recs[v].manifest.models[
            v].fit, scored=float(np.mean(ok)), clips=len(infos),
            multiple_commands=int(sum(len(f) > 1 for f in fired[v])),
            # clips that moved the robot other than asked: any command not the clip's own
            wrong_command_clips=int(sum(any(c != i.label for c in f)
                                        for f, i in zip(fired[v], infos, strict=True))))
        out[v] = s
        log(f"  {v}: {sum(ok)}/{len(ok)} clips scored ({100 * np.mean(ok):.1f} %)")
    if "fp32" in fired and "int8" in fired:
        out["int8"]["agreement_with_fp32"] = round(float(np.mean(
            [a == b for a, b in zip(fired["fp32"], fired["int8"], strict=True)])), 4)
    out["clips"] = [{"clip": i.clip, "label": i.label, "arm": i.arm, "frames": i.frames,
                     "fired": {v: fired[v][n] for v in variants},
                     "scored": {v: outcome[v][n] for v in variants}}
                    for n, i in enumerate(infos)]
    out["classes"] = list(classes)
    out["pipeline"] = "mhi"
    out["lost_frames"] = {"fraction": drop, "numbered": numbered}
    return out


def bench(model: str | Path, frames: int = 600, variant: str = "int8", threads: int = 1,
          size: tuple[int, int] = (640, 480)) -> dict[str, Any]:
    """Per-frame cost of what the recognition thread does with a 640x480 RGB camera frame:
    grey + INTER_AREA to the MHI size + MHI update, and one CNN run on every frame (the
    worst case: the runtime runs it only when a gesture ends). Frames are rendered clips
    resized to ``size`` as the camera reader does. Returns p50/p99/max in ms per part."""
    rec = MhiRecogniser.from_manifest(model, variant, threads=threads, force=True)
    clip: list[np.ndarray] = []
    n = 0
    while len(clip) < 120:
        images, _ = render_clip(99, n, ("up", "open", "none", "left")[n % 4])
        clip += [cv2.cvtColor(cv2.resize(i, size, interpolation=cv2.INTER_LINEAR),
                              cv2.COLOR_BGR2RGB) for i in images]
        n += 1
    mhi_ms, cnn_ms, cpu_ms = [], [], []
    for k in range(frames + 30):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        mhi = rec.history.update(gray_for_mhi(clip[k % len(clip)], rec.settings.size, "rgb"))
        t1 = time.perf_counter_ns()
        rec.classify(mhi)
        t2 = time.perf_counter_ns()
        c1 = time.thread_time_ns()
        if k >= 30:  # warm-up: onnxruntime's first runs allocate
            mhi_ms.append((t1 - t0) / 1e6)
            cnn_ms.append((t2 - t1) / 1e6)
            # CPU time of this thread: what the work costs when no other process preempts it
            # (the wall times above include waiting for a core on a shared machine).
            cpu_ms.append((c1 - c0) / 1e6)
    total = np.add(mhi_ms, cnn_ms)

    def pct(a: Sequence[float] | np.ndarray) -> dict[str, float]:
        return {"p50": round(float(np.percentile(a, 50)), 3),
                "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(np.max(a)), 3)}

    import os
    return {"variant": variant, "frames": frames, "frame_size": list(size),
            "mhi_size": list(rec.settings.size), "threads": threads,
            "affinity": sorted(os.sched_getaffinity(0)), "mhi_update_ms": pct(mhi_ms),
            "cnn_ms": pct(cnn_ms), "mhi_plus_cnn_ms": pct(total),
            "mhi_plus_cnn_thread_cpu_ms": pct(cpu_ms),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def _report_timing(folder: Path, timing: dict[str, Any], argv: Sequence[str] | None) -> None:
    from export.mhi_report import write_report
    from export.mhi_train import EVALUATION

    manifest = json.loads((folder / "manifest.json").read_text())
    result = json.loads((folder / EVALUATION).read_text())
    command = " ".join(["python -m export.mhi_eval", *(sys.argv[1:] if argv is None else argv)])
    write_report(folder, manifest, result, {"command": command, "results": timing})


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-eval --pipeline mhi",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="MHI model folder (models/mhi)")
    ap.add_argument("--dataset", type=Path, help="folder written by edge-render-gestures")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bench", type=int, metavar="FRAMES",
                    help="instead: time MHI + CNN per 640x480 frame over FRAMES frames")
    ap.add_argument("--drop", type=float, default=0.0, metavar="FRACTION",
                    help="lose this fraction of frames at random (seeded by clip and frame), as"
                         " a camera a slow reader falls behind does; the recogniser is told "
                         "the frame numbers, as in the runtime")
    ap.add_argument("--drop-unnumbered", action="store_true",
                    help="with --drop: do not tell the recogniser the frame numbers (to see"
                         " what counting lost frames is worth)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--write-report", action="store_true",
                    help="with --bench: add the timing to the model folder's report.md")
    args = ap.parse_args(argv)
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    try:
        if args.bench:
            result = {v: bench(args.model, args.bench, v) for v in args.variants.split(",")}
            if args.write_report:
                _report_timing(Path(args.model), result, argv)
        elif args.dataset is None:
            ap.error("--dataset is required (or --bench)")
        else:
            if not 0.0 <= args.drop < 1.0:
                ap.error(f"--drop {args.drop}: allowed 0 <= FRACTION < 1")
            result = evaluate_mhi(args.model, args.dataset, args.variants.split(","),
                                  args.threads, log, drop=args.drop,
                                  numbered=not args.drop_unnumbered)
            result.update(dataset=str(args.dataset), model=str(args.model),
                          protocol="held-out renders")
    except GestureEdgeError as exc:
        print(f"edge-eval: {exc}", file=sys.stderr)
        return 2
    if args.json or args.bench:
        print(json.dumps(result, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
