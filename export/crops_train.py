"""``edge-export --pipeline crops``: the 2D-CNN, the contour matcher and their fusion with the
landmark classifier, from the labelled hand photos.

The photos and their split are ``models/hand-fingers``' (``export.crops_data``): its test
photos are never used here, by any member, for any choice. On the other ("training") photos:

1. cross-validation folds: ``CV_FOLDS`` stratified folds by blocks of consecutive frames;
2. each CNN candidate (``CNN_CANDIDATES``, the paper's recipe first) is trained on the box
   crops of each fold's training photos (with multi-crop, rotation and mirror augmentation;
   some candidates also on those photos' run-time ROI crops) and scored on the held-out fold
   through the run-time path (the crop from the landmark pipeline's ROI); the best mean
   accuracy is chosen;
3. the contour matcher's templates are fitted on each fold's box crops and its distances to
   probabilities temperature chosen by the out-of-fold log loss;
4. the landmark SVM (``models/hand-fingers``' kernel and C) is refitted per fold, so that all
   three members have out-of-fold probabilities on the same photos; the fusion's rule
   (``edge.image_models.FUSION_RULES``) is the one with the best nested cross-validated
   accuracy (``choose_fusion``: each rule's weights chosen on two folds, scored on the third),
   and its weights the grid point with the best out-of-fold accuracy on all of them (ties:
   lower log loss);
5. the shipped CNN and templates are fitted on all training photos; the CNN is exported fp32 and
   int8 (static QDQ, per-channel, calibrated on training crops) and int8 gated against fp32;
6. the held-out photos are scored once, at the end, by ``export.crops_eval`` (the same code as
   ``edge-eval --pipeline photos``), for each member and the fusion.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.contour import HISTOGRAM_BINS, ContourMatcher, contour_shape, distances_to_probs
from edge.crops import BOX_SCALE, CROP_SIZE, box_rect
from edge.hands import keypoint_features
from edge.image_models import FUSION_RULES, CnnRecogniser, fuse, read_manifest
from edge.inference import sha256_file
from export.crops_cnn import (
    AUGMENT_COPIES,
    AUGMENT_ROTATION_DEG,
    AUGMENT_SCALE,
    AUGMENT_SHIFT,
    CnnConfig,
    augmented_crops,
    export_onnx,
    predict_probs,
    train_cnn,
)
from export.crops_data import DEFAULT_CACHE, LANDMARK_MODEL, PhotoSet, crops_of, load_photo_set
from export.hands_data import FINGER_CLASSES

Log = Callable[[str], None]
CV_FOLDS = 3
#: The paper's recipe first; then a smaller learning rate, which small data sets often need.
#: Each with its training views: "box" the labelled boxes only; "box+roi" also the run-time
#: ROI of each training photo whose hand the landmark pipeline found (the same crop function
#: and augmentation, on the region the recogniser sees at run time).
#: The last one: the paper's ~60 epochs for the best 30-epoch setting, whose training loss
#: was still falling (0.5) at 30.
CNN_CANDIDATES = ((CnnConfig(lr=0.01, dropout=0.7), "box"),
                  (CnnConfig(lr=0.001, dropout=0.3), "box+roi"),
                  (CnnConfig(lr=0.01, dropout=0.3), "box+roi"),
                  (CnnConfig(lr=0.01, dropout=0.3, epochs=60), "box+roi"))
#: Temperatures tried for the contour matcher's softmax(-d / T) (Bhattacharyya d is 0..1; the
#: class distances of one crop differ by ~0.01-0.1).
TEMPERATURES = (0.003, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1)
#: Templates per class tried (1: the class's mean histogram; more: k-means centres of its
#: training histograms, for classes shown in several ways, e.g. which two fingers are up).
TEMPLATES_PER_CLASS = (1, 4, 8)
WEIGHT_STEP = 0.05
#: Rule gated: the landmark SVM decides alone when its top probability reaches the gate; its
#: out-of-fold top probability is >= 0.8 on 95 % of the photos it gets right.
GATES = (0.5, 0.6, 0.7, 0.8, 0.9)
GATED_WEIGHT_STEP = 0.1  # a coarser simplex: 5 gates x 66 points
MEMBERS = ("landmarks", "image", "contour")
#: int8 may lose at most this many accuracy points against fp32 on the training photos'
#: run-time crops (as the EMG and landmark int8 gates), or it is marked unfit.
MAX_INT8_LOSS_POINTS = 1.0
CALIBRATION_CROPS = 256


def folds_of(ps: PhotoSet, rows: np.ndarray, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from sklearn.model_selection import StratifiedGroupKFold

    cv = StratifiedGroupKFold(CV_FOLDS, shuffle=True, random_state=seed)
    return [(rows[a], rows[b]) for a, b in cv.split(rows, ps.y[rows], ps.groups[rows])]


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    return float(-np.log(np.clip(p[np.arange(len(y)), y], 1e-9, None)).mean())


def landmark_oof(ps: PhotoSet, folds: Sequence[tuple[np.ndarray, np.ndarray]],
                 params: dict[str, Any], seed: int) -> np.ndarray:
    """Out-of-fold probabilities of the landmark SVM (rows where no hand was found: NaN)."""
    from export.hands_train import make_svm, mirrored, quietly

    out = np.full((len(ps.y), len(FINGER_CLASSES)), np.nan)
    x = np.zeros((len(ps.y), 42), np.float32)
    x[ps.found] = np.stack([keypoint_features(lm) for lm in ps.landmarks[ps.found]])
    for tr, te in folds:
        tr, te = tr[ps.found[tr]], te[ps.found[te]]
        m = make_svm(params, seed)
        quietly(lambda m=m, tr=tr: m.fit(np.concatenate([x[tr], mirrored(x[tr])]),
                                         np.concatenate([ps.y[tr], ps.y[tr]])))
        out[te] = m.predict_proba(x[te])
    return out


def histograms(crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contour histograms ``(n, B)`` of crops and whether a hand region was found ``(n,)``."""
    h = np.full((len(crops), HISTOGRAM_BINS), 1.0 / HISTOGRAM_BINS)
    ok = np.zeros(len(crops), bool)
    for i, c in enumerate(crops):
        s = contour_shape(c)
        if s is not None:
            h[i], ok[i] = s.histogram, True
    return h, ok


def fit_templates(h: np.ndarray, y: np.ndarray, n_classes: int, k: int, seed: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``k`` templates per class (its mean when ``k`` is 1, else k-means centres of its
    histograms, fewer if it has fewer examples) and the class of each."""
    from sklearn.cluster import KMeans

    if k == 1:
        return ContourMatcher.mean_templates(h, y, n_classes), np.arange(n_classes)
    ts, tc = [], []
    for c in range(n_classes):
        hc = h[y == c]
        kk = min(k, len(hc))
        centres = KMeans(kk, n_init=3, random_state=seed).fit(hc).cluster_centers_
        centres = np.clip(centres, 1e-9, None)
        ts.append(centres / centres.sum(1, keepdims=True))
        tc += [c] * kk
    return np.concatenate(ts), np.asarray(tc)


def fusion_grid(step: float) -> list[tuple[float, float, float]]:
    n = round(1 / step)
    return [(a / n, b / n, (n - a - b) / n) for a in range(n + 1) for b in range(n + 1 - a)]


def _scored(stack: np.ndarray, y: np.ndarray, weights: Sequence[float], rule: str,
            gate: float) -> tuple[int, float]:
    """Correct count and log loss of one fusion setting (no output: wrong, uniform)."""
    p = fuse(stack, np.asarray(weights), rule, gate)
    none = np.isnan(p[:, 0])
    p[none] = 1.0 / p.shape[1]
    pred = np.where(none, -1, p.argmax(1))
    return int((pred == y).sum()), log_loss(p, y)


def rule_settings(rule: str) -> list[tuple[tuple[float, ...], float]]:
    """The (weights, gate) grid of a rule: the simplex at ``WEIGHT_STEP`` (gated: at
    ``GATED_WEIGHT_STEP`` for each of ``GATES``)."""
    if rule == "gated":
        return [(w, g) for g in GATES for w in fusion_grid(GATED_WEIGHT_STEP)]
    return [(w, 1.0) for w in fusion_grid(WEIGHT_STEP)]


def fit_rule(stack: np.ndarray, y: np.ndarray, rule: str
             ) -> tuple[tuple[float, ...], float, list[dict[str, Any]]]:
    """The setting of ``rule`` with the best accuracy on these rows (ties: lower log loss),
    and the table of every setting."""
    table, best = [], None
    for w, g in rule_settings(rule):
        correct, ll = _scored(stack, y, w, rule, g)
        table.append({"weights": dict(zip(MEMBERS, w, strict=True)), "gate": g,
                      "accuracy": round(correct / len(y), 4), "log_loss": round(ll, 4)})
        if best is None or (correct, -ll) > (best[0], -best[1]):
            best = (correct, ll, w, g)
    assert best is not None
    return best[2], best[3], table


def choose_fusion(stack: np.ndarray, y: np.ndarray, fold: np.ndarray, n_photos: int
                  ) -> tuple[str, dict[str, float], float, list[dict[str, Any]],
                             list[dict[str, Any]]]:
    """The fusion rule, weights and gate, by nested cross-validation on out-of-fold member
    probabilities ``stack`` ``(M, n, C)`` (NaN: no output) of the training photos whose hand
    was found.

    For each rule, its setting is chosen on the other folds' rows and scored on each fold's
    (``fold``: the fold of each row): that estimates the accuracy of choosing the setting,
    which the accuracy of the setting chosen on every row overstates. The rule with the best
    nested accuracy wins (ties: the earlier, simpler rule); its setting is then chosen on every
    row. Accuracy over ``n_photos`` (a photo with no hand found is wrong)."""
    rules = []
    for rule in FUSION_RULES:
        nested = 0
        for k in np.unique(fold):
            w, g, _ = fit_rule(stack[:, fold != k], y[fold != k], rule)
            nested += _scored(stack[:, fold == k], y[fold == k], w, rule, g)[0]
        w, g, table = fit_rule(stack, y, rule)
        chosen, _ = _scored(stack, y, w, rule, g)
        rules.append({"rule": rule, "nested_cv_accuracy": round(nested / n_photos, 4),
                      "weights": dict(zip(MEMBERS, w, strict=True)), "gate": g,
                      "cv_accuracy_of_chosen_setting": round(chosen / n_photos, 4),
                      "table": table})
    best = max(rules, key=lambda r: r["nested_cv_accuracy"])  # first of equals
    top = sorted(best["table"], key=lambda r: (-r["accuracy"], r["log_loss"]))[:10]
    summary = [{k: v for k, v in r.items() if k != "table"} for r in rules]
    return best["rule"], best["weights"], best["gate"], summary, top


def quantise_cnn(fp32: Path, int8: Path, crops: np.ndarray, input_name: str) -> None:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from edge.crops import crop_tensor

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(crop_tensor(c) for c in crops)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {input_name: x}

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre))
        quantize_static(str(pre), str(int8), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8)


def _entry(path: Path, folder: Path, input_name: str) -> dict[str, Any]:
    return {"file": path.name, "kind": "cnn", "sha256": sha256_file(path),
            "size_bytes": path.stat().st_size,
            "input": {"name": input_name, "shape": ["batch", 3, CROP_SIZE, CROP_SIZE],
                      "dtype": "float32"}, "outputs": ["probs"]}


def fusion_models(models: Path, image_models: dict[str, Any]) -> dict[str, Any]:
    """The fusion manifest's ``models``: per CNN variant, the chain of every graph the fusion
    runs (``edge.image_models.FUSION_CHAIN_ROLES``: the landmark model's palm detector,
    landmark network and SVM, then the CNN), files relative to the fusion's folder, so that
    ``edge-run`` verifies each against the sha256 it was scored with."""
    from edge.image_models import FUSION_CHAIN_ROLES

    lm = json.loads((models / "hand-fingers" / "manifest.json").read_text())

    def beside_fusion(file: str, member: str) -> str:
        # Member files are relative to their own folder; the fusion's sibling of it.
        return file if file.startswith("../") else f"../{member}/{file}"

    chain = [{**st, "file": beside_fusion(st["file"], "hand-fingers")} for st in lm["chain"]]
    out = {}
    for variant, entry in image_models.items():
        cnn = {k: entry[k] for k in ("sha256", "size_bytes", "input", "outputs")}
        stages = [*chain, {**cnn, "role": "cnn", "file": beside_fusion(entry["file"],
                                                                         "hand-crops")}]
        assert tuple(st["role"] for st in stages) == FUSION_CHAIN_ROLES
        out[variant] = {"kind": "fusion", "chain": stages, "fit": bool(entry.get("fit", True))}
    return out


def _versions() -> dict[str, str]:
    import cv2
    import onnxruntime
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__,
            "numpy": np.__version__}


def _stage_key(ps: PhotoSet, cfg: CnnConfig, extra: str) -> str:
    """Cache key of a CNN stage: the photos, the config, and the source of the functions and
    constants it runs (docstrings and comments elsewhere in their modules do not count)."""
    import hashlib
    import inspect

    import edge.crops as ec
    import export.crops_cnn as cc

    h = hashlib.sha256(f"{ps.labels_sha256}{sorted(cfg.as_dict().items())}{extra}".encode())
    for obj in (ec.crop_hand, ec.box_rect, ec.jitter_rect, ec.crop_tensor, cc.HandCropCNN,
                cc.augmented_crops, cc.train_cnn, cc.predict_probs):
        h.update(inspect.getsource(obj).encode())
    h.update(repr((ec.CROP_SIZE, ec.BOX_SCALE, cc.AUGMENT_COPIES, cc.AUGMENT_SHIFT,
                   cc.AUGMENT_SCALE, cc.AUGMENT_ROTATION_DEG)).encode())
    return h.hexdigest()[:16]


def _views_key(views: str) -> str:
    return "" if views == "box" else views


def cnn_cv(ps: PhotoSet, folds: Sequence[tuple[np.ndarray, np.ndarray]], aug: np.ndarray,
           idx: dict[int, int], roi_crops: np.ndarray, roi_at: dict[int, int], cfg: CnnConfig,
           views: str, cache: Path, log: Log) -> tuple[np.ndarray, list[float]]:
    """Out-of-fold probabilities of one CNN candidate on the run-time crops and its per-fold
    accuracy (a photo with no hand found is wrong). Cached in ``cache`` by photos, config,
    folds and the code's source, since it is the costly stage (minutes per fold)."""
    fold_sig = "".join(f"{a.tolist()}{b.tolist()}" for a, b in folds)
    path = cache / f"cnn-cv-{_stage_key(ps, cfg, fold_sig + _views_key(views))}.npz"
    if path.is_file():
        z = np.load(path)
        log(f"  cnn {cfg.as_dict()}: out-of-fold results from {path}")
        return z["oof"], z["accs"].tolist()
    oof = np.full((len(ps.y), len(FINGER_CLASSES)), np.nan)
    accs = []
    for k, (f_tr, f_te) in enumerate(folds):
        log(f"  cnn {cfg.as_dict()} fold {k + 1}/{CV_FOLDS}")
        net = train_cnn(aug[[idx[int(r)] for r in f_tr]], ps.y[f_tr], len(FINGER_CLASSES),
                        cfg, log)
        rows = np.array([r for r in f_te if ps.found[r]], dtype=int)
        oof[rows] = predict_probs(net, roi_crops[[roi_at[int(r)] for r in rows]])
        # A photo with no hand found is wrong for every member (there is no crop to classify).
        accs.append(float((oof[rows].argmax(1) == ps.y[rows]).sum() / len(f_te)))
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, oof=oof, accs=np.asarray(accs))
    return oof, accs


def run(data: Path, models: Path, cache: Path, seed: int, log: Log,
        epochs: int | None = None) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)  # deterministic, and one core of a shared 2-core budget
    t_start = time.monotonic()
    ps = load_photo_set(data, cache, LANDMARK_MODEL, log)
    lm_manifest = read_manifest(LANDMARK_MODEL)[1]
    split_seed = int(lm_manifest["training"]["seed"])
    tr0, va0, te = ps.split(split_seed)
    train = np.sort(np.concatenate([tr0, va0]))
    log(f"crops: {len(ps.y)} one-hand photos; training {len(train)}, held out {len(te)} "
        f"(models/hand-fingers' split, seed {split_seed})")
    folds = folds_of(ps, train, seed)
    n_cls = len(FINGER_CLASSES)

    # Training crops (boxes, augmented) and run-time crops (ROIs) of every training photo.
    idx = {int(r): k for k, r in enumerate(train)}
    aug = augmented_crops([lambda i=i: ps.image_rgb(int(i)) for i in train],
                          [box_rect(ps.photos[i].box) for i in train], AUGMENT_COPIES, seed)
    found = ps.found[train]
    roi_rows = train[found]
    roi_crops = crops_of(ps, roi_rows, [ps.roi(int(i)) for i in roi_rows])
    roi_at = {int(r): k for k, r in enumerate(roi_rows)}
    log(f"  {aug.shape[0]} x {aug.shape[1]} training crops, {len(roi_rows)} run-time crops "
        f"({time.monotonic() - t_start:.0f} s)")

    def fold_parts(te_rows: np.ndarray) -> np.ndarray:
        return np.array([r for r in te_rows if ps.found[r]], dtype=int)

    # --- CNN candidates ------------------------------------------------------------------
    cnn_table = []
    oof_by_cfg: list[np.ndarray] = []
    aug_roi = augmented_crops([lambda i=i: ps.image_rgb(int(i)) for i in train],
                              [ps.roi(int(i)) if ps.found[i] else box_rect(ps.photos[i].box)
                               for i in train], AUGMENT_COPIES, seed + 1)
    views_of = {"box": aug, "box+roi": np.concatenate([aug, aug_roi], axis=1)}
    candidates = [(c if epochs is None else dataclasses.replace(c, epochs=epochs), v)
                  for c, v in CNN_CANDIDATES]
    for cfg, views in candidates:
        oof, accs = cnn_cv(ps, folds, views_of[views], idx, roi_crops, roi_at, cfg, views,
                           cache, log)
        cnn_table.append({**cfg.as_dict(), "views": views,
                          "cv_accuracy": round(float(np.mean(accs)), 4),
                          "cv_std": round(float(np.std(accs)), 4)})
        oof_by_cfg.append(oof)
        log(f"    cv accuracy {np.mean(accs) * 100:.2f} % (+- {np.std(accs) * 100:.2f})")
    best_k = int(np.argmax([r["cv_accuracy"] for r in cnn_table]))
    cnn_cfg, cnn_views = candidates[best_k]

    # --- contour matcher -------------------------------------------------------------------
    t0 = time.perf_counter()
    h_box, ok_box = histograms(aug[:, 0])
    h_roi, ok_roi = histograms(roi_crops)
    contour_ms = (time.perf_counter() - t0) * 1000 / (len(aug) + len(roi_crops))
    k_table = []
    dist_by_k = {}
    for k in TEMPLATES_PER_CLASS:
        dist = np.full((len(ps.y), n_cls), np.nan)
        for f_tr, f_te in folds:
            ti = np.array([idx[int(r)] for r in f_tr])
            ti = ti[ok_box[ti]]
            t, tc = fit_templates(h_box[ti], ps.y[train[ti]], n_cls, k, seed)
            m = ContourMatcher(FINGER_CLASSES, t, 1.0, template_classes=tc)
            for r in fold_parts(f_te):
                if ok_roi[roi_at[int(r)]]:
                    dist[r] = m.distances(h_roi[roi_at[int(r)]])
        have = ~np.isnan(dist[:, 0])
        acc = float((dist[have].argmin(1) == ps.y[have]).sum() / len(train))
        k_table.append({"templates_per_class": k, "cv_accuracy": round(acc, 4)})
        dist_by_k[k] = dist
    best = max(k_table, key=lambda r: r["cv_accuracy"])  # first of equals: fewer templates
    k_best = best["templates_per_class"]
    contour_cv = best["cv_accuracy"]
    dist = dist_by_k[k_best]
    have = ~np.isnan(dist[:, 0])
    t_table = [{"temperature": t, "log_loss": round(log_loss(
        distances_to_probs(dist[have], t), ps.y[have]), 4)} for t in TEMPERATURES]
    temperature = min(t_table, key=lambda r: r["log_loss"])["temperature"]
    log(f"  contour: cv accuracy {contour_cv * 100:.2f} % (no region in "
        f"{(~ok_roi).sum()} run-time crops), temperature {temperature}, "
        f"{contour_ms:.2f} ms per crop")

    # --- fusion weights on out-of-fold probabilities ---------------------------------------
    lm_params = {"kernel": lm_manifest["classifier"]["kernel"],
                 "C": lm_manifest["classifier"]["C"]}
    oof = {"landmarks": landmark_oof(ps, folds, lm_params, seed), "image": oof_by_cfg[best_k],
           "contour": np.where(have[:, None], distances_to_probs(np.nan_to_num(dist), temperature),
                               np.nan)}
    rows = train[ps.found[train]]
    # A member with no output for a photo (NaN: the contour matcher without a region) is left
    # out and its weight goes to the others, as at run time (edge.image_models.fuse).
    stack = np.stack([oof[m][rows] for m in MEMBERS])
    fold_of = np.zeros(len(ps.y), int)
    for k, (_, f_te) in enumerate(folds):
        fold_of[f_te] = k
    rule, weights, fusion_gate, rule_table, w_table = choose_fusion(
        stack, ps.y[rows], fold_of[rows], len(train))
    member_cv = {m: round(float((np.nan_to_num(oof[m][rows], nan=-1).argmax(1)
                                 == ps.y[rows]).sum() / len(train)), 4) for m in MEMBERS}
    fusion_cv = next(r["nested_cv_accuracy"] for r in rule_table if r["rule"] == rule)
    nested = {r["rule"]: r["nested_cv_accuracy"] for r in rule_table}
    log(f"  fusion rule {rule}, weights {weights}, gate {fusion_gate}: nested cv accuracy "
        f"{fusion_cv * 100:.2f} % (rules {nested}; members {member_cv})")

    # --- shipped models ---------------------------------------------------------------------
    log(f"  final cnn {cnn_cfg.as_dict()} on {len(train)} photos")
    final = cache / ("cnn-final-" + _stage_key(ps, cnn_cfg, str(train.tolist()) + str(seed)
                                               + _views_key(cnn_views)) + ".pt")
    if final.is_file():
        from export.crops_cnn import HandCropCNN

        net = HandCropCNN(n_cls, cnn_cfg.width, cnn_cfg.dropout)
        net.load_state_dict(torch.load(final))
        net.eval()
        log(f"  final cnn from {final}")
    else:
        net = train_cnn(views_of[cnn_views], ps.y[train], n_cls, cnn_cfg, log)
        torch.save(net.state_dict(), final)
    crops_dir = models / "hand-crops"
    crops_dir.mkdir(parents=True, exist_ok=True)
    fp32, int8 = crops_dir / "cnn_fp32.onnx", crops_dir / "cnn_int8.onnx"
    export_onnx(net, str(fp32))
    rng = np.random.default_rng(seed)
    calib = aug[rng.choice(len(aug), min(CALIBRATION_CROPS, len(aug)), replace=False), 0]
    quantise_cnn(fp32, int8, calib, "crop")
    torch.save(net.state_dict(), crops_dir / "cnn.pt")
    manifest_image: dict[str, Any] = {
        "schema_version": 2, "kind": "image", "classes": list(FINGER_CLASSES),
        "created_by": "edge-export --pipeline crops", "tracker": "../hand-fingers",
        "preprocessing": {"crop": "edge.crops.crop_hand", "size": CROP_SIZE,
                          "box_scale": BOX_SCALE,
                          "input": "RGB float32 in [0, 1], NCHW (edge.crops.crop_tensor)",
                          "run_time_region": "HandResult.roi (landmark network's ROI)",
                          "training_region": "labelled box (edge.crops.box_rect)"},
        "models": {"fp32": _entry(fp32, crops_dir, "crop"),
                   "int8": {**_entry(int8, crops_dir, "crop"), "fit": False}},
        "network": {"blocks": "3 x (conv3x3, BN, ReLU, maxpool2) + conv3x3, BN, ReLU; GAP; "
                              "dropout; linear", "width": cnn_cfg.width,
                    "parameters": int(sum(p.numel() for p in net.parameters()))},
        "training": {"data": "hand-photos/labels.csv", "data_sha256": ps.labels_sha256,
                     "split": "models/hand-fingers' (export.hands_eval.photo_split)",
                     "seed": split_seed, "cv_seed": seed, "cv_folds": CV_FOLDS,
                     "photos": {"training": int(len(train)), "held_out": int(len(te))},
                     "chosen": {**cnn_cfg.as_dict(), "views": cnn_views}, "cv": cnn_table,
                     "augmentation": {"copies": AUGMENT_COPIES, "shift": AUGMENT_SHIFT,
                                      "scale": list(AUGMENT_SCALE),
                                      "rotation_deg": AUGMENT_ROTATION_DEG, "mirror": True},
                     "optimiser": "Adam, cosine decay to 0, cross-entropy"},
        "versions": _versions(),
    }
    (crops_dir / "manifest.json").write_text(json.dumps(manifest_image, indent=2,
                                                        sort_keys=True) + "\n")
    # Gate: int8 against fp32 on the training photos' run-time crops.
    acc = {}
    for v in ("fp32", "int8"):
        r = CnnRecogniser(crops_dir, v, force=True)
        acc[v] = float((r.predict_crops(roi_crops).argmax(1) == ps.y[roi_rows]).mean())
    agree = float((CnnRecogniser(crops_dir, "int8", force=True).predict_crops(roi_crops)
                   .argmax(1) == CnnRecogniser(crops_dir, "fp32").predict_crops(roi_crops)
                   .argmax(1)).mean())
    loss = (acc["fp32"] - acc["int8"]) * 100
    gate = {"rows": "training photos' run-time crops", "n": int(len(roi_rows)),
            "fp32_accuracy": round(acc["fp32"], 4), "int8_accuracy": round(acc["int8"], 4),
            "agreement": round(agree, 4), "loss_points": round(loss, 2),
            "max_loss_points": MAX_INT8_LOSS_POINTS}
    manifest_image["models"]["int8"].update(fit=bool(loss <= MAX_INT8_LOSS_POINTS), gate=gate)
    (crops_dir / "manifest.json").write_text(json.dumps(manifest_image, indent=2,
                                                        sort_keys=True) + "\n")
    log(f"  int8 gate: {gate}")

    ti = np.arange(len(train))[ok_box]
    templates, template_classes = fit_templates(h_box[ti], ps.y[train[ti]], n_cls, k_best, seed)
    contour_dir = models / "hand-contour"
    contour_dir.mkdir(parents=True, exist_ok=True)
    from edge import contour as C

    manifest_contour = {
        "schema_version": 2, "kind": "contour", "classes": list(FINGER_CLASSES),
        "created_by": "edge-export --pipeline crops", "tracker": "../hand-fingers",
        "preprocessing": {"crop": "edge.crops.crop_hand", "size": CROP_SIZE,
                          "box_scale": BOX_SCALE, "bins": HISTOGRAM_BINS,
                          "segmentation": {"method": "crop-adaptive (Cr, Cb) likelihood",
                                           "centre_disc": C.CENTRE_DISC,
                                           "border_ring": C.BORDER_RING,
                                           "colour_bins": C.COLOUR_BINS,
                                           "morph_kernel": C.MORPH_KERNEL,
                                           "min_hand_pixels": C.MIN_HAND_PIXELS},
                          "smooth_vertices": C.SMOOTH_VERTICES},
        "templates": np.round(templates, 6).tolist(),
        "template_classes": template_classes.tolist(), "temperature": temperature,
        "probabilities": "softmax(-bhattacharyya / temperature), temperature by out-of-fold "
                         "log loss",
        "training": {"data": "hand-photos/labels.csv", "data_sha256": ps.labels_sha256,
                     "seed": split_seed, "cv_folds": CV_FOLDS,
                     "cv_accuracy": round(contour_cv, 4), "templates_cv": k_table,
                     "temperatures": t_table,
                     "templates_from": f"{int(ok_box.sum())} training box crops"},
        "versions": _versions(),
    }
    (contour_dir / "manifest.json").write_text(json.dumps(manifest_contour, indent=2) + "\n")

    fusion_dir = models / "hand-fusion"
    fusion_dir.mkdir(parents=True, exist_ok=True)
    folders = {"landmarks": "../hand-fingers", "image": "../hand-crops",
               "contour": "../hand-contour"}
    manifest_fusion = {
        "schema_version": 2, "kind": "fusion", "classes": list(FINGER_CLASSES),
        "created_by": "edge-export --pipeline crops", "tracker": "../hand-fingers",
        "members": [{"kind": m, "model": folders[m], "weight": round(weights[m], 4)}
                    for m in MEMBERS],
        "preprocessing": {"crop": "edge.crops.crop_hand", "size": CROP_SIZE,
                          "run_time_region": "HandResult.roi (landmark network's ROI)"},
        "models": fusion_models(models, manifest_image["models"]),
        "rule": {"name": rule, "gate": fusion_gate,
                 "about": "edge.image_models.fuse: a member without output is left out and "
                          "the others' weights renormalised"},
        "training": {"data": "hand-photos/labels.csv", "data_sha256": ps.labels_sha256,
                     "seed": split_seed, "cv_folds": CV_FOLDS, "weight_step": WEIGHT_STEP,
                     "gates": list(GATES), "gated_weight_step": GATED_WEIGHT_STEP,
                     "cv_accuracy": round(fusion_cv, 4), "member_cv_accuracy": member_cv,
                     "rules": rule_table, "grid_top": w_table},
        "versions": _versions(),
    }
    (fusion_dir / "manifest.json").write_text(json.dumps(manifest_fusion, indent=2) + "\n")
    log(f"crops: done in {time.monotonic() - t_start:.0f} s")
    return {"cnn": cnn_table, "cnn_chosen": {**cnn_cfg.as_dict(), "views": cnn_views}, "gate": gate,
            "contour_cv": contour_cv, "contour_ms": contour_ms, "temperatures": t_table,
            "rule": rule, "weights": weights, "fusion_gate": fusion_gate, "fusion_cv": fusion_cv,
            "rules": rule_table, "member_cv": member_cv}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-export --pipeline crops", description=__doc__
                                 .split("\n")[0])
    ap.add_argument("--pipeline", choices=["crops"], default="crops")
    ap.add_argument("--data", type=Path, required=True,
                    help="shared data folder holding hand-photos/")
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                    help="where the photos' tracker results are cached")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=None,
                    help="override every CNN candidate's epochs (a smoke run; not shipped)")
    args = ap.parse_args(argv)
    out = run(args.data / "hand-photos", args.models, args.cache, args.seed,
              lambda s: print(s, file=sys.stderr, flush=True), args.epochs)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
