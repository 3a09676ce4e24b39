"""Tiny ONNX models and manifests for runtime tests (no training, no torch).

``write_model_folder`` writes ``manifest.json`` plus ``fp32.onnx`` / ``int8.onnx`` /
``baseline.onnx`` laid out exactly as ``edge-export`` does (same schema, real sha256), with a
linear-softmax "CRNN" that takes (batch, W, 8) float input. Options corrupt one part.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edge.mapping import SHARED7_LABELS
from edge.preprocess import PreprocessConfig

W, C = 52, 8


def linear_softmax(window: int, channels: int, n_classes: int, seed: int = 0) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    weights = rng.normal(0, 0.01, (window * channels, n_classes)).astype(np.float32)
    x = helper.make_tensor_value_info("emg", TensorProto.FLOAT, ["batch", window, channels])
    y = helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", n_classes])
    shape = numpy_helper.from_array(np.array([-1, window * channels], np.int64), "shape")
    w = numpy_helper.from_array(weights, "w")
    nodes = [
        helper.make_node("Reshape", ["emg", "shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "w"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["probs"], axis=1),
    ]
    graph = helper.make_graph(nodes, "fake", [x], [y], initializer=[shape, w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def write_model_folder(folder: Path, *, corrupt: str | None = None,
                       model_window: int = W, int8_fit: bool = True) -> Path:
    """Write a manifest and three variants to ``folder``; returns the manifest path.

    ``corrupt="bytes"``: the fp32 and int8 files are garbage with a matching sha256 (so only
    onnxruntime can tell); ``corrupt="hash"``: a byte flipped after hashing. ``model_window``
    different from 52 gives a model whose input shape disagrees with the manifest.
    """
    folder.mkdir(parents=True, exist_ok=True)
    cfg = PreprocessConfig(window=W, channels=C).with_constants([0.0] * C, [10.0] * C)
    models = {}
    for variant in ("fp32", "int8", "baseline"):
        path = folder / f"{variant}.onnx"
        data = linear_softmax(model_window, C, len(SHARED7_LABELS)).SerializeToString()
        if corrupt == "bytes" and variant != "baseline":
            data = b"this is not an onnx model" * 10
        path.write_bytes(data)
        digest = hashlib.sha256(data).hexdigest()
        if corrupt == "hash" and variant != "baseline":
            path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
        entry = {
            "file": path.name, "sha256": digest, "size_bytes": len(data),
            "input": {"name": "emg", "shape": ["batch", W, C], "dtype": "float32"},
            "output": "probs", "kind": "crnn", "accuracy": {},
        }
        if variant == "int8":
            entry["fit"] = int8_fit
            entry["gate"] = {"max_loss_points": 2.0, "loss_points": 0.5}
        models[variant] = entry
    manifest = {
        "schema_version": 1, "kind": "emg-gesture", "created_by": "tests",
        "created_from": "tests/fake_models.py", "classes": list(SHARED7_LABELS),
        "preprocessing": cfg.to_dict(), "models": models,
        "training": {"persons": ["Female0"]},
    }
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2))
    return path


def centroid_model(centroids: np.ndarray, window: int, sharpness: float) -> onnx.ModelProto:
    """Nearest centroid on log(1 + mean |x|) per channel, as softmax(-sharpness * d^2)."""
    n_classes, channels = centroids.shape
    x = helper.make_tensor_value_info("emg", TensorProto.FLOAT, ["batch", window, channels])
    y = helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", n_classes])
    inits = [
        numpy_helper.from_array(centroids.astype(np.float32)[None], "centroids"),  # (1, K, C)
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.array(-sharpness, np.float32), "neg_k"),
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
        numpy_helper.from_array(np.array([2], np.int64), "axis2"),
    ]
    nodes = [
        helper.make_node("Abs", ["emg"], ["abs"]),
        helper.make_node("ReduceMean", ["abs"], ["mav"], axes=[1], keepdims=0),
        helper.make_node("Add", ["mav", "one"], ["mav1"]),
        helper.make_node("Log", ["mav1"], ["feat"]),
        helper.make_node("Unsqueeze", ["feat", "axis1"], ["feat3"]),
        helper.make_node("Sub", ["feat3", "centroids"], ["diff"]),
        helper.make_node("Mul", ["diff", "diff"], ["sq"]),
        helper.make_node("ReduceSum", ["sq", "axis2"], ["dist"], keepdims=0),
        helper.make_node("Mul", ["dist", "neg_k"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["probs"], axis=1),
    ]
    graph = helper.make_graph(nodes, "centroid", [x], [y], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def write_centroid_folder(folder: Path, session_dir: Path, sharpness: float = 5.0) -> Path:
    """A manifest whose every variant is a nearest-centroid model fitted on ``session_dir``.

    Fitted on the very recordings a test then replays, so it recognises them almost
    perfectly: it exercises the runtime and the robots, not generalisation (that is the
    export's job, measured on held-out people).
    """
    feats: dict[int, list[np.ndarray]] = {c: [] for c in range(len(SHARED7_LABELS))}
    for f in sorted(session_dir.glob("classe_*.dat")):
        i = int(f.stem.split("_")[1])
        sig = np.fromfile(f, "<i2").reshape(-1, C).astype(np.float32)
        for s in range(0, len(sig) - W + 1, 5):
            feats[i % len(SHARED7_LABELS)].append(np.log1p(np.abs(sig[s:s + W]).mean(0)))
    centroids = np.stack([np.mean(feats[c], axis=0) for c in sorted(feats)])
    folder.mkdir(parents=True, exist_ok=True)
    cfg = PreprocessConfig(window=W, channels=C, highpass_hz=None, normalisation="none")
    data = centroid_model(centroids, W, sharpness).SerializeToString()
    models = {}
    for variant in ("fp32", "int8", "baseline"):
        path = folder / f"{variant}.onnx"
        path.write_bytes(data)
        models[variant] = {
            "file": path.name, "sha256": hashlib.sha256(data).hexdigest(),
            "size_bytes": len(data),
            "input": {"name": "emg", "shape": ["batch", W, C], "dtype": "float32"},
            "output": "probs", "kind": "crnn", "accuracy": {},
        }
    manifest = {
        "schema_version": 1, "kind": "emg-gesture", "created_by": "tests",
        "created_from": f"nearest centroid on {session_dir}", "classes": list(SHARED7_LABELS),
        "preprocessing": cfg.to_dict(), "models": models,
    }
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2))
    return path
