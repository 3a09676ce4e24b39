"""``edge-doctor``: can this machine run a profile, and if not, what to install.

    edge-doctor --profile profiles/NAME.toml [--source sim|ble] [--no-robots] [--scan S] [--json]

One line per check: Python and architecture, onnxruntime and its providers, where rclpy comes
from (a PyPI wheel in this venv, a system ROS under ``/opt/ros/<distro>``, or another prefix on
``PYTHONPATH``), the ROS 2 distro and RMW, control_msgs and its type hashes against the ones the
node and the robots' drivers were built from, what the profile needs of the distro (Humble lacks
some of Jazzy), the BLE stack (bleak, BlueZ adapters; an armband in range only with ``--scan``),
camera backends (picamera2, V4L2 devices), cores and affinity against the profile's budget, and
the profile's models with their sha256. Each missing piece names the command that installs it.

Exit status 0 when the profile can run (warnings allowed), 2 when something it needs is
missing. ``edge-run`` runs the same checks (``preflight``) before it starts any helper process.

Nothing here touches hardware by default: the BLE check lists adapters from sysfs, the camera
check lists device nodes; only ``--scan S`` listens for armbands, for at most S seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import platform
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

from app.profile import Profile, load_profile
from drivers.ros import distro as ros_distro
from drivers.ros.distro import dist_version
from drivers.ros.interfaces.typehash import REFERENCE_HASHES, installed_hashes
from edge.errors import ConfigError, GestureEdgeError

Status = Literal["ok", "warn", "fail", "info"]
EXIT_OK, EXIT_MISSING = 0, 2
# The Python the project supports (pyproject requires-python); Humble's Ubuntu 22.04 has 3.10.
MIN_PYTHON = (3, 10)
# An armband scan longer than this is a user's choice, not a doctor's: BLE advertising of a
# Myo comes every ~100 ms, so a few seconds find one that is awake and in range.
MAX_SCAN_S = 30.0


@dataclasses.dataclass(frozen=True)
class Check:
    """The outcome of one check: what was found, and the command that fixes a failure."""

    name: str
    status: Status
    detail: str
    fix: str = ""

    def line(self) -> str:
        mark = {"ok": "ok  ", "warn": "WARN", "fail": "FAIL", "info": "    "}[self.status]
        text = f"[{mark}] {self.name}: {self.detail}"
        return f"{text}\n       fix: {self.fix}" if self.fix else text


class NotReadyError(GestureEdgeError):
    """Something a profile needs is missing on this machine; one line per missing piece."""

    def __init__(self, missing: list[Check], profile: Path) -> None:
        self.missing = missing
        lines = [f"{c.name}: {c.detail}; to install: {c.fix}" for c in missing]
        lines[-1] += f" (`edge-doctor --profile {profile}` lists every check)"
        super().__init__("\n  ".join(lines))


@dataclasses.dataclass(frozen=True)
class Needs:
    """What a run of a profile needs, after the command line's overrides."""

    source: str
    robots: tuple[str, ...]
    gripper_interface: str = "GripperCommand"
    base_topic_type: str = "TwistStamped"

    @classmethod
    def of(cls, profile: Profile, source: str | None = None, no_robots: bool = False) -> Needs:
        r = profile.robots
        return cls(source=source or str(getattr(profile.sensor, "source", "")),
                   robots=() if no_robots else tuple(r.targets),
                   gripper_interface=r.gripper_interface, base_topic_type=r.base_topic_type)


# ---- install commands ----------------------------------------------------------------------


def _venv_hint() -> str:
    return sys.prefix if sys.prefix != sys.base_prefix else "<your venv>"


def ros_install_fix(found: ros_distro.RosInstall, what: str = "ros-base") -> str:
    """The command that installs a ROS 2 piece on this machine's install path.

    A ROS 2 from outside the venv (``/opt/ros``, a sourced prefix), an aarch64 machine (no
    wheels exist for it) or Humble (no wheels either) get the distro's apt packages; the PyPI
    wheels in the venv get pip and the in-project control_msgs build.
    """
    system = found.rclpy_path is not None and not found.origin.startswith("the PyPI")
    if system or platform.machine() in ("aarch64", "arm64") or found.name == "humble":
        d = found.name or "jazzy"
        pkgs = {"ros-base": f"ros-{d}-ros-base ros-{d}-rmw-fastrtps-cpp ros-{d}-control-msgs",
                "control_msgs": f"ros-{d}-control-msgs"}[what]
        return f"sudo apt install {pkgs} && source /opt/ros/{d}/setup.bash && make device-venv"
    if what == "control_msgs":
        return (f"pip install '.[ros,ros-build]' && python -m drivers.ros.interfaces.build"
                f" --venv {_venv_hint()}   (or: make venv)")
    return ("pip install '.[ros]' (x86_64 wheels; then build control_msgs: make venv), or on a"
            " system ROS: source /opt/ros/jazzy/setup.bash && make device-venv")


# ---- the checks ----------------------------------------------------------------------------


def check_python() -> Check:
    v = sys.version_info
    where = "venv" if sys.prefix != sys.base_prefix else "no venv"
    detail = (f"{platform.python_version()} on {platform.machine()} ({platform.system()},"
              f" {where}: {sys.prefix})")
    if (v.major, v.minor) < MIN_PYTHON:
        return Check("python", "fail", detail,
                     "Python >= 3.10 is needed (JetPack 4.6's 3.6 is too old: run in a"
                     " container, see README, Devices)")
    return Check("python", "ok", detail)


def _find(module: str) -> Any:
    """The module's spec, or None when it is absent or an import blocker refuses it."""
    try:
        return importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None


def check_onnxruntime() -> Check:
    try:
        import onnxruntime as ort
    except ImportError as exc:
        return Check("onnxruntime", "fail", f"not importable ({exc})", "pip install '.[edge]'")
    providers = ort.get_available_providers()
    detail = f"{ort.__version__}, providers {', '.join(providers)}"
    if "CPUExecutionProvider" not in providers:
        return Check("onnxruntime", "fail", detail + " (no CPUExecutionProvider)",
                     "pip install --force-reinstall onnxruntime")
    return Check("onnxruntime", "ok", detail)


def check_ros(needs: Needs) -> list[Check]:
    """rclpy, its origin and distro, the RMW, control_msgs and the distro's fit to the profile."""
    if not needs.robots:
        return [Check("rclpy", "info", "not needed (no robots, or --no-robots)")]
    found = ros_distro.detect()
    checks: list[Check] = []
    if found.error is not None:
        fix = (ros_install_fix(found) if found.rclpy_path is None else
               "make the venv with the interpreter the distro's rclpy was built for:"
               " PYTHON=/usr/bin/python3 make device-venv")
        checks.append(Check("rclpy", "fail", found.error, fix))
        return checks
    checks.append(Check("rclpy", "ok", f"{found.rclpy_version or '?'} from {found.origin}"
                                       f" ({found.rclpy_path})"))
    if found.name is None:
        checks.append(Check("ros distro", "warn",
                            "unknown (no ROS_DISTRO, and rclpy's install does not say)",
                            "source /opt/ros/<distro>/setup.bash before running"))
    elif found.name not in ros_distro.SUPPORTED:
        checks.append(Check("ros distro", "fail",
                            f"{found.name} (from {found.distro_source}); supported:"
                            f" {', '.join(ros_distro.SUPPORTED)}",
                            "install ROS 2 Jazzy (Ubuntu 24.04) or Humble (Ubuntu 22.04)"))
    else:
        checks.append(Check("ros distro", "warn" if found.conflict else "ok",
                            f"{found.name} (from {found.distro_source})"
                            + (f"; {found.conflict}" if found.conflict else "")))
    checks.append(_check_rmw())
    if "gripper" in needs.robots:
        checks.append(check_control_msgs(found, needs.gripper_interface))
    for problem in ros_distro.profile_problems(found.name, needs.robots,
                                               needs.gripper_interface, needs.base_topic_type):
        checks.append(Check("distro vs profile", problem.status, problem.detail, problem.fix))
    return checks


def _check_rmw() -> Check:
    wanted = os.environ.get("RMW_IMPLEMENTATION") or "rmw_fastrtps_cpp (default)"
    try:
        from rclpy.utilities import get_rmw_implementation_identifier

        loaded = get_rmw_implementation_identifier()
    except Exception as exc:  # the RMW library failing to load surfaces as rclpy's own errors
        return Check("rmw", "fail", f"{wanted} does not load: {type(exc).__name__}: {exc}",
                     "install it (ros-<distro>-rmw-fastrtps-cpp, or pip: ros-jazzy-rmw-"
                     "fastrtps-cpp) or unset RMW_IMPLEMENTATION")
    return Check("rmw", "ok", f"{loaded} (asked: {wanted})")


def check_control_msgs(found: ros_distro.RosInstall, interface: str) -> Check:
    """control_msgs importable with the profile's gripper action, its C type support loaded,
    its type hashes the ones the robots' drivers were built from."""
    try:
        import control_msgs
        from control_msgs import action
        from control_msgs.msg import GripperCommand as GripperCommandMsg

        for t in (GripperCommandMsg, getattr(action, interface)):
            type(t).__import_type_support__()
    except AttributeError:
        return Check("control_msgs", "fail", f"has no action {interface} (robots."
                     f"gripper_interface); it is older than the robots' driver",
                     ros_install_fix(found, "control_msgs"))
    except ImportError as exc:
        return Check("control_msgs", "fail", f"not importable ({exc}); the gripper's action"
                     " types come from it", ros_install_fix(found, "control_msgs"))
    except Exception as exc:  # a type support library that does not load (LD_LIBRARY_PATH)
        return Check("control_msgs", "fail",
                     f"imports but its type support does not load: {type(exc).__name__}: {exc}",
                     "source the setup file of the prefix it is in, or rebuild it"
                     f" ({ros_install_fix(found, 'control_msgs')})")
    prefix = Path(control_msgs.__file__).resolve().parents[4]
    where = f"in {prefix}"
    if not found.has_type_hashes:
        return Check("control_msgs", "ok", f"{where}; {found.name} has no type hashes (they came"
                     " with Iron), fields checked by import only")
    installed = installed_hashes("control_msgs", prefix)
    if not installed:
        return Check("control_msgs", "warn", f"{where}; no type description files under"
                     f" {prefix / 'share/control_msgs'} to compare hashes with")
    differ = [n for n, h in REFERENCE_HASHES.items() if n in installed and installed[n] != h]
    missing = [n for n in REFERENCE_HASHES if n not in installed]
    if differ:
        return Check("control_msgs", "fail",
                     f"{where}; type hashes differ from the robots' drivers' for {differ}"
                     f" (installed {installed[differ[0]]}, expected"
                     f" {REFERENCE_HASHES[differ[0]]}): other fields, so goals would be misread",
                     "install the control_msgs your robots run (ros-<distro>-control-msgs), or"
                     " rebuild the project's: python -m drivers.ros.interfaces.build --venv"
                     f" {_venv_hint()} --force")
    detail = (f"{where}; type hashes match the reference ({len(REFERENCE_HASHES) - len(missing)}"
              f" types, control_msgs/msg/GripperCommand"
              f" {installed.get('control_msgs/msg/GripperCommand', '?')[:18]}...)")
    if missing:
        return Check("control_msgs", "warn", detail + f"; absent: {missing}")
    return Check("control_msgs", "ok", detail)


def check_ble(needs: Needs, profile: Profile, scan_s: float | None) -> list[Check]:
    if needs.source == "sim":
        if _find("bumble") is None:
            return [Check("ble", "fail", "bumble is missing (the simulated armband needs it)",
                          "pip install '.[ble]'")]
        return [Check("ble", "ok", f"bumble {dist_version('bumble') or '?'} (simulated armband)")]
    if needs.source != "ble":
        return [Check("ble", "info", "not needed")]
    checks: list[Check] = []
    if _find("bleak") is None:
        return [Check("ble", "fail", "bleak is missing (talks to the armband through BlueZ)",
                      "pip install '.[ble]'")]
    checks.append(Check("bleak", "ok", f"bleak {dist_version('bleak') or '?'}"))
    adapters = sorted(p.name for p in Path("/sys/class/bluetooth").glob("hci*"))
    if not adapters:
        checks.append(Check("bluetooth adapter", "fail", "no adapter in /sys/class/bluetooth",
                            "sudo apt install bluez && sudo systemctl enable --now bluetooth;"
                            " check `bluetoothctl list` (a Pi's adapter needs pi-bluetooth)"))
        return checks
    checks.append(Check("bluetooth adapter", "ok", ", ".join(adapters)))
    if scan_s is not None:
        checks.append(_scan(profile, scan_s))
    return checks


def _scan(profile: Profile, scan_s: float) -> Check:
    """Listen for the profile's armband for ``scan_s`` seconds (blocks that long)."""
    import asyncio

    from bleak import BleakScanner

    name = getattr(profile.sensor, "name", "") or ""
    address = (getattr(profile.sensor, "address", "") or "").lower()
    try:
        devices = asyncio.run(BleakScanner.discover(timeout=scan_s))
    except Exception as exc:  # BlueZ / D-Bus errors arrive as bleak's or dbus-fast's types
        return Check("armband", "fail", f"scan failed: {type(exc).__name__}: {exc}",
                     "sudo systemctl start bluetooth; is the user in group bluetooth?")
    hits = [d for d in devices if (address and d.address.lower() == address)
            or (not address and name and (d.name or "") == name)]
    want = address or repr(name)
    if not hits:
        return Check("armband", "fail", f"{want} not seen in {scan_s:g} s ({len(devices)}"
                     " other devices)", "charge it, wake it (move it), keep it within a few"
                     " metres, and make sure no other host (Myo Connect) holds it")
    return Check("armband", "ok", f"{hits[0].address} {hits[0].name!r} in range")


def camera_backend(profile: Profile) -> str | None:
    """The camera backend a profile runs (``[camera]`` or a camera ``[sensor]``), or None."""
    camera = getattr(profile, "camera", None) or (
        profile.sensor if getattr(profile.sensor, "kind", "") == "camera" else None)
    backend = getattr(camera, "backend", None)
    return None if backend is None else str(getattr(backend, "value", backend))


def check_camera(backend: str | None, *, has_picamera2: bool | None = None,
                 videos: list[str] | None = None) -> list[Check]:
    """picamera2 and the V4L2 device nodes against the backend the profile runs (lists only)."""
    if videos is None:
        videos = sorted(str(p) for p in Path("/dev").glob("video*"))
    if has_picamera2 is None:
        has_picamera2 = _find("picamera2") is not None
    detail = (f"picamera2 {'importable' if has_picamera2 else 'absent'}; V4L2 devices:"
              f" {', '.join(videos) or 'none'}")
    if backend in (None, "replay"):
        return [Check("camera", "info", detail + " (the profile needs no camera)")]
    if backend == "picamera2" and not has_picamera2:
        return [Check("camera", "fail", detail, "sudo apt install python3-picamera2 (Raspberry"
                      " Pi OS / Ubuntu on a Pi) and make the venv with --system-site-packages")]
    if backend == "opencv" and not videos:
        return [Check("camera", "fail", detail, "plug in the camera; `v4l2-ctl"
                      " --list-devices` (apt install v4l-utils) shows what the kernel sees")]
    return [Check("camera", "ok", detail + f" (backend {backend})")]


def available_cpus() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def check_cores(profile: Profile, cpus: list[int] | None = None) -> Check:
    cpus = available_cpus() if cpus is None else cpus
    budget = profile.device.cores
    threads = profile.model.intra_threads
    detail = (f"{len(cpus)} usable (affinity {cpus}, {os.cpu_count()} online); profile budget"
              f" {budget}, model intra_threads {threads}")
    if len(cpus) < threads:
        # More inference threads than CPUs only adds contention with the sensor and ROS.
        return Check("cores", "fail", detail, f"set model.intra_threads <= {len(cpus)} in"
                     f" {profile.path.name} or widen the affinity (taskset)")
    if len(cpus) < budget:
        return Check("cores", "warn", detail + f"; fewer than device.cores = {budget}",
                     f"set device.cores = {len(cpus)} in {profile.path.name} or widen the"
                     " affinity (taskset)")
    return Check("cores", "ok", detail)


def check_models(profile: Profile) -> Check:
    from edge.manifest import load_manifest, verify_files

    path = profile.manifest_path
    try:
        manifest = load_manifest(path)
        verify_files(manifest)
    except GestureEdgeError as exc:
        return Check("models", "fail", str(exc),
                     "make export (regenerates models/emg-raw), or restore the model folder"
                     f" and point model.manifest in {profile.path.name} at it")
    variants = ", ".join(sorted(manifest.models))
    if profile.model.variant not in manifest.models:
        return Check("models", "fail", f"{path}: no variant {profile.model.variant!r} (has"
                     f" {variants})", f"set model.variant in {profile.path.name} to one of"
                     f" {variants}")
    return Check("models", "ok", f"{path.parent.name}: {variants} present, sha256 verified;"
                 f" runs {profile.model.variant}")


# ---- running them --------------------------------------------------------------------------


def run_checks(profile: Profile, needs: Needs, *, scan_s: float | None = None,
               include: Iterable[str] | None = None) -> list[Check]:
    """Every check for ``profile`` (or those named in ``include``); blocks about 1-2 s (the
    rclpy and RMW imports), plus ``scan_s`` when an armband scan is asked for."""
    steps: dict[str, Callable[[], list[Check]]] = {
        "python": lambda: [check_python()],
        "onnxruntime": lambda: [check_onnxruntime()],
        "models": lambda: [check_models(profile)],
        "cores": lambda: [check_cores(profile)],
        "ros": lambda: check_ros(needs),
        "ble": lambda: check_ble(needs, profile, scan_s),
        "camera": lambda: check_camera(camera_backend(profile)),
    }
    chosen = list(steps) if include is None else [k for k in steps if k in set(include)]
    return [c for key in chosen for c in steps[key]()]


def preflight(profile: Profile, needs: Needs) -> list[Check]:
    """The checks ``edge-run`` makes before it starts anything (no camera list, no scan)."""
    return run_checks(profile, needs, include=("python", "onnxruntime", "ros", "ble"))


def failures(checks: Iterable[Check]) -> list[Check]:
    return [c for c in checks if c.status == "fail"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="edge-doctor",
                                 description="Say whether this machine can run a profile, and"
                                             " what to install if not.")
    ap.add_argument("--profile", required=True, type=Path, help="profiles/NAME.toml")
    ap.add_argument("--source", choices=("sim", "ble"), help="override sensor.source")
    ap.add_argument("--no-robots", action="store_true", help="skip the ROS 2 checks")
    ap.add_argument("--scan", type=float, metavar="S",
                    help=f"listen for the profile's armband for S seconds (<= {MAX_SCAN_S:g})")
    ap.add_argument("--json", action="store_true", help="print the checks as JSON")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-doctor``; returns 0 when the profile can run here, 2 when not."""
    args = _parser().parse_args(argv)
    if args.scan is not None and not 0 < args.scan <= MAX_SCAN_S:
        print(f"edge-doctor: --scan {args.scan} must be 0 < S <= {MAX_SCAN_S:g} seconds",
              file=sys.stderr)
        return EXIT_MISSING
    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"edge-doctor: {exc}", file=sys.stderr)
        return EXIT_MISSING
    checks = run_checks(profile, Needs.of(profile, args.source, args.no_robots),
                        scan_s=args.scan)
    bad = failures(checks)
    if args.json:
        print(json.dumps([dataclasses.asdict(c) for c in checks], indent=2))
    else:
        print(f"edge-doctor: profile {profile.path}")
        for c in checks:
            print(c.line())
        print(f"{len(bad)} missing: the profile cannot run here" if bad
              else "the profile can run here")
    return EXIT_MISSING if bad else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
