"""The MHI export end to end at toy size (lerobot's "train for a few steps" CI check): render,
train, export fp32 + int8, gate, manifest, report; the runtime loads what it wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.inference import sha256_file
from edge.mhi import MhiRecogniser, load_mhi_manifest
from export.cli import main as edge_export
from export.render_gestures import write_dataset


@pytest.mark.slow
def test_edge_export_writes_a_gated_model_folder_the_runtime_loads(tmp_path: Path):
    train, test, out = tmp_path / "train", tmp_path / "test", tmp_path / "model"
    write_dataset(train, seed=21, clips=33, size=(96, 72))
    write_dataset(test, seed=22, clips=11, size=(96, 72))
    argv = ["--pipeline", "mhi", "--train", str(train), "--test", str(test), "--out", str(out),
            "--widths", "4", "--epochs", "2"]
    assert edge_export(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["created_from"] == "edge-export --pipeline mhi " + " ".join(argv[2:])
    loaded = load_mhi_manifest(out)
    assert loaded.classes[-1] == "none" and loaded.settings.tau == 35
    for v in ("fp32", "int8"):
        entry = manifest["models"][v]
        assert sha256_file(out / entry["file"]) == entry["sha256"]
        assert entry["accuracy"]["held-out-renders"]["clips"] == 11
    gate = manifest["models"]["int8"]["gate"]
    assert manifest["models"]["int8"]["fit"] == (gate["loss_points"] <= gate["max_loss_points"])
    assert manifest["kind"] == "mhi"
    report = (out / "report.md").read_text()
    assert "All figures here are on rendered clips" in report and "Held-out renders" in report
    assert len(json.loads((out / "evaluation.json").read_text())["clips"]) == 11
    assert (out / "confusion_int8.png").is_file()
    # the int8 file runs in the runtime's recogniser and agrees in shape with fp32
    rec = MhiRecogniser.from_manifest(out, "int8", force=True)
    probs = rec.classify(np.zeros((48, 64), np.uint8))
    assert probs.shape == (11,) and abs(float(probs.sum()) - 1.0) < 1e-3


def _probs(rows: list[tuple[str, float]]) -> np.ndarray:
    """One probability row per (best class, its probability); the rest spread evenly."""
    from export.render_gestures import LABELS

    out = np.zeros((len(rows), len(LABELS)), np.float32)
    for i, (label, p) in enumerate(rows):
        out[i] = (1.0 - p) / (len(LABELS) - 1)
        out[i, LABELS.index(label)] = p
    return out


def test_clips_score_as_the_runtime_scores_them_at_each_threshold():
    from export.mhi_train import clips_scored
    from export.render_gestures import LABELS

    up, none = LABELS.index("up"), LABELS.index("none")
    # clip 0 (up): one sure sample; clip 1 (up): a hesitant one; clip 2 (none): a hesitant
    # "left"; clip 3 (up): two samples, the second a sure wrong "down".
    probs = _probs([("up", 0.95), ("up", 0.55), ("left", 0.6), ("up", 0.9), ("down", 0.85)])
    y = np.array([up, up, none, up, up])
    ids = np.array([0, 1, 2, 3, 3])
    assert clips_scored(probs, y, ids, 0.5) == 2 / 4   # clip 2 fires "left", clip 3 two labels
    assert clips_scored(probs, y, ids, 0.7) == 2 / 4   # clip 1 silent now, clip 2 rejected
    assert clips_scored(probs, y, ids, 0.86) == 3 / 4  # clip 3's "down" rejected too
    assert clips_scored(probs, y, ids, 0.96) == 1 / 4  # only the none clip


def test_the_threshold_is_the_best_on_held_out_clips_and_the_higher_on_a_tie():
    from export.mhi_train import choose_threshold
    from export.render_gestures import LABELS

    up, none = LABELS.index("up"), LABELS.index("none")
    probs = _probs([("up", 0.95), ("up", 0.55), ("left", 0.6), ("up", 0.9), ("down", 0.85)])
    y, ids = np.array([up, up, none, up, up]), np.array([0, 1, 2, 3, 3])
    best, table = choose_threshold(probs, y, ids, (0.5, 0.7, 0.86, 0.88, 0.96))
    assert table == {"0.5": 0.5, "0.7": 0.5, "0.86": 0.75, "0.88": 0.75, "0.96": 0.25}
    assert best == 0.88
