"""The photos as the image recognisers see them: tracker results, crops, the shared split.

Every one-hand photo of a ``hand-photos``-like folder goes once through the landmark pipeline
(static mode, as ``export.hands_eval``): the hand found inside the labelled box, its landmarks
and its ROI. That is cached (``.npz`` keyed by the labels file's and the networks' sha256, in a
cache folder you choose) because the CNN, the contour matcher, the fusion and their evaluation
all need it and it costs ~25 ms per photo.

The split is ``export.hands_eval.photo_split`` with the seed of ``models/hand-fingers``: the
test photos of the landmark classifier are the test photos of every recogniser here, so the
fusion's held-out photos are held out for each of its members.

``python -m export.crops_data --photos DIR`` prints the ROI-to-box scale that sets
``edge.crops.BOX_SCALE``.
"""

from __future__ import annotations

import argparse
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.crops import crop_hand
from edge.hand_models import tracker_from_manifest
from edge.hands import RotatedRect
from edge.manifest import sha256_file as file_sha256
from export.hands_data import Photo, load_photos, photo_group
from export.hands_eval import in_box, photo_split

DEFAULT_CACHE = Path.home() / ".cache" / "gesture-edge"
LANDMARK_MODEL = Path(__file__).resolve().parent.parent / "models" / "hand-fingers"


@dataclass(frozen=True)
class PhotoSet:
    """The one-hand photos of a folder with what the landmark pipeline found in each."""

    root: Path
    photos: list[Photo]
    labels_sha256: str
    found: np.ndarray  # (n,) bool: a hand found inside the labelled box
    landmarks: np.ndarray  # (n, 21, 3) pixels; zeros where not found
    rois: np.ndarray  # (n, 5) cx, cy, width, height, rotation; zeros where not found
    y: np.ndarray  # (n,) finger count
    groups: np.ndarray  # (n,) blocks of consecutive frames (export.hands_data.photo_group)

    def roi(self, i: int) -> RotatedRect:
        return RotatedRect(*(float(v) for v in self.rois[i]))

    def image_rgb(self, i: int) -> np.ndarray:
        path = self.root / "images" / self.photos[i].filename
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise FileNotFoundError(f"{path} is not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def split(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return photo_split(self.photos, seed)


def _cache_key(labels: Path, model: Path) -> str:
    h = hashlib.sha256(file_sha256(labels).encode())
    h.update((model / "manifest.json").read_bytes())
    return h.hexdigest()[:16]


def load_photo_set(root: str | Path, cache: Path = DEFAULT_CACHE,
                   model: Path = LANDMARK_MODEL, log=print) -> PhotoSet:
    """The photo set of ``root``; runs the tracker on every one-hand photo the first time
    (blocks ~25 ms per photo on one core), then reads ``cache``."""
    root = Path(root)
    photos = load_photos(root)
    labels = root / "labels.csv"
    path = cache / f"photo-hands-{_cache_key(labels, model)}.npz"
    if path.is_file():
        z = np.load(path)
        found, lms, rois = z["found"], z["landmarks"], z["rois"]
    else:
        tracker = tracker_from_manifest(model, static=True)
        found = np.zeros(len(photos), bool)
        lms = np.zeros((len(photos), 21, 3))
        rois = np.zeros((len(photos), 5))
        for i, ph in enumerate(photos):
            bgr = cv2.imread(str(root / "images" / ph.filename))
            for hand in tracker.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)):
                if in_box(hand, ph.box):
                    r = hand.roi
                    found[i], lms[i] = True, hand.landmarks
                    rois[i] = (r.cx, r.cy, r.width, r.height, r.rotation)
                    break
            if (i + 1) % 200 == 0:
                log(f"  tracked {i + 1}/{len(photos)} photos")
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, found=found, landmarks=lms, rois=rois)
    return PhotoSet(root, photos, file_sha256(labels), found, lms, rois,
                    np.array([p.fingers for p in photos]),
                    np.array([photo_group(p.filename) for p in photos]))


def roi_box_ratio(ps: PhotoSet, rows: Sequence[int]) -> np.ndarray:
    """ROI side / labelled box's long side, for the rows where a hand was found."""
    out = []
    for i in rows:
        if ps.found[i]:
            x0, y0, x1, y1 = ps.photos[i].box
            out.append(ps.rois[i, 2] / max(x1 - x0, y1 - y0))
    return np.asarray(out)


def crops_of(ps: PhotoSet, rows: Sequence[int], rects: Sequence[RotatedRect]) -> np.ndarray:
    """``crop_hand`` of each row's photo at the given rect: ``(n, S, S, 3)`` uint8."""
    return np.stack([crop_hand(ps.image_rgb(i), r) for i, r in zip(rows, rects, strict=True)])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="ROI-to-box scale on the training photos")
    ap.add_argument("--photos", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ps = load_photo_set(args.photos, args.cache)
    tr, va, te = ps.split(args.seed)
    r = roi_box_ratio(ps, np.concatenate([tr, va]))
    rot = np.degrees(ps.rois[np.concatenate([tr, va])][ps.found[np.concatenate([tr, va])], 4])
    print(f"photos {len(ps.photos)}, found {ps.found.mean() * 100:.1f} %; split "
          f"{len(tr)}/{len(va)}/{len(te)}")
    print(f"ROI side / box long side on train+validation: median {np.median(r):.3f}, "
          f"p10 {np.percentile(r, 10):.3f}, p90 {np.percentile(r, 90):.3f}")
    print(f"ROI rotation (deg): p10 {np.percentile(rot, 10):.1f}, median {np.median(rot):.1f}, "
          f"p90 {np.percentile(rot, 90):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
