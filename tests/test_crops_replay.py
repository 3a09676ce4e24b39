"""A recorded session replayed as a camera stream: tracking, the fused recogniser, the decision
layer and the gesture map, in process; the commands come from the fusion's probabilities."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.commands import CartesianStep, GripperCommand, JointJog, Stop
from edge.crops import crop_hand
from edge.decision import NS_PER_S, DecisionConfig, DecisionLayer
from edge.image_models import (
    CnnRecogniser,
    FusedRecogniser,
    HandView,
    load_recogniser,
    tracker_for,
)
from edge.mapping import DriveLimits, GestureMapper
from export.hands_data import load_photos

REPO = Path(__file__).resolve().parent.parent
FUSION = REPO / "models" / "hand-fusion"
SESSION = "1528664299.56_pic"
#: The first 79 photos of this session hold four, three, two, one and no raised fingers, in
#: runs of 27, 15, 6, 6 and 25 consecutive frames.
FRAMES = 79
FRAME_NS = NS_PER_S // 10  # the photos are every few video frames: about 10 per second


@pytest.fixture(scope="module")
def session(shared_data: Path) -> list[tuple[np.ndarray, str]]:
    root = shared_data / "hand-photos"
    photos = [p for p in load_photos(root) if p.filename.startswith(SESSION)][:FRAMES]
    return [(cv2.cvtColor(cv2.imread(str(root / "images" / p.filename)), cv2.COLOR_BGR2RGB),
             str(p.fingers)) for p in photos]


def test_replayed_session_commands_come_from_the_fusion(session) -> None:
    fusion = load_recogniser(FUSION)
    assert isinstance(fusion, FusedRecogniser)
    tracker = tracker_for(FUSION)  # tracking mode: the detector runs only when a hand is lost
    layer = DecisionLayer(DecisionConfig(labels=fusion.classes, vote_window=3, repeat_s=0.0))
    actions = {"0": GripperCommand(1.0), "1": JointJog("shoulder_pan", math.radians(5)),
               "2": CartesianStep("z", 0.01), "3": CartesianStep("z", -0.01), "4": Stop(),
               "5": GripperCommand(0.0)}
    mapper = GestureMapper(actions, DriveLimits())
    fired: list[tuple[int, str, object]] = []
    fused_argmax: list[str | None] = []
    for k, (frame, _) in enumerate(session):
        t = k * FRAME_NS
        hand = tracker.process_one(frame)
        probs = None if hand is None else fusion.predict_view(HandView(frame, hand))
        fused_argmax.append(None if probs is None else fusion.classes[int(np.argmax(probs))])
        if probs is None:
            continue
        v = layer.update(t, probs)
        if v.fire is not None:
            fired.append((k, v.fire, mapper.command(v.fire, t)))
    assert tracker.stats.detections_run < len(session) / 2, "tracking should carry the hand"
    gestures = [g for _, g, _ in fired]
    # The runs of four, three and no fingers each fire their command, in the recorded order.
    order = [gestures.index(g) for g in ("4", "3", "0")]
    assert order == sorted(order), gestures
    labels = [lab for _, lab in session]
    for k, g, cmd in fired:
        assert cmd == actions[g]
        # A firing is the fusion's own recent output, and the gesture shown then.
        assert g in fused_argmax[max(0, k - 2): k + 1]
        assert g in labels[max(0, k - 3): k + 1], (k, g, labels[max(0, k - 3): k + 1])
    assert any(isinstance(c, GripperCommand) and c.position == 1.0 for _, _, c in fired)


def test_shipped_cnn_runs_the_crop_of_the_roi(session) -> None:
    """The CNN recogniser's input is exactly crop_hand(frame, roi), and int8 follows fp32."""
    tracker = tracker_for(FUSION, static=True)
    fp32 = CnnRecogniser(REPO / "models" / "hand-crops", "fp32")
    int8 = CnnRecogniser(REPO / "models" / "hand-crops", "int8", force=True)
    agree = 0
    n = 0
    for frame, _ in session[::8]:
        hand = tracker.process_one(frame)
        if hand is None:
            continue
        view = HandView(frame, hand)
        p = fp32.predict_view(view)
        assert p == pytest.approx(fp32.predict_crops(crop_hand(frame, hand.roi)[None])[0])
        assert p.sum() == pytest.approx(1.0, abs=1e-5)
        agree += int(np.argmax(int8.predict_view(view)) == np.argmax(p))
        n += 1
    assert n >= 8 and agree >= n - 1


def test_edge_eval_photos_json_has_one_shape_for_every_kind(shared_data: Path, tmp_path: Path,
                                                          capsys) -> None:
    """``edge-eval --pipeline photos --json`` on a small photo folder (not the training file,
    so every photo is scored) for each kind: the same keys, a missed hand counted wrong."""
    import csv
    import json

    from export.evaluate import main as edge_eval

    src = shared_data / "hand-photos"
    with open(src / "labels.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["filename"].startswith(SESSION)][:6]
    (tmp_path / "images").mkdir()
    for r in rows:
        (tmp_path / "images" / r["filename"]).symlink_to(src / "images" / r["filename"])
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    shapes = {}
    for name in ("hand-fingers", "hand-crops", "hand-contour", "hand-fusion"):
        assert edge_eval(["--pipeline", "photos", "--model", str(REPO / "models" / name),
                          "--dataset", str(tmp_path), "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        variant = next(k for k, v in out.items() if isinstance(v, dict) and "mean" in v)
        r = out[variant]
        assert r["windows"] == len(rows)
        assert sum(map(sum, r["confusion"])) + r["missed"] == len(rows)
        shapes[name] = set(r) - {"per_session", "per_brightness"}  # image-path extras
    assert len({frozenset(s) for s in shapes.values()}) == 1, shapes
