"""Hand crops (edge.crops) and the contour feature (edge.contour) on hand-made inputs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.contour import (
    ContourMatcher,
    bhattacharyya,
    centre_distances,
    distances_to_probs,
    drop_wrist_slopes,
    inscribed_circle,
    outer_contour,
    shape_histogram,
    shape_of_mask,
    skin_mask,
)
from edge.crops import BOX_SCALE, box_rect, crop_hand, crop_tensor, jitter_rect
from edge.hands import HandResult, RotatedRect
from edge.image_models import HandView
from export.crops_cnn import augmented_crops


def gradient_image(h: int = 240, w: int = 320) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    img = np.stack([xx * 255 // (w - 1), yy * 255 // (h - 1), (xx + yy) % 256], -1)
    return img.astype(np.uint8)


def hand_at(rect: RotatedRect) -> HandResult:
    return HandResult(np.zeros((21, 3)), 1.0, "right", 1.0, rect)


def test_training_and_runtime_crops_are_one_function() -> None:
    """The training set builder (copy 0, unjittered) and the run-time view cut the same pixels
    from the same region, byte for byte: there is one crop function."""
    img = gradient_image()
    rect = RotatedRect(150.0, 110.0, 90.0, 90.0, 0.3)
    training = augmented_crops([lambda: img], [rect], copies=1, seed=0)[0, 0]
    runtime = HandView(img, hand_at(rect)).crop
    assert training.dtype == runtime.dtype == np.uint8
    assert np.array_equal(training, runtime)
    assert np.array_equal(runtime, crop_hand(img, rect))


def test_box_region_is_the_scaled_square_about_the_box() -> None:
    r = box_rect((100, 50, 160, 250))
    assert (r.cx, r.cy) == (130.0, 150.0)
    assert r.width == r.height == pytest.approx(200 * BOX_SCALE)
    assert r.rotation == 0.0
    with pytest.raises(ValueError, match="xmax > xmin"):
        box_rect((10, 10, 10, 20))


def test_unrotated_crop_is_the_resized_region() -> None:
    img = gradient_image()
    crop = crop_hand(img, RotatedRect(160.0, 120.0, 128.0, 128.0, 0.0), 64)
    ref = cv2.resize(img[56:184, 96:224], (64, 64), interpolation=cv2.INTER_AREA)
    assert np.abs(crop.astype(int) - ref.astype(int)).mean() < 3


def test_rotation_turns_the_region_up() -> None:
    """A region turned by 180 degrees is the unturned crop upside down and mirrored."""
    img = gradient_image()
    a = crop_hand(img, RotatedRect(160.0, 120.0, 100.0, 100.0, 0.0))
    b = crop_hand(img, RotatedRect(160.0, 120.0, 100.0, 100.0, math.pi))
    assert np.abs(np.rot90(a, 2).astype(int) - b.astype(int)).mean() < 4


def test_jitter_moves_along_the_regions_own_axes() -> None:
    r = RotatedRect(100.0, 100.0, 50.0, 50.0, math.pi / 2)
    j = jitter_rect(r, (0.2, 0.0), 1.5, 0.1)
    # x of a rect turned by 90 degrees points down the image (y grows).
    assert (j.cx, j.cy) == pytest.approx((100.0, 110.0))
    assert j.width == pytest.approx(75.0) and j.rotation == pytest.approx(math.pi / 2 + 0.1)


def test_crop_tensor_is_nchw_unit_range() -> None:
    x = crop_tensor(np.full((2, 8, 8, 3), 255, np.uint8))
    assert x.shape == (2, 3, 8, 8) and x.dtype == np.float32 and float(x.max()) == 1.0


def test_crop_refuses_a_non_rgb_image() -> None:
    with pytest.raises(ValueError, match="RGB uint8"):
        crop_hand(np.zeros((10, 10), np.uint8), RotatedRect(5, 5, 4, 4, 0))


# --- contour feature on hand-made binary shapes ----------------------------------------------
def square_mask() -> np.ndarray:
    m = np.zeros((64, 64), np.uint8)
    m[20:41, 20:41] = 255  # 21 x 21 pixels, centre (30, 30)
    return m


def test_square_inscribed_circle_and_vertex_distances() -> None:
    m = square_mask()
    cx, cy, r = inscribed_circle(m)
    # Centre pixel (30, 30); the nearest background pixel is 11 px away (x = 19 or 41).
    assert (cx, cy, r) == (30.0, 30.0, pytest.approx(11.0))
    contour = outer_contour(m)
    assert len(contour) == 80  # the 21 x 21 square's boundary pixels
    d = centre_distances(contour, (cx, cy))
    # Starts at the lowest vertex nearest the centre's x: (30, 40), 10 px below the centre.
    assert d[0] == pytest.approx(10.0)
    assert d.min() == pytest.approx(10.0)  # mid-points of the four sides
    assert d.max() == pytest.approx(math.hypot(10, 10))  # the four corners
    assert int(np.isclose(d, math.hypot(10, 10)).sum()) == 4


def test_finger_shape_inscribed_circle_stays_in_the_palm() -> None:
    """A palm (the square) with one raised finger (5 px wide, up to y = 5)."""
    m = square_mask()
    m[5:20, 28:33] = 255
    s = shape_of_mask(m, bins=16)
    assert s.centre == (30.0, 30.0) and s.radius == pytest.approx(11.0)
    d = centre_distances(s.contour, s.centre)
    assert d.max() == pytest.approx(math.hypot(2, 25))  # fingertip corners (28|32, 5)
    # The fingertip is the histogram's peak, in its middle (the contour from the wrist round
    # the hand and back): the finger is opposite the wrist.
    peak = int(s.histogram.argmax())
    assert 4 <= peak <= 11
    assert s.histogram.sum() == pytest.approx(1.0)


def test_drop_wrist_slopes_cuts_first_downslope_and_last_upslope() -> None:
    d = np.array([5, 6, 7, 4, 3, 2, 8, 9, 8, 2, 3, 4, 7, 6, 5], float)
    assert drop_wrist_slopes(d, smooth=1).tolist() == [2, 8, 9, 8, 2]
    # Slopes run only over allowed vertices (below the palm): here they stop at index 4 / 11.
    allowed = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1], bool)
    assert drop_wrist_slopes(d, allowed, smooth=1).tolist() == [3, 2, 8, 9, 8, 2, 3, 4]
    # Nothing would remain of a single slope: the profile is kept whole.
    mono = np.arange(10.0)
    assert drop_wrist_slopes(mono, smooth=1).tolist() == mono.tolist()


def test_histogram_bhattacharyya_and_probabilities() -> None:
    assert shape_histogram(np.full(100, 3.0), bins=10) == pytest.approx(np.full(10, 0.1))
    p = np.array([0.5, 0.5, 0.0, 0.0])
    t = np.array([[0.5, 0.5, 0, 0], [0, 0, 0.5, 0.5], [0.25, 0.25, 0.25, 0.25]])
    d = bhattacharyya(p, t)
    assert d[0] == pytest.approx(0.0, abs=1e-7) and d[1] == pytest.approx(1.0)
    assert 0 < d[2] < 1
    probs = distances_to_probs(d, 0.1)
    assert probs.sum() == pytest.approx(1.0) and probs.argmax() == 0
    assert (np.diff(probs[[0, 2, 1]]) < 0).all()  # nearer template, more likely


def test_matcher_picks_the_nearest_template() -> None:
    finger = square_mask()
    finger[5:20, 28:33] = 255
    h_fist = shape_of_mask(square_mask()).histogram
    h_one = shape_of_mask(finger).histogram
    m = ContourMatcher(("fist", "one"), np.stack([h_fist, h_one]), 0.01)
    assert m.predict_histogram(h_one).argmax() == 1
    assert m.predict_histogram(h_fist).argmax() == 0
    with pytest.raises(ValueError, match="one histogram\nper class|one class per template"):
        ContourMatcher(("a", "b", "c"), np.stack([h_fist, h_one]), 0.01)
    # Several templates per class: a class's distance is its nearest template's.
    two = ContourMatcher(("fist", "one"), np.stack([h_fist, np.full_like(h_one, 1 / len(h_one)),
                                                    h_one]), 0.01, template_classes=[0, 1, 1])
    assert two.distances(h_one)[1] == pytest.approx(0.0, abs=1e-7)
    assert two.distances(h_fist)[0] == pytest.approx(0.0, abs=1e-7)


def test_skin_mask_finds_a_hand_coloured_blob_on_a_wall() -> None:
    """A skin-toned disc on a beige-grey wall: the crop's own colour models separate them."""
    crop = np.empty((64, 64, 3), np.uint8)
    crop[:] = (170, 165, 150)  # wall
    cv2.circle(crop, (32, 34), 18, (200, 140, 120), -1)  # hand
    m = skin_mask(crop)
    disc = np.zeros((64, 64), np.uint8)
    cv2.circle(disc, (32, 34), 18, 255, -1)
    inter = ((m > 0) & (disc > 0)).sum()
    union = ((m > 0) | (disc > 0)).sum()
    assert inter / union > 0.9
