"""Write a model folder: fp32 + int8 CRNN, baseline, torch checkpoint, manifest.

Shared by ``edge-export`` (models trained on many people) and ``edge-calibrate`` (a model
adapted to one person), so both produce the same layout and manifest schema.
"""

from __future__ import annotations

import os
import pickle
import platform
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.pipeline import Pipeline

from edge.errors import ModelError
from edge.inference import Classifier, sha256_file
from edge.manifest import MANIFEST_NAME, SCHEMA_VERSION, write_manifest
from edge.preprocess import PreprocessConfig
from export.model import CRNN, CRNNEnsemble, members_of
from export.onnx_export import (
    BASELINE_INPUT,
    BASELINE_OUTPUT,
    CRNN_INPUT,
    CRNN_OUTPUTS,
    QUANT_SETTINGS,
    export_baseline,
    export_crnn,
    initializer_bytes,
    quantize_crnn,
    replace_dense,
)

FILES = {"fp32": "crnn_fp32.onnx", "int8": "crnn_int8.onnx", "baseline": "baseline_lda.onnx"}
CHECKPOINT = "crnn.pt"
#: int8 is unfit when it loses more than this many accuracy points against fp32 on
#: held-out people: beyond that the smaller model is not worth its errors.
INT8_MAX_LOSS_POINTS = 1.0


def library_versions() -> dict[str, str]:
    import onnx
    import onnxruntime
    import onnxscript
    import skl2onnx
    import sklearn

    return {"python": platform.python_version(), "numpy": np.__version__,
            "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxscript": onnxscript.__version__, "onnxruntime": onnxruntime.__version__,
            "scikit-learn": sklearn.__version__, "skl2onnx": skl2onnx.__version__}


def _architecture(model: CRNN) -> dict[str, Any]:
    return {"n_classes": model.n_classes, "window": model.window, "channels": model.channels,
            "hidden": model.gru.hidden_size, "embedding": model.embed[0].out_features,
            "dropout": float(model.drop.p), "feature_skip": model.feature_skip,
            "window_norm": model.window_norm, "hudgins_skip": model.hudgins_skip}


def save_checkpoint(model: CRNN | CRNNEnsemble, path: Path) -> Path:
    """Weights plus architecture, so ``edge-calibrate`` can rebuild and fine-tune the CRNN
    (an ensemble: every member's)."""
    torch.save({"members": [{"state_dict": m.state_dict(), "architecture": _architecture(m)}
                            for m in members_of(model)]}, path)
    return path


def load_checkpoint(path: Path) -> CRNN | CRNNEnsemble:
    if not path.is_file():
        raise ModelError(f"{path}: CRNN checkpoint missing; re-export the model with edge-export")
    members = []
    try:
        blob = torch.load(path, weights_only=True)
        # A checkpoint of one network written before ensembles existed has no "members".
        for part in blob.get("members", [blob]):
            model = CRNN(**part["architecture"])
            model.load_state_dict(part["state_dict"])
            model.eval()
            members.append(model)
    except (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, TypeError,
            AttributeError) as exc:
        # What torch.load and load_state_dict raise for a damaged or foreign file.
        raise ModelError(f"{path}: not a CRNN checkpoint edge-export wrote ({exc}); "
                         f"re-export the model with edge-export") from exc
    return members[0] if len(members) == 1 else CRNNEnsemble(members).eval()


def file_record(path: Path) -> dict[str, Any]:
    return {"file": path.name, "sha256": sha256_file(path), "size_bytes": path.stat().st_size}


@dataclass
class ModelFolder:
    """A folder being written; ``manifest`` is completed by the caller, then ``finish``."""

    out: Path
    manifest: dict[str, Any]

    def classifier(self, variant: str, threads: int = 2) -> Classifier:
        return Classifier.from_manifest(self.out, variant, threads=threads, force=True)

    def apply_int8_gate(self, fp32_acc: float, int8_acc: float, agreement: float,
                        where: str, max_loss_points: float = INT8_MAX_LOSS_POINTS) -> bool:
        """Mark int8 fit or unfit from accuracies (fractions) measured on ``where``."""
        loss = (fp32_acc - int8_acc) * 100.0
        fit = loss <= max_loss_points
        entry = self.manifest["models"]["int8"]
        entry["fit"] = fit
        entry["gate"] = {"max_loss_points": max_loss_points, "loss_points": round(loss, 3),
                         "fp32_accuracy": round(fp32_acc, 4), "int8_accuracy": round(int8_acc, 4),
                         "agreement": round(agreement, 4), "measured_on": where}
        return fit

    def finish(self) -> Path:
        return write_manifest(self.manifest, self.out)


def write_models(out: Path, model: CRNN | CRNNEnsemble, baseline: Pipeline, cfg: PreprocessConfig,
                 classes: tuple[str, ...], calibration: np.ndarray, created_by: str,
                 extra: dict[str, Any], dense_from: Path | None = None) -> ModelFolder:
    """Export every file into ``out`` and write a provisional manifest (int8 not yet gated).

    ``calibration`` holds network-input windows for the int8 calibration (real data).
    ``extra`` is merged into the manifest (training, evaluation records). ``dense_from``
    names an fp32 ONNX of the same network that differs from ``model`` only in its dense
    layers: it is patched instead of exported again (fast per-user calibration).
    """
    out.mkdir(parents=True, exist_ok=True)
    if model.n_classes != len(classes):
        raise ModelError(f"model has {model.n_classes} outputs but {len(classes)} class names")
    if dense_from is not None:
        fp32 = replace_dense(dense_from, out / FILES["fp32"], model)
    else:
        fp32 = export_crnn(model, out / FILES["fp32"])
    int8 = quantize_crnn(fp32, out / FILES["int8"], calibration)
    base = export_baseline(baseline, 4 * cfg.channels, out / FILES["baseline"])
    ckpt = save_checkpoint(model, out / CHECKPOINT)
    crnn_input = {"name": CRNN_INPUT, "shape": ["batch", cfg.window, cfg.channels],
                  "dtype": "float32"}
    models: dict[str, Any] = {
        "fp32": {**file_record(fp32), "input": crnn_input, "output": CRNN_OUTPUTS[0],
                 "kind": "crnn", "accuracy": {}},
        "int8": {**file_record(int8), "input": crnn_input, "output": CRNN_OUTPUTS[0],
                 "kind": "crnn", "accuracy": {}, "fit": True,
                 "quantisation": QUANT_SETTINGS},
        "baseline": {**file_record(base), "kind": "hudgins-lda", "accuracy": {},
                     "input": {"name": BASELINE_INPUT, "shape": ["batch", 4 * cfg.channels],
                               "dtype": "float32"}, "output": BASELINE_OUTPUT,
                     "features": "hudgins (mav, zc, ssc, wl per channel), then StandardScaler "
                                 "+ LDA (lsqr, auto shrinkage)"},
    }
    manifest: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION, "kind": "emg-gesture", "created_by": created_by,
        "created_from": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "classes": list(classes), "preprocessing": cfg.to_dict(), "models": models,
        "checkpoint": {**file_record(ckpt), "architecture": "CRNN (export/model.py)"
                       if isinstance(model, CRNN) else
                       f"ensemble of {len(members_of(model))} CRNNs (export/model.py)"},
        "sizes": {"int8_over_fp32": round(int8.stat().st_size / fp32.stat().st_size, 3),
                  # Weights alone, without the graph structure (the QDQ graph's nodes and
                  # their tensor names, which int8 cannot shrink).
                  "int8_over_fp32_weights": round(initializer_bytes(int8)
                                                  / initializer_bytes(fp32), 3)},
        "versions": library_versions(), **extra,
    }
    folder = ModelFolder(out, manifest)
    folder.finish()
    return folder


@contextmanager
def staged_folder(out: Path, replace: bool = False) -> Iterator[Path]:
    """A temporary folder beside ``out`` that becomes ``out`` only when the block completes.

    Refuses (``ModelError``) an existing ``out`` unless ``replace``, and even then anything
    but a model folder (one holding ``manifest.json``), so a mistyped ``--out`` never
    deletes someone's files. Whatever ends the block early (an error, KeyboardInterrupt)
    removes the temporary folder and leaves ``out`` as it was; a killed process leaves a
    hidden ``.<name>.partial-*`` folder beside it and ``out`` untouched. On success an old
    ``out`` is renamed aside, the new one renamed into place, then the old one deleted.
    """
    out = Path(out)
    check_out_folder(out, replace)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        # mkdtemp makes it private (0700); a model folder is read by other users' runtimes.
        tmp.chmod(0o755)
        yield tmp
        check_out_folder(out, replace)  # it may have appeared while the models were written
        if out.exists():
            # rename(2) may replace an empty folder: a fresh unique name for the old model.
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, old)
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(old, out)
                raise
            shutil.rmtree(old)
        else:
            os.rename(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone already after a successful rename


def check_out_folder(out: Path, replace: bool) -> None:
    """``ModelError`` unless ``out`` is free, or ``replace`` and ``out`` is a model folder."""
    if not out.exists() and not out.is_symlink():
        return
    if not replace:
        raise ModelError(f"{out} already exists; pass --force to replace it (the old folder "
                         f"stays until the new one is complete) or choose another --out")
    if not out.is_dir() or out.is_symlink() or not (out / MANIFEST_NAME).is_file():
        raise ModelError(f"{out} exists and is not a model folder (no {MANIFEST_NAME}); it is "
                         f"not replaced even with --force: choose another --out")
