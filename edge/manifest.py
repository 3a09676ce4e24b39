"""The model manifest (``manifest.json``): what a model expects and how good it is.

``edge-export`` and ``edge-calibrate`` write it beside the ONNX files; ``edge.inference``
reads it through ``load_manifest``, which validates every field it relies on and names the
field, the bad value and what was expected when something is wrong. The edge runtime
imports it: only the standard library and ``edge.preprocess`` (numpy).

Schema (``schema_version`` 1)::

    schema_version   1
    kind             "emg-gesture"
    created_by       tool and package version that wrote it
    created_from     free-form note (command line)
    classes          [name, ...]                 class i of every model's output
    preprocessing    edge.preprocess.PreprocessConfig.to_dict()
                     (mode, sample_rate_hz, window, stride, channels, highpass_hz,
                      normalisation, offset, scale, feature_threshold)
    models           {variant: model}            variant in fp32 | int8 | baseline
        file         file name, relative to the manifest's folder
        sha256       hex digest of the file
        size_bytes   file size
        input        {name, shape, dtype}        shape[0] is "batch" (dynamic)
        output       name of the probability output
        kind         "crnn" | "hudgins-lda"
        accuracy     {protocol: {mean, min, per_person}} measured on held-out people
        fit          (int8 only) false when int8 failed the accuracy gate
        gate         (int8 only) {max_loss_points, loss_points, agreement}
        quantisation (int8 only) settings used
    checkpoint       {file, sha256, size_bytes, architecture}: torch weights for
                     edge-calibrate (not read by the runtime)
    sizes            {int8_over_fp32, int8_over_fp32_weights}
    training         root, root_name, persons {train, validation, test}, fitted_on,
                     refit_on_validation, sessions, counts (per person: sessions, files,
                     samples; window counts), train_stride, seed, threads, config,
                     history {epochs_run, best_epoch, best_val_accuracy},
                     int8_calibration_windows
    evaluation       protocols that produced the accuracies, held-out persons, agreements
    versions         library versions of the export (python, numpy, torch, onnx,
                     onnxscript, onnxruntime, scikit-learn, skl2onnx)

Only ``schema_version``, ``classes``, ``preprocessing`` and ``models`` are validated on load;
the rest is a record for people and for ``edge-eval``. ``verify_file`` checks a file the
manifest names (a model or the checkpoint) against its sha256 and size before it is read;
``verify_files`` checks them all.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge.errors import ConfigError, ModelError
from edge.preprocess import PreprocessConfig

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
VARIANTS = ("fp32", "int8", "baseline")
MODEL_KINDS = ("crnn", "hudgins-lda")
DTYPES = ("float32",)
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class TensorSpec:
    """Name, shape (``"batch"`` or ints) and dtype of a model input."""

    name: str
    shape: tuple[int | str, ...]
    dtype: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class ModelEntry:
    """One model file of the manifest."""

    variant: str
    file: str
    sha256: str
    size_bytes: int
    input: TensorSpec
    output: str
    kind: str
    accuracy: dict[str, Any] = field(default_factory=dict)
    fit: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Manifest:
    """A validated manifest; ``path`` is the manifest file, ``folder`` holds the models."""

    path: Path
    classes: tuple[str, ...]
    preprocessing: PreprocessConfig
    models: dict[str, ModelEntry]
    raw: dict[str, Any]

    @property
    def folder(self) -> Path:
        return self.path.parent

    def model_path(self, variant: str) -> Path:
        return self.folder / self.entry(variant).file

    def entry(self, variant: str) -> ModelEntry:
        if variant not in self.models:
            raise ModelError(f"{self.path}: no model variant {variant!r}; this manifest has "
                             f"{sorted(self.models)}")
        return self.models[variant]


def _fail(path: Path, where: str, message: str) -> ModelError:
    return ModelError(f"manifest {path}: field '{where}' {message}")


def _get(obj: Mapping[str, Any], key: str, kind: type | tuple[type, ...], path: Path,
         where: str) -> Any:
    if key not in obj:
        raise _fail(path, f"{where}{key}", "is missing")
    value = obj[key]
    # bool is an int subclass: never accept it where a number is meant.
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise _fail(path, f"{where}{key}", f"must be {kind}, got {value!r}")
    if not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise _fail(path, f"{where}{key}", f"must be {names}, got {value!r}")
    return value


def _tensor(obj: Any, path: Path, where: str) -> TensorSpec:
    if not isinstance(obj, Mapping):
        raise _fail(path, where, f"must be an object {{name, shape, dtype}}, got {obj!r}")
    name = _get(obj, "name", str, path, f"{where}.")
    shape = _get(obj, "shape", list, path, f"{where}.")
    if not shape or shape[0] != "batch" or not all(
            isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape[1:]):
        raise _fail(path, f"{where}.shape", f"must be [\"batch\", positive ints...], got {shape}")
    dtype = _get(obj, "dtype", str, path, f"{where}.")
    if dtype not in DTYPES:
        raise _fail(path, f"{where}.dtype", f"must be one of {list(DTYPES)}, got {dtype!r}")
    return TensorSpec(name=name, shape=tuple(shape), dtype=dtype)


def _model(variant: str, obj: Any, path: Path) -> ModelEntry:
    where = f"models.{variant}"
    if not isinstance(obj, Mapping):
        raise _fail(path, where, f"must be an object, got {obj!r}")
    file = _get(obj, "file", str, path, f"{where}.")
    if Path(file).name != file:
        raise _fail(path, f"{where}.file", f"must be a file name beside the manifest, got {file!r}")
    sha = _get(obj, "sha256", str, path, f"{where}.")
    if not _SHA_RE.match(sha):
        raise _fail(path, f"{where}.sha256", f"must be 64 lower-case hex digits, got {sha!r}")
    size = _get(obj, "size_bytes", int, path, f"{where}.")
    if size <= 0:
        raise _fail(path, f"{where}.size_bytes", f"must be > 0, got {size}")
    kind = _get(obj, "kind", str, path, f"{where}.")
    if kind not in MODEL_KINDS:
        raise _fail(path, f"{where}.kind", f"must be one of {list(MODEL_KINDS)}, got {kind!r}")
    accuracy = obj.get("accuracy", {})
    if not isinstance(accuracy, Mapping):
        raise _fail(path, f"{where}.accuracy", f"must be an object, got {accuracy!r}")
    fit = obj.get("fit", True)
    if not isinstance(fit, bool):
        raise _fail(path, f"{where}.fit", f"must be true or false, got {fit!r}")
    known = {"file", "sha256", "size_bytes", "input", "output", "kind", "accuracy", "fit"}
    return ModelEntry(
        variant=variant, file=file, sha256=sha, size_bytes=size,
        input=_tensor(obj.get("input"), path, f"{where}.input"),
        output=_get(obj, "output", str, path, f"{where}."), kind=kind,
        accuracy=dict(accuracy), fit=fit,
        extra={k: v for k, v in obj.items() if k not in known})


def parse_manifest(data: Any, path: Path) -> Manifest:
    """Validate an already decoded manifest object (``path`` is used in messages)."""
    if not isinstance(data, Mapping):
        raise ModelError(f"manifest {path}: must be a JSON object, got {type(data).__name__}")
    version = _get(data, "schema_version", int, path, "")
    if version != SCHEMA_VERSION:
        raise _fail(path, "schema_version", f"is {version}; this runtime reads version "
                    f"{SCHEMA_VERSION}: re-export the model or update gesture-edge")
    classes = _get(data, "classes", list, path, "")
    if len(classes) < 2 or not all(isinstance(c, str) and c for c in classes) \
            or len(set(classes)) != len(classes):
        raise _fail(path, "classes", f"must list at least 2 distinct names, got {classes}")
    pre = _get(data, "preprocessing", dict, path, "")
    try:
        cfg = PreprocessConfig.from_dict(pre)
    except ConfigError as exc:
        raise ModelError(f"manifest {path}: {exc}") from exc
    if not cfg.fitted:
        raise _fail(path, "preprocessing.offset/scale", f"are empty but normalisation is "
                    f"{cfg.normalisation!r}: the export did not store its constants")
    models_obj = _get(data, "models", dict, path, "")
    if not models_obj:
        raise _fail(path, "models", "must name at least one model")
    models: dict[str, ModelEntry] = {}
    for variant, obj in models_obj.items():
        if variant not in VARIANTS:
            raise _fail(path, f"models.{variant}", f"is not a known variant {list(VARIANTS)}")
        entry = _model(variant, obj, path)
        expected = ((cfg.window, cfg.channels) if entry.kind == "crnn"
                    else (4 * cfg.channels,))
        if tuple(entry.input.shape[1:]) != expected:
            raise _fail(path, f"models.{variant}.input.shape",
                        f"is {list(entry.input.shape)} but preprocessing gives "
                        f"[\"batch\", {', '.join(map(str, expected))}]")
        models[variant] = entry
    return Manifest(path=path, classes=tuple(classes), preprocessing=cfg, models=models,
                    raw=dict(data))


def resolve_manifest_path(path: str | Path) -> Path:
    """A manifest file, or a folder holding ``manifest.json``."""
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    if not p.is_file():
        raise ModelError(f"manifest {p} not found; pass a model folder holding {MANIFEST_NAME} "
                         f"or the file itself (make export writes models/emg-raw/)")
    return p


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate ``manifest.json`` (or the one inside folder ``path``)."""
    p = resolve_manifest_path(path)
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ModelError(f"manifest {p} is not valid JSON ({exc})") from exc
    return parse_manifest(data, p)


def write_manifest(data: Mapping[str, Any], folder: str | Path) -> Path:
    """Validate ``data`` and write it as ``folder/manifest.json`` (sorted, stable bytes)."""
    path = Path(folder) / MANIFEST_NAME
    parse_manifest(json.loads(json.dumps(data)), path)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return path


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in 64 KiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def verify_file(entry: ModelEntry | Mapping[str, Any], manifest: Manifest) -> Path:
    """The path of a file ``manifest`` names, once it is there with its recorded sha256.

    ``entry`` is a model entry or a ``{file, sha256, size_bytes}`` record such as the
    manifest's ``checkpoint``. Raises ``ModelError`` naming the file, the manifest and the
    fix when the record is malformed, the file is missing, or its sha256 differs.
    Reads the whole file once (a few ms per MB).
    """
    if isinstance(entry, ModelEntry):
        name, sha, size = entry.file, entry.sha256, entry.size_bytes
    else:
        name, sha, size = entry.get("file"), entry.get("sha256"), entry.get("size_bytes")
        if not (isinstance(name, str) and Path(name).name == name and isinstance(sha, str)
                and _SHA_RE.match(sha)):
            raise ModelError(f"manifest {manifest.path}: file record {dict(entry)!r} needs a "
                             f"file name beside the manifest and a 64-digit sha256; re-export "
                             f"the model")
    path = manifest.folder / name
    if not path.is_file():
        raise ModelError(f"{path}: model file named in {manifest.path} is missing; restore the "
                         f"folder or re-export the model")
    digest = sha256_file(path)
    if digest != sha:
        raise ModelError(f"{path}: sha256 {digest} differs from the manifest's {sha} ("
                         f"{path.stat().st_size} bytes, the manifest says {size}); the file is "
                         f"corrupt, truncated or from another export: re-export the model")
    return path


def checkpoint_path(manifest: Manifest) -> Path:
    """The verified torch checkpoint (``crnn.pt``) of ``manifest``; ``ModelError`` if absent."""
    record = manifest.raw.get("checkpoint")
    if not isinstance(record, Mapping):
        raise ModelError(f"manifest {manifest.path}: field 'checkpoint' is missing; this model "
                         f"has no torch weights to adapt: re-export it with edge-export")
    return verify_file(record, manifest)


def verify_files(manifest: Manifest, *, checkpoint: bool = False) -> None:
    """Check every model file of ``manifest`` (and the checkpoint when ``checkpoint``)."""
    for entry in manifest.models.values():
        verify_file(entry, manifest)
    if checkpoint:
        checkpoint_path(manifest)
