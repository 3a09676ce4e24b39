"""The ONNX pipeline against MediaPipe itself on real photos (only where mediapipe is
installed: the conversion venv, `pip install '.[hands-convert]'`; skipped otherwise)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.hands import HandTracker

mp = pytest.importorskip("mediapipe")


def test_landmarks_agree_with_mediapipe(shared_data: Path) -> None:
    root = shared_data / "hand-photos"
    with open(root / "labels.csv", newline="") as f:
        names = sorted({r["filename"] for r in csv.DictReader(f)})[::40][:20]
    ours = HandTracker(static=True)
    errors, z_errors, both = [], [], 0
    with mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=1,
                                  model_complexity=1) as theirs:
        for name in names:
            img = cv2.cvtColor(cv2.imread(str(root / "images" / name)), cv2.COLOR_BGR2RGB)
            r = theirs.process(img)
            hand = ours.process_one(img)
            assert (r.multi_hand_landmarks is None) == (hand is None), name
            if hand is None:
                continue
            both += 1
            # MediaPipe normalises x by the width, y by the height and z as x
            ref = np.array([[p.x * img.shape[1], p.y * img.shape[0], p.z * img.shape[1]]
                            for p in r.multi_hand_landmarks[0].landmark])
            errors.append(np.linalg.norm(ref[:, :2] - hand.landmarks[:, :2], axis=1).mean())
            z_errors.append(np.abs(ref[:, 2] - hand.landmarks[:, 2]).mean())
            # MediaPipe labels a mirrored image; these photos are not mirrored
            label = r.multi_handedness[0].classification[0].label.lower()
            assert hand.handedness != label, name
    assert both >= 15
    assert float(np.mean(errors)) < 0.5  # pixels, 640x480
    assert float(np.mean(z_errors)) < 0.5
