"""The 50 Hz smoothed-mode model: its data, a quick export, and the runtime's mode check.

* The smoothed-mode training data is the simulated armband's own stream: one envelope
  function (``drivers.myo.envelope``) serves both, checked here on a real recording.
* ``edge-export --mode smoothed --quick`` on four real people writes a manifest v2 for the
  smoothed mode (50 x 8 windows at 50 Hz, min-max, no high-pass) whose runtime path equals the
  training path; CI runs it within its time.
* The shipped profiles pair each mode with its own model, and ``edge-run`` refuses the raw
  model with a smoothed sensor and the smoothed model with a raw sensor, naming both.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.profile import check_model_fits_sensor, load_profile
from drivers.myo.envelope import SmoothedEnvelope, smoothed_stream
from drivers.myo.recordings import read_recording
from edge.errors import ConfigError
from edge.inference import Classifier
from edge.manifest import load_manifest
from edge.preprocess import network_input
from export.cli import main as export_main
from export.data import in_mode, load_dataset, windows_of
from export.onnx_export import onnx_input_shape
from firmware_sim.myo import sources

REPO = Path(__file__).resolve().parents[1]
PROFILES = REPO / "profiles"
SHIPPED = REPO / "models" / "emg-smoothed" / "manifest.json"
RAW = REPO / "models" / "emg-raw" / "manifest.json"
PEOPLE = ["Female0", "Female1", "Male0", "Male1"]


def test_the_simulator_streams_exactly_the_training_envelope(myo_root: Path) -> None:
    raw = read_recording(myo_root / "Male0" / "training0" / "classe_5.dat")
    assert sources.SmoothedEmg is SmoothedEnvelope  # one implementation, not a copy
    whole = smoothed_stream(raw)
    assert whole.dtype == np.uint16 and whole.shape == (len(raw) // 4, 8)
    # Fed in uneven blocks, as the simulator's ticks feed it, the stream is the same.
    sim = SmoothedEnvelope()
    rows = [r for i in range(0, len(raw), 7) for r in sim(raw[i:i + 7])]
    np.testing.assert_array_equal(np.array(rows), whole)
    np.testing.assert_array_equal(sources.smooth_reference(raw), whole)
    # The export's smoothed dataset is that stream, recording by recording.
    ds = load_dataset(myo_root, persons=["Male0"])
    smooth = in_mode(ds, "smoothed")
    rec = next(r for r in smooth.recordings if r.index == 5)
    np.testing.assert_array_equal(rec.data, whole)
    assert in_mode(ds, "raw") is ds
    # A hand closing is visible in the envelope: above the rest recording's level.
    rest = smoothed_stream(read_recording(myo_root / "Male0" / "training0" / "classe_0.dat"))
    assert whole.mean() > 2 * rest.mean()


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Path:
    out = tmp_path_factory.mktemp("smoothed") / "models"
    rc = export_main(["--data", str(shared_data), "--out", str(out), "--quick",
                      "--mode", "smoothed", "--persons", ",".join(PEOPLE), "--no-per-user"])
    assert rc == 0
    return out


def test_quick_smoothed_export_writes_a_smoothed_manifest(exported: Path) -> None:
    m = load_manifest(exported)
    assert m.version == 2
    pre = m.preprocessing
    assert (pre.mode, pre.sample_rate_hz, pre.window, pre.stride) == ("smoothed", 50.0, 50, 1)
    assert pre.normalisation == "minmax" and pre.highpass_hz is None
    for v in ("fp32", "int8"):
        assert onnx_input_shape(exported / m.entry(v).file)[1:] == [50, 8]
        assert "cross_subject" in m.entry(v).accuracy
    gate = m.raw["models"]["int8"]["gate"]
    assert gate["max_loss_points"] == 1.0 and isinstance(m.entry("int8").fit, bool)
    assert "drivers.myo.envelope" in m.raw["training"]["signal"]
    assert m.raw["created_from"] == "edge-export --mode smoothed --quick"
    report = (exported / "report.md").read_text()
    assert "No real smoothed-mode recordings exist here" in report
    assert "edge-export --data" in report and "--mode smoothed" in report


def test_smoothed_runtime_path_equals_training_path(exported: Path, myo_root: Path) -> None:
    m = load_manifest(exported)
    ds = in_mode(load_dataset(myo_root, persons=["Male0"]), "smoothed")
    x, _, _ = windows_of(ds.recordings[:3], m.preprocessing)
    assert x.dtype == np.uint16  # what the driver's ring holds in smoothed mode
    trained = network_input(x, m.preprocessing)
    clf = Classifier.from_manifest(exported, "fp32")
    for i in (0, len(x) // 2, len(x) - 1):
        np.testing.assert_array_equal(clf.prepare(x[i]), trained[i:i + 1])
    assert clf.predict_batch(x).shape == (len(x), 7)


def test_shipped_profiles_pair_each_mode_with_its_model() -> None:
    smoothed_model, raw_model = load_manifest(SHIPPED), load_manifest(RAW)
    for name in ("rpi4-smoothed.toml", "dev-2core-smoothed.toml"):
        prof = load_profile(PROFILES / name)
        assert prof.sensor.mode == "smoothed"
        assert load_manifest(prof.manifest_path).path == smoothed_model.path
        check_model_fits_sensor(prof, smoothed_model)
        with pytest.raises(ConfigError, match="sensor.mode = 'smoothed'.*'raw'"):
            check_model_fits_sensor(prof, raw_model)
    with pytest.raises(ConfigError, match="sensor.mode = 'raw'.*'smoothed'"):
        check_model_fits_sensor(load_profile(PROFILES / "rpi4.toml"), smoothed_model)


def swapped_profile(tmp_path: Path, base: str, manifest: Path) -> Path:
    """The shipped profile ``base`` with its model replaced by ``manifest`` (and its replay
    made absolute, as the copy lives elsewhere)."""
    lines = []
    for line in (PROFILES / base).read_text().splitlines():
        if line.startswith("manifest = "):
            line = f'manifest = "{manifest}"'
        elif line.startswith("replay = "):
            line = f'replay = "{PROFILES / "demo-script.toml"}"'
        lines.append(line)
    path = tmp_path / base
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(("base", "manifest", "sensor", "model"), [
    ("dev-2core-smoothed.toml", RAW, "'smoothed' (50 Hz)", "'raw' EMG at 200 Hz"),
    ("dev-2core.toml", SHIPPED, "'raw' (200 Hz)", "'smoothed' EMG at 50 Hz"),
])
def test_edge_run_refuses_the_other_modes_model(tmp_path: Path, base: str, manifest: Path,
                                                sensor: str, model: str) -> None:
    path = swapped_profile(tmp_path, base, manifest)
    proc = subprocess.run([sys.executable, "-m", "app.run", "--profile", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert proc.stderr.startswith("edge-run: "), proc.stderr
    for fragment in (f"sensor.mode = {sensor}", f"trained on {model}", str(manifest)):
        assert fragment in proc.stderr, (fragment, proc.stderr)
