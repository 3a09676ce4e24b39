"""edge-calibrate never writes a half model, checks every file it reads, and refuses unfit int8.

Issue 10 item 4. The model is a copy of the shipped ``models/emg-raw`` (real ONNX files and
``crnn.pt``); recordings are either one real cycle of a shared-dataset person or seeded random
int8 values, on which the int8 variant fails its accuracy gate (5 points lost against fp32,
the limit is 1).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ModelError
from edge.inference import Classifier
from edge.manifest import load_manifest, verify_file
from export import calibrate as calibrate_cli
from export.data import load_dataset
from export.evaluate import evaluate_per_user
from export.package import ModelFolder

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "emg-raw"
# A killed run must have started writing its models within this long (it loads torch and
# fits an LDA first: seconds on an idle machine, much more on two shared cores).
WRITING_DEADLINE_S = 300.0


def _model_copy(folder: Path) -> Path:
    shutil.copytree(SHIPPED, folder)
    return folder


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture
def random_recordings(tmp_path: Path) -> Path:
    """One person's seven gestures of seeded random int8 values: an int8-unfit calibration."""
    session = tmp_path / "rec" / "me" / "s1"
    session.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(7):
        rng.integers(-128, 128, (400, 8)).astype("<i2").tofile(session / f"classe_{i}.dat")
    return session.parent


@pytest.fixture
def real_recordings(tmp_path: Path, myo_root: Path) -> Path:
    """Cycle 0 (one recording of each gesture) of a real person."""
    session = tmp_path / "real" / "me" / "s1"
    session.mkdir(parents=True)
    for i in range(7):
        (session / f"classe_{i}.dat").symlink_to(myo_root / "Female0" / "training0"
                                                 / f"classe_{i}.dat")
    return session.parent


def _calibrate(model: Path, recordings: Path, out: Path, *flags: str) -> int:
    return calibrate_cli.main(["--model", str(model), "--recordings", str(recordings),
                               "--out", str(out), *flags])


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
@pytest.mark.parametrize("name", ["crnn.pt", "crnn_int8.onnx", "crnn_fp32.onnx"])
def test_a_damaged_file_of_the_model_is_refused_before_any_work(
        tmp_path: Path, random_recordings: Path, capsys: pytest.CaptureFixture[str],
        name: str, damage: str) -> None:
    model = _model_copy(tmp_path / "model")
    path = model / name
    if damage == "flip":
        _flip_byte(path)
    elif damage == "truncate":
        path.write_bytes(path.read_bytes()[:-10])
    else:
        path.unlink()
    out = tmp_path / "out"
    assert _calibrate(model, random_recordings, out) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    expected = {"flip": r"sha256 .* differs from the manifest's .* \(\d+ bytes",
                "truncate": r"differs from the manifest's .*, truncated",
                "delete": "is missing"}[damage]
    assert err.startswith(f"edge-calibrate: {path}: ")
    assert re.search(expected, err) and "re-export" in err
    assert not out.exists() and _leftovers(tmp_path) == []


def test_edge_eval_per_user_checks_the_checkpoint_too(tmp_path: Path,
                                                       random_recordings: Path) -> None:
    model = _model_copy(tmp_path / "model")
    _flip_byte(model / "crnn.pt")
    session = random_recordings / "s1"
    for i in range(7, 14):  # a second cycle to test on
        shutil.copy(session / f"classe_{i - 7}.dat", session / f"classe_{i}.dat")
    ds = load_dataset(random_recordings.parent)
    with pytest.raises(ModelError, match="crnn.pt: sha256 .* differs from the manifest"):
        evaluate_per_user(model, ds, ["me"], calibration_cycles=(0,), log=lambda s: None)


def test_the_runtime_refuses_a_truncated_model_file(tmp_path: Path) -> None:
    model = _model_copy(tmp_path / "model")
    (model / "crnn_int8.onnx").write_bytes((model / "crnn_int8.onnx").read_bytes()[:100])
    with pytest.raises(ModelError, match=r"crnn_int8.onnx: sha256 .* \(100 bytes, the manifest"):
        Classifier.from_manifest(model, "int8")
    assert Classifier.from_manifest(model, "fp32").classes  # the intact files still load


def test_a_missing_checkpoint_record_is_refused(tmp_path: Path, random_recordings: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    model = _model_copy(tmp_path / "model")
    manifest = load_manifest(model)
    raw = dict(manifest.raw)
    del raw["checkpoint"]
    (model / "manifest.json").write_text(json.dumps(raw))
    assert _calibrate(model, random_recordings, tmp_path / "out") == 2
    assert "field 'checkpoint' is missing" in capsys.readouterr().err


def test_an_existing_out_folder_is_refused_without_force(
        tmp_path: Path, random_recordings: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    old = _model_copy(tmp_path / "old")
    before = _digests(old)

    def no_fit(*args: object, **kwargs: object) -> None:
        raise AssertionError("refused only after fitting")

    monkeypatch.setattr(calibrate_cli, "adapt_crnn", no_fit)
    assert _calibrate(SHIPPED, random_recordings, old) == 2
    assert "already exists; pass --force" in capsys.readouterr().err
    assert _digests(old) == before


def test_force_never_replaces_a_folder_that_is_not_a_model(
        tmp_path: Path, random_recordings: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.txt").write_text("not a model")
    assert _calibrate(SHIPPED, random_recordings, other, "--force", "--keep-unfit") == 2
    assert "is not a model folder" in capsys.readouterr().err
    assert (other / "thesis.txt").read_text() == "not a model"
    assert _leftovers(tmp_path) == []


def test_force_replaces_an_old_model_once_the_new_one_is_complete(
        tmp_path: Path, real_recordings: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = _model_copy(tmp_path / "old")
    assert _calibrate(SHIPPED, real_recordings, old, "--force") == 0
    m = load_manifest(old)
    assert m.raw["created_by"] == "edge-calibrate" and m.entry("int8").fit
    for entry in m.models.values():
        verify_file(entry, m)
    assert _leftovers(tmp_path) == []
    assert oct(old.stat().st_mode & 0o777) == "0o755"


def test_an_interrupted_run_leaves_the_old_model_intact(
        tmp_path: Path, random_recordings: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    old = _model_copy(tmp_path / "old")
    before = _digests(old)
    written: list[Path] = []

    def interrupt(self: ModelFolder, *args: object, **kwargs: object) -> bool:
        written.extend(self.out.iterdir())  # every model file is written by now
        raise KeyboardInterrupt

    monkeypatch.setattr(ModelFolder, "apply_int8_gate", interrupt)
    assert _calibrate(SHIPPED, random_recordings, old, "--force", "--keep-unfit") == 130
    assert "interrupted" in capsys.readouterr().err
    assert {p.name for p in written} >= {"crnn_fp32.onnx", "crnn_int8.onnx", "crnn.pt"}
    assert all(p.parent != old for p in written)  # written beside it, not into it
    assert _digests(old) == before
    assert _leftovers(tmp_path) == []


def test_a_killed_run_leaves_the_old_model_intact(tmp_path: Path,
                                                  random_recordings: Path) -> None:
    old = _model_copy(tmp_path / "old")
    before = _digests(old)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "export.calibrate", "--model", str(SHIPPED), "--recordings",
         str(random_recordings), "--out", str(old), "--force", "--keep-unfit"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + WRITING_DEADLINE_S
        while not list(tmp_path.glob(".old.partial-*/crnn_fp32.onnx")):
            assert proc.poll() is None, "edge-calibrate ended before it wrote anything"
            assert time.monotonic() < deadline, "edge-calibrate never started writing"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert _digests(old) == before
    # A killed process cannot clean up: its partial folder is hidden and names itself.
    assert all(".partial-" in name for name in _leftovers(tmp_path))


def test_an_unfit_int8_is_said_loudly_and_not_written(
        tmp_path: Path, random_recordings: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mine"
    assert _calibrate(SHIPPED, random_recordings, out) == 3
    err = capsys.readouterr().err
    assert "int8 model is UNFIT" in err and "--keep-unfit" in err
    assert f"nothing was written to {out}" in err
    assert not out.exists() and _leftovers(tmp_path) == []


def test_keep_unfit_writes_it_marked_unfit_with_a_warning(
        tmp_path: Path, random_recordings: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mine"
    assert _calibrate(SHIPPED, random_recordings, out, "--keep-unfit") == 0
    captured = capsys.readouterr()
    assert "WARNING: the int8 model" in captured.err and "UNFIT" in captured.err
    m = load_manifest(out)
    assert not m.entry("int8").fit
    with pytest.raises(ModelError, match="marked unfit"):
        Classifier.from_manifest(out, "int8")
