"""int8 of the hand-landmark network, gated on landmark error and on the finger classifier.

    python -m export.hands_int8 --photos ../shared/data/hand-photos [--out models/hands]

Static QDQ quantisation, per-channel int8 weights (per-tensor breaks this network: tens of
pixels of error), uint8 activations, calibrated on the 224x224 regions our pipeline cuts from
the *training* photos of the finger-count split, and on as many regions without a hand (the
same regions moved sideways by 1.2 of their width, and a black frame): calibrated on hands
only, the presence logit never goes below zero in int8, so presence floors at 0.5 and tracking
is never lost. The gate runs on the *validation* photos: the int8 landmarks against fp32's, in
pixels of the 640x480 frame; the shipped finger-count classifier's accuracy on both; and
presence on the hand and off it (the share of no-hand regions int8 calls a hand, where fp32
does not). ``hand_landmark_full_int8.onnx`` and ``int8_gate.json`` are written; the int8
network passes when its mean error is at most ``MAX_MEAN_PX``, the classifier loses at most
``MAX_LOSS_POINTS`` and presence flips on at most ``MAX_PRESENCE_FLIPS`` of the regions; which
one to run is then the faster one on the device (``export.hands_bench`` measures both).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from edge.hand_models import LandmarkClassifier
from edge.hands import (
    PRESENCE_THRESHOLD,
    HandTracker,
    LandmarkNet,
    RotatedRect,
    warp_to_tensor,
)
from edge.inference import sha256_file
from export.hands_data import Photo, load_photos
from export.hands_eval import in_box, photo_split

#: Landmarks may move this much on average (pixels at 640x480) before int8 is unfit: a
#: fingertip is about 15 px wide at arm's length, and the features are ratios of distances.
MAX_MEAN_PX = 2.0
#: The downstream classifier may lose this many accuracy points, as the EMG int8 gate.
MAX_LOSS_POINTS = 1.0
#: A hand seen where there is none keeps tracking a phantom (and a robot commanded by it):
#: int8 may disagree with fp32 about presence on at most this share of regions.
MAX_PRESENCE_FLIPS = 0.01
#: Regions moved sideways by this many widths hold no hand (used as negatives).
OFF_HAND_SHIFT = 1.2
CALIBRATION_REGIONS = 200


def _regions(root: Path, photos: Sequence[Photo]) -> list[tuple[np.ndarray, RotatedRect, int]]:
    """(frame, ROI, finger count) of the hand found in each photo's box; photos without one
    are left out (both variants see the same regions, so the gate compares like with like)."""
    tracker = HandTracker(static=True)
    out = []
    for ph in photos:
        img = cv2.cvtColor(cv2.imread(str(root / "images" / ph.filename)), cv2.COLOR_BGR2RGB)
        for hand in tracker.process(img):
            if in_box(hand, ph.box):
                out.append((img, hand.roi, ph.fingers))
                break
    return out


def off_hand(img: np.ndarray, roi: RotatedRect) -> list[tuple[np.ndarray, RotatedRect]]:
    """Regions without a hand beside one with: moved sideways both ways, and a black frame."""
    w = img.shape[1]
    return [(img, replace(roi, cx=min(max(roi.cx + d * roi.width, 0.0), float(w))))
            for d in (-OFF_HAND_SHIFT, OFF_HAND_SHIFT)] + [(np.zeros_like(img), roi)]


class _Reader:
    def __init__(self, tensors: list[np.ndarray], name: str) -> None:
        self._it: Iterator[np.ndarray] = iter(tensors)
        self._name = name

    def get_next(self) -> dict[str, np.ndarray] | None:
        nxt = next(self._it, None)
        return None if nxt is None else {self._name: nxt}

    def rewind(self) -> None:  # some onnxruntime versions call it
        pass


def quantise(fp32: Path, int8: Path, tensors: list[np.ndarray], input_name: str) -> None:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(_Reader, CalibrationDataReader):
        pass

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=False)
        quantize_static(str(pre), str(int8), Reader(tensors, input_name),
                        quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)


def median_ms(net: LandmarkNet, tensor: np.ndarray, n: int = 200) -> float:
    for _ in range(20):
        net.session.run(None, {net.input_name: tensor})
    t = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        net.session.run(None, {net.input_name: tensor})
        t.append(time.perf_counter_ns() - t0)
    return float(np.median(t) / 1e6)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.hands_int8",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--photos", required=True, type=Path)
    ap.add_argument("--out", type=Path, default=Path("models/hands"))
    ap.add_argument("--fingers", type=Path, default=Path("models/hand-fingers"))
    args = ap.parse_args(argv)
    photos = load_photos(args.photos)
    seed = int(json.loads((args.fingers / "manifest.json").read_text())["training"]["seed"])
    tr, va, _ = photo_split(photos, seed)
    rng = np.random.default_rng(seed)
    cal_idx = np.sort(rng.choice(tr, size=min(CALIBRATION_REGIONS, len(tr)), replace=False))
    cal = _regions(args.photos, [photos[i] for i in cal_idx])
    fp32_path = args.out / "hand_landmark_full.onnx"
    int8_path = args.out / "hand_landmark_full_int8.onnx"
    fp32 = LandmarkNet(fp32_path)
    tensors = [warp_to_tensor(im, r, 224, cv2.BORDER_REPLICATE)[0]
               for img, roi, _ in cal for im, r in [(img, roi)] + off_hand(img, roi)]
    print(f"calibrating on {len(tensors)} regions of training photos", flush=True)
    quantise(fp32_path, int8_path, tensors, fp32.input_name)
    int8 = LandmarkNet(int8_path)
    val = _regions(args.photos, [photos[i] for i in va])
    clf = LandmarkClassifier.from_manifest(args.fingers)
    truth = np.array([clf.classes.index(str(f)) for _, _, f in val])
    errs: list[float] = []
    flips: list[bool] = []
    preds: dict[str, list[int]] = {"fp32": [], "int8": []}
    for img, roi, _ in val:
        a, _, _ = fp32.run(img, roi)
        b, _, _ = int8.run(img, roi)
        errs.append(float(np.linalg.norm(a[:, :2] - b[:, :2], axis=1).mean()))
        for im, r in [(img, roi)] + off_hand(img, roi):
            pa, pb = fp32.run(im, r)[1], int8.run(im, r)[1]
            flips.append((pa >= PRESENCE_THRESHOLD) != (pb >= PRESENCE_THRESHOLD))
        preds["fp32"].append(int(clf.predict(a).argmax()))
        preds["int8"].append(int(clf.predict(b).argmax()))
    acc = {k: float((np.array(v) == truth).mean()) for k, v in preds.items()}
    tensor = warp_to_tensor(val[0][0], val[0][1], 224, cv2.BORDER_REPLICATE)[0]
    t32, t8 = median_ms(fp32, tensor), median_ms(int8, tensor)
    loss = (acc["fp32"] - acc["int8"]) * 100
    gate = {"int8_file": int8_path.name, "sha256": sha256_file(int8_path),
            "calibration_regions": len(tensors), "validation_regions": len(val),
            "mean_px": round(float(np.mean(errs)), 3),
            "p95_px": round(float(np.percentile(errs, 95)), 3),
            "max_mean_px": MAX_MEAN_PX, "fingers_accuracy_fp32": round(acc["fp32"], 4),
            "fingers_accuracy_int8": round(acc["int8"], 4),
            "loss_points": round(loss, 2), "max_loss_points": MAX_LOSS_POINTS,
            "presence_flips": round(float(np.mean(flips)), 4),
            "presence_regions": len(flips), "max_presence_flips": MAX_PRESENCE_FLIPS,
            "fit": bool(np.mean(errs) <= MAX_MEAN_PX and loss <= MAX_LOSS_POINTS
                        and np.mean(flips) <= MAX_PRESENCE_FLIPS),
            "median_ms_one_thread_here": {"fp32": round(t32, 2), "int8": round(t8, 2)},
            "command": "python -m export.hands_int8 --photos " + str(args.photos)}
    (args.out / "int8_gate.json").write_text(json.dumps(gate, indent=2, sort_keys=True) + "\n")
    print(json.dumps(gate, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
