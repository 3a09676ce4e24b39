"""The device install path on this machine: ROS 2 outside the venv, the venv with only
``.[edge,ble]``, and the EMG demo running to its summary with the gripper moving.

The ROS 2 Jazzy wheels and control_msgs go into a prefix of their own (``scripts/ros-prefix.sh``)
that plays the part of a device's ``/opt/ros/jazzy``; its ``setup.bash`` makes it visible the
way the distro's does (PYTHONPATH, LD_LIBRARY_PATH, AMENT_PREFIX_PATH, ROS_DISTRO). The venv is
made by ``scripts/device-venv.sh``, the README's device command. It took 4 min 38 s on two
cores under a load of about 9, with an empty pip cache (pip installs, an 80 s control_msgs
build, a 30 s demo), so it is ``slow``; ``GESTURE_EDGE_ROS_PREFIX=DIR`` reuses (or leaves) a
prefix, and a run with one already built took 1 min 50 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
# The interpreter the venvs are made from: this venv's base, as a device's /usr/bin/python3.
BASE_PYTHON = Path(sys.base_prefix) / "bin" / f"python{sys.version_info.major}." \
    f"{sys.version_info.minor}"
CLOSED_RAD = 0.7929


def clean_env() -> dict[str, str]:
    """This process's environment without anything of the test venv's own ROS."""
    env = dict(os.environ)
    for key in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH",
                "_ROS_WHEELS_BOOTSTRAP_COMPLETE", "ROS_DISTRO", "VIRTUAL_ENV"):
        env.pop(key, None)
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if not p.startswith(sys.prefix))
    return env


def sourced(prefix: Path, command: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run ``command`` in bash after ``source PREFIX/setup.bash``, from the repo root."""
    return subprocess.run(["bash", "-c", f'source "{prefix}/setup.bash" && {command}'],
                          capture_output=True, text=True, timeout=timeout_s, cwd=REPO,
                          env=clean_env())


@pytest.fixture(scope="module")
def ros_prefix(tmp_path_factory: pytest.TempPathFactory) -> Path:
    given = os.environ.get("GESTURE_EDGE_ROS_PREFIX")
    prefix = Path(given) if given else tmp_path_factory.mktemp("system") / "ros-jazzy"
    result = subprocess.run(["bash", str(REPO / "scripts" / "ros-prefix.sh"), str(prefix),
                             str(BASE_PYTHON)], capture_output=True, text=True, timeout=1200,
                            cwd=REPO, env=clean_env())
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return prefix


def test_device_venv_over_a_system_ros_runs_the_demo(ros_prefix: Path, tmp_path: Path,
                                                     shared_data: Path) -> None:
    venv = tmp_path / "device-venv"
    made = sourced(ros_prefix, f'PYTHON="{BASE_PYTHON}" scripts/device-venv.sh "{venv}"'
                   f' edge,ble profiles/dev-2core.toml', timeout_s=900)
    # The script ends with edge-doctor: every check passes over the system ROS.
    assert made.returncode == 0, made.stdout[-3000:] + made.stderr[-3000:]
    assert f"from the ROS 2 prefix {ros_prefix}" in made.stdout
    assert "the profile can run here" in made.stdout

    # ROS is not in the venv: without the setup file sourced, rclpy is not there.
    bare = subprocess.run([str(venv / "bin" / "python"), "-c", "import rclpy"],
                          capture_output=True, text=True, timeout=60, env=clean_env())
    assert bare.returncode != 0 and "No module named 'rclpy'" in bare.stderr
    installed = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list",
                                "--format=json", "--path", str(_site(venv))],
                               capture_output=True, text=True, timeout=60, env=clean_env())
    names = {d["name"].lower() for d in json.loads(installed.stdout)}
    assert "onnxruntime" in names and "bumble" in names and "gesture-edge" in names
    assert not {n for n in names if n.startswith("ros-")}, names

    stats = tmp_path / "robots.json"
    run = sourced(ros_prefix, f'"{venv}/bin/edge-run" --profile profiles/dev-2core.toml'
                  f' --data "{shared_data}" --sim-robot-stats "{stats}" --quiet',
                  timeout_s=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "summary" in run.stdout
    assert "ros jazzy, rclpy " in run.stdout and f"from the ROS 2 prefix {ros_prefix}" in run.stdout
    robots = json.loads(stats.read_text(encoding="utf-8"))
    goals = [h["goal_rad"] for h in robots["robotiq"]["history"]]
    assert goals and goals[0] == pytest.approx(CLOSED_RAD) and goals[-1] == 0.0, goals
    assert robots["violations"] == 0


def _site(venv: Path) -> Path:
    return venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" \
        / "site-packages"
