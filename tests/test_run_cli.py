"""``edge-run`` error paths: a clear message on stderr, non-zero exit, no traceback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomllib
from fake_models import write_model_folder

from app.launch import prepare_script
from app.report import Reporter, decision_json
from app.run import main
from edge.commands import GripperCommand
from edge.decision import Decision
from edge.errors import DatasetError

REPO = Path(__file__).resolve().parents[1]


def profile(tmp_path: Path, manifest: Path, extra: str = "", replay: str = "",
            model: str = "") -> Path:
    """A profile of ``manifest`` (int8) on the simulated armband; ``model`` adds lines to
    its ``[model]`` table, ``extra`` tables after ``[sensor]``."""
    p = tmp_path / "p.toml"
    p.write_text(
        f'[model]\nmanifest = "{manifest}"\nvariant = "int8"\n{model}'
        f'[sensor]\nsource = "sim"\nreplay = "{replay}"\n{extra}'
    )
    return p


def dev_profile(tmp_path: Path, old: str, new: str) -> Path:
    """``profiles/dev-2core.toml`` with its relative paths made absolute and ``old``
    replaced by ``new`` (which must be in it), written into ``tmp_path``."""
    text = (REPO / "profiles" / "dev-2core.toml").read_text()
    assert old in text, old
    text = text.replace('"../models/', f'"{REPO}/models/').replace(
        '"demo-script.toml"', f'"{REPO}/profiles/demo-script.toml"').replace(old, new, 1)
    p = tmp_path / "dev.toml"
    p.write_text(text)
    return p


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.run", *args], capture_output=True, text=True, timeout=60,
        cwd=REPO,
    )


def assert_clean_error(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("edge-run: "), proc.stderr
    for f in fragments:
        assert f in proc.stderr, (f, proc.stderr)
    assert proc.stdout == ""


def test_unknown_profile_field(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    p = profile(tmp_path, manifest, extra="[decision]\nthreshhold = 0.5\n")
    proc = run_cli("--profile", str(p))
    assert proc.returncode == 2
    assert_clean_error(proc, "decision.threshhold", "threshold")


def test_corrupt_model_file(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m", corrupt="bytes")
    proc = run_cli("--profile", str(profile(tmp_path, manifest)))
    assert proc.returncode == 2
    assert_clean_error(proc, "int8.onnx", "cannot load")


def test_model_file_not_matching_its_hash(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m", corrupt="hash")
    proc = run_cli("--profile", str(profile(tmp_path, manifest)))
    assert_clean_error(proc, "sha256", "corrupt")


def test_wrong_input_shape(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m", model_window=40)
    proc = run_cli("--profile", str(profile(tmp_path, manifest)))
    assert proc.returncode == 2
    assert_clean_error(proc, "input shape", "52")


def test_unfit_int8_is_refused_unless_forced(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m", int8_fit=False)
    proc = run_cli("--profile", str(profile(tmp_path, manifest)))
    assert_clean_error(proc, "unfit")


def test_missing_manifest(tmp_path: Path) -> None:
    proc = run_cli("--profile", str(profile(tmp_path, tmp_path / "nope" / "manifest.json")))
    assert_clean_error(proc, "manifest", "not found")


def test_missing_profile(tmp_path: Path) -> None:
    proc = run_cli("--profile", str(tmp_path / "absent.toml"))
    assert_clean_error(proc, "cannot read profile")


def test_missing_recordings(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    script = tmp_path / "s.toml"
    script.write_text(f'root = "{tmp_path}"\n[[segment]]\nfile = "P/classe_0.dat"\nseconds = 1\n')
    proc = run_cli("--profile", str(profile(tmp_path, manifest, replay=str(script))))
    assert proc.returncode == 2
    assert_clean_error(proc, "classe_0.dat", "not found")


def test_data_root_that_does_not_exist(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    p = profile(tmp_path, manifest, replay=str(REPO / "profiles" / "demo-script.toml"))
    proc = run_cli("--profile", str(p), "--data", str(tmp_path / "no-data"))
    assert_clean_error(proc, "no-data", "--data")


def test_labels_the_model_lacks(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    p = profile(tmp_path, manifest, extra='[map]\npreset = "myo10"\n')
    proc = run_cli("--profile", str(p))
    assert_clean_error(proc, "does not know")


def test_bad_duration_in_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    manifest = write_model_folder(tmp_path / "m")
    assert main(["--profile", str(profile(tmp_path, manifest)), "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err


def test_console_script_is_declared() -> None:
    table = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert table["project"]["scripts"]["edge-run"] == "app.run:main"
    assert table["project"]["scripts"]["edge-profile"] == "app.bench:main"


def test_prepare_script_rewrites_the_root(tmp_path: Path, shared_data: Path) -> None:
    script = REPO / "profiles" / "demo-script.toml"
    out = prepare_script(script, shared_data, "myo-armband-dataset/PreTrainingDataset", tmp_path)
    table = tomllib.loads(out.read_text())
    assert Path(table["root"]) == (shared_data / "myo-armband-dataset" /
                                   "PreTrainingDataset").resolve()
    assert table["segment"] == tomllib.loads(script.read_text())["segment"]
    # Without --data the script is used as it is.
    assert prepare_script(script, None, "x", tmp_path) == script
    with pytest.raises(DatasetError, match="not found"):
        prepare_script(script, tmp_path, "nothing-here", tmp_path)


def test_events_lines_carry_the_required_fields(tmp_path: Path) -> None:
    import io

    out, events = io.StringIO(), io.StringIO()
    rep = Reporter(out, events, quiet=False, t0_ns=0)
    stages = {"sample": 1_000_000, "acquired": 1_200_000, "recognised": 1_900_000,
              "decided": 2_000_000, "sent": 2_100_000}
    rep.on_decision(Decision(1_000_000, "hand_close", 0.93, GripperCommand(1.0), stages,
                             "accepted"))
    rep.on_decision(Decision(1_025_000, "neutral", 0.88, None, dict(stages), "rest"))
    records = [json.loads(line) for line in events.getvalue().splitlines()]
    assert [r["command"] for r in records] == [
        {"type": "GripperCommand", "position": 1.0, "max_effort": 0.0}, None]
    for r in records:
        assert {"t_ns", "gesture", "confidence", "command", "latency_ms"} <= set(r)
        assert r["latency_ms"]["total"] == pytest.approx(1.1)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "hand_close" in lines[0] and "GripperCommand" in lines[0]
    summary = rep.summary({"decisions": 2, "commands": 1, "dropped": {"recognition": 0}}, {})
    assert "p50" in summary and "p99" in summary and "decisions 2" in summary
    assert decision_json(Decision(0, None, 0.0, None, {}))["command"] is None


class FakeNode:
    """The parts of drivers.ros.node.EdgeRosNode that RosSink uses."""

    def __init__(self, joints: tuple[float, ...] | None, status: str = "sent") -> None:
        from types import SimpleNamespace

        from drivers.ros.limits import ArmLimits

        self.config = SimpleNamespace(arm_limits=ArmLimits())
        self.joint_positions = joints
        self.status = status
        self.published: list[object] = []
        self.reported: list[dict[str, object]] = []

    def publish(self, command: object) -> object:
        from types import SimpleNamespace

        self.published.append(command)
        return SimpleNamespace(status=self.status, detail="limit" if self.status == "refused"
                               else "")

    def report_decision(self, **kw: object) -> None:
        self.reported.append(kw)


def test_ros_sink_resolves_cartesian_steps_and_reports_every_decision() -> None:
    from app.run import RosSink
    from edge.commands import CartesianStep, JointTarget
    from edge.errors import SafetyError
    from edge.kinematics import StepLimits, forward

    home = (0.3, -2.0, 2.0, -1.6, -1.5707963, 0.0)
    node = FakeNode(home)
    sink = RosSink(node, StepLimits())
    sink.send(Decision(1, "radial_deviation", 0.9, CartesianStep("z", 0.05), {"sample": 1}))
    sink.send(Decision(2, "neutral", 0.9, None, {"sample": 2}))
    (target,) = node.published
    assert isinstance(target, JointTarget)
    assert forward(target.positions)[2, 3] - forward(home)[2, 3] == pytest.approx(0.05)
    assert [r["gesture"] for r in node.reported] == ["radial_deviation", "neutral"]
    assert node.reported[0]["command"] == target  # what was actually commanded
    with pytest.raises(SafetyError, match="joint_states"):
        RosSink(FakeNode(None), StepLimits()).send(
            Decision(3, "x", 0.9, CartesianStep("z", 0.05), {}))
    refusing = FakeNode(home, status="refused")
    with pytest.raises(SafetyError, match="limit"):
        RosSink(refusing, StepLimits()).send(Decision(4, "x", 0.9, GripperCommand(1.0), {}))
    assert len(refusing.reported) == 1


def test_no_armband_is_a_clear_runtime_error(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    p = tmp_path / "ble.toml"
    p.write_text(f'[model]\nmanifest = "{manifest}"\n[sensor]\nsource = "ble"\nname = "NoSuchMyo"'
                 '\nconnect_timeout_s = 2.0\n[robots]\ntargets = []\n')
    proc = run_cli("--profile", str(p))
    assert "Traceback" not in proc.stderr
    if not any(Path("/sys/class/bluetooth").glob("hci*")):
        # No adapter at all: edge-run's preflight (app.doctor) refuses before connecting.
        assert proc.returncode == 2
        [line] = proc.stderr.strip().splitlines()
        assert line.startswith("edge-run: bluetooth adapter: no adapter in /sys/class/bluetooth")
        return
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("edge-run: armband")
    assert "warning" not in proc.stderr


def test_smoothed_sensor_with_the_raw_model_is_refused_naming_both(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    proc = run_cli("--profile", str(profile(tmp_path, manifest, extra='mode = "smoothed"\n')))
    assert proc.returncode == 2
    assert_clean_error(proc, "sensor.mode = 'smoothed'", "50 Hz", str(manifest), "'raw'",
                       "200 Hz")


def test_unknown_sensor_kind_names_the_known_ones(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    proc = run_cli("--profile", str(profile(tmp_path, manifest, extra='kind = "sonar"\n')))
    assert proc.returncode == 2
    assert_clean_error(proc, "sensor kind 'sonar'", "myo")


def test_ctrl_c_during_the_model_load_exits_130(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    # The model's probe prediction runs inside `except Exception` (onnxruntime's errors):
    # a SIGINT there must stop the run (130), not be reported as a model error (2).
    from edge.inference import Classifier

    def interrupted_predict(self: Classifier, window: object) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(30)  # the handler raises out of this sleep at once
        raise AssertionError("SIGINT did not interrupt the model probe")

    monkeypatch.setattr(Classifier, "predict", interrupted_predict)
    manifest = write_model_folder(tmp_path / "m")
    status = main(["--profile", str(profile(tmp_path, manifest)), "--no-robots"])
    err = capsys.readouterr().err
    assert status == 130, err
    assert "stopped by SIGINT" in err and "model" not in err


def test_cores_that_are_not_available_are_refused_by_name(tmp_path: Path) -> None:
    allowed = sorted(os.sched_getaffinity(0))
    missing = max(allowed) + 1
    proc = run_cli("--profile", str(profile(tmp_path, write_model_folder(tmp_path / "m"))),
                   "--cores", f"0,{missing}", "--no-robots")
    assert_clean_error(proc, f"core(s) [{missing}] are not available", str(allowed))
    assert proc.returncode == 2


def test_cores_pin_the_runtime_before_the_model_loads(tmp_path: Path) -> None:
    # Core 0 only; the missing manifest then fails after pinning, so nothing else starts.
    code = ("import os, sys; from app.run import main; status = main(sys.argv[1:]);"
            " print(sorted(os.sched_getaffinity(0))); sys.exit(status)")
    proc = subprocess.run(
        [sys.executable, "-c", code, "--profile", str(profile(tmp_path, tmp_path / "none")),
         "--cores", "0", "--no-robots"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2 and "not found" in proc.stderr
    assert proc.stdout.strip() == "[0]"
