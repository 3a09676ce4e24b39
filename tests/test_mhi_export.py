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
