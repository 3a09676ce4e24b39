"""``edge-eval --pipeline photos`` for the image recognisers (kinds image, contour, fusion).

Every one-hand photo goes through the run-time chain as a camera frame would: the landmark
pipeline (palm detection + landmarks, static mode, from the manifest's ``tracker``), the hand
found inside the labelled box, then the recogniser on that ``HandView`` (crop from the ROI).
A photo with no hand found, or a hand the recogniser sees nothing in, counts as wrong.

The JSON is the landmark evaluation's shape (``export.hands_eval``): keyed by the variant run
(``int8`` or ``fp32``; the contour matcher has only ``fp32``), with ``mean``, ``per_class``,
``confusion``, ``windows``, ``missed``, ``detection_rate``, plus ``per_session`` (accuracy per
photo session: the file names tell sessions, not lighting) and ``per_brightness`` (per third
of the scored photos by the luma inside the hand's box, ``BRIGHTNESS``). When the dataset is
the models' own (the labels' sha256), only the held-out photos of ``models/hand-fingers``'
split are scored.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError
from edge.image_models import HandView, load_recogniser, read_manifest, tracker_for
from edge.manifest import sha256_file as file_sha256
from export.hands_data import load_photos, photo_group
from export.hands_eval import classification_scores, in_box, photo_split

Log = Callable[[str], None]
IMAGE_KINDS = ("image", "contour", "fusion")


def model_kind(model: str | Path) -> str | None:
    """The ``kind`` a model folder's manifest declares (None if it has none or cannot be
    read: the caller's own loader then reports what is wrong)."""
    p = Path(model)
    p = p / "manifest.json" if p.is_dir() else p
    try:
        kind = json.loads(p.read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


def session_of(filename: str) -> str:
    return photo_group(filename).split("#")[0]


#: Brightness thirds of the scored photos, by the mean luma (Y of YCrCb, 0-255) inside the
#: hand's labelled box: the photos carry no indoor / outdoor label, and the light on the hand
#: is what a recogniser of pixels depends on.
BRIGHTNESS = ("darkest third", "middle third", "brightest third")


def box_luma(bgr: np.ndarray, box: Sequence[float]) -> float:
    """Mean luma of the labelled box (clipped to the image)."""
    h, w = bgr.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    roi = bgr[max(0, y0):min(h, y1), max(0, x0):min(w, x1)]
    if roi.size == 0:
        return float("nan")
    return float(cv2.cvtColor(roi, cv2.COLOR_BGR2YCrCb)[..., 0].mean())


def brightness_range(third: str, edges: np.ndarray) -> str:
    k = BRIGHTNESS.index(third)
    lo = "0" if k == 0 else f"{edges[k - 1]:.0f}"
    hi = "255" if k == 2 else f"{edges[k]:.0f}"
    return f"{lo}-{hi}"


def evaluate_recognisers(models: Sequence[str | Path], dataset: Path,
                         include_training: bool = False, log: Log = print, threads: int = 1,
                         variant: str = "int8", landmark_variant: str = "fp32"
                         ) -> dict[str, dict[str, Any]]:
    """Scores of each model (folder -> the JSON above) on the same photos and hands: the
    tracker runs once per photo (~25 ms), then every recogniser. Blocks for a few seconds per
    hundred photos."""
    recs = [load_recogniser(m, variant, threads) for m in models]
    classes = recs[0].classes
    for m, r in zip(models, recs, strict=True):
        if r.classes != classes:
            raise ConfigError(f"{m} classifies {list(r.classes)}, {models[0]} {list(classes)}")
    photos = load_photos(dataset)
    labels = [str(p.fingers) for p in photos]
    if set(labels) - set(classes):
        raise ConfigError(f"{dataset} has finger counts {sorted(set(labels))} but the models "
                          f"classify {list(classes)}")
    y = np.array([classes.index(v) for v in labels])
    rows = np.arange(len(photos))
    m0 = read_manifest(models[0])[1]
    training = m0.get("training", {})
    if training.get("data_sha256") == file_sha256(dataset / "labels.csv") \
            and not include_training:
        rows = photo_split(photos, int(training.get("seed", 0)))[2]
        log(f"dataset is the models' training data: scoring its {len(rows)} held-out photos "
            "only (--include-training-rows to score all)")
    tracker = tracker_for(models[0], landmark_variant, static=True, threads=threads)
    pred = np.full((len(recs), len(rows)), -1)
    found = np.zeros(len(rows), bool)
    luma = np.zeros(len(rows))
    for k, i in enumerate(rows):
        path = dataset / "images" / photos[i].filename
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise ConfigError(f"{path} is not a readable image")
        luma[k] = box_luma(bgr, photos[i].box)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        hand = next((h for h in tracker.process(rgb) if in_box(h, photos[i].box)), None)
        if hand is None:
            continue
        found[k] = True
        view = HandView(rgb, hand)
        for j, r in enumerate(recs):
            p = r.predict_view(view)
            if p is not None:
                pred[j, k] = int(np.argmax(p))
        if (k + 1) % 100 == 0:
            log(f"  {k + 1}/{len(rows)} photos")
    sessions = [session_of(photos[i].filename) for i in rows]
    edges = np.percentile(luma, [100 / 3, 200 / 3]) if len(rows) else np.zeros(2)
    light = [BRIGHTNESS[int(np.searchsorted(edges, v, side="right"))] for v in luma]
    out: dict[str, dict[str, Any]] = {}
    for j, (m, r) in enumerate(zip(models, recs, strict=True)):
        scores = classification_scores(y[rows], pred[j], classes)
        scores["detection_rate"] = round(float(found.mean()), 4)
        per: dict[str, list[bool]] = defaultdict(list)
        for s, ok in zip(sessions, pred[j] == y[rows], strict=True):
            per[s].append(bool(ok))
        scores["per_session"] = {s: {"accuracy": round(float(np.mean(v)), 4), "photos": len(v)}
                                 for s, v in sorted(per.items())}
        by_light: dict[str, list[bool]] = {b: [] for b in BRIGHTNESS}
        for b, ok in zip(light, pred[j] == y[rows], strict=True):
            by_light[b].append(bool(ok))
        scores["per_brightness"] = {
            b: {"accuracy": round(float(np.mean(v)), 4) if v else None, "photos": len(v),
                "box_luma": brightness_range(b, edges)} for b, v in by_light.items()}
        run_variant = variant if r.kind in ("image", "fusion") else "fp32"
        out[str(m)] = {run_variant: scores, "kind": r.kind}
    return out


def evaluate_photos(model: str | Path, dataset: Path, include_training: bool = False,
                    log: Log = print, threads: int = 1, landmark_variant: str = "fp32",
                    variant: str = "int8") -> dict[str, Any]:
    """One model's scores (the ``edge-eval --pipeline photos --json`` object)."""
    return evaluate_recognisers([model], dataset, include_training, log, threads, variant,
                                landmark_variant)[str(model)]
