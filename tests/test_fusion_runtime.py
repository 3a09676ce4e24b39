"""The fusion rules (one code for training and run time), their choice by nested
cross-validation, and the runtime model kinds ``image`` / ``fusion`` that ``edge-run`` loads."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomllib
from test_fusion import contour_model, fusion_model, hand_view

from edge.errors import ModelError
from edge.image_models import (
    FrameRecogniser,
    FusedRecogniser,
    HandView,
    fuse,
    load_recogniser,
    tracker_for,
)
from edge.inference import load_recogniser as runtime_recogniser
from export.crops_train import choose_fusion

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "models"
NAN = [math.nan, math.nan]


def test_mean_leaves_out_a_member_without_output() -> None:
    probs = np.array([[[0.6, 0.4], [0.2, 0.8]], [[0.0, 1.0], NAN]])  # (M=2, n=2, C=2)
    out = fuse(probs, np.array([0.25, 0.75]), "mean")
    assert out[0] == pytest.approx([0.15, 0.85])  # 0.25 * (0.6, 0.4) + 0.75 * (0, 1)
    assert out[1] == pytest.approx([0.2, 0.8])  # the second member gave nothing


def test_log_pool_lets_a_sure_member_veto_a_class() -> None:
    probs = np.array([[[0.9, 0.1]], [[0.0, 1.0]]])
    w = np.array([0.7, 0.3])
    assert fuse(probs, w, "mean")[0].argmax() == 0
    # exp(0.7 log 0.9 + 0.3 log 1e-6) against exp(0.7 log 0.1 + 0.3 log 1)
    a, b = 0.9 ** 0.7 * 1e-6 ** 0.3, 0.1 ** 0.7
    assert fuse(probs, w, "log")[0] == pytest.approx([a / (a + b), b / (a + b)])


def test_gated_rule_trusts_the_first_member_only_when_it_is_sure() -> None:
    probs = np.array([[[0.85, 0.15], [0.55, 0.45]], [[0.1, 0.9], [0.1, 0.9]]])
    out = fuse(probs, np.array([0.5, 0.5]), "gated", gate=0.8)
    assert out[0] == pytest.approx([0.85, 0.15])  # sure: the first member alone
    assert out[1] == pytest.approx([0.325, 0.675])  # unsure: the mean
    assert np.isnan(fuse(np.full((2, 1, 2), math.nan), np.array([0.5, 0.5]), "mean")).all()
    with pytest.raises(ValueError, match="expected one of"):
        fuse(probs, np.array([0.5, 0.5]), "max")


def test_nested_choice_scores_each_rule_on_folds_it_was_not_chosen_on() -> None:
    """Member 0 is right on every photo but sure of none; member 1 is right on the even
    photos only: the mean must lean on member 0, and every rule's nested accuracy is counted
    over all photos, the photos without a hand (two here) wrong."""
    rng = np.random.default_rng(0)
    n, c = 60, 3
    y = rng.integers(0, c, n)
    p0 = np.full((n, c), 0.3)
    p0[np.arange(n), y] = 0.4
    p1 = np.full((n, c), 0.05)
    wrong = (y + 1) % c
    p1[np.arange(n), np.where(np.arange(n) % 2 == 0, y, wrong)] = 0.9
    stack = np.stack([p0, p1, np.full((n, c), 1 / c)])
    rule, weights, _, table, _ = choose_fusion(stack, y, np.arange(n) % 3, n + 2)
    assert rule == "mean" and weights["landmarks"] > weights["image"]
    assert [r["rule"] for r in table] == ["mean", "log", "gated"]
    assert all(r["nested_cv_accuracy"] <= n / (n + 2) for r in table)
    assert table[0]["nested_cv_accuracy"] == round(n / (n + 2), 4)  # rounded in the table


def test_rule_and_gate_are_read_from_the_manifest(tmp_path: Path) -> None:
    contour_model(tmp_path / "a", 1)
    contour_model(tmp_path / "b", 2)
    folder = fusion_model(tmp_path / "f", [("contour", "../a", 0.5), ("contour", "../b", 0.5)])
    m = json.loads((folder / "manifest.json").read_text())
    m["rule"] = {"name": "gated", "gate": 0.7}
    (folder / "manifest.json").write_text(json.dumps(m))
    fused = load_recogniser(folder)
    assert isinstance(fused, FusedRecogniser) and (fused.rule, fused.gate) == ("gated", 0.7)
    view = hand_view()
    p, outputs = fused.predict_members(view)
    assert p is not None and all(o is not None for o in outputs)
    m["rule"] = {"name": "vote"}
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelError, match="field 'rule'"):
        load_recogniser(folder)


def test_edge_run_loads_the_fusion_as_a_frame_recogniser() -> None:
    r = runtime_recogniser(MODELS / "hand-fusion", "int8")
    assert isinstance(r, FrameRecogniser) and r.kind == "fusion"
    assert r.classes == ("0", "1", "2", "3", "4", "5", "none")
    p = r.predict(np.zeros((480, 640, 3), np.uint8))  # no hand: one-hot none
    assert p.tolist() == [0, 0, 0, 0, 0, 0, 1]
    assert "1 frames, 0 with a hand" in r.run_summary()
    assert isinstance(runtime_recogniser(MODELS / "hand-crops", "fp32"), FrameRecogniser)


@pytest.fixture
def models_copy(tmp_path: Path) -> Path:
    """A models/ folder whose members link the shipped ones and whose fusion is a copy."""
    root = tmp_path / "models"
    root.mkdir()
    for name in ("hands", "hand-fingers", "hand-crops", "hand-contour"):
        (root / name).symlink_to(MODELS / name)
    (root / "hand-fusion").mkdir()
    shutil.copy(MODELS / "hand-fusion" / "manifest.json", root / "hand-fusion")
    return root / "hand-fusion"


def _edit(folder: Path, change) -> None:
    m = json.loads((folder / "manifest.json").read_text())
    change(m)
    (folder / "manifest.json").write_text(json.dumps(m))


def test_a_graph_that_is_not_the_one_scored_is_refused(models_copy: Path) -> None:
    assert isinstance(runtime_recogniser(models_copy, "int8"), FrameRecogniser)

    def other_cnn(m: dict) -> None:
        m["models"]["int8"]["chain"][3]["sha256"] = "0" * 64

    _edit(models_copy, other_cnn)
    with pytest.raises(ModelError, match="cnn_int8.onnx: sha256"):
        runtime_recogniser(models_copy, "int8")


def test_a_chain_out_of_order_or_an_unfit_int8_is_refused(models_copy: Path) -> None:
    def swap(m: dict) -> None:  # the SVM before the landmark network
        chain = m["models"]["fp32"]["chain"]
        chain[1], chain[2] = chain[2], chain[1]

    _edit(models_copy, swap)
    with pytest.raises(ModelError, match="chain roles"):
        runtime_recogniser(models_copy, "fp32")
    _edit(models_copy, lambda m: m["models"]["int8"].update(fit=False))
    with pytest.raises(ModelError, match="unfit"):
        runtime_recogniser(models_copy, "int8")


def test_a_frame_gets_the_fused_probabilities_of_its_hand(shared_data: Path) -> None:
    """A held-out photo through edge-run's recogniser equals the fusion on the tracker's hand
    in that frame (same code, same process), with 0 for none; the summary counts the hand."""
    demo = tomllib.loads((REPO / "profiles" / "camera-demo-script.toml").read_text())
    seg = next(s for s in demo["segment"] if s["label"] == "3")
    bgr = cv2.imread(str(shared_data / "hand-photos" / seg["file"]))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    r = runtime_recogniser(MODELS / "hand-fusion", "int8")
    p = r.predict(rgb)
    hand = tracker_for(MODELS / "hand-fusion").process_one(rgb)
    assert hand is not None and r.last_hand is not None
    fused = load_recogniser(MODELS / "hand-fusion", "int8").predict_view(HandView(rgb, hand))
    assert fused is not None
    assert p[:-1] == pytest.approx(fused, abs=1e-6) and p[-1] == 0
    assert r.classes[int(np.argmax(p))] == "3"
    assert "1 frames, 1 with a hand" in r.run_summary()
