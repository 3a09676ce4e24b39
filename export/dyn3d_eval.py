"""Re-score a dyn3d model folder on rendered clips, and measure the int8 alternatives.

    python -m export.dyn3d_eval --model models/dyn3d --dataset DIR [--json]
    python -m export.dyn3d_eval --model models/dyn3d --dataset DIR --int8-alternatives \
        [--bench-runs 200] [--write-report]

``--streams`` plays every held-out clip through the runtime's recogniser (``edge.dyn3d``: the
ring, a classification every ``stride`` frames, one label per gesture) as a stream: the clip's
first frame held for 20 frames (the hand still where the gesture starts), the clip, its last
frame held for 20 frames. A gesture clip scores when it fires exactly its label once, a "still"
clip when it fires nothing.

``--int8-alternatives`` builds, beside the shipped int8 (static QDQ of the convs, pools and
dense layer; LSTM fp32), the LSTM through ``quantize_dynamic`` (onnxruntime's
DynamicQuantizeLSTM: int8 weights, the only int8 LSTM it has) alone and on top of the shipped
int8, and gives each one's held-out clip accuracy, agreement with fp32, file size and batch-1
time per clip on one thread. Nothing is shipped from it: it says which int8 helps here.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.dyn3d import STILL_LABEL, Dyn3dRecogniser
from export.dyn3d_train import EVALUATION, FILES, bench, evaluate, run_onnx, session
from export.jobs import exit_status
from export.render_dynamic import read_set


def _dynamic_lstm(src: Path, dst: Path) -> Path:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    # The exporter builds the LSTM's W and R from slices of the torch weights; pre-processing
    # folds them into initializers, which quantize_dynamic needs to quantise them at all.
    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=False)
    quantize_dynamic(str(pre), str(dst), op_types_to_quantize=["LSTM"],
                     weight_type=QuantType.QInt8)
    pre.unlink()
    return dst


def int8_alternatives(folder: Path, x: np.ndarray, y: np.ndarray, runs: int,
                      log: Any = print) -> list[dict[str, Any]]:
    """One row per variant: fp32, the shipped int8, dynamic-int8 LSTM alone, both."""
    fp32, int8 = folder / FILES["fp32"], folder / FILES["int8"]
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        variants = {
            "fp32": fp32,
            "int8 convs + dense, LSTM fp32 (shipped)": int8,
            "fp32 convs + dense, int8 LSTM (dynamic)": _dynamic_lstm(fp32, Path(tmp) / "a.onnx"),
            "int8 convs + dense + int8 LSTM (dynamic)": _dynamic_lstm(int8, Path(tmp) / "b.onnx"),
        }
        ref = run_onnx(session(fp32, threads=2), x).argmax(1)
        for name, path in variants.items():
            pred = run_onnx(session(path, threads=2), x).argmax(1)
            t = bench(path, x[0], runs)
            rows.append({"variant": name, "accuracy": round(float((pred == y).mean()), 4),
                         "agreement_with_fp32": round(float((pred == ref).mean()), 4),
                         "size_bytes": path.stat().st_size, "timing": t})
            log(f"  {name}: {rows[-1]['accuracy'] * 100:.1f} %, p50 {t['p50_ms']} ms, "
                f"p99 {t['p99_ms']} ms")
    return rows


#: Frames the hand is held still before and after each clip in ``stream_outcomes``: a whole
#: ring, so the recogniser sees the still hand alone before the gesture and after it.
HOLD_FRAMES = 20


def stream_outcomes(rec: Dyn3dRecogniser, x: np.ndarray, y: np.ndarray,
                    log: Any = print) -> dict[str, Any]:
    """Each clip as a hold-gesture-hold stream through ``rec`` (module doc)."""
    classes, variant = rec.classes, rec.variant
    fired_all, ok = [], []
    for clip, label in zip(x, y, strict=True):
        frames = [clip[0]] * HOLD_FRAMES + list(clip) + [clip[-1]] * HOLD_FRAMES
        rec.reset()
        fired = [r.label for r in (rec.push(f) for f in frames) if r is not None and r.label]
        want = [] if classes[label] == STILL_LABEL else [classes[label]]
        fired_all.append(fired)
        ok.append(fired == want)
    out = {"variant": variant, "clips": int(len(y)), "scored": round(float(np.mean(ok)), 4),
           "per_class": {c: round(float(np.mean([o for o, t in zip(ok, y, strict=True)
                                                   if t == i])), 4)
                         for i, c in enumerate(classes) if (y == i).any()},
           "multiple_labels": int(sum(len(f) > 1 for f in fired_all)),
           "silent_gestures": int(sum(not f for f, t in zip(fired_all, y, strict=True)
                                      if classes[t] != STILL_LABEL)),
           "wrong_label_clips": int(sum(any(lab != classes[t] for lab in f)
                                        for f, t in zip(fired_all, y, strict=True))),
           "stride": rec.settings.stride, "threshold": rec.settings.threshold,
           "hold_frames": HOLD_FRAMES}
    log(f"  streams {variant}: {out['scored'] * 100:.1f} % of {len(y)} clips scored, "
        f"{out['wrong_label_clips']} with a wrong label, {out['multiple_labels']} with more "
        "than one")
    return out


def _save(folder: Path, key: str, value: Any, argv: Sequence[str] | None) -> dict[str, Any]:
    """Add ``value`` (and this command) to the folder's evaluation.json; the whole of it."""
    saved = json.loads((folder / EVALUATION).read_text())
    saved[key] = value
    saved[f"{key}_command"] = " ".join(["python -m export.dyn3d_eval",
                                        *(sys.argv[1:] if argv is None else argv)])
    (folder / EVALUATION).write_text(json.dumps(saved, indent=1, sort_keys=True) + "\n")
    return saved


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.dyn3d_eval",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="dyn3d model folder")
    ap.add_argument("--dataset", type=Path, required=True,
                    help="clips written by python -m export.render_dynamic")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--int8-alternatives", action="store_true",
                    help="also measure the int8 LSTM variants (see the module doc)")
    ap.add_argument("--streams", action="store_true",
                    help="also play each clip as a hold-gesture-hold stream through the "
                         "runtime's recogniser, fp32 and int8 (see the module doc)")
    ap.add_argument("--bench-runs", type=int, default=200)
    ap.add_argument("--write-report", action="store_true",
                    help="add --int8-alternatives / --streams to the folder's evaluation.json "
                         "and report.md")
    args = ap.parse_args(argv)
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print

    def job() -> None:
        x, y, _ = read_set(args.dataset)
        result = evaluate(args.model, x, y, log=log)
        extra: dict[str, Any] = {}
        if args.int8_alternatives:
            extra["int8_alternatives"] = int8_alternatives(args.model, x, y, args.bench_runs,
                                                           log)
        if args.streams:
            extra["streams"] = {v: stream_outcomes(Dyn3dRecogniser.from_manifest(
                args.model, v, threads=1, force=True), x, y, log) for v in FILES}
        result.update(extra)
        if args.write_report and extra:
            from export.dyn3d_report import write_report

            saved: dict[str, Any] = {}
            for key, value in extra.items():
                saved = _save(args.model, key, value, argv)
            manifest = json.loads((args.model / "manifest.json").read_text())
            write_report(args.model, manifest, saved)
        if args.json:
            print(json.dumps(result, indent=2, sort_keys=True))

    return exit_status("python -m export.dyn3d_eval", job)


if __name__ == "__main__":
    raise SystemExit(main())
