"""The model manifest (``manifest.json``): what a model expects and how good it is.

``edge-export`` and ``edge-calibrate`` write it beside the ONNX files; ``edge.inference``
reads it through ``load_manifest``, which validates every field it relies on and names the
field, the bad value and what was expected when something is wrong. The edge runtime
imports it: only the standard library and ``edge.preprocess`` (numpy).

Schema (``schema_version`` 2; version 1 differs only where noted)::

    schema_version   2 (1: the first release, still read)
    kind             the model kind, a name in ``edge.modelkinds`` ("emg"; version 1 and the
                     exporter so far write "emg-gesture", read as "emg"); it selects how
                     ``preprocessing`` is read and applied
    created_by       tool and package version that wrote it
    created_from     free-form note (command line)
    classes          [name, ...]                 class i of every model's output
    preprocessing    the kind's table; for "emg" edge.preprocess.PreprocessConfig.to_dict()
                     (mode, sample_rate_hz, window, stride, channels, highpass_hz,
                      normalisation, offset, scale, feature_threshold)
    models           {variant: model}            variant in fp32 | int8 | baseline
        file         file name, relative to the manifest's folder: beside it, or in a
                     sibling folder under the same models/ ("../hands/x.onnx"); no other
                     path (nothing outside models/)
        sha256       hex digest of the file
        size_bytes   file size
        input        {name, shape, dtype}        shape[0] is "batch" (dynamic); dtype
                                                 float32 or uint8 (uint8: version 2 only)
        output       name of the probability output
        chain        (version 2, instead of file .. output) a list of ONNX Runtime
                     sessions run in turn, each {file, sha256, size_bytes, input, output}:
                     the output of one is the input of the next (a landmark network feeding
                     a classifier); the last one's output is the probabilities
        kind         "crnn" | "hudgins-lda" for "emg"; any name for other model kinds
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

Only ``schema_version``, ``kind``, ``classes``, ``preprocessing`` and ``models`` are
validated on load; the rest is a record for people and for ``edge-eval``. ``verify_file``
checks a file the manifest names (a model stage or the checkpoint) against its sha256 and size
before it is read; ``verify_files`` checks them all.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from edge.errors import ConfigError, ModelError
from edge.modelkinds import ModelKind, model_kind

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
MANIFEST_NAME = "manifest.json"
VARIANTS = ("fp32", "int8", "baseline")
EMG_MODEL_KINDS = ("crnn", "hudgins-lda")
DTYPES = ("float32", "uint8")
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
class Stage:
    """One ONNX Runtime session of a model: its file, hash, input and output."""

    file: str
    sha256: str
    size_bytes: int
    input: TensorSpec
    output: str
    role: str = ""  # what the session does in a chain (hand models: palm_detection, ...)


@dataclass(frozen=True)
class ModelEntry:
    """One model of the manifest: one file, or a chain of them (``stages``).

    ``file``, ``sha256``, ``size_bytes`` and ``input`` are the first session's, ``output``
    the last one's (for a single file, simply the file's).
    """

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
    stages: tuple[Stage, ...] = ()


@dataclass(frozen=True)
class Manifest:
    """A validated manifest; ``path`` is the manifest file, ``folder`` holds the models."""

    path: Path
    classes: tuple[str, ...]
    preprocessing: Any  # the kind's config: edge.preprocess.PreprocessConfig for "emg"
    models: dict[str, ModelEntry]
    raw: dict[str, Any]
    kind: str = "emg"
    version: int = SCHEMA_VERSION

    @property
    def model_kind(self) -> ModelKind:
        return model_kind(self.kind)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def model_path(self, variant: str) -> Path:
        """The (first) ONNX file of ``variant``."""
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


def _tensor(obj: Any, path: Path, where: str, dtypes: tuple[str, ...] = DTYPES) -> TensorSpec:
    if not isinstance(obj, Mapping):
        raise _fail(path, where, f"must be an object {{name, shape, dtype}}, got {obj!r}")
    name = _get(obj, "name", str, path, f"{where}.")
    shape = _get(obj, "shape", list, path, f"{where}.")
    if not shape or shape[0] != "batch" or not all(
            isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape[1:]):
        raise _fail(path, f"{where}.shape", f"must be [\"batch\", positive ints...], got {shape}")
    dtype = _get(obj, "dtype", str, path, f"{where}.")
    if dtype not in dtypes:
        raise _fail(path, f"{where}.dtype", f"must be one of {list(dtypes)}, got {dtype!r}")
    return TensorSpec(name=name, shape=tuple(shape), dtype=dtype)


def model_file_ok(file: str) -> bool:
    """Whether ``file`` names a model file beside the manifest (``x.onnx``) or in a sibling
    folder under the same ``models/`` folder (``../hands/x.onnx``, networks several models
    share). Anything else (absolute, deeper, ``../..``) could reach outside ``models/``."""
    parts = PurePosixPath(file).parts
    plain = all(p not in ("", ".", "..") and "\\" not in p for p in parts[-2:])
    if len(parts) == 1:
        return plain and not PurePosixPath(file).is_absolute()
    return len(parts) == 3 and parts[0] == ".." and plain


def _stage(obj: Any, path: Path, where: str, dtypes: tuple[str, ...]) -> Stage:
    if not isinstance(obj, Mapping):
        raise _fail(path, where, f"must be an object, got {obj!r}")
    file = _get(obj, "file", str, path, f"{where}.")
    if not model_file_ok(file):
        raise _fail(path, f"{where}.file", "must be a file name beside the manifest or in a "
                    f"sibling folder under models/ ('../hands/x.onnx'), got {file!r}")
    sha = _get(obj, "sha256", str, path, f"{where}.")
    if not _SHA_RE.match(sha):
        raise _fail(path, f"{where}.sha256", f"must be 64 lower-case hex digits, got {sha!r}")
    size = _get(obj, "size_bytes", int, path, f"{where}.")
    if size <= 0:
        raise _fail(path, f"{where}.size_bytes", f"must be > 0, got {size}")
    if "output" in obj or "outputs" not in obj:
        output = _get(obj, "output", str, path, f"{where}.")
    else:
        # A session with several outputs (the hand networks) lists them all; the probability
        # output of a classifier is "probs" (skl2onnx with zipmap=False).
        outputs = _get(obj, "outputs", list, path, f"{where}.")
        if not outputs or not all(isinstance(o, str) and o for o in outputs):
            raise _fail(path, f"{where}.outputs", f"must list output names, got {outputs!r}")
        output = "probs" if "probs" in outputs else outputs[0]
    role = obj.get("role", "")
    if not isinstance(role, str):
        raise _fail(path, f"{where}.role", f"must be a string, got {role!r}")
    return Stage(file=file, sha256=sha, size_bytes=size,
                 input=_tensor(obj.get("input"), path, f"{where}.input", dtypes),
                 output=output, role=role)


def _model(variant: str, obj: Any, path: Path, version: int, kind_name: str) -> ModelEntry:
    where = f"models.{variant}"
    if not isinstance(obj, Mapping):
        raise _fail(path, where, f"must be an object, got {obj!r}")
    dtypes = DTYPES if version >= 2 else ("float32",)
    if version >= 2 and "chain" in obj:
        chain = obj["chain"]
        if not isinstance(chain, list) or not chain:
            raise _fail(path, f"{where}.chain", f"must list at least one session, got {chain!r}")
        stages = tuple(_stage(st, path, f"{where}.chain[{i}]", dtypes)
                       for i, st in enumerate(chain))
    else:
        stages = (_stage(obj, path, where, dtypes),)
    kind = _get(obj, "kind", str, path, f"{where}.")
    if kind_name == "emg" and kind not in EMG_MODEL_KINDS:
        raise _fail(path, f"{where}.kind", f"must be one of {list(EMG_MODEL_KINDS)}, got"
                    f" {kind!r}")
    accuracy = obj.get("accuracy", {})
    if not isinstance(accuracy, Mapping):
        raise _fail(path, f"{where}.accuracy", f"must be an object, got {accuracy!r}")
    fit = obj.get("fit", True)
    if not isinstance(fit, bool):
        raise _fail(path, f"{where}.fit", f"must be true or false, got {fit!r}")
    known = {"file", "sha256", "size_bytes", "input", "output", "kind", "accuracy", "fit",
             "chain"}
    first, last = stages[0], stages[-1]
    return ModelEntry(
        variant=variant, file=first.file, sha256=first.sha256, size_bytes=first.size_bytes,
        input=first.input, output=last.output, kind=kind,
        accuracy=dict(accuracy), fit=fit,
        extra={k: v for k, v in obj.items() if k not in known}, stages=stages)


def parse_manifest(data: Any, path: Path) -> Manifest:
    """Validate an already decoded manifest object (``path`` is used in messages)."""
    if not isinstance(data, Mapping):
        raise ModelError(f"manifest {path}: must be a JSON object, got {type(data).__name__}")
    version = _get(data, "schema_version", int, path, "")
    if version not in READABLE_VERSIONS:
        raise _fail(path, "schema_version", f"is {version}; this runtime reads versions "
                    f"{list(READABLE_VERSIONS)}: re-export the model or update gesture-edge")
    # Version 1 had one kind, and some version-1 files do not name it.
    kind_field = data.get("kind", "emg-gesture") if version == 1 else _get(
        data, "kind", str, path, "")
    try:
        kind = model_kind(kind_field)
    except ConfigError as exc:
        raise _fail(path, "kind", str(exc)) from None
    classes = _get(data, "classes", list, path, "")
    if len(classes) < 2 or not all(isinstance(c, str) and c for c in classes) \
            or len(set(classes)) != len(classes):
        raise _fail(path, "classes", f"must list at least 2 distinct names, got {classes}")
    pre = _get(data, "preprocessing", dict, path, "")
    try:
        cfg = kind.parse(pre)
    except ConfigError as exc:
        raise ModelError(f"manifest {path}: {exc}") from exc
    if getattr(cfg, "fitted", True) is False:
        raise _fail(path, "preprocessing.offset/scale", f"are empty but normalisation is "
                    f"{cfg.normalisation!r}: the export did not store its constants")
    if version >= 2 and "models" not in data and "chain" in data:
        # One model written as a top-level chain (the hand models): the fp32 variant.
        models_obj = {"fp32": {"kind": kind.name, "chain": data["chain"],
                               "accuracy": data.get("accuracy", {})}}
    else:
        models_obj = _get(data, "models", dict, path, "")
    if not models_obj:
        raise _fail(path, "models", "must name at least one model")
    models: dict[str, ModelEntry] = {}
    for variant, obj in models_obj.items():
        if variant not in VARIANTS:
            raise _fail(path, f"models.{variant}", f"is not a known variant {list(VARIANTS)}")
        entry = _model(variant, obj, path, version, kind.name)
        expected = tuple(kind.input_shape(cfg, entry.kind))
        if tuple(entry.input.shape[1:]) != expected:
            raise _fail(path, f"models.{variant}.input.shape",
                        f"is {list(entry.input.shape)} but preprocessing gives "
                        f"[\"batch\", {', '.join(map(str, expected))}]")
        models[variant] = entry
    return Manifest(path=path, classes=tuple(classes), preprocessing=cfg, models=models,
                    raw=dict(data), kind=kind.name, version=version)


def resolve_manifest_path(path: str | Path, what: str = "manifest",
                          hint: str = f"pass a model folder holding {MANIFEST_NAME} or the file "
                                      "itself (make export writes models/emg-raw/)") -> Path:
    """A manifest file, or a folder holding ``manifest.json``; ``ModelError`` ``"<what> <path>
    not found; <hint>"`` when there is none."""
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    if not p.is_file():
        raise ModelError(f"{what} {p} not found; {hint}")
    return p


def read_manifest_json(path: str | Path, what: str = "manifest",
                       hint: str | None = None) -> tuple[Path, Any]:
    """The manifest's path and its decoded JSON (not yet validated: each model kind's parser
    does that); ``ModelError`` when it is missing (see ``resolve_manifest_path``) or not JSON."""
    p = (resolve_manifest_path(path, what) if hint is None
         else resolve_manifest_path(path, what, hint))
    try:
        return p, json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ModelError(f"manifest {p} is not valid JSON ({exc})") from exc


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate ``manifest.json`` (or the one inside folder ``path``)."""
    p, data = read_manifest_json(path)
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


def verify_file(entry: ModelEntry | Stage | Mapping[str, Any], manifest: Manifest) -> Path:
    """The path of a file ``manifest`` names, once it is there with its recorded sha256.

    ``entry`` is a model entry (its first stage), one stage of a chain, or a
    ``{file, sha256, size_bytes}`` record such as the
    manifest's ``checkpoint``. Raises ``ModelError`` naming the file, the manifest and the
    fix when the record is malformed, the file is missing, or its sha256 differs.
    Reads the whole file once (a few ms per MB).
    """
    if isinstance(entry, (ModelEntry, Stage)):
        name, sha, size = entry.file, entry.sha256, entry.size_bytes
    else:
        name, sha, size = entry.get("file"), entry.get("sha256"), entry.get("size_bytes")
        if not (isinstance(name, str) and model_file_ok(name) and isinstance(sha, str)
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
        for stage in entry.stages:
            verify_file(stage, manifest)
    if checkpoint:
        checkpoint_path(manifest)
