"""A real ONNX model of constant probabilities for MHI tests (built with onnx.helper, run by
onnxruntime like any exported model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from edge.inference import sha256_file
from edge.mhi import MhiSettings
from edge.mhi_map import MHI10_LABELS as LABELS

W, H = 64, 48


def constant_model(path: Path, probs: dict[str, float]) -> Path:
    """mhi [batch,1,H,W] -> probs [batch, n]: softmax of a bias (weights zero), so every MHI
    gets the same probabilities."""
    n = len(LABELS)
    p = np.full(n, 1e-6)
    for k, v in probs.items():
        p[LABELS.index(k)] = v
    bias = np.log(p / p.sum()).astype(np.float32)
    nodes = [helper.make_node("Flatten", ["mhi"], ["flat"]),
             helper.make_node("Gemm", ["flat", "w", "b"], ["logits"]),
             helper.make_node("Softmax", ["logits"], ["probs"], axis=1)]
    graph = helper.make_graph(
        nodes, "constant", [helper.make_tensor_value_info("mhi", TensorProto.FLOAT,
                                                          ["batch", 1, H, W])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", n])],
        [helper.make_tensor("w", TensorProto.FLOAT, [H * W, n], np.zeros(H * W * n)),
         helper.make_tensor("b", TensorProto.FLOAT, [n], bias)])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def model_folder(tmp: Path, probs: dict[str, float], **settings: float) -> Path:
    f = constant_model(tmp / "m.onnx", probs)
    entry = {"file": f.name, "sha256": sha256_file(f), "size_bytes": f.stat().st_size,
             "kind": "mhi-cnn", "output": "probs",
             "input": {"name": "mhi", "shape": ["batch", 1, H, W], "dtype": "float32"}}
    manifest = {"schema_version": 2, "kind": "mhi", "classes": list(LABELS),
                "preprocessing": MhiSettings(**settings).to_dict(),  # type: ignore[arg-type]
                "models": {"fp32": entry, "int8": {**entry, "fit": False}}}
    (tmp / "manifest.json").write_text(json.dumps(manifest))
    return tmp
