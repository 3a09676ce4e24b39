"""``edge-export --pipeline hands``: train and export the hand-shape and trajectory classifiers.

Three models, each a scikit-learn pipeline (standardisation + SVM) converted with skl2onnx
(``zipmap=False``, output ``probs``), with a version-2 manifest (``edge.hand_models``) and a
``report.md`` beside it:

- ``models/hand-shape``: open palm / closed fist / pointing from ``keypoint.csv`` rows;
- ``models/hand-fingers``: finger counts 0-5 from landmarks that this project's own ONNX
  pipeline (``edge.hands``) extracts from the ``hand-photos`` folder;
- ``models/hand-trajectory``: stop / clockwise / counter-clockwise / move from
  ``point_history.csv``.

Each dataset is split 60/20/20 stratified (photos: by blocks of consecutive frames, see
``export.hands_data``). The kernel and C are chosen by 5-fold cross-validation inside the
training part only; the validation part scores the model fitted on the training part; the
shipped model is refitted on training + validation with the chosen settings and scored once on
the test part. Hand shapes are trained with mirrored copies too (x -> -x): a camera may or may
not mirror, and a left hand is a mirrored right hand. Deterministic: fixed seeds, no timing in
the manifest.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.hand_models import KINDS, SCHEMA_VERSION, parse_hand_manifest
from edge.hands import (
    ANCHOR_MAX_SCALE,
    ANCHOR_MIN_SCALE,
    ANCHOR_STRIDES,
    LANDMARK_INPUT_SIZE,
    MODELS_DIR,
    NMS_IOU_THRESHOLD,
    PALM_INPUT_SIZE,
    PALM_ROI_SCALE,
    PALM_ROI_SHIFT_Y,
    PALM_SCORE_THRESHOLD,
    PRESENCE_THRESHOLD,
    TRACK_ROI_SCALE,
    TRACK_ROI_SHIFT_Y,
    HandTracker,
    keypoint_features,
)
from edge.inference import sha256_file
from edge.manifest import MANIFEST_NAME
from export.hands_data import (
    FINGER_CLASSES,
    KEYPOINT_CLASSES,
    TRAJECTORY_CLASSES,
    load_feature_csv,
    load_photos,
    photo_group,
    row_groups,
    stratified_split,
)
from export.hands_eval import classification_scores, photo_landmarks, photo_split

Log = Callable[[str], None]
CV_FOLDS = 5
#: The candidates cross-validation chooses among (kernel, C); gamma is sklearn's "scale".
CANDIDATES: tuple[dict[str, Any], ...] = (
    {"kernel": "linear", "C": 1.0}, {"kernel": "linear", "C": 10.0},
    {"kernel": "rbf", "C": 1.0}, {"kernel": "rbf", "C": 10.0}, {"kernel": "rbf", "C": 100.0},
    {"kernel": "poly", "C": 1.0}, {"kernel": "poly", "C": 10.0},
)
LANDMARKS_SUBDIR = Path("hand-landmarks")
PHOTOS_SUBDIR = Path("hand-photos")


def make_svm(params: dict[str, Any], seed: int) -> Any:
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    # probability=True: Platt scaling, fitted by an internal CV seeded here (deterministic).
    # scikit-learn 1.9 deprecates it for CalibratedClassifierCV, which skl2onnx does not
    # convert for an SVC without ensembling; it still works until 1.11 (fit/convert_quietly).
    return make_pipeline(StandardScaler(), SVC(**params, probability=True, random_state=seed))


def quietly(fn: Callable[[], Any]) -> Any:
    """``fn()`` with scikit-learn's FutureWarning about SVC(probability=True) silenced."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning, module="sklearn")
        return fn()


def mirrored(x: np.ndarray) -> np.ndarray:
    """Keypoint rows of the mirrored hand: every x (even columns) negated."""
    m = x.copy()
    m[:, 0::2] *= -1
    return m


def choose(x: np.ndarray, y: np.ndarray, groups: np.ndarray | None, seed: int, mirror: bool,
           log: Log) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The candidate with the best mean cross-validated accuracy inside the training rows."""
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold
    from sklearn.svm import SVC

    if groups is None:
        folds = list(StratifiedKFold(CV_FOLDS, shuffle=True, random_state=seed).split(x, y))
    else:
        folds = list(StratifiedGroupKFold(CV_FOLDS, shuffle=True, random_state=seed)
                     .split(x, y, groups))
    table = []
    for params in CANDIDATES:
        accs = []
        for tr, va in folds:
            xt, yt = (np.concatenate([x[tr], mirrored(x[tr])]), np.concatenate([y[tr], y[tr]])) \
                if mirror else (x[tr], y[tr])
            # Selection by accuracy needs no probabilities: a plain SVC is 5x faster to fit.
            from sklearn.pipeline import make_pipeline
            from sklearn.preprocessing import StandardScaler
            m = make_pipeline(StandardScaler(), SVC(**params)).fit(xt, yt)
            accs.append(float((m.predict(x[va]) == y[va]).mean()))
        table.append({**params, "cv_accuracy": round(float(np.mean(accs)), 4),
                      "cv_std": round(float(np.std(accs)), 4)})
        log(f"  cv {params}: {np.mean(accs) * 100:.2f} % (+- {np.std(accs) * 100:.2f})")
    best = max(table, key=lambda r: r["cv_accuracy"])  # first of equals: the simpler candidate
    return {"kernel": best["kernel"], "C": best["C"]}, table


def to_onnx(model: Any, n_features: int, input_name: str, path: Path) -> None:
    """skl2onnx with zipmap off; the probability output renamed ``probs``."""
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    onx = convert_sklearn(model, initial_types=[(input_name, FloatTensorType([None, n_features]))],
                          options={id(model[-1]): {"zipmap": False}}, target_opset=17)
    old = onx.graph.output[1].name
    for node in onx.graph.node:
        node.output[:] = ["probs" if o == old else o for o in node.output]
    onx.graph.output[1].name = "probs"
    onx.producer_version = ""  # no library-version noise in the bytes beyond the manifest
    onx.graph.name = path.parent.name  # skl2onnx names the graph with a random uuid
    path.write_bytes(onx.SerializeToString())


def _entry(role: str, path: Path, folder: Path, input_name: str, shape: list[Any],
           outputs: list[str]) -> dict[str, Any]:
    import os

    return {"role": role, "file": os.path.relpath(path, folder), "sha256": sha256_file(path),
            "size_bytes": path.stat().st_size,
            "input": {"name": input_name, "shape": shape, "dtype": "float32"},
            "outputs": outputs}


def pipeline_constants() -> dict[str, Any]:
    return {"palm_input": PALM_INPUT_SIZE, "landmark_input": LANDMARK_INPUT_SIZE,
            "anchors": {"strides": list(ANCHOR_STRIDES), "min_scale": ANCHOR_MIN_SCALE,
                        "max_scale": ANCHOR_MAX_SCALE, "count": 2016},
            "palm_score_threshold": PALM_SCORE_THRESHOLD, "nms_iou": NMS_IOU_THRESHOLD,
            "palm_roi": {"scale": PALM_ROI_SCALE, "shift_y": PALM_ROI_SHIFT_Y},
            "tracking_roi": {"scale": TRACK_ROI_SCALE, "shift_y": TRACK_ROI_SHIFT_Y},
            "presence_threshold": PRESENCE_THRESHOLD, "input": "RGB uint8, any size"}


def library_versions() -> dict[str, str]:
    import onnxruntime
    import skl2onnx
    import sklearn

    return {"numpy": np.__version__, "scikit-learn": sklearn.__version__,
            "skl2onnx": skl2onnx.__version__, "onnxruntime": onnxruntime.__version__}


def train_target(name: str, kind: str, classes: Sequence[str], x: np.ndarray, y: np.ndarray,
                 groups: np.ndarray | None, split: tuple[np.ndarray, np.ndarray, np.ndarray],
                 out: Path, data_info: dict[str, Any], seed: int, mirror: bool, log: Log,
                 extra_eval: dict[str, Any] | None = None) -> dict[str, Any]:
    """Choose, fit, export one classifier; write its manifest; return the report's figures."""
    from edge.hand_models import LandmarkClassifier

    tr, va, te = split
    log(f"{name}: {len(y)} rows, split train {len(tr)} / validation {len(va)} / test {len(te)}")
    params, table = choose(x[tr], y[tr], None if groups is None else groups[tr], seed, mirror,
                           log)
    log(f"  chosen {params}")

    def fit(idx: np.ndarray) -> Any:
        xt, yt = (np.concatenate([x[idx], mirrored(x[idx])]), np.concatenate([y[idx], y[idx]])) \
            if mirror else (x[idx], y[idx])
        return quietly(lambda: make_svm(params, seed).fit(xt, yt))

    val_scores = classification_scores(y[va], fit(tr).predict(x[va]), classes)
    model = fit(np.concatenate([tr, va]))
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / "classifier.onnx"
    input_name = "landmarks" if kind == "landmarks" else "trajectory"
    quietly(lambda: to_onnx(model, x.shape[1], input_name, onnx_path))
    chain = [
        _entry("palm_detection", MODELS_DIR / "palm_detection_full.onnx", out, "input_1",
               ["batch", PALM_INPUT_SIZE, PALM_INPUT_SIZE, 3], ["Identity", "Identity_1"]),
        _entry("hand_landmark", MODELS_DIR / "hand_landmark_full.onnx", out, "input_1",
               ["batch", LANDMARK_INPUT_SIZE, LANDMARK_INPUT_SIZE, 3],
               ["Identity", "Identity_1", "Identity_2", "Identity_3"]),
        _entry("classifier", onnx_path, out, input_name, ["batch", x.shape[1]],
               ["label", "probs"]),
    ]
    manifest: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION, "kind": kind, "classes": list(classes),
        "created_by": "edge-export --pipeline hands",
        "preprocessing": {"features": KINDS[kind], **(
            {"landmarks": 21, "relative_to": "wrist (landmark 0)",
             "normalisation": "divided by the largest absolute value of the 42"}
            if kind == "landmarks" else
            {"points": 16, "landmark": 8, "relative_to": "first point",
             "normalisation": "divided by image width (x) and height (y)"})},
        "pipeline": pipeline_constants(),
        "chain": chain,
        "classifier": {"model": "StandardScaler + SVC (probability: Platt)", **params},
        "training": {**data_info, "seed": seed,
                     "split": "60/20/20 stratified, grouped by blocks of consecutive "
                     + ("frames of one session" if "photos" in data_info else "rows"),
                     "rows": {"train": int(len(tr)), "validation": int(len(va)),
                              "test": int(len(te))},
                     "mirrored_copies": mirror, "cv_folds": CV_FOLDS, "cv": table,
                     "fitted_on": "train + validation"},
        "versions": library_versions(),
    }
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    parse_hand_manifest(json.loads(text), out / MANIFEST_NAME)
    (out / MANIFEST_NAME).write_text(text)
    clf = LandmarkClassifier.from_manifest(out)
    onnx_probs = clf.predict_features(x[te])
    sk_probs = model.predict_proba(x[te])
    test_scores = classification_scores(y[te], onnx_probs.argmax(1), classes)
    agreement = float((onnx_probs.argmax(1) == sk_probs.argmax(1)).mean())
    manifest["accuracy"] = {"test": {"accuracy": test_scores["mean"],
                                     "per_class": test_scores["per_class"]},
                            "validation": {"accuracy": val_scores["mean"]},
                            "onnx_agrees_with_sklearn": round(agreement, 4),
                            **(extra_eval or {})}
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    log(f"  validation {val_scores['mean'] * 100:.2f} %, test {test_scores['mean'] * 100:.2f} %"
        f" (ONNX agrees with sklearn on {agreement * 100:.1f} %)")
    return {"name": name, "params": params, "cv": table, "validation": val_scores,
            "test": test_scores, "agreement": agreement, "classes": list(classes)}


def write_report(out: Path, r: dict[str, Any], command: str, notes: Sequence[str]) -> None:
    classes = r["classes"]
    t = r["test"]
    lines = [f"# {r['name']}", "", f"Produced by `{command}` (deterministic).", ""]
    lines += list(notes) + [""]
    lines += ["## Cross-validation inside the training part (5 folds)", "",
              "| kernel | C | accuracy | std |", "|---|---:|---:|---:|"]
    for row in r["cv"]:
        lines.append(f"| {row['kernel']} | {row['C']:g} | {row['cv_accuracy'] * 100:.2f} % | "
                     f"{row['cv_std'] * 100:.2f} |")
    lines += ["", f"Chosen: {r['params']['kernel']}, C = {r['params']['C']:g}.", "",
              "## Held-out figures", "",
              f"- validation part (model fitted on the training part): "
              f"{r['validation']['mean'] * 100:.2f} %",
              f"- **test part** (shipped model, fitted on training + validation): "
              f"**{t['mean'] * 100:.2f} %** of {t['windows']} rows",
              f"- the ONNX file agrees with scikit-learn on {r['agreement'] * 100:.1f} % of "
              "test rows", ""]
    lines += ["| class | precision | recall | F1 | support |", "|---|---:|---:|---:|---:|"]
    for c in classes:
        s = t["per_class"][c]
        lines.append(f"| {c} | {s['precision']:.3f} | {s['recall']:.3f} | {s['f1']:.3f} | "
                     f"{s['support']} |")
    lines += ["", "Confusion matrix on the test part (rows true, columns predicted"
              + (", a missed hand is in no column" if t.get("missed") else "") + "):", "",
              "| true \\ predicted | " + " | ".join(classes) + " |",
              "|---|" + "---:|" * len(classes)]
    for c, row in zip(classes, t["confusion"], strict=True):
        lines.append(f"| {c} | " + " | ".join(str(v) for v in row) + " |")
    lines += ["", "Per-frame latency of the whole chain on 2 pinned cores (tracking and detection "
              "frames, p50 / p99): [../hands/latency.md](../hands/latency.md), from "
              "`taskset -c 0,1 python -m export.hands_bench --photos ../shared/data/hand-photos "
              "--out models/hands/latency.md`."]
    (out / "report.md").write_text("\n".join(lines) + "\n")


def run_hands_export(data: Path, models: Path = Path("models"), seed: int = 0,
                     targets: Sequence[str] = ("shape", "trajectory", "fingers"),
                     log: Log = print) -> dict[str, Any]:
    """The three hand classifiers from the shared data folder; returns their figures."""
    t0 = time.monotonic()
    results: dict[str, Any] = {}
    command = f"edge-export --pipeline hands --data {data}"
    lm_dir = data / LANDMARKS_SUBDIR if (data / LANDMARKS_SUBDIR).is_dir() else data
    if "shape" in targets:
        path = lm_dir / "keypoint.csv"
        x, y = load_feature_csv(path, 42, len(KEYPOINT_CLASSES))
        r = train_target("Hand shape from landmarks (keypoint.csv)", "landmarks",
                         KEYPOINT_CLASSES, x, y, row_groups(len(y)),
                         stratified_split(y, row_groups(len(y)), seed),
                         models / "hand-shape", {"data": "hand-landmarks/keypoint.csv",
                                                 "data_sha256": sha256_file(path)},
                         seed, True, log)
        write_report(models / "hand-shape", r, command, [
            "Real MediaPipe landmarks (hand-landmarks/keypoint.csv), 60/20/20 stratified by "
            "class, keeping blocks of 20 consecutive rows together (rows were recorded as "
            "consecutive video frames; neighbours are near copies). Score again with "
            "`edge-eval --pipeline landmarks --model "
            "models/hand-shape --dataset ../shared/data/hand-landmarks/keypoint.csv --json` "
            "(it scores only the test rows of this file)."])
        results["shape"] = r
    if "trajectory" in targets:
        path = lm_dir / "point_history.csv"
        x, y = load_feature_csv(path, 32, len(TRAJECTORY_CLASSES))
        r = train_target("Fingertip trajectory (point_history.csv)", "trajectory",
                         TRAJECTORY_CLASSES, x, y, row_groups(len(y)),
                         stratified_split(y, row_groups(len(y)), seed),
                         models / "hand-trajectory",
                         {"data": "hand-landmarks/point_history.csv",
                          "data_sha256": sha256_file(path)}, seed, False, log)
        write_report(models / "hand-trajectory", r, command, [
            "16 index-fingertip points (hand-landmarks/point_history.csv), 60/20/20 "
            "stratified, blocks of 20 consecutive rows kept together. "
            "No mirrored copies: mirroring swaps clockwise and counter-clockwise. Score again "
            "with `edge-eval --pipeline landmarks --model models/hand-trajectory --dataset "
            "../shared/data/hand-landmarks/point_history.csv --json`."])
        results["trajectory"] = r
    if "fingers" in targets:
        root = data / PHOTOS_SUBDIR if (data / PHOTOS_SUBDIR).is_dir() else data
        photos = load_photos(root)
        log(f"fingers: extracting landmarks of {len(photos)} one-hand photos with edge.hands "
            "(palm detection + landmarks on every photo)")
        tracker = HandTracker(static=True, threads=1)
        lms, found = photo_landmarks(tracker, root, photos, log)
        y_all = np.array([p.fingers for p in photos])
        groups_all = np.array([photo_group(p.filename) for p in photos])
        tr, va, te = photo_split(photos, seed)
        # Photos without a hand found cannot train; in the test part they count as wrong.
        keep_tr, keep_va = tr[found[tr]], va[found[va]]
        x = np.zeros((len(photos), 42), np.float32)
        x[found] = np.stack([keypoint_features(lm) for lm in lms[found]])
        det_test = float(found[te].mean())
        r = train_target("Finger count from photos (hand-photos)", "landmarks", FINGER_CLASSES,
                         x, y_all, groups_all, (keep_tr, keep_va, te[found[te]]),
                         models / "hand-fingers",
                         {"data": "hand-photos/labels.csv",
                          "data_sha256": sha256_file(root / "labels.csv"),
                          "photos": {"one_hand": len(photos), "hand_found": int(found.sum())}},
                         seed, True, log,
                         extra_eval={"test_photos": {"detection_rate": round(det_test, 4)}})
        # The honest photo figure: every test photo, a missed hand counted as wrong.
        from edge.hand_models import LandmarkClassifier

        clf = LandmarkClassifier.from_manifest(models / "hand-fingers")
        pred = np.full(len(te), -1)
        ft = found[te]
        pred[ft] = clf.predict_features(x[te][ft]).argmax(1)
        photo_scores = classification_scores(y_all[te], pred, FINGER_CLASSES)
        r["photos"] = {**photo_scores, "detection_rate": det_test}
        mpath = models / "hand-fingers" / MANIFEST_NAME
        m = json.loads(mpath.read_text())
        m["accuracy"]["test_photos"] = {"accuracy_all_photos": photo_scores["mean"],
                                        "detection_rate": round(det_test, 4),
                                        "photos": int(len(te))}
        mpath.write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
        write_report(models / "hand-fingers", {**r, "test": photo_scores}, command, [
            f"Landmarks extracted by this project's ONNX pipeline (edge.hands, palm detection "
            f"on every photo) from the {len(photos)} one-hand photos of hand-photos/; a hand "
            f"was found inside the labelled box in {found.mean() * 100:.1f} % of them. Split "
            "60/20/20 stratified by finger count, keeping blocks of "
            "20 consecutive frames of one session together (near-duplicate neighbours never "
            "straddle train and test; who is in which photo is not known). Photos with no hand "
            "found are left out of training; in the test figures below they count as wrong. "
            f"Hand found in {det_test * 100:.1f} % of the {len(te)} test photos; accuracy on "
            f"the test photos where a hand was found: {r['test']['mean'] * 100:.2f} %.",
            "Score again with `edge-eval --pipeline photos --model models/hand-fingers "
            "--dataset ../shared/data/hand-photos --json` (only this file's test photos)."])
        results["fingers"] = r
    log(f"hand models written in {time.monotonic() - t0:.0f} s")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    import argparse
    import sys

    from edge.errors import GestureEdgeError

    ap = argparse.ArgumentParser(prog="edge-export --pipeline hands",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path,
                    help="shared data folder holding hand-landmarks/ and hand-photos/")
    ap.add_argument("--models", type=Path, default=Path("models"),
                    help="where hand-shape/, hand-fingers/, hand-trajectory/ go "
                         "(default models)")
    ap.add_argument("--targets", default="shape,trajectory,fingers",
                    help="comma-separated subset of shape, trajectory, fingers")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    targets = [t for t in args.targets.split(",") if t]
    bad = set(targets) - {"shape", "trajectory", "fingers"}
    if bad:
        print(f"edge-export: unknown --targets {sorted(bad)}; choose from shape, trajectory, "
              "fingers", file=sys.stderr)
        return 2
    try:
        run_hands_export(args.data, args.models, args.seed, targets)
    except GestureEdgeError as exc:
        print(f"edge-export: {exc}", file=sys.stderr)
        return 2
    return 0
