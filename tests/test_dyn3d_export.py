"""The 3D-CNN + LSTM: its structure, and the export end to end at toy size (compose clips,
cross-validate, train, export fp32 + int8, check against torch, gate, manifest, report)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from edge.dyn3d import load_dyn3d_manifest, network_input
from edge.errors import ModelError
from edge.manifest import verify_files
from export.cli import main as edge_export
from export.dyn3d_model import STEP_FEATURES, Dyn3dNet, flops, parameter_count
from export.render_dynamic import DYN_CLASSES, load_sources, write_set


def test_the_network_has_the_papers_structure():
    torch.manual_seed(0)
    net = Dyn3dNet(len(DYN_CLASSES), width=4, hidden=16).eval()
    x = torch.rand(3, 20, 48, 64, 3)
    steps = net.steps(x)
    assert steps.shape == (3, 20, STEP_FEATURES)  # one 384-d vector per frame
    assert torch.allclose(steps.norm(dim=2), torch.ones(3, 20), atol=1e-4)  # unit-normalised
    probs = net(x)
    assert probs.shape == (3, len(DYN_CLASSES))
    assert torch.allclose(probs.sum(1), torch.ones(3), atol=1e-5)
    f = flops(net)
    # LSTM: 20 steps x 4 gates x hidden x (input + hidden) multiply-adds, x 2
    assert f["lstm"] == 2 * 20 * 4 * 16 * (384 + 16)
    assert f["total"] == f["conv3d"] + f["lstm"] + f["dense"] and f["conv3d"] > f["lstm"]
    assert parameter_count(net) == sum(p.numel() for p in net.parameters())
    with pytest.raises(ValueError, match="64x48"):
        Dyn3dNet(6, size=(96, 72))


@pytest.fixture(scope="module")
def toy_export(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("dyn3d")
    photos = shared_data / "hand-photos"
    ph = shared_data / "hand-landmarks" / "point_history.csv"
    train, test, out = root / "train", root / "test", root / "model"
    write_set(train, load_sources(photos, ph, "train"), 1, 24, ph)
    write_set(test, load_sources(photos, ph, "test"), 2, 12, ph)
    argv = ["--pipeline", "dyn3d", "--train", str(train), "--test", str(test), "--out",
            str(out), "--hiddens", "8,16", "--grids", "4x4", "--epochs", "1", "--bench-runs", "5",
            "--threads", "1"]
    assert edge_export(argv) == 0
    return {"out": out, "argv": argv, "test": test}


def test_edge_export_writes_a_gated_dyn3d_folder(toy_export: dict):
    out = toy_export["out"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["created_from"] == ("edge-export --pipeline dyn3d "
                                        + " ".join(toy_export["argv"][2:]))
    assert manifest["kind"] == "dyn3d" and manifest["classes"] == list(DYN_CLASSES)
    loaded = load_dyn3d_manifest(out)
    verify_files(loaded, checkpoint=True)  # every file present with its recorded sha256
    assert {v: e.accuracy["held-out-clips"]["clips"] for v, e in loaded.models.items()} == {
        "fp32": 12, "int8": 12}
    gate = loaded.models["int8"].extra["gate"]
    assert loaded.models["int8"].fit == (gate["loss_points"] <= gate["max_loss_points"])
    cv = manifest["training"]["cross_validation"]
    assert set(cv) == {"4x4/8", "4x4/16"}
    assert all(len(c["fold_accuracy"]) == 3 for c in cv.values())
    best = max(c["mean"] for c in cv.values())
    # the best mean, the smaller LSTM on a tie
    want = 8 if cv["4x4/8"]["mean"] == best else 16
    assert manifest["training"]["hidden"] == want and manifest["training"]["grid"] == [4, 4]
    assert manifest["model"]["flops_per_clip"]["total"] > 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["fp32"]["max_abs_diff_vs_torch"] < 1e-3
    assert np.asarray(ev["fp32"]["confusion"]).sum() == 12
    assert set(ev["timing"]) == {"fp32", "int8"} and ev["timing"]["int8"]["runs"] == 5
    report = (out / "report.md").read_text()
    assert "Synthetic clips, not video of people" in report and "Held-out clips" in report
    assert (out / "confusion_int8.png").is_file()


def test_the_exported_int8_model_runs_and_the_manifest_validates(toy_export: dict):
    import onnxruntime as ort

    out = toy_export["out"]
    loaded = load_dyn3d_manifest(out)
    assert loaded.preprocessing.frames == 20 and loaded.preprocessing.size == (64, 48)
    sess = ort.InferenceSession(str(out / loaded.models["int8"].file),
                                providers=["CPUExecutionProvider"])
    clips = np.zeros((3, 20, 48, 64, 3), np.uint8)
    (probs,) = sess.run(None, {"clip": network_input(clips)})
    assert probs.shape == (3, len(DYN_CLASSES)) and np.allclose(probs.sum(1), 1, atol=1e-3)
    bad = json.loads((out / "manifest.json").read_text())
    bad["models"]["int8"]["input"]["shape"] = ["batch", 16, 48, 64, 3]
    (out / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ModelError, match="input.shape"):
        load_dyn3d_manifest(out / "bad.json")


def test_the_runtime_loads_the_export_and_classifies_a_ring_of_camera_frames(toy_export: dict):
    from edge.dyn3d import Dyn3dFrameRecogniser
    from edge.inference import load_recogniser
    from export.render_dynamic import read_set

    rec = load_recogniser(toy_export["out"], "fp32")
    assert isinstance(rec, Dyn3dFrameRecogniser) and rec.classes == DYN_CLASSES
    clips, _, _ = read_set(toy_export["test"])
    # camera-sized frames (640x480 RGB): the recogniser resizes them to the clip size
    import cv2

    for k, f in enumerate(clips[0]):
        probs = rec.predict(cv2.resize(f, (640, 480)), k)
        assert probs.shape == (len(DYN_CLASSES),) and abs(float(probs.sum()) - 1) < 1e-3
    decisions = list(rec.recogniser.decisions)
    assert len(decisions) == 1 and decisions[0].frame == 19


def test_the_eval_command_rescores_as_the_export_did(toy_export: dict, capsys):
    from export.dyn3d_eval import main as dyn3d_eval

    out = toy_export["out"]
    assert dyn3d_eval(["--model", str(out), "--dataset", str(toy_export["test"]), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    manifest = json.loads((out / "manifest.json").read_text())
    for v in ("fp32", "int8"):
        assert result[v]["accuracy"] == manifest["models"][v]["accuracy"]["held-out-clips"][
            "accuracy"]


def test_the_lstm_quantises_dynamically_and_still_runs(toy_export: dict, tmp_path: Path):
    import onnx
    import onnxruntime as ort

    from export.dyn3d_eval import _dynamic_lstm

    q = _dynamic_lstm(toy_export["out"] / "dyn3d_fp32.onnx", tmp_path / "q.onnx")
    ops = {n.op_type for n in onnx.load(str(q)).graph.node}
    assert "DynamicQuantizeLSTM" in ops and "LSTM" not in ops
    sess = ort.InferenceSession(str(q), providers=["CPUExecutionProvider"])
    (probs,) = sess.run(None, {"clip": np.full((2, 20, 48, 64, 3), 0.5, np.float32)})
    assert probs.shape == (2, len(DYN_CLASSES)) and np.allclose(probs.sum(1), 1, atol=1e-3)
