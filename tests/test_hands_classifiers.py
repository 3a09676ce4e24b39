"""The shipped hand classifiers (models/hand-*): manifests verified, held-out rows classified,
and ``edge-eval --pipeline landmarks|photos --json`` printing the EMG evaluation's shape."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ModelError
from edge.hand_models import (
    LandmarkClassifier,
    load_hand_manifest,
    parse_hand_manifest,
    tracker_from_manifest,
)
from export.evaluate import main as edge_eval
from export.hands_data import (
    KEYPOINT_CLASSES,
    load_feature_csv,
    row_groups,
    stratified_split,
)

REPO = Path(__file__).resolve().parents[1]
SHAPE = REPO / "models" / "hand-shape"
FINGERS = REPO / "models" / "hand-fingers"
TRAJECTORY = REPO / "models" / "hand-trajectory"


def test_manifests_are_v2_chains_with_verified_files() -> None:
    for folder, kind in ((SHAPE, "landmarks"), (FINGERS, "landmarks"),
                         (TRAJECTORY, "trajectory")):
        m = load_hand_manifest(folder)
        assert m.raw["schema_version"] == 2 and m.kind == kind
        assert list(m.chain) == ["palm_detection", "hand_landmark", "classifier"]
        clf = LandmarkClassifier.from_manifest(folder)
        assert clf.classes == m.classes


def test_a_changed_file_is_refused(tmp_path: Path) -> None:
    # A models/ folder of its own: the shared networks in a sibling folder, as in the repo.
    data = json.loads((SHAPE / "manifest.json").read_text())
    (tmp_path / "hands").symlink_to((SHAPE.parent / "hands").resolve())
    folder = tmp_path / "shape"
    folder.mkdir()
    shutil.copy(SHAPE / "classifier.onnx", folder / "classifier.onnx")
    data["chain"][2]["sha256"] = "0" * 64
    (folder / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(ModelError, match="sha256"):
        LandmarkClassifier.from_manifest(folder)


@pytest.mark.parametrize("file", ["/work/models/hands/palm_detection_full.onnx",
                                  "../../hands/palm_detection_full.onnx",
                                  "../hands/sub/palm_detection_full.onnx"])
def test_a_chain_file_outside_models_is_refused(file: str) -> None:
    data = json.loads((SHAPE / "manifest.json").read_text())
    data["chain"][0]["file"] = file
    with pytest.raises(ModelError, match=r"chain\[0\].file' must be a file name beside"):
        parse_hand_manifest(data, SHAPE / "manifest.json")


def test_manifest_errors_name_the_field() -> None:
    data = json.loads((SHAPE / "manifest.json").read_text())
    with pytest.raises(ModelError, match="'kind'"):
        parse_hand_manifest({**data, "kind": "emg"}, SHAPE / "manifest.json")
    with pytest.raises(ModelError, match="'chain'"):
        parse_hand_manifest({**data, "chain": data["chain"][::-1]}, SHAPE / "manifest.json")
    with pytest.raises(ModelError, match="schema_version"):
        parse_hand_manifest({**data, "schema_version": 1}, SHAPE / "manifest.json")


def test_hand_shape_on_held_out_rows(shared_data: Path) -> None:
    path = shared_data / "hand-landmarks" / "keypoint.csv"
    x, y = load_feature_csv(path, 42, len(KEYPOINT_CLASSES))
    seed = load_hand_manifest(SHAPE).raw["training"]["seed"]
    test = stratified_split(y, row_groups(len(y)), seed)[2]
    clf = LandmarkClassifier.from_manifest(SHAPE)
    probs = clf.predict_features(x[test])
    assert probs.shape == (len(test), 3)
    assert np.allclose(probs.sum(1), 1.0, atol=1e-4)
    assert (probs.argmax(1) == y[test]).mean() > 0.95
    # a mirrored hand is the same shape (trained with mirrored copies)
    mirrored = x[test].copy()
    mirrored[:, 0::2] *= -1
    assert (clf.predict_features(mirrored).argmax(1) == y[test]).mean() > 0.95


def test_trajectory_api_refuses_the_wrong_kind() -> None:
    shape = LandmarkClassifier.from_manifest(SHAPE)
    traj = LandmarkClassifier.from_manifest(TRAJECTORY)
    with pytest.raises(ValueError, match=r"landmarks model: use predict\(\)"):
        shape.predict_trajectory(np.zeros((16, 2)), 640, 480)
    with pytest.raises(ValueError, match="use predict_trajectory"):
        traj.predict(np.zeros((21, 3)))
    still = traj.predict_trajectory(np.full((16, 2), 320.0), 640, 480)
    assert traj.classes[int(still.argmax())] == "stop"


def _eval_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert edge_eval(list(args) + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_landmarks_json_scores_only_test_rows(shared_data: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = shared_data / "hand-landmarks" / "keypoint.csv"
    out = _eval_json(capsys, "--pipeline", "landmarks", "--model", str(SHAPE),
                     "--dataset", str(path))
    r = out["fp32"]
    _, y = load_feature_csv(path, 42, 3)
    assert r["windows"] == len(stratified_split(y, row_groups(len(y)), 0)[2])
    assert set(r["per_class"]) == set(KEYPOINT_CLASSES)
    assert set(r["per_class"]["pointing"]) == {"precision", "recall", "f1", "support"}
    assert np.asarray(r["confusion"]).shape == (3, 3)
    assert 0.95 < r["mean"] <= 1.0 and out["pipeline"] == "landmarks"


def test_eval_photos_json_counts_missed_hands_as_wrong(
        shared_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a small photo folder (images linked, not copied) with one black frame: no hand there
    src = shared_data / "hand-photos"
    with open(src / "labels.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    pick = [r for r in rows if r["filename"].startswith("1528664299.56_pic0000")][:3]
    (tmp_path / "images").mkdir()
    for r in pick:
        (tmp_path / "images" / r["filename"]).symlink_to(src / "images" / r["filename"])
    import cv2

    cv2.imwrite(str(tmp_path / "images" / "black.jpg"), np.zeros((480, 640, 3), np.uint8))
    black = {**pick[0], "filename": "black.jpg"}
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(pick + [black])
    out = _eval_json(capsys, "--pipeline", "photos", "--model", str(FINGERS),
                     "--dataset", str(tmp_path))
    r = out["fp32"]
    assert r["windows"] == 4 and r["detection_rate"] == pytest.approx(0.75)
    assert r["missed"] == 1 and r["mean"] <= 0.75
    assert np.asarray(r["confusion"]).shape == (6, 6)


def test_tracker_from_manifest_uses_the_chain() -> None:
    t = tracker_from_manifest(FINGERS, static=True)
    assert t.static and t.max_hands == 1


def test_int8_landmarks_only_when_gated(tmp_path: Path) -> None:
    from edge.hand_models import INT8_GATE_NAME, int8_landmark_model
    from edge.hands import MODELS_DIR

    assert int8_landmark_model().name == "hand_landmark_full_int8.onnx"
    t = tracker_from_manifest(FINGERS, "int8", static=True)
    assert t.landmarks.session is not None
    gate = json.loads((MODELS_DIR / INT8_GATE_NAME).read_text())
    (tmp_path / gate["int8_file"]).write_bytes(b"not the gated file")
    (tmp_path / INT8_GATE_NAME).write_text(json.dumps(gate))
    with pytest.raises(ModelError, match="not the file"):
        int8_landmark_model(tmp_path)
    (tmp_path / INT8_GATE_NAME).write_text(json.dumps({**gate, "fit": False}))
    with pytest.raises(ModelError, match="failed its gate"):
        int8_landmark_model(tmp_path)
    with pytest.raises(ModelError, match="not found"):
        int8_landmark_model(tmp_path / "nowhere")
