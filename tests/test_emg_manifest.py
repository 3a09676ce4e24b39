"""edge.manifest validation and the checks Classifier.from_manifest makes before loading."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from edge.errors import ModelError
from edge.inference import Classifier
from edge.manifest import load_manifest, parse_manifest, write_manifest

PAYLOAD = b"not really an onnx model"


def valid_manifest() -> dict[str, Any]:
    sha = hashlib.sha256(PAYLOAD).hexdigest()
    crnn_in = {"name": "emg", "shape": ["batch", 52, 8], "dtype": "float32"}
    return {
        "schema_version": 1, "kind": "emg-gesture", "classes": ["rest", "fist", "open"],
        "preprocessing": {"mode": "raw", "sample_rate_hz": 200.0, "window": 52, "stride": 5,
                          "channels": 8, "highpass_hz": 2.0, "normalisation": "standard",
                          "offset": [0.0] * 8, "scale": [10.0] * 8, "feature_threshold": 1.0},
        "models": {
            "fp32": {"file": "crnn_fp32.onnx", "sha256": sha, "size_bytes": len(PAYLOAD),
                     "input": crnn_in, "output": "probs", "kind": "crnn"},
            "int8": {"file": "crnn_int8.onnx", "sha256": sha, "size_bytes": len(PAYLOAD),
                     "input": crnn_in, "output": "probs", "kind": "crnn", "fit": False,
                     "gate": {"loss_points": 3.2}},
            "baseline": {"file": "baseline_lda.onnx", "sha256": sha,
                         "size_bytes": len(PAYLOAD), "kind": "hudgins-lda", "output": "p",
                         "input": {"name": "features", "shape": ["batch", 32],
                                   "dtype": "float32"}},
        },
    }


def test_valid_manifest_parses(tmp_path: Path) -> None:
    path = write_manifest(valid_manifest(), tmp_path)
    m = load_manifest(tmp_path)
    assert m.path == path and m.classes == ("rest", "fist", "open")
    assert m.preprocessing.window == 52 and m.preprocessing.highpass_hz == 2.0
    assert set(m.models) == {"fp32", "int8", "baseline"}
    assert m.models["int8"].fit is False and m.models["fp32"].fit is True
    assert m.models["int8"].extra["gate"] == {"loss_points": 3.2}
    assert m.model_path("fp32") == tmp_path / "crnn_fp32.onnx"


def _broken(edit: str) -> dict[str, Any]:
    d = copy.deepcopy(valid_manifest())
    if edit == "no-classes":
        del d["classes"]
    elif edit == "sha":
        d["models"]["fp32"]["sha256"] = "abc"
    elif edit == "shape":
        d["models"]["fp32"]["input"]["shape"] = ["batch", 50, 8]
    elif edit == "fixed-batch":
        d["models"]["fp32"]["input"]["shape"] = [1, 52, 8]
    elif edit == "version":
        d["schema_version"] = 7
    elif edit == "variant":
        d["models"]["fp16"] = d["models"].pop("fp32")
    elif edit == "scale":
        d["preprocessing"]["scale"] = [0.0] * 8
    elif edit == "no-constants":
        d["preprocessing"]["offset"] = []
    elif edit == "fit":
        d["models"]["int8"]["fit"] = "yes"
    elif edit == "path":
        d["models"]["fp32"]["file"] = "../elsewhere.onnx"
    return d


@pytest.mark.parametrize("edit, field", [
    ("no-classes", "classes"), ("sha", "models.fp32.sha256"),
    ("shape", "models.fp32.input.shape"), ("fixed-batch", "models.fp32.input.shape"),
    ("version", "schema_version"), ("variant", "models.fp16"), ("scale", "scale"),
    ("no-constants", "preprocessing.offset/scale"), ("fit", "models.int8.fit"),
    ("path", "models.fp32.file"),
])
def test_errors_name_the_field(edit: str, field: str) -> None:
    with pytest.raises(ModelError, match=field.replace(".", r"\.")):
        parse_manifest(_broken(edit), Path("m/manifest.json"))


def test_missing_manifest_and_bad_json(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not found"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_manifest(tmp_path)


def test_classifier_checks_before_loading(tmp_path: Path) -> None:
    write_manifest(valid_manifest(), tmp_path)
    # int8 is marked unfit: refused without force, whatever the file holds.
    with pytest.raises(ModelError, match="unfit"):
        Classifier.from_manifest(tmp_path, "int8")
    with pytest.raises(ModelError, match="missing"):
        Classifier.from_manifest(tmp_path, "fp32")
    (tmp_path / "crnn_fp32.onnx").write_bytes(PAYLOAD + b"tampered")
    with pytest.raises(ModelError, match="sha256"):
        Classifier.from_manifest(tmp_path, "fp32")
    with pytest.raises(ModelError, match="variant"):
        Classifier.from_manifest(tmp_path, "fp16")


def test_written_manifest_is_stable(tmp_path: Path) -> None:
    a = write_manifest(valid_manifest(), tmp_path).read_bytes()
    b = write_manifest(json.loads(a), tmp_path).read_bytes()
    assert a == b


def v2_manifest() -> dict[str, Any]:
    d = copy.deepcopy(valid_manifest())
    d["schema_version"], d["kind"] = 2, "emg"
    fp32 = d["models"]["fp32"]
    stage = {k: fp32.pop(k) for k in ("file", "sha256", "size_bytes", "input", "output")}
    fp32["chain"] = [stage]
    return d


def test_version_1_and_version_2_read_alike(tmp_path: Path) -> None:
    v1 = parse_manifest(valid_manifest(), Path("m/manifest.json"))
    v2 = parse_manifest(v2_manifest(), Path("m/manifest.json"))
    assert (v1.version, v1.kind) == (1, "emg") and (v2.version, v2.kind) == (2, "emg")
    assert v1.preprocessing == v2.preprocessing
    for variant in ("fp32", "int8", "baseline"):
        a, b = v1.models[variant], v2.models[variant]
        assert (a.file, a.sha256, a.input, a.output) == (b.file, b.sha256, b.input, b.output)
        assert len(a.stages) == len(b.stages) == 1


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(kind="sonar"), "kind.*unknown model kind 'sonar'; known kinds: .*emg"),
    (lambda d: d.pop("kind"), r"'kind' is missing"),
    (lambda d: d["models"]["fp32"].update(chain=[]), r"models\.fp32\.chain"),
    (lambda d: d["models"]["fp32"]["chain"][0]["input"].update(dtype="int4"),
     r"models\.fp32\.chain\[0\]\.input\.dtype.*float32.*uint8"),
    (lambda d: d["models"]["fp32"].update(kind="resnet"), r"models\.fp32\.kind"),
])
def test_version_2_errors_name_the_field(edit: Any, message: str) -> None:
    d = v2_manifest()
    edit(d)
    with pytest.raises(ModelError, match=message):
        parse_manifest(d, Path("m/manifest.json"))


def test_uint8_inputs_need_version_2() -> None:
    d = valid_manifest()
    d["models"]["fp32"]["input"]["dtype"] = "uint8"
    with pytest.raises(ModelError, match=r"models\.fp32\.input\.dtype.*\['float32'\]"):
        parse_manifest(d, Path("m/manifest.json"))
