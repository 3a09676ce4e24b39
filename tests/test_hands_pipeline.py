"""The palm + landmark pipeline around MediaPipe's networks (edge.hands): anchors, box decoding,
weighted NMS, ROI geometry on hand-made values; then the real networks on a real photo."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.hands import (
    MODELS_DIR,
    NUM_ANCHORS,
    PALM_ROI_SCALE,
    HandTracker,
    PalmDetection,
    RotatedRect,
    decode_boxes,
    keypoint_features,
    landmarks_roi,
    palm_roi,
    point_history_features,
    project_landmarks,
    rotation_from,
    sigmoid_scores,
    ssd_anchors,
    transform_rect,
    unletterbox,
    warp_to_tensor,
    weighted_nms,
)

# A photo with one hand, its labelled box (xmin, ymin, xmax, ymax) from labels.csv.
PHOTO = "1528664299.56_pic00000.jpg"


def test_anchors_count_order_and_values() -> None:
    a = ssd_anchors()
    assert a.shape == (NUM_ANCHORS, 2) == (2016, 2)
    # stride 8: 24 x 24 positions x 2 anchors; the three stride-16 layers share 12 x 12 x 6
    assert a[0].tolist() == a[1].tolist() == pytest.approx([0.5 / 24, 0.5 / 24])
    assert a[2].tolist() == pytest.approx([1.5 / 24, 0.5 / 24])
    assert a[1151].tolist() == pytest.approx([23.5 / 24, 23.5 / 24])
    assert a[1152].tolist() == pytest.approx([0.5 / 12, 0.5 / 12])
    assert (a[1152:1158] == a[1152]).all() and a[1158].tolist() == pytest.approx(
        [1.5 / 12, 0.5 / 12])
    assert a[-1].tolist() == pytest.approx([11.5 / 12, 11.5 / 12])


def test_decode_boxes_adds_offsets_in_input_pixels_to_anchor() -> None:
    raw = np.zeros((1, 18), np.float32)
    raw[0, :4] = [19.2, -9.6, 38.4, 19.2]  # +0.1, -0.05, w 0.2, h 0.1 of 192
    raw[0, 4:6] = [-96.0, 48.0]  # keypoint 0 at anchor + (-0.5, +0.25)
    boxes, kps = decode_boxes(raw, np.array([[0.5, 0.5]], np.float32))
    assert boxes[0].tolist() == pytest.approx([0.5, 0.4, 0.7, 0.5], abs=1e-6)
    assert kps.shape == (1, 7, 2)
    assert kps[0, 0].tolist() == pytest.approx([0.0, 0.75], abs=1e-6)
    assert kps[0, 1].tolist() == pytest.approx([0.5, 0.5], abs=1e-6)


def test_sigmoid_clips_logits() -> None:
    s = sigmoid_scores(np.array([-1e6, 0.0, 1e6], np.float32))
    assert np.isfinite(s).all()
    assert s[1] == pytest.approx(0.5) and s[0] < 1e-40 and s[2] == pytest.approx(1.0)


def test_weighted_nms_merges_overlaps_and_keeps_best_score() -> None:
    boxes = np.array([[0.1, 0.1, 0.3, 0.3],     # best
                      [0.12, 0.1, 0.32, 0.3],   # IoU ~0.82 with the best: merged
                      [0.6, 0.6, 0.8, 0.8],     # elsewhere: its own palm
                      [0.2, 0.1, 0.4, 0.3]],    # IoU 1/3 with the best, > 0.3: merged
                     np.float32)
    scores = np.array([0.9, 0.6, 0.7, 0.5], np.float32)
    kps = np.repeat(boxes[:, None, :2], 7, axis=1)
    dets = weighted_nms(scores, boxes, kps)
    assert [d.score for d in dets] == pytest.approx([0.9, 0.7])
    w = np.array([0.9, 0.6, 0.5])
    want = (boxes[[0, 1, 3]] * w[:, None]).sum(0) / w.sum()
    assert dets[0].box.tolist() == pytest.approx(want.tolist(), abs=1e-6)
    assert dets[0].keypoints[3].tolist() == pytest.approx(want[:2].tolist(), abs=1e-6)
    assert dets[1].box.tolist() == pytest.approx([0.6, 0.6, 0.8, 0.8])


def test_weighted_nms_keeps_boxes_at_or_below_threshold_apart() -> None:
    # IoU of two unit-high boxes offset by half their width: 1/3 > 0.3; by 0.6: 0.25 <= 0.3
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [0.6, 0.0, 1.6, 1.0]], np.float32)
    dets = weighted_nms(np.array([0.8, 0.7], np.float32), boxes, np.zeros((2, 7, 2)))
    assert len(dets) == 2


@pytest.mark.parametrize(("p1", "deg"), [((100, 100), 0.0), ((200, 200), 90.0),
                                          ((0, 200), -90.0), ((200, 100), 45.0)])
def test_rotation_turns_wrist_to_finger_vector_upright(p1: tuple[int, int], deg: float) -> None:
    # wrist at (100, 200); y points down, so (100, 100) is straight up
    assert math.degrees(rotation_from(np.array([100, 200]), np.array(p1))) == pytest.approx(deg)


def test_roi_shift_goes_towards_the_fingers_and_squares() -> None:
    up = transform_rect(RotatedRect(100, 100, 40, 20, 0.0), 2.0, -0.5)
    assert (up.cx, up.cy, up.width, up.height) == pytest.approx((100, 90, 80, 80))
    right = transform_rect(RotatedRect(100, 100, 40, 20, math.pi / 2), 1.0, -0.5)
    assert (right.cx, right.cy) == pytest.approx((110, 100))


def test_palm_roi_from_detection_in_a_640x480_image() -> None:
    # palm box 64 x 48 px centred at (320, 240); wrist below the middle-finger base
    kp = np.zeros((7, 2), np.float32)
    kp[0] = [0.5, 0.55]
    kp[2] = [0.5, 0.45]
    det = PalmDetection(0.9, np.array([0.45, 0.45, 0.55, 0.55], np.float32), kp)
    roi = palm_roi(det, 640, 480)
    side = 64 * PALM_ROI_SCALE
    assert roi.rotation == pytest.approx(0.0)
    assert (roi.cx, roi.cy, roi.width, roi.height) == pytest.approx((320, 240 - 24, side, side))


def test_unletterbox_maps_square_input_back_to_the_image() -> None:
    # 640 x 480 letterboxed into a square: 1/8 of the side is padding above and below
    det = PalmDetection(0.9, np.array([0.0, 0.125, 1.0, 0.875], np.float32),
                        np.full((7, 2), 0.5, np.float32))
    out = unletterbox(det, 0.0, 0.125)
    assert out.box.tolist() == pytest.approx([0.0, 0.0, 1.0, 1.0])
    assert out.keypoints[0].tolist() == pytest.approx([0.5, 0.5])


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(50, 600), cy=st.floats(50, 400), side=st.floats(20, 400),
       rot=st.floats(-math.pi, math.pi), u=st.floats(0, 224), v=st.floats(0, 224))
def test_projection_inverts_the_warp(cx: float, cy: float, side: float, rot: float, u: float,
                                     v: float) -> None:
    """A point of the 224 x 224 tensor projected back lands where the warp took it from."""
    rect = RotatedRect(cx, cy, side, side, rot)
    _, m = warp_to_tensor(np.zeros((480, 640, 3), np.uint8), rect, 224, cv2.BORDER_REPLICATE)
    src = cv2.perspectiveTransform(np.array([[[u, v]]], np.float64), np.linalg.inv(m))[0, 0]
    raw = np.zeros((21, 3))
    raw[0, :2] = [u, v]
    got = project_landmarks(raw.reshape(-1), rect)[0, :2]
    assert got.tolist() == pytest.approx(src.tolist(), abs=1e-3 * side + 1e-3)


def test_landmarks_roi_follows_the_hand_rotation() -> None:
    # an upright "hand" (fingers up) rotated by 30 degrees about (300, 300)
    rng = np.random.default_rng(0)
    lm = np.zeros((21, 3))
    lm[:, 0] = rng.uniform(-40, 40, 21)
    lm[:, 1] = rng.uniform(-120, 0, 21)
    lm[0, :2] = [0, 0]
    lm[5, :2], lm[9, :2], lm[13, :2] = [-20, -80], [0, -85], [20, -80]
    a = math.radians(30)
    rotm = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    lm[:, :2] = lm[:, :2] @ rotm.T + 300
    roi = landmarks_roi(lm)
    assert math.degrees(roi.rotation) == pytest.approx(30.0, abs=1e-6)
    assert roi.width == pytest.approx(roi.height)


def test_features_match_the_csv_layouts() -> None:
    lm = np.zeros((21, 3))
    lm[:, 0] = np.arange(21) + 10
    lm[:, 1] = 50 - np.arange(21)
    f = keypoint_features(lm)
    assert f.shape == (42,) and f[:2].tolist() == [0, 0]
    assert np.abs(f).max() == pytest.approx(1.0) and f[-2:].tolist() == pytest.approx([1, -1])
    pts = np.stack([np.arange(16) * 64.0, np.arange(16) * 48.0], 1) + 100
    ph = point_history_features(pts, 640, 480)
    assert ph.shape == (32,) and ph[:2].tolist() == [0, 0]
    assert ph[-2:].tolist() == pytest.approx([1.5, 1.5])


# --- the real networks ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def photo(shared_data: Path) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    root = shared_data / "hand-photos"
    with open(root / "labels.csv", newline="") as f:
        row = next(r for r in csv.DictReader(f) if r["filename"] == PHOTO)
    bgr = cv2.imread(str(root / "images" / PHOTO))
    box = (int(row["xmin"]), int(row["ymin"]), int(row["xmax"]), int(row["ymax"]))
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), box


def _iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_real_photo_hand_found_where_its_box_says(photo: tuple[np.ndarray, tuple]) -> None:
    image, box = photo
    tracker = HandTracker(static=True)
    hands = tracker.process(image)
    assert len(hands) == 1
    hand = hands[0]
    assert hand.landmarks.shape == (21, 3) and hand.presence > 0.9
    assert hand.palm is not None and hand.palm.score > 0.5
    # the labelled box is drawn loosely around the hand and forearm; the landmarks span the hand
    assert _iou(hand.bbox(), box) > 0.6
    x0, y0, x1, y1 = hand.bbox()
    assert box[0] - 10 <= x0 and x1 <= box[2] + 10 and box[1] - 10 <= y0 and y1 <= box[3] + 10
    assert hand.handedness in ("left", "right")


@pytest.mark.parametrize("landmark_file", ["hand_landmark_full.onnx",
                                           "hand_landmark_full_int8.onnx"])
def test_tracking_skips_the_detector_and_recovers_after_loss(
        photo: tuple[np.ndarray, tuple], landmark_file: str) -> None:
    image, _ = photo
    tracker = HandTracker(landmark_model=MODELS_DIR / landmark_file)
    first = tracker.process_one(image)
    second = tracker.process_one(image)
    assert first is not None and second is not None
    assert not first.tracked and second.tracked
    assert tracker.stats.detections_run == 1
    # the same image tracked: the landmarks stay on the hand
    assert np.abs(second.landmarks[:, :2] - first.landmarks[:, :2]).mean() < 5.0
    assert tracker.process_one(np.zeros_like(image)) is None  # hand gone
    assert tracker.stats.lost == 1
    # a region beside the hand holds none: presence must drop there too
    off = replace(second.roi, cx=second.roi.cx + 1.2 * second.roi.width)
    assert tracker.landmarks.run(image, off)[1] < 0.5
    again = tracker.process_one(image)
    assert again is not None and not again.tracked
    assert tracker.stats.detections_run == 3


def test_mirrored_flag_flips_handedness(photo: tuple[np.ndarray, tuple]) -> None:
    image, _ = photo
    plain = HandTracker(static=True).process_one(image)
    mirror = HandTracker(static=True, mirrored=True).process_one(image)
    assert plain is not None and mirror is not None
    assert {plain.handedness, mirror.handedness} == {"left", "right"}


def test_rejects_non_rgb_uint8() -> None:
    with pytest.raises(ValueError, match="RGB uint8"):
        HandTracker(static=True).process(np.zeros((48, 64), np.float32))
