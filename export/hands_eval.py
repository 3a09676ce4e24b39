"""Evaluation of the hand models: ``edge-eval --pipeline landmarks|photos``.

``landmarks``: a class-first CSV laid out as ``keypoint.csv`` (or ``point_history.csv`` for a
trajectory model) through the shipped classifier. ``photos``: a folder laid out as
``hand-photos`` (``images/`` + ``labels.csv``); every one-hand photo goes through the whole
chain (palm detection, landmarks, classifier) as a camera frame would; a photo where no hand is
found inside its labelled box counts as wrong, and the detection rate is reported.

Both print the EMG evaluation's JSON shape: per variant (here ``fp32``, the only one) ``mean``
(accuracy), ``confusion`` (rows true, columns predicted), ``windows`` (rows scored), plus
``per_class`` {precision, recall, f1, support} and, for photos, ``detection_rate``. When the
dataset is the model's own training file (same sha256), only the rows of its test split are
scored, unless ``--include-training-rows`` is given (that figure would not be honest).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError, GestureEdgeError
from edge.hand_models import FEATURE_SIZES, LandmarkClassifier, tracker_from_manifest
from edge.hands import HandResult, HandTracker, keypoint_features
from edge.inference import sha256_file
from export.hands_data import (
    Photo,
    load_feature_csv,
    load_photos,
    photo_group,
    row_groups,
    stratified_split,
)
from export.metrics import confusion_matrix

Log = Callable[[str], None]


def classification_scores(y: np.ndarray, pred: np.ndarray, classes: Sequence[str]
                          ) -> dict[str, Any]:
    """Accuracy, per-class precision / recall / F1 / support, confusion matrix.

    ``pred`` may hold -1 (no hand found): wrong for its row, predicted as no class.
    """
    n = len(classes)
    found = pred >= 0
    cm = confusion_matrix(y[found], pred[found], n)
    per_class: dict[str, dict[str, float]] = {}
    for i, c in enumerate(classes):
        tp = int(((pred == i) & (y == i)).sum())
        n_pred = int((pred == i).sum())
        support = int((y == i).sum())
        p = tp / n_pred if n_pred else 0.0
        r = tp / support if support else 0.0
        per_class[c] = {"precision": round(p, 4), "recall": round(r, 4),
                        "f1": round(2 * p * r / (p + r), 4) if p + r else 0.0,
                        "support": support}
    acc = float((pred == y).mean()) if len(y) else float("nan")
    return {"mean": round(acc, 4), "per_class": per_class, "confusion": cm.tolist(),
            "windows": int(len(y)), "missed": int((~found).sum())}


def in_box(hand: HandResult, box: Sequence[int]) -> bool:
    """Whether the hand's landmark bounds are centred inside a labelled box (pixels)."""
    x0, y0, x1, y1 = hand.bbox()
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return box[0] <= cx <= box[2] and box[1] <= cy <= box[3]


def photo_landmarks(tracker: HandTracker, root: Path, photos: Sequence[Photo],
                    log: Log = print) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks ``(n, 21, 3)`` of the hand found in each photo's labelled box, and whether one
    was found ``(n,)`` (rows of missed photos are zeros). Blocks ~25 ms per photo on a core."""
    out = np.zeros((len(photos), 21, 3), np.float64)
    found = np.zeros(len(photos), bool)
    for i, ph in enumerate(photos):
        bgr = cv2.imread(str(root / "images" / ph.filename))
        if bgr is None:
            raise ConfigError(f"{root / 'images' / ph.filename} is not a readable image")
        for hand in tracker.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)):
            if in_box(hand, ph.box):
                out[i], found[i] = hand.landmarks, True
                break
        if (i + 1) % 200 == 0:
            log(f"  landmarks of {i + 1}/{len(photos)} photos ({found[:i + 1].mean() * 100:.1f} "
                "% found)")
    return out, found


def photo_split(photos: Sequence[Photo], seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    y = np.array([p.fingers for p in photos])
    groups = np.array([photo_group(p.filename) for p in photos])
    return stratified_split(y, groups, seed)


def _honest_rows(manifest: dict[str, Any], data_sha: str, n: int, split: Callable[[], Any],
                 include_training: bool, log: Log) -> np.ndarray:
    training = manifest.get("training", {})
    if training.get("data_sha256") == data_sha and not include_training:
        test = split()[2]
        log(f"dataset is the model's training data: scoring its {len(test)} test rows only "
            "(--include-training-rows to score all)")
        return np.asarray(test)
    return np.arange(n)


def evaluate_landmarks(model: str | Path, dataset: Path, include_training: bool = False,
                       log: Log = print) -> dict[str, Any]:
    clf = LandmarkClassifier.from_manifest(model)
    x, y = load_feature_csv(dataset, FEATURE_SIZES[clf.manifest.features], len(clf.classes))
    seed = int(clf.manifest.raw.get("training", {}).get("seed", 0))
    rows = _honest_rows(clf.manifest.raw, sha256_file(dataset), len(y),
                        lambda: stratified_split(y, row_groups(len(y)), seed),
                        include_training, log)
    pred = clf.predict_features(x[rows]).argmax(1)
    return {"fp32": classification_scores(y[rows], pred, clf.classes)}


def evaluate_photos(model: str | Path, dataset: Path, include_training: bool = False,
                    log: Log = print, threads: int = 1, landmark_variant: str = "fp32"
                    ) -> dict[str, Any]:
    from export.crops_eval import IMAGE_KINDS, model_kind

    if model_kind(model) in IMAGE_KINDS:  # CNN, contour matcher, fusion: export.crops_eval
        from export.crops_eval import evaluate_photos as evaluate_image_photos

        return evaluate_image_photos(model, dataset, include_training, log, threads,
                                     landmark_variant)
    clf = LandmarkClassifier.from_manifest(model)
    if clf.kind != "landmarks":
        raise ConfigError(f"{model} is a {clf.kind} model; --pipeline photos needs a hand-shape "
                          "(landmarks) model such as models/hand-fingers")
    photos = load_photos(dataset)
    labels = [p.fingers for p in photos]
    if set(map(str, labels)) - set(clf.classes):
        raise ConfigError(f"{dataset} has finger counts {sorted(set(labels))} but {model} "
                          f"classifies {list(clf.classes)}")
    y = np.array([clf.classes.index(str(v)) for v in labels])
    seed = int(clf.manifest.raw.get("training", {}).get("seed", 0))
    rows = _honest_rows(clf.manifest.raw, sha256_file(dataset / "labels.csv"), len(y),
                        lambda: photo_split(photos, seed), include_training, log)
    tracker = tracker_from_manifest(model, landmark_variant, static=True, threads=threads)
    sel = [photos[i] for i in rows]
    lms, found = photo_landmarks(tracker, dataset, sel, log)
    pred = np.full(len(sel), -1)
    if found.any():
        feats = np.stack([keypoint_features(lm) for lm in lms[found]])
        pred[found] = clf.predict_features(feats).argmax(1)
    out = classification_scores(y[rows], pred, clf.classes)
    out["detection_rate"] = round(float(found.mean()), 4)
    return {"fp32": out}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-eval --pipeline landmarks|photos",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--pipeline", required=True, choices=["landmarks", "photos"])
    ap.add_argument("--model", required=True, help="hand model folder (e.g. models/hand-shape)")
    ap.add_argument("--dataset", required=True, type=Path,
                    help="landmarks: a CSV laid out as keypoint.csv / point_history.csv; "
                         "photos: a folder of images/ + labels.csv")
    ap.add_argument("--include-training-rows", action="store_true",
                    help="also score rows the model was trained on (not an honest figure)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--landmark-variant", choices=["fp32", "int8"], default="fp32",
                    help="photos: the landmark network to run (int8: the gated int8 one)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    log: Log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    try:
        if args.pipeline == "landmarks":
            result = evaluate_landmarks(args.model, args.dataset, args.include_training_rows, log)
        else:
            result = evaluate_photos(args.model, args.dataset, args.include_training_rows, log,
                                     args.threads, args.landmark_variant)
    except GestureEdgeError as exc:
        print(f"edge-eval: {exc}", file=sys.stderr)
        return 2
    result.update(pipeline=args.pipeline, dataset=str(args.dataset), model=str(args.model))
    if args.pipeline == "photos":
        result["landmark_variant"] = args.landmark_variant
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        r = next(v for v in result.values() if isinstance(v, dict) and "mean" in v)
        print(f"accuracy {r['mean'] * 100:.1f} % of {r['windows']} rows"
              + (f", hand found in {r['detection_rate'] * 100:.1f} %"
                 if "detection_rate" in r else ""))
        for c, s in r["per_class"].items():
            print(f"  {c:<18} P {s['precision']:.3f}  R {s['recall']:.3f}  F1 {s['f1']:.3f}  "
                  f"n {s['support']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
