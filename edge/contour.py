"""The contour matcher: hand shape from the outline of the skin in a hand crop.

The sign-sentence paper's second recogniser, on a colour camera instead of depth:

1. ``skin_mask``: the hand's pixels by colour, with the colour models learnt from the crop
   itself: a 2D histogram of (Cr, Cb) over a disc at the crop's centre (the ROI is centred on
   the hand) against one over its border ring (background, and the arm the crop cuts), a pixel
   kept where the hand's likelihood is the higher; opened and closed by a small ellipse, and
   only the connected component with most pixels near the centre kept. Y is ignored, so it
   stands brightness changes. A fixed skin box in YCrCb (Chai-Ngan, ``fixed_skin_mask``) does
   poorly on these photos (beige walls are "skin", bluish-lit hands are not):
   ``python -m export.contour_seg`` measures both against the labelled boxes;
2. ``outer_contour``: its outer contour (``cv2.findContours``, external, every pixel);
3. ``inscribed_circle``: the centre of the largest inscribed circle, the maximum of the
   mask's Euclidean distance transform (the palm's centre: fingers are thinner than the palm);
4. ``centre_distances``: the distance from that centre to every contour vertex, in contour
   order starting at the vertex lowest in the crop (crops are fingers-up, so the wrist is at
   the bottom);
5. ``drop_wrist_slopes``: the profile without its first downslope and its last upslope, the
   two sides of the wrist, as the paper does (an initial rise along the crop's cut edge is
   dropped with them), the slopes limited to vertices below the inscribed circle: without
   that limit a fist's outline is one long "slope" and cross-validation inside the training
   photos loses 7 points (41.5 against 49.0 % with mean templates);
6. ``shape_histogram``: what is left, as a histogram of ``bins`` bars over the contour's
   length (bar k is the mean distance over the k-th ``1/bins`` of the kept contour), divided
   by its sum: invariant to the hand's size, and a fingertip is a peak;
7. ``ContourMatcher``: the Bhattacharyya distance ``sqrt(1 - sum sqrt(p q))`` of the histogram
   to each class's templates (the mean training histogram, or k-means centres of them: the
   number per class chosen by cross-validation), a class's distance its nearest template's;
   as probabilities for the fusion, ``softmax(-distance / temperature)`` with the temperature
   fitted by cross-validation on the training photos (the one that minimises the log loss).

numpy + OpenCV only; about half a millisecond per 64x64 crop on one core (``export.contour_seg``
measures it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

#: Skin in YCrCb: Chai and Ngan's box (IEEE TCSVT 9(4), 1999), Cr 133-173, Cb 77-127.
SKIN_CR = (133, 173)
SKIN_CB = (77, 127)
#: The hand's colour model is learnt over this disc (radius as a fraction of the crop's side):
#: in a run-time ROI or a training crop the hand covers at least the central ~half.
CENTRE_DISC = 0.25
#: The background's over this border ring (fraction of the side, ~6 px of 64).
BORDER_RING = 0.1
#: Histogram bins per chroma axis (Cr, Cb): 8 levels per bin.
COLOUR_BINS = 32
#: Morphology kernel side (pixels of a 64-px crop): removes speckle without closing the gaps
#: between adjacent fingers (2-4 px at this size).
MORPH_KERNEL = 3
#: Below this many pixels (of 64 x 64) the mask is not a hand: no shape is reported.
MIN_HAND_PIXELS = 80
HISTOGRAM_BINS = 32
#: Profile smoothing (vertices, a moving average) before the slopes are found: single-pixel
#: steps of the outline would otherwise end a slope after one vertex.
SMOOTH_VERTICES = 5


def fixed_skin_mask(crop_rgb: np.ndarray) -> np.ndarray:
    """Skin by Chai and Ngan's fixed YCrCb box (kept as the measured baseline)."""
    ycrcb = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2YCrCb)
    raw = cv2.inRange(ycrcb, (0, SKIN_CR[0], SKIN_CB[0]), (255, SKIN_CR[1], SKIN_CB[1]))
    return largest_central_component(_clean(raw))


def _clean(mask: np.ndarray) -> np.ndarray:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (MORPH_KERNEL, MORPH_KERNEL))
    return cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k)


def _ring_and_disc(size: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[:size, :size]
    disc = np.hypot(xx - size / 2, yy - size / 2) < CENTRE_DISC * size
    ring = np.zeros((size, size), bool)
    b = max(1, round(BORDER_RING * size))
    ring[:b] = ring[-b:] = True
    ring[:, :b] = ring[:, -b:] = True
    return disc, ring


def skin_mask(crop_rgb: np.ndarray) -> np.ndarray:
    """``(S, S)`` uint8 mask (0 / 255) of the hand in a square RGB crop; zeros if none.

    Blocks for well under a millisecond at 64x64 (two 1024-bin histograms and a lookup).
    """
    size = crop_rgb.shape[0]
    if crop_rgb.shape[:2] != (size, size):
        raise ValueError(f"expected a square crop, got shape {crop_rgb.shape}")
    ycrcb = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2YCrCb)
    q = 256 // COLOUR_BINS
    idx = (ycrcb[..., 1] // q).astype(np.intp) * COLOUR_BINS + ycrcb[..., 2] // q
    disc, ring = _ring_and_disc(size)
    n = COLOUR_BINS * COLOUR_BINS

    def model(where: np.ndarray) -> np.ndarray:
        # +0.5 per bin: a colour never seen in one region is unlikely there, not impossible.
        h = np.bincount(idx[where], minlength=n).astype(np.float64) + 0.5
        h = cv2.GaussianBlur((h / h.sum()).reshape(COLOUR_BINS, COLOUR_BINS), (3, 3), 0)
        return h.ravel()

    hand, background = model(disc), model(ring)
    raw = np.where(hand[idx] > background[idx], 255, 0).astype(np.uint8)
    return largest_central_component(_clean(raw))


def largest_central_component(mask: np.ndarray) -> np.ndarray:
    """The connected component of ``mask`` with most pixels in the crop's central half (the
    hand the ROI is centred on, not a face or an arm at the edge); zeros if there is none."""
    n, labels = cv2.connectedComponents((mask > 0).astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    h, w = mask.shape
    centre = labels[h // 4: h - h // 4, w // 4: w - w // 4]
    counts = np.bincount(centre.ravel(), minlength=n)[1:]
    if counts.max() == 0:
        counts = np.bincount(labels.ravel(), minlength=n)[1:]
    return np.where(labels == 1 + int(counts.argmax()), 255, 0).astype(np.uint8)


def outer_contour(mask: np.ndarray) -> np.ndarray:
    """The outer contour of the mask's largest region: ``(N, 2)`` int x, y, every boundary
    pixel in order; ``(0, 2)`` for an empty mask."""
    contours, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), np.int32)
    return max(contours, key=cv2.contourArea).reshape(-1, 2)


def inscribed_circle(mask: np.ndarray) -> tuple[float, float, float]:
    """Centre x, y and radius (pixels) of the largest circle inside the mask: the maximum of
    its exact Euclidean distance transform (distance to the nearest zero pixel)."""
    dist = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    y, x = np.unravel_index(int(dist.argmax()), dist.shape)
    return float(x), float(y), float(dist[y, x])


def start_at_wrist(contour: np.ndarray, centre: tuple[float, float]) -> np.ndarray:
    """The contour's vertices from the one lowest in the crop (largest y; of those, nearest
    the centre's x), the wrist's side since crops are fingers-up, on in contour order."""
    pts = np.asarray(contour).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    start = int(np.lexsort((np.abs(pts[:, 0] - centre[0]), -pts[:, 1]))[0])
    return np.roll(pts, -start, axis=0)


def centre_distances(contour: np.ndarray, centre: tuple[float, float]) -> np.ndarray:
    """Distance from ``centre`` to each vertex, in contour order, from the wrist's side."""
    pts = start_at_wrist(contour, centre).astype(np.float64)
    return np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1])


def drop_wrist_slopes(d: np.ndarray, allowed: np.ndarray | None = None,
                      smooth: int = SMOOTH_VERTICES) -> np.ndarray:
    """The profile without its first downslope and last upslope (the wrist's two sides).

    From the start: skip a rise, then the fall that follows (first downslope); from the end,
    backwards, the same (last upslope). A slope runs only over vertices where ``allowed`` is
    True (``contour_shape`` allows those below the palm's inscribed circle, where the wrist
    is: unbounded, a fist's whole outline can be one "slope"). Slopes are read on a moving
    average of ``smooth`` vertices; the values returned are the raw ones. A profile that would
    vanish is kept whole.
    """
    d = np.asarray(d, dtype=np.float64)
    n = len(d)
    if n < 3:
        return d
    ok = np.ones(n, bool) if allowed is None else np.asarray(allowed, bool)
    s = np.convolve(np.pad(d, smooth // 2, mode="edge"), np.ones(smooth) / smooth, "valid") \
        if smooth > 1 else d
    i = 0
    while i + 1 < n and ok[i + 1] and s[i + 1] >= s[i]:
        i += 1
    while i + 1 < n and ok[i + 1] and s[i + 1] <= s[i]:
        i += 1
    j = n - 1
    while j - 1 > i and ok[j - 1] and s[j - 1] >= s[j]:
        j -= 1
    while j - 1 > i and ok[j - 1] and s[j - 1] <= s[j]:
        j -= 1
    return d[i: j + 1] if j - i >= 2 else d


def shape_histogram(d: np.ndarray, bins: int = HISTOGRAM_BINS) -> np.ndarray:
    """``bins`` bars over the profile's length (mean distance of each equal part), summing to 1."""
    d = np.asarray(d, dtype=np.float64)
    if len(d) < bins:  # fewer vertices than bars: sample the profile linearly
        d = np.interp(np.linspace(0, len(d) - 1, bins * 4), np.arange(len(d)), d)
    edges = np.linspace(0, len(d), bins + 1).round().astype(int)
    bars = np.add.reduceat(d, edges[:-1]) / np.diff(edges)
    total = bars.sum()
    return bars / total if total > 0 else np.full(bins, 1.0 / bins)


@dataclass(frozen=True)
class ContourShape:
    """What the matcher extracted from one crop (for inspection and tests)."""

    mask: np.ndarray
    contour: np.ndarray
    centre: tuple[float, float]
    radius: float
    histogram: np.ndarray


def contour_shape(crop_rgb: np.ndarray, bins: int = HISTOGRAM_BINS) -> ContourShape | None:
    """Steps 1-6 on one RGB crop; None when no skin region of ``MIN_HAND_PIXELS`` is found."""
    mask = skin_mask(crop_rgb)
    if int((mask > 0).sum()) < MIN_HAND_PIXELS:
        return None
    return shape_of_mask(mask, bins)


def shape_of_mask(mask: np.ndarray, bins: int = HISTOGRAM_BINS) -> ContourShape:
    """Steps 2-6 on a binary mask (the part a depth camera's segmentation would replace)."""
    contour = outer_contour(mask)
    cx, cy, r = inscribed_circle(mask)
    pts = start_at_wrist(contour, (cx, cy)).astype(np.float64)
    d = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
    below_palm = pts[:, 1] > cy + r
    d = drop_wrist_slopes(d, below_palm)
    return ContourShape(mask, contour, (cx, cy), r, shape_histogram(d, bins))


def bhattacharyya(p: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Bhattacharyya distance ``sqrt(1 - sum sqrt(p q))`` of a histogram ``(B,)`` to each row
    of ``templates`` ``(C, B)``; all sum to 1. 0 for identical, 1 for disjoint histograms."""
    bc = np.sqrt(np.clip(p, 0, None)[None] * np.clip(templates, 0, None)).sum(1)
    return np.sqrt(np.clip(1.0 - bc, 0.0, None))


def distances_to_probs(distances: np.ndarray, temperature: float) -> np.ndarray:
    """``softmax(-d / temperature)`` over the last axis: the nearest template the most likely;
    a small temperature approaches the hard nearest-template decision."""
    z = -np.asarray(distances, dtype=np.float64) / temperature
    z -= z.max(-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


class ContourMatcher:
    """Templates ``(T, B)`` (one or more per class, ``template_classes`` ``(T,)``), and the
    temperature that turns distances into probabilities. A class's distance is that of its
    nearest template. ``predict(crop_rgb)`` blocks for about half a millisecond (64x64, one
    core)."""

    def __init__(self, classes: Sequence[str], templates: np.ndarray, temperature: float,
                 bins: int = HISTOGRAM_BINS, template_classes: Sequence[int] | None = None
                 ) -> None:
        t = np.asarray(templates, dtype=np.float64)
        tc = np.arange(len(classes)) if template_classes is None \
            else np.asarray(template_classes, dtype=np.int64)
        if t.ndim != 2 or t.shape[1] != bins or len(tc) != len(t):
            raise ValueError(f"templates have shape {t.shape} for {len(tc)} template classes; "
                             f"expected (T, {bins}) with one class per template (one histogram "
                             "per class without template_classes)")
        if set(tc.tolist()) != set(range(len(classes))):
            raise ValueError(f"template classes {sorted(set(tc.tolist()))} must cover every "
                             f"class 0..{len(classes) - 1}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.classes = tuple(classes)
        self.templates = t / t.sum(1, keepdims=True)
        self.template_classes = tc
        self.temperature = float(temperature)
        self.bins = bins

    @staticmethod
    def mean_templates(histograms: np.ndarray, y: np.ndarray, n_classes: int) -> np.ndarray:
        """Each class's mean histogram; a class with no example gets the uniform histogram."""
        h = np.asarray(histograms, dtype=np.float64)
        out = np.full((n_classes, h.shape[1]), 1.0 / h.shape[1])
        for c in range(n_classes):
            if (y == c).any():
                out[c] = h[y == c].mean(0)
        return out

    def distances(self, histogram: np.ndarray) -> np.ndarray:
        """Per class: the Bhattacharyya distance to its nearest template ``(C,)``."""
        d = bhattacharyya(histogram, self.templates)
        out = np.full(len(self.classes), np.inf)
        np.minimum.at(out, self.template_classes, d)
        return out

    def predict_histogram(self, histogram: np.ndarray) -> np.ndarray:
        return distances_to_probs(self.distances(histogram), self.temperature)

    def predict(self, crop_rgb: np.ndarray) -> np.ndarray | None:
        """Class probabilities ``(C,)`` for one RGB crop; None if no hand-sized skin region."""
        shape = contour_shape(crop_rgb, self.bins)
        return None if shape is None else self.predict_histogram(shape.histogram)
