"""How well the contour matcher's segmentation finds the hand on the photos (a measurement).

    python -m export.contour_seg --photos ../shared/data/hand-photos [--n 300]

On training photos only (``models/hand-fingers``' split), each photo's training crop
(``edge.crops.box_rect`` of its labelled box) is segmented by ``edge.contour.skin_mask``
(crop-adaptive colour models) and by the fixed YCrCb skin box (``fixed_skin_mask``); the kept
component's bounding box is compared with where the labelled box lies in the crop (IoU). Also
the time per crop of each segmentation and of the whole contour feature (one core).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from edge.contour import contour_shape, fixed_skin_mask, skin_mask
from edge.crops import BOX_SCALE, CROP_SIZE, box_rect, crop_hand
from export.crops_data import DEFAULT_CACHE, load_photo_set


def box_in_crop(box: Sequence[int], size: int = CROP_SIZE, scale: float = BOX_SCALE
                ) -> np.ndarray:
    """Where a labelled box lies in its own training crop (pixels of the crop)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    side = max(x1 - x0, y1 - y0) * scale
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return np.array([(x0 - cx) / side, (y0 - cy) / side, (x1 - cx) / side,
                     (y1 - cy) / side]) * size + size / 2


def mask_box_iou(mask: np.ndarray, box: np.ndarray) -> float:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return 0.0
    b = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    ix = max(0.0, min(box[2], b[2]) - max(box[0], b[0]))
    iy = max(0.0, min(box[3], b[3]) - max(box[1], b[1]))
    inter = ix * iy
    union = (box[2] - box[0]) * (box[3] - box[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    ap.add_argument("--n", type=int, default=300, help="training photos sampled")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ps = load_photo_set(args.photos, args.cache)
    tr, va, _ = ps.split(args.seed)
    train = np.concatenate([tr, va])
    rows = np.random.default_rng(args.seed).choice(train, min(args.n, len(train)), False)
    crops = [crop_hand(ps.image_rgb(int(i)), box_rect(ps.photos[i].box)) for i in rows]
    boxes = [box_in_crop(ps.photos[i].box) for i in rows]
    methods: dict[str, Callable[[np.ndarray], object]] = {
        "adaptive (skin_mask)": skin_mask, "fixed YCrCb box": fixed_skin_mask}
    print(f"{len(rows)} training photos' box crops ({CROP_SIZE} px)")
    for name, fn in methods.items():
        t0 = time.thread_time_ns()
        masks = [fn(c) for c in crops]
        ms = (time.thread_time_ns() - t0) / 1e6 / len(crops)
        iou = np.array([mask_box_iou(m, b) for m, b in zip(masks, boxes, strict=True)])
        print(f"  {name}: median IoU {np.median(iou):.3f}, IoU >= 0.5 in "
              f"{(iou >= 0.5).mean() * 100:.1f} %, {ms:.3f} ms per crop (CPU)")
    t0 = time.thread_time_ns()
    for c in crops:
        contour_shape(c)
    print(f"  whole contour feature: {(time.thread_time_ns() - t0) / 1e6 / len(crops):.3f} ms "
          "per crop (CPU)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
