"""Which ROS 2 this process runs on, where it comes from, and what a profile needs of it.

Two install paths are supported (README, "Devices"; docs/ros.md):

- the PyPI wheels (``ros-jazzy-*``) in the project's venv: x86_64 development and CI only, the
  wheels have no aarch64 build;
- a system ROS 2 (``/opt/ros/<distro>``, from the distro's apt packages, or any prefix made
  visible by its ``setup.bash``) under a venv made with ``--system-site-packages``.

``detect()`` finds rclpy without starting ROS (an import and file reads, well under a second)
and names the distro from rclpy's own install: its path (``/opt/ros/<distro>/...``), the wheel
metadata (``ros-<distro>-rclpy``), then ``ROS_DISTRO``. ``profile_problems`` lists what a
profile needs that the distro lacks. Pure Python, no rclpy at import time.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import os
import re
import sys
from pathlib import Path
from typing import Literal

# Distros this package runs on. Jazzy is what the tests run; Humble is supported where its
# differences are small (docs/ros.md) and is untested here (no Humble build on this machine).
SUPPORTED = ("jazzy", "humble")
KNOWN = ("humble", "iron", "jazzy", "kilted", "rolling")
# Distros before Iron: no type hashes (RIHS01, REP 2011, came with Iron) and the old
# discovery variable ROS_LOCALHOST_ONLY instead of ROS_AUTOMATIC_DISCOVERY_RANGE.
PRE_IRON = ("humble",)
SYSTEM_ROOT = Path("/opt/ros")


@dataclasses.dataclass(frozen=True)
class RosInstall:
    """What ``detect`` found. ``error`` is set (and the rest mostly empty) when rclpy is absent."""

    name: str | None = None
    distro_source: str = ""
    origin: str = ""
    rclpy_path: Path | None = None
    rclpy_version: str | None = None
    conflict: str = ""
    error: str | None = None

    @property
    def has_type_hashes(self) -> bool:
        return self.name not in PRE_IRON


@dataclasses.dataclass(frozen=True)
class Problem:
    status: Literal["fail", "warn", "info"]
    detail: str
    fix: str = ""


def _prefix_of(module_file: Path) -> Path:
    """PREFIX of PREFIX/lib/pythonX.Y/site-packages/PKG/__init__.py."""
    return module_file.resolve().parents[4]


def _version_from_share(prefix: Path, package: str) -> str | None:
    try:
        text = (prefix / "share" / package / "package.xml").read_text(encoding="utf-8")
    except OSError:
        return None
    m = re.search(r"<version>([^<]+)</version>", text)
    return m.group(1) if m else None


def detect() -> RosInstall:
    """Find rclpy and name its distro; never raises for an absent or broken install."""
    try:
        spec = importlib.util.find_spec("rclpy")
    except (ImportError, ValueError) as exc:
        spec, why = None, str(exc)
    else:
        why = "No module named 'rclpy'"
    if spec is None or spec.origin is None:
        return RosInstall(name=_env_distro(), distro_source="ROS_DISTRO",
                          error=f"rclpy is not importable ({why}): no ROS 2 in this Python"
                                f" ({sys.executable})")
    path = Path(spec.origin).resolve()
    prefix = _prefix_of(path)
    # The version the install itself records: a wheel's metadata (its share/ package.xml may
    # be the upstream one), else the prefix's package.xml, as on a system ROS.
    version = _version_from_share(prefix, "rclpy")
    if path.is_relative_to(Path(sys.prefix).resolve()):
        version = _wheel_version() or version
        origin = "the PyPI ROS 2 wheels in this venv"
    elif path.is_relative_to(SYSTEM_ROOT):
        origin = f"the system ROS 2 in {prefix}"
    else:
        origin = f"the ROS 2 prefix {prefix} (outside this venv, on PYTHONPATH)"
    name, source = None, ""
    under_system = path.relative_to(SYSTEM_ROOT).parts[0] if path.is_relative_to(SYSTEM_ROOT) \
        else None
    if under_system in KNOWN:
        name, source = under_system, f"rclpy's path {SYSTEM_ROOT / under_system}"
    else:
        for distro in KNOWN:
            if dist_version(f"ros-{distro}-rclpy") is not None:
                name, source = distro, f"the ros-{distro}-rclpy wheel"
                break
    env = _env_distro()
    conflict = ""
    if name is None and env is not None:
        name, source = env, "ROS_DISTRO"
    elif env is not None and env != name:
        conflict = f"ROS_DISTRO={env} but rclpy is {name}'s: source {name}'s setup.bash only"
    error = None
    site = path.parents[2].name  # pythonX.Y of the rclpy install
    here = f"python{sys.version_info.major}.{sys.version_info.minor}"
    if site.startswith("python") and site != here:
        error = (f"rclpy in {prefix} is built for {site}, this interpreter is {here}"
                 f" ({sys.executable}): make the venv with the distro's own python3")
    return RosInstall(name=name, distro_source=source, origin=origin, rclpy_path=path,
                      rclpy_version=version, conflict=conflict, error=error)


def describe() -> str:
    """One line for reports: the distro and where rclpy comes from, or why there is none."""
    found = detect()
    if found.error is not None and found.rclpy_path is None:
        return "none (rclpy not importable)"
    return (f"{found.name or 'unknown distro'}, rclpy {found.rclpy_version or '?'} from"
            f" {found.origin}")


def _env_distro() -> str | None:
    value = os.environ.get("ROS_DISTRO", "").strip().lower()
    return value or None


def dist_version(name: str) -> str | None:
    """The installed version of distribution ``name``, or None."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _wheel_version() -> str | None:
    return dist_version("ros-rclpy")


def profile_problems(distro: str | None, targets: tuple[str, ...], gripper_interface: str,
                     base_topic_type: str) -> list[Problem]:
    """What a profile's robots need that ``distro`` lacks (facts in docs/ros.md)."""
    problems: list[Problem] = []
    if distro == "humble" and "gripper" in targets and \
            gripper_interface == "ParallelGripperCommand":
        problems.append(Problem(
            "fail", "robots.gripper_interface = ParallelGripperCommand, but Humble's"
            " ros2_controllers has no parallel gripper controller to serve it (it came with"
            " Jazzy)", 'set robots.gripper_interface = "GripperCommand" (Humble\'s'
            " gripper_controllers GripperActionController)"))
    if "base" in targets and base_topic_type == "Twist" and distro not in (None, "humble"):
        problems.append(Problem(
            "warn", f"robots.base_topic_type = Twist, but {distro}'s diff_drive_controller takes"
            " only TwistStamped on ~/cmd_vel", 'set robots.base_topic_type = "TwistStamped"'
            " unless the base's driver subscribes a plain Twist"))
    if "base" in targets and base_topic_type == "Twist" and distro == "humble":
        problems.append(Problem(
            "info", "Humble's diff_drive_controller takes a plain Twist on"
            " ~/cmd_vel_unstamped only with use_stamped_vel: false; point topics.base_cmd there"))
    return problems


def localhost_discovery_env(distro: str | None) -> dict[str, str]:
    """The variables that keep DDS discovery on this host, in the distro's spelling.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` came with Iron; Humble reads ``ROS_LOCALHOST_ONLY``.
    """
    if distro in PRE_IRON:
        return {"ROS_LOCALHOST_ONLY": "1"}
    return {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
