"""``edge-eval``'s per-trial accuracy and onset-to-first-command timing, on constructed
recordings and a fake classifier whose answer is known window by window."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from edge.preprocess import PreprocessConfig
from export.data import Dataset, Recording
from export.evaluate import onset_timing
from export.metrics import trial_scores

CLASSES = ("neutral", "a", "b")


class NewestSampleClassifier:
    """Says class ``round(x / 10)`` of the window's newest sample, with certainty."""

    preprocessing = PreprocessConfig.for_mode("raw")

    def predict_batch(self, windows: np.ndarray) -> np.ndarray:
        labels = np.rint(windows[:, -1, 0] / 10).astype(int)
        return np.eye(len(CLASSES))[labels]


def _dataset(gesture_value: dict[int, float]) -> Dataset:
    recs = []
    for label in range(3):
        data = np.full((1000, 8), gesture_value.get(label, 10.0 * label), dtype=np.float32)
        recs.append(Recording(person="P", session="s", index=label, label=label, cycle=0,
                              data=data, path=Path(f"classe_{label}.dat")))
    return Dataset(root=Path("."), classes=CLASSES, recordings=recs)


def test_onset_to_first_command_counts_from_the_first_gesture_sample() -> None:
    """Windows end every 5 samples; the first three windows whose newest sample is past the
    onset (2 s of rest, sample 400) say the gesture, and the default decision layer (strict
    majority of 5, the counter accepts a certain result at once) fires on the third:
    window ends 402, 407, 412, so 12 samples = 60 ms after onset."""
    out: dict[str, Any] = onset_timing(NewestSampleClassifier(), _dataset({}), ["P"])  # type: ignore[arg-type]
    assert out["trials"] == 2 and out["missed"] == 0 and out["wrong_first"] == 0
    assert out["median_ms"] == 60.0 and out["p90_ms"] == 60.0


def test_a_gesture_never_recognised_is_missed_and_one_taken_for_another_is_wrong() -> None:
    out = onset_timing(NewestSampleClassifier(), _dataset({1: 20.0, 2: 0.0}),  # type: ignore[arg-type]
                       ["P"])
    # Gesture a looks like b (fires b, never a); gesture b looks like rest (fires nothing).
    assert out["trials"] == 2 and out["missed"] == 2 and out["wrong_first"] == 1


def test_per_trial_accuracy_is_the_majority_of_each_recording() -> None:
    y = np.array([1, 1, 1, 2, 2, 2, 0, 0])
    pred = np.array([1, 0, 1, 0, 0, 2, 0, 0])
    rec = np.array([0, 0, 0, 1, 1, 1, 2, 2])
    persons = np.array(["P"] * 6 + ["Q"] * 2)
    out = trial_scores(y, pred, persons, rec, 3)
    assert out["per_person"] == {"P": 0.5, "Q": 1.0} and out["trials"] == 3
    assert out["mean"] == 0.75 and out["min"] == 0.5
