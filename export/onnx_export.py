"""ONNX export of the CRNN (fp32, dynamic batch), its int8 static QDQ version, and the baseline.

Facts this follows (``../shared/reference/onnxruntime-edge.md``):
* torch 2.13 exports with the dynamo exporter; a batch-1 example can freeze the batch
  dimension, so the example has batch 2 and the exported input shape is checked.
* int8 is static QDQ, per-channel weights, calibrated on real (preprocessed) windows, with
  ``reduce_range`` (7-bit weights) because x86 CPUs without VNNI saturate U8S8 otherwise.
  The GRU has no quantised kernel in onnxruntime and stays fp32, so the model is mixed.
* Files are saved unoptimised; ``edge.inference`` optimises at load for the CPU it runs on.
"""

from __future__ import annotations

import contextlib
import io
import logging
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import onnx
import torch
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process
from sklearn.pipeline import Pipeline

from edge.errors import ModelError
from export.model import CRNN, CRNNEnsemble, members_of

CRNN_INPUT = "emg"
CRNN_OUTPUTS = ("probs", "embedding")
BASELINE_INPUT = "features"
BASELINE_OUTPUT = "probabilities"
#: The operators computed in int8: the convolutions, their poolings and the dense layers.
#: Everything else stays fp32, in particular the in-graph Hudgins features: zero crossings
#: and slope-sign changes compare steps of about one unit against a threshold of one,
#: which an 8-bit copy of the input cannot resolve.
QUANTISED_OPS = ["Conv", "MaxPool", "Gemm"]
#: Settings of the int8 model, recorded in the manifest.
QUANT_SETTINGS: dict[str, object] = {
    "format": "QDQ", "per_channel": True, "reduce_range": True,
    "activation_type": "QUInt8", "weight_type": "QInt8", "calibrate_method": "MinMax",
    "int8_ops": QUANTISED_OPS,
    "fp32_ops": ["GRU", "output Gemm (head)", "Softmax", "Hudgins features", "averaging"],
    "gru_weights": "int8 storage (symmetric, per gate row) + DequantizeLinear; fp32 compute",
    "head_weights": "int8 storage (symmetric, per class) + DequantizeLinear; fp32 compute",
}


def strip_debug_info(path: Path) -> Path:
    """Drop what only a debugger reads: per-node torch stack traces and names, doc strings,
    intermediate shape annotations (onnxruntime infers them at load). About 15 % of the
    fp32 file and a third of the int8 one; the graph and its weights are untouched."""
    model = onnx.load(str(path))
    for node in model.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    for coll in (model.graph.input, model.graph.output, model.graph.initializer):
        for item in coll:
            del item.metadata_props[:]
            item.doc_string = ""
    del model.graph.value_info[:]
    del model.metadata_props[:]
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def initializer_bytes(path: Path) -> int:
    """Bytes of the model's stored tensors (weights, scales, zero points)."""
    model = onnx.load(str(path))
    return int(sum(onnx.numpy_helper.to_array(i).nbytes for i in model.graph.initializer))


def onnx_input_shape(path: Path) -> list[int | str]:
    """Shape of the model's first input: ints for fixed dims, names for symbolic ones."""
    model = onnx.load(str(path))
    dims = model.graph.input[0].type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in dims]


def dynamo_export(model: torch.nn.Module, example: torch.Tensor, path: Path, input_name: str,
                  output_names: Sequence[str]) -> Path:
    """Export ``model`` (its ``forward(x)`` takes one tensor) to ``path`` with torch's dynamo
    exporter: one file, no external data, a dynamic batch, debug information stripped.

    ``example`` must have a batch of at least 2 (a batch-1 example can freeze the dimension).
    Raises ``ModelError`` if the exported input's first dimension is not symbolic or the rest
    is not ``example``'s. Blocks for seconds (tracing and the exporter's optimiser).
    """
    if example.shape[0] < 2:
        raise ValueError(f"example batch is {example.shape[0]}; give at least 2")
    batch = torch.export.Dim("batch", min=1, max=65536)
    # The exporter prints progress to stdout and warns about its own internals; neither
    # is actionable here and both would drown the training log.
    # torch logs that optional torchvision ops are skipped: irrelevant to these models.
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            model, (example,), dynamo=True, input_names=[input_name],
            output_names=list(output_names), dynamic_shapes={"x": {0: batch}},
            external_data=False, optimize=True)
    if program is None:
        raise ModelError("torch.onnx.export returned no program")
    program.save(str(path), external_data=False)
    strip_debug_info(path)
    shape = onnx_input_shape(path)
    want = list(example.shape[1:])
    if shape[1:] != want or isinstance(shape[0], int):
        raise ModelError(f"{path}: exported input shape is {shape}, expected "
                         f"[batch, {', '.join(map(str, want))}] with a dynamic batch")
    return path


def export_crnn(model: CRNN | CRNNEnsemble, path: Path) -> Path:
    """Export ``model`` to ``path`` (one file, no external data) with a dynamic batch.

    Raises ``ModelError`` if the exported input's first dimension is not symbolic.
    """
    model.eval()
    example = torch.zeros(2, model.window, model.channels)
    return dynamo_export(model, example, path, CRNN_INPUT, CRNN_OUTPUTS)


#: The dense layers at the end of the CRNN, by their ONNX initializer names (the dynamo
#: exporter keeps torch's parameter names for Gemm weights).
DENSE_INITIALIZERS = ("embed.0.weight", "embed.0.bias", "head.weight", "head.bias")


def replace_dense(src: Path, dst: Path, model: CRNN | CRNNEnsemble) -> Path:
    """Copy the CRNN ONNX ``src`` to ``dst`` with the dense layers of ``model`` (of every
    member of an ensemble: their initializers are prefixed ``members.<i>.``).

    Used by calibration methods that change only the dense layers: patching four
    initializers takes milliseconds, where a fresh torch export takes seconds. The output
    width follows the model (a new gesture set may have another number of classes).
    """
    onx = onnx.load(str(src))
    state = model.state_dict()
    prefixes = [""] if isinstance(model, CRNN) else [
        f"members.{i}." for i in range(len(members_of(model)))]
    names = {p + n: state[p + n].detach().numpy().astype(np.float32)
             for p in prefixes for n in DENSE_INITIALIZERS}
    found = set()
    for init in onx.graph.initializer:
        if init.name in names:
            if (tuple(init.dims) != names[init.name].shape
                    and init.name.split(".")[-2] != "head"):
                raise ModelError(f"{src}: {init.name} has shape {list(init.dims)}, the model "
                                 f"{list(names[init.name].shape)}; not the same network")
            init.CopyFrom(onnx.numpy_helper.from_array(names[init.name], init.name))
            found.add(init.name)
    if found != set(names):
        raise ModelError(f"{src}: no initializers {sorted(set(names) - found)}; not a CRNN "
                         f"exported by export_crnn")
    for out in onx.graph.output:
        if out.name == CRNN_OUTPUTS[0]:
            out.type.tensor_type.shape.dim[1].dim_value = model.n_classes
    onnx.checker.check_model(onx)
    onnx.save(onx, str(dst))
    return dst


class WindowReader(CalibrationDataReader):
    """Feeds preprocessed real windows to the int8 calibration, a batch at a time."""

    def __init__(self, x: np.ndarray, input_name: str = CRNN_INPUT, batch: int = 64) -> None:
        self._batches: Iterator[np.ndarray] = iter(
            [x[i:i + batch] for i in range(0, len(x), batch)])
        self._name = input_name

    def get_next(self) -> dict[str, np.ndarray] | None:
        nxt = next(self._batches, None)
        return None if nxt is None else {self._name: nxt}


def quantize_crnn(fp32_path: Path, int8_path: Path, calibration: np.ndarray) -> Path:
    """Static QDQ int8 of ``fp32_path``, calibrated on ``calibration`` (network input)."""
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        # Shape inference + hardware-independent folding (BatchNorm into Conv) first, as
        # onnxruntime recommends before static quantisation.
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=False)
        # The output layer and softmax stay fp32: a per-user LDA head has logits spanning
        # hundreds of units, which 8-bit activations cannot resolve (int8 lost 7 points
        # on a calibrated model with them quantised); they are 0.5 k weights, so the size
        # cost is nothing.
        graph = onnx.load(str(pre)).graph
        keep_fp32 = [n.name for n in graph.node
                     if any(i.endswith("head.weight") for i in n.input)
                     or n.op_type == "Softmax"]
        quantize_static(
            str(pre), str(int8_path), WindowReader(calibration),
            quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep_fp32,
            op_types_to_quantize=QUANTISED_OPS)
    return strip_debug_info(int8_weight_storage(int8_path))


def int8_weight_storage(path: Path) -> Path:
    """Store the fp32-computed weight matrices as int8 with a DequantizeLinear in front
    (in place): the GRU's W and R, and the output layers' weights.

    onnxruntime has no quantised GRU, so static quantisation leaves its weights fp32 and they
    are most of the int8 file; the output layer is kept out of static quantisation because
    its activations need fp32 range (see ``quantize_crnn``), not its weights. Weight-only
    storage keeps the arithmetic fp32 (the DequantizeLinear of a constant runs once per call,
    or is folded at load) and cuts the file: symmetric int8, one scale per GRU gate row
    (axis 1 of ``[dirs, 3*hidden, in]``) and per output class (axis 0 of ``[classes, in]``).
    """
    model = onnx.load(str(path))
    inits = {i.name: i for i in model.graph.initializer}
    targets: list[tuple[str, int]] = []
    for node in model.graph.node:
        if node.op_type == "GRU":
            targets += [(node.input[pos], 1) for pos in (1, 2)]  # the bias stays fp32: tiny
        elif node.op_type == "Gemm" and node.input[1].endswith("head.weight"):
            targets.append((node.input[1], 0))
    new_nodes = []
    for name, axis in targets:
        if name not in inits:
            continue
        w = onnx.numpy_helper.to_array(inits[name]).astype(np.float32)
        other = tuple(a for a in range(w.ndim) if a != axis)
        scale = np.abs(w).max(axis=other) / 127.0
        scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
        shape = [1] * w.ndim
        shape[axis] = -1
        q = np.clip(np.round(w / scale.reshape(shape)), -127, 127).astype(np.int8)
        model.graph.initializer.remove(inits[name])
        model.graph.initializer.extend([
            onnx.numpy_helper.from_array(q, f"{name}_int8"),
            onnx.numpy_helper.from_array(scale, f"{name}_int8_scale"),
            onnx.numpy_helper.from_array(np.zeros_like(scale, dtype=np.int8),
                                         f"{name}_int8_zero_point")])
        new_nodes.append(onnx.helper.make_node(
            "DequantizeLinear", [f"{name}_int8", f"{name}_int8_scale",
                                 f"{name}_int8_zero_point"], [name], axis=axis,
            name=f"{name}_dequantize"))
    # Dequantize nodes go first so the graph stays topologically sorted.
    nodes = list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend(new_nodes + nodes)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def export_baseline(pipe: Pipeline, n_features: int, path: Path) -> Path:
    """The scaler + LDA pipeline through skl2onnx, with a probability tensor output."""
    from skl2onnx import convert_sklearn
    from skl2onnx.common.data_types import FloatTensorType

    clf = pipe.steps[-1][1]
    onx = convert_sklearn(
        pipe, initial_types=[(BASELINE_INPUT, FloatTensorType([None, n_features]))],
        options={id(clf): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3})
    # skl2onnx names the graph with a random UUID; a fixed name keeps the export
    # byte-for-byte reproducible.
    onx.graph.name = "hudgins_lda"
    path.write_bytes(onx.SerializeToString())
    return path
