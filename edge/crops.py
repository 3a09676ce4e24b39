"""Hand crops: the one function that cuts a hand out of a frame, at training and at run time.

Both image recognisers (the 2D-CNN, ``edge.image_models``, and the contour matcher,
``edge.contour``) see the hand through ``crop_hand``. A crop is a square region of the frame,
given as a ``RotatedRect`` (``edge.hands``), warped to ``size`` x ``size`` with its rotated "up"
pointing up in the crop:

- at run time the region is the landmark network's own ROI (``HandResult.roi``: a rotated
  square about the hand, fingers up, scale 2.0 of the tracked palm-and-finger bounds);
- at training it comes from a photo's labelled box (``box_rect``): an axis-aligned square about
  the box's centre, ``BOX_SCALE`` times the box's long side, so that the hand fills a training
  crop about as much as it fills a run-time ROI (``BOX_SCALE`` is the median ratio of ROI side
  to box long side on the training photos, measured by ``export.crops_data``).

The warp is ``edge.hands.warp_to_tensor``'s (the same corner order, OpenCV perspective warp,
replicated border) so a crop is exactly the pixels the landmark network would see, resized.
numpy + OpenCV only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from edge.hands import RotatedRect

#: Side of a crop in pixels. 64 keeps the CNN within a few ms on one core and the contour's
#: distance transform well under a millisecond; fingers are still 5-10 px wide at this size.
CROP_SIZE = 64
#: Training square = this times the labelled box's long side. The run-time ROI is 2.0 x the
#: palm-and-finger-base bounds, which on the training photos is a median 1.18 x the labelled
#: (whole-hand) box's long side (``python -m export.crops_data``): the same framing at both.
BOX_SCALE = 1.2


def crop_hand(image_rgb: np.ndarray, rect: RotatedRect, size: int = CROP_SIZE) -> np.ndarray:
    """The square ``rect`` of an RGB uint8 image, warped to ``(size, size, 3)`` uint8.

    The rect's rotated "up" is up in the crop; pixels outside the image repeat the edge (as the
    landmark network's warp). Blocks for one ``cv2.warpPerspective`` (tens of microseconds).
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {image_rgb.dtype} "
                         f"{image_rgb.shape}")
    if not (rect.width > 0 and rect.height > 0):
        raise ValueError(f"crop region must have a positive size, got {rect}")
    src = rect.corners()
    dst = np.array([[0, size], [0, 0], [size, 0], [size, size]], dtype=np.float32)
    m = cv2.getPerspectiveTransform(src, dst)
    return cv2.warpPerspective(image_rgb, m, (size, size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def box_rect(box: Sequence[float], scale: float = BOX_SCALE, rotation_rad: float = 0.0
             ) -> RotatedRect:
    """The training crop region of a labelled box (xmin, ymin, xmax, ymax, pixels): a square
    of ``scale`` times its long side about its centre, turned by ``rotation_rad``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"box must have xmax > xmin and ymax > ymin, got {tuple(box)}")
    side = max(x1 - x0, y1 - y0) * scale
    return RotatedRect((x0 + x1) / 2, (y0 + y1) / 2, side, side, rotation_rad)


def jitter_rect(rect: RotatedRect, shift: tuple[float, float], scale: float,
                rotation_rad: float) -> RotatedRect:
    """``rect`` moved by ``shift`` (fractions of its side, in its own axes), scaled and turned:
    the multi-crop and rotation augmentation of training, through the same crop function."""
    c, s = math.cos(rect.rotation), math.sin(rect.rotation)
    dx, dy = shift[0] * rect.width, shift[1] * rect.height
    return RotatedRect(rect.cx + dx * c - dy * s, rect.cy + dx * s + dy * c,
                       rect.width * scale, rect.height * scale, rect.rotation + rotation_rad)


def crop_tensor(crops: np.ndarray) -> np.ndarray:
    """Crops ``(n, S, S, 3)`` or one ``(S, S, 3)`` uint8 RGB -> the CNN's input ``(n, 3, S, S)``
    float32 in [0, 1] (NCHW, as PyTorch trains it)."""
    x = np.asarray(crops)
    if x.ndim == 3:
        x = x[None]
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32) * np.float32(1 / 255)
