"""``edge-doctor`` and ``edge-run``'s preflight: each missing piece is named with its fix.

Absence is simulated, never made by uninstalling: a child interpreter runs the command with an
import blocker on ``sys.meta_path`` (``rclpy``, ``control_msgs``), or a test hands the checks a
broken model folder or a narrower CPU set.
"""

from __future__ import annotations

import platform
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from app.doctor import Needs, check_cores, main
from app.profile import load_profile, profile_from_dict
from drivers.ros import distro

REPO = Path(__file__).resolve().parents[1]
DEV = REPO / "profiles" / "dev-2core.toml"

# Runs ``module.main(argv)`` in a fresh interpreter in which importing any of BLOCKED fails as
# if it were not installed (the way a venv without it behaves).
BLOCKED_MAIN = textwrap.dedent("""
    import importlib, sys
    BLOCKED = set(sys.argv[1].split(","))

    class Blocker:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, Blocker())
    module = importlib.import_module(sys.argv[2])
    sys.exit(module.main(sys.argv[3:]))
""")


def run_blocked(blocked: str, module: str, *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", BLOCKED_MAIN, blocked, module, *argv],
                          capture_output=True, text=True, timeout=120, cwd=REPO)


def control_msgs_fix() -> str:
    from app.doctor import ros_install_fix

    return ros_install_fix(distro.detect(), "control_msgs")


def failed_lines(out: str, name: str) -> list[str]:
    lines = out.splitlines()
    return [f"{line} || {lines[i + 1] if i + 1 < len(lines) else ''}"
            for i, line in enumerate(lines) if line.startswith(f"[FAIL] {name}:")]


@pytest.mark.ros
def test_everything_present_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--profile", str(DEV)]) == 0
    out = capsys.readouterr().out
    assert "[FAIL]" not in out
    for name in ("python", "onnxruntime", "models", "cores", "rclpy", "ros distro", "rmw",
                 "control_msgs", "ble", "camera"):
        assert f"] {name}:" in out, name
    assert "ros distro: jazzy" in out
    assert "type hashes match the reference" in out
    assert out.rstrip().endswith("the profile can run here")


def test_missing_control_msgs_is_named_with_its_fix() -> None:
    result = run_blocked("control_msgs", "app.doctor", "--profile", str(DEV))
    assert result.returncode == 2, result.stdout + result.stderr
    [line] = failed_lines(result.stdout, "control_msgs")
    assert "No module named 'control_msgs'" in line
    # The fix follows this machine's install path: on the PyPI wheels (x86_64) the in-project
    # build, on a system ROS the distro's package (test_install_commands_follow_...).
    assert f"fix: {control_msgs_fix()}" in line
    assert "1 missing: the profile cannot run here" in result.stdout


def test_missing_rclpy_is_named_with_its_fix() -> None:
    result = run_blocked("rclpy", "app.doctor", "--profile", str(DEV))
    assert result.returncode == 2, result.stdout + result.stderr
    [line] = failed_lines(result.stdout, "rclpy")
    assert "rclpy is not importable" in line and sys.executable in line
    if platform.machine() == "x86_64":
        assert "fix: pip install '.[ros]'" in line and "make device-venv" in line
    else:
        assert "fix: sudo apt install ros-" in line and "make device-venv" in line
    # Without rclpy nothing of ROS is checked further, and the rest is still reported.
    assert "] rmw:" not in result.stdout and "] models:" in result.stdout


def test_no_robots_needs_no_ros() -> None:
    result = run_blocked("rclpy,control_msgs", "app.doctor", "--profile", str(DEV),
                         "--no-robots")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "rclpy: not needed" in result.stdout


def _profile_with_model(tmp_path: Path, manifest: Path) -> Path:
    text = DEV.read_text(encoding="utf-8")
    text = text.replace('manifest = "../models/emg-raw/manifest.json"',
                        f'manifest = "{manifest}"')
    text = text.replace('replay = "demo-script.toml"', f'replay = "{DEV.parent}/demo-script.toml"')
    path = tmp_path / "dev-copy.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("damage", ["deleted", "altered"])
def test_missing_or_altered_model_is_named_with_its_fix(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str) -> None:
    models = tmp_path / "emg-raw"
    shutil.copytree(REPO / "models" / "emg-raw", models)
    int8 = models / _int8_file(load_profile(DEV).manifest_path)
    if damage == "deleted":
        int8.unlink()
    else:
        int8.write_bytes(int8.read_bytes() + b"\0")
    profile = _profile_with_model(tmp_path, models / "manifest.json")
    assert main(["--profile", str(profile), "--no-robots"]) == 2
    [line] = failed_lines(capsys.readouterr().out, "models")
    assert str(int8) in line
    assert ("is missing" if damage == "deleted" else "differs from the manifest's") in line
    assert "fix: make export" in line


def _int8_file(manifest: Path) -> str:
    from edge.manifest import load_manifest

    return load_manifest(manifest).entry("int8").stages[0].file


def test_a_missing_manifest_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    profile = _profile_with_model(tmp_path, tmp_path / "nowhere" / "manifest.json")
    assert main(["--profile", str(profile), "--no-robots"]) == 2
    [line] = failed_lines(capsys.readouterr().out, "models")
    assert "nowhere" in line and "fix: make export" in line


def test_cores_against_the_budget() -> None:
    profile = profile_from_dict({"device": {"cores": 4}, "model": {
        "manifest": "m.json", "intra_threads": 2}})
    assert check_cores(profile, [0, 1, 2, 3]).status == "ok"
    short = check_cores(profile, [0, 1])
    assert short.status == "warn" and "device.cores = 2" in short.fix
    starved = check_cores(profile, [0])
    assert starved.status == "fail" and "model.intra_threads <= 1" in starved.fix


def test_edge_run_stops_before_any_helper_with_one_line() -> None:
    """The README's device-install failure: control_msgs missing -> one clear line, exit 2."""
    result = run_blocked("control_msgs", "app.run", "--profile", str(DEV))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("edge-run: control_msgs: not importable")
    assert f"to install: {control_msgs_fix()}" in lines[0]
    assert "Traceback" not in result.stderr
    # Nothing started: no decision lines, no summary.
    assert result.stdout == ""


# ---- Humble and Jazzy ----------------------------------------------------------------------


def test_humble_refuses_the_parallel_gripper() -> None:
    [p] = distro.profile_problems("humble", ("ur3", "gripper"), "ParallelGripperCommand",
                                  "TwistStamped")
    assert p.status == "fail" and 'gripper_interface = "GripperCommand"' in p.fix
    assert distro.profile_problems("jazzy", ("ur3", "gripper"), "ParallelGripperCommand",
                                   "TwistStamped") == []
    assert distro.profile_problems("humble", ("ur3", "gripper"), "GripperCommand",
                                   "TwistStamped") == []


def test_a_plain_twist_base_on_jazzy_is_a_warning() -> None:
    [p] = distro.profile_problems("jazzy", ("base",), "GripperCommand", "Twist")
    assert p.status == "warn" and "TwistStamped" in p.fix
    [h] = distro.profile_problems("humble", ("base",), "GripperCommand", "Twist")
    assert h.status == "info" and "cmd_vel_unstamped" in h.detail


def test_discovery_variable_per_distro() -> None:
    assert distro.localhost_discovery_env("humble") == {"ROS_LOCALHOST_ONLY": "1"}
    assert distro.localhost_discovery_env("jazzy") == {"ROS_AUTOMATIC_DISCOVERY_RANGE":
                                                       "LOCALHOST"}


@pytest.mark.ros
def test_distro_detected_from_the_wheels_and_a_conflicting_env_shown(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DISTRO", raising=False)
    found = distro.detect()
    assert (found.name, found.error) == ("jazzy", None)
    assert found.distro_source == "the ros-jazzy-rclpy wheel"
    assert found.origin == "the PyPI ROS 2 wheels in this venv" and found.has_type_hashes
    monkeypatch.setenv("ROS_DISTRO", "humble")
    assert "ROS_DISTRO=humble but rclpy is jazzy's" in distro.detect().conflict


def test_needs_follow_the_command_line() -> None:
    profile = load_profile(DEV)
    assert Needs.of(profile).robots == ("ur3", "gripper")
    assert Needs.of(profile, no_robots=True).robots == ()
    assert Needs.of(profile, source="ble").source == "ble"


def test_install_commands_follow_the_install_path(monkeypatch: pytest.MonkeyPatch) -> None:
    from app import doctor

    system = distro.RosInstall(name="jazzy", origin="the system ROS 2 in /opt/ros/jazzy",
                               rclpy_path=Path("/opt/ros/jazzy/lib/python3.12/site-packages"
                                               "/rclpy/__init__.py"))
    assert doctor.ros_install_fix(system, "control_msgs") == (
        "sudo apt install ros-jazzy-control-msgs && source /opt/ros/jazzy/setup.bash"
        " && make device-venv")
    absent = distro.RosInstall(error="rclpy is not importable")
    monkeypatch.setattr(doctor.platform, "machine", lambda: "x86_64")
    assert doctor.ros_install_fix(absent).startswith("pip install '.[ros]'")
    monkeypatch.setattr(doctor.platform, "machine", lambda: "aarch64")
    assert doctor.ros_install_fix(absent).startswith(
        "sudo apt install ros-jazzy-ros-base ros-jazzy-rmw-fastrtps-cpp ros-jazzy-control-msgs")
    humble = distro.RosInstall(name="humble", error="rclpy is not importable")
    assert "ros-humble-control-msgs" in doctor.ros_install_fix(humble, "control_msgs")


@pytest.mark.ros
def test_a_control_msgs_with_other_fields_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """The installed type hashes are compared with the robots' drivers' (RIHS01, Jazzy)."""
    from app import doctor

    name = "control_msgs/action/GripperCommand"
    other = dict(doctor.REFERENCE_HASHES, **{name: "RIHS01_" + "0" * 64})
    monkeypatch.setattr(doctor, "REFERENCE_HASHES", other)
    check = doctor.check_control_msgs(distro.detect(), "GripperCommand")
    assert check.status == "fail"
    assert name in check.detail and "RIHS01_" + "0" * 64 in check.detail
    assert "--force" in check.fix


@pytest.mark.ros
def test_json_lists_every_check(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert main(["--profile", str(DEV), "--json"]) == 0
    checks = json.loads(capsys.readouterr().out)
    assert {c["name"] for c in checks} >= {"python", "onnxruntime", "models", "rclpy",
                                           "control_msgs"}
    assert all(set(c) == {"name", "status", "detail", "fix"} for c in checks)


def test_camera_backends_against_what_is_there() -> None:
    from app.doctor import check_camera

    [none] = check_camera(None, has_picamera2=False, videos=[])
    assert none.status == "info" and "needs no camera" in none.detail
    [picam] = check_camera("picamera2", has_picamera2=False, videos=["/dev/video0"])
    assert picam.status == "fail" and "sudo apt install python3-picamera2" in picam.fix
    [usb] = check_camera("opencv", has_picamera2=False, videos=[])
    assert usb.status == "fail" and "v4l2-ctl --list-devices" in usb.fix
    [ok] = check_camera("opencv", has_picamera2=False, videos=["/dev/video0"])
    assert ok.status == "ok" and "/dev/video0" in ok.detail


def test_humble_is_checked_by_import_only() -> None:
    from app.doctor import check_control_msgs

    check = check_control_msgs(distro.RosInstall(name="humble"), "GripperCommand")
    if check.status == "fail":  # no control_msgs in this venv: nothing to say about hashes
        pytest.skip(check.detail)
    assert check.status == "ok" and "humble has no type hashes" in check.detail


# A fake system ROS: an rclpy package laid out as /opt/ros/<distro>/lib/pythonX.Y/site-packages.
DETECT = textwrap.dedent("""
    import sys
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from drivers.ros import distro
    distro.SYSTEM_ROOT = Path(sys.argv[1])
    found = distro.detect()
    print(found.name, "|", found.distro_source, "|", found.origin, "|", found.rclpy_version,
          "|", found.error)
""")


@pytest.mark.parametrize("python", ["same", "other"])
def test_a_system_ros_is_named_from_its_path(tmp_path: Path, python: str) -> None:
    version = (f"python{sys.version_info.major}.{sys.version_info.minor}" if python == "same"
               else "python3.10" if sys.version_info[:2] != (3, 10) else "python3.12")
    root = tmp_path / "opt" / "ros"
    site = root / "humble" / "lib" / version / "site-packages"
    (site / "rclpy").mkdir(parents=True)
    (site / "rclpy" / "__init__.py").write_text("")
    (root / "humble" / "share" / "rclpy").mkdir(parents=True)
    (root / "humble" / "share" / "rclpy" / "package.xml").write_text(
        "<package><name>rclpy</name><version>3.3.16</version></package>")
    env = {k: v for k, v in __import__("os").environ.items() if k != "ROS_DISTRO"}
    out = subprocess.run([sys.executable, "-c", DETECT, str(root), str(site)],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
    assert out.returncode == 0, out.stderr
    name, source, origin, rclpy_version, error = (p.strip() for p in out.stdout.split("|"))
    assert (name, rclpy_version) == ("humble", "3.3.16")
    assert source == f"rclpy's path {root / 'humble'}"
    assert origin == f"the system ROS 2 in {root / 'humble'}"
    if python == "same":
        assert error == "None"
    else:
        assert f"built for {version}" in error and "distro's own python3" in error
