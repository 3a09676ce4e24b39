"""The fusion reads its weights from its manifest and averages its members with them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.contour import HISTOGRAM_BINS
from edge.errors import ModelError
from edge.hands import HandResult, RotatedRect
from edge.image_models import (
    RECOGNISER_KINDS,
    ContourRecogniser,
    FusedRecogniser,
    HandView,
    LandmarkRecogniser,
    load_recogniser,
)

REPO = Path(__file__).resolve().parent.parent
CLASSES = ["0", "1", "2", "3", "4", "5"]


def contour_model(folder: Path, seed: int) -> Path:
    folder.mkdir()
    t = np.random.default_rng(seed).random((len(CLASSES), HISTOGRAM_BINS)) + 0.1
    (folder / "manifest.json").write_text(json.dumps({
        "schema_version": 2, "kind": "contour", "classes": CLASSES, "tracker": "../x",
        "preprocessing": {"size": 64, "bins": HISTOGRAM_BINS},
        "templates": (t / t.sum(1, keepdims=True)).tolist(), "temperature": 0.02}))
    return folder


def fusion_model(folder: Path, members: list[tuple[str, str, float]]) -> Path:
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({
        "schema_version": 2, "kind": "fusion", "classes": CLASSES,
        "members": [{"kind": k, "model": m, "weight": w} for k, m, w in members]}))
    return folder


def hand_view() -> HandView:
    """A skin-toned hand-like blob (palm and two fingers) on a wall, the ROI about it."""
    img = np.empty((200, 200, 3), np.uint8)
    img[:] = (160, 170, 175)
    cv2.circle(img, (100, 120), 30, (205, 150, 125), -1)
    cv2.rectangle(img, (85, 50), (95, 110), (205, 150, 125), -1)
    cv2.rectangle(img, (105, 45), (115, 110), (205, 150, 125), -1)
    lm = np.zeros((21, 3))
    lm[:, 0] = np.linspace(70, 130, 21)
    lm[:, 1] = np.linspace(150, 50, 21)
    return HandView(img, HandResult(lm, 1.0, "right", 1.0, RotatedRect(100, 100, 120, 120, 0)))


def test_weights_come_from_the_manifest_and_weight_the_average(tmp_path: Path) -> None:
    a = contour_model(tmp_path / "a", 1)
    b = contour_model(tmp_path / "b", 2)
    fused = load_recogniser(fusion_model(tmp_path / "f", [("contour", "../a", 0.3),
                                                          ("contour", "../b", 0.7)]))
    assert isinstance(fused, FusedRecogniser)
    assert fused.weights == [("contour", 0.3), ("contour", 0.7)]
    view = hand_view()
    pa, pb = ContourRecogniser(a).predict_view(view), ContourRecogniser(b).predict_view(view)
    assert pa is not None and pb is not None and not np.allclose(pa, pb)
    assert fused.predict_view(view) == pytest.approx(0.3 * pa + 0.7 * pb)


def test_member_without_output_leaves_the_others(tmp_path: Path) -> None:
    """On a frame with no skin the contour matcher sees nothing; the landmark member's
    probabilities are then the fusion's, its weight renormalised to 1."""
    contour_model(tmp_path / "c", 1)
    fused = load_recogniser(fusion_model(tmp_path / "f", [
        ("landmarks", str(REPO / "models" / "hand-fingers"), 0.4), ("contour", "../c", 0.6)]))
    view = hand_view()
    blank = HandView(np.full_like(view.frame_rgb, 128), view.hand)
    assert fused.members[1][0].predict_view(blank) is None
    lm = LandmarkRecogniser(REPO / "models" / "hand-fingers").predict_view(blank)
    assert fused.predict_view(blank) == pytest.approx(lm)


def test_bad_weights_and_kinds_are_refused(tmp_path: Path) -> None:
    contour_model(tmp_path / "c", 1)
    with pytest.raises(ModelError, match="sum to 0.9"):
        load_recogniser(fusion_model(tmp_path / "f1", [("contour", "../c", 0.9)]))
    with pytest.raises(ModelError, match="kind contour, the fusion says 'image'"):
        load_recogniser(fusion_model(tmp_path / "f2", [("image", "../c", 1.0)]))
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "manifest.json").write_text(json.dumps(
        {"schema_version": 2, "kind": "trajectory", "classes": CLASSES}))
    with pytest.raises(ModelError, match="expected one of"):
        load_recogniser(tmp_path / "t")
    assert set(RECOGNISER_KINDS) == {"landmarks", "image", "contour", "fusion"}
