"""Build the control_msgs gripper interfaces against the ROS 2 wheels and install them in a venv.

control_msgs is not published as a wheel. This runs cmake on the definitions beside this file
(msg/, action/, package.xml, CMakeLists.txt) with the rosidl generators from the venv's
``ros-build`` group and installs the result into the venv's own prefix, exactly where the
wheels put theirs:

- C/C++ libraries in ``<venv>/lib`` (``ros_wheels_bootstrapper``'s .pth puts that folder on
  ``LD_LIBRARY_PATH`` when the venv's Python starts, which is how rosidl_typesupport_c finds
  ``libcontrol_msgs__rosidl_typesupport_fastrtps_c.so`` at run time, as it finds std_msgs');
- the Python package in ``<venv>/lib/pythonX.Y/site-packages/control_msgs``;
- definitions, type description JSON and cmake config in ``<venv>/share/control_msgs``, and
  the ament index marker in ``<venv>/share/ament_index``, so anything that reads the ament
  index with ``AMENT_PREFIX_PATH=<venv>`` sees control_msgs beside the wheels' packages.

So ``from control_msgs.action import GripperCommand`` works in ``<venv>/bin/python`` with no
setup script sourced. Usage::

    python -m drivers.ros.interfaces.build --venv .venv [--force] [--jobs N]

Idempotent: a stamp records the hash of the sources and the interpreter; a second run with
nothing changed checks the import and returns in about a second. A full build takes 20-45 s
on two cores (up to about 70 s while the machine is busy).
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from edge.errors import GestureEdgeError

PACKAGE = "control_msgs"
SOURCE_DIR = Path(__file__).resolve().parent
# The files whose content decides the build; anything else here (this script, typehash.py)
# can change without forcing a rebuild.
SOURCE_FILES = (
    "package.xml",
    "CMakeLists.txt",
    "msg/GripperCommand.msg",
    "action/GripperCommand.action",
    "action/ParallelGripperCommand.action",
)
STAMP_NAME = "gesture_edge_build.json"
# Bumped when the way of building changes, so old stamps no longer count.
BUILD_RECIPE = 1


class InterfaceBuildError(GestureEdgeError):
    """The control_msgs interfaces could not be built or installed."""


def _say(message: str) -> None:
    print(f"[control_msgs] {message}", flush=True)


def source_digest() -> str:
    """sha256 over the interface sources, the recipe version and this interpreter."""
    digest = hashlib.sha256(f"recipe {BUILD_RECIPE} {sys.version}".encode())
    for rel in SOURCE_FILES:
        digest.update(rel.encode())
        digest.update((SOURCE_DIR / rel).read_bytes())
    return digest.hexdigest()


def _venv_python(venv: Path) -> Path:
    python = venv / "bin" / "python"
    if not python.exists():
        raise InterfaceBuildError(
            f"no Python at {python}: --venv must name a virtual environment "
            "(create it with `make venv`)"
        )
    return python


def _site_packages_rel(python: Path) -> str:
    """The venv's purelib folder relative to the venv, e.g. lib/python3.11/site-packages."""
    out = subprocess.run(
        [
            str(python),
            "-c",
            "import sys, sysconfig, os; "
            "print(os.path.relpath(sysconfig.get_paths()['purelib'], sys.prefix))",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    return out.stdout.strip()


def check_tools() -> dict[str, str]:
    """Find cmake, a C and a C++ compiler and a build tool; raise naming what is missing."""
    missing: list[str] = []
    found: dict[str, str] = {}
    cmake = shutil.which("cmake")
    if cmake is None:
        missing.append("cmake (>= 3.16)")
    else:
        found["cmake"] = cmake
    for key, env, names in (("cc", "CC", ("cc", "gcc", "clang")), ("cxx", "CXX", ("c++", "g++"))):
        candidates = [os.environ[env]] if os.environ.get(env) else list(names)
        path = next((p for p in map(shutil.which, candidates) if p), None)
        if path is None:
            missing.append(f"a {'C' if key == 'cc' else 'C++'} compiler ({'/'.join(names)})")
        else:
            found[key] = path
    ninja = shutil.which("ninja")
    make = shutil.which("make")
    if ninja:
        found["generator"] = "Ninja"
    elif make:
        found["generator"] = "Unix Makefiles"
    else:
        missing.append("ninja or make")
    if missing:
        raise InterfaceBuildError(
            "cannot build control_msgs: missing "
            + ", ".join(missing)
            + ". Install them (Debian: `apt-get install cmake g++ ninja-build`) and rerun "
            "`python -m drivers.ros.interfaces.build --venv .venv`."
        )
    return found


def check_generators(venv: Path) -> None:
    """The rosidl generators and ament_cmake must be in the venv (the ros-build group)."""
    share = venv / "share"
    needed = (
        "ament_cmake",
        "ament_cmake_ros",
        "rosidl_default_generators",
        "rosidl_core_generators",
        "python_cmake_module",
        "sensor_msgs",
        "action_msgs",
    )
    absent = [name for name in needed if not (share / name / "cmake").is_dir()]
    if absent:
        raise InterfaceBuildError(
            f"{venv} lacks the ROS 2 build wheels ({', '.join(absent)}): install the "
            "ros-build group (`pip install -e '.[ros,ros-build]'`) and rerun."
        )


def _build_env(venv: Path) -> dict[str, str]:
    env = os.environ.copy()
    env["AMENT_PREFIX_PATH"] = str(venv)
    env["CMAKE_PREFIX_PATH"] = str(venv)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    # The generators run in the venv's Python, whose bootstrapper sets LD_LIBRARY_PATH
    # itself; set it here too so cmake's own probes of the wheels' libraries find them.
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (str(venv / "lib"), env.get("LD_LIBRARY_PATH", "")) if p
    )
    # The guard tells the bootstrapper the environment is already set; drop it so the venv's
    # Python sets LD_LIBRARY_PATH for itself, as it will at run time.
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


def _run(cmd: list[str], log: Path, env: dict[str, str], *, progress: bool = False) -> None:
    """Run ``cmd`` with its output in ``log``; echo build progress; raise with the log tail."""
    with log.open("a", encoding="utf-8") as out:
        out.write(f"\n$ {' '.join(cmd)}\n")
        out.flush()
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True
        )
        assert proc.stdout is not None
        last_shown = 0.0
        for line in proc.stdout:
            out.write(line)
            # Ninja prints "[k/N] ..." per step: show about one a second, and the last.
            if progress and line.startswith("["):
                now = time.monotonic()
                head = line.split("]", 1)[0] + "]"
                k, _, n = head.strip("[]").partition("/")
                if now - last_shown > 1.0 or k == n:
                    last_shown = now
                    _say(f"  {line.strip()[:110]}")
        code = proc.wait()
    if code != 0:
        tail = log.read_text(encoding="utf-8").splitlines()[-25:]
        raise InterfaceBuildError(
            f"`{' '.join(cmd[:3])} ...` failed with exit code {code}; last lines of {log}:\n"
            + "\n".join(tail)
        )


def verify_import(venv: Path) -> dict[str, str]:
    """Import control_msgs in a fresh venv Python and load its C type support.

    Returns the type hashes that rosidl recorded in the installed type descriptions.
    Blocks for the child interpreter, about a second.
    """
    code = (
        "from control_msgs.action import GripperCommand, ParallelGripperCommand\n"
        "from control_msgs.msg import GripperCommand as GripperCommandMsg\n"
        "for t in (GripperCommandMsg, GripperCommand, ParallelGripperCommand):\n"
        "    type(t).__import_type_support__()\n"
        "    assert t._TYPE_SUPPORT is not None, t\n"
        "print('ok')\n"
    )
    env = os.environ.copy()
    # A fresh process that sets up its own library path, as a user's would.
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    env.pop("LD_LIBRARY_PATH", None)
    env.pop("AMENT_PREFIX_PATH", None)
    result = subprocess.run(
        [str(_venv_python(venv)), "-c", code],
        capture_output=True,
        text=True,
        env=env,
        cwd="/",
        timeout=60,
    )
    if result.returncode != 0 or "ok" not in result.stdout:
        raise InterfaceBuildError(
            f"control_msgs was installed in {venv} but does not import there:\n"
            f"{result.stderr.strip()[-2000:]}\nrerun with --force to rebuild"
        )
    from drivers.ros.interfaces.typehash import installed_hashes

    return installed_hashes(PACKAGE, venv)


def _read_stamp(path: Path) -> dict[str, object]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


@contextmanager
def _lock(path: Path) -> Iterator[None]:
    """One build per venv at a time (another engineer's `make venv` may run concurrently)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def build(venv: Path, *, force: bool = False, jobs: int | None = None) -> dict[str, str]:
    """Build and install control_msgs into ``venv`` unless it is already up to date.

    Blocks for the whole build (20-70 s on two cores; about 1 s when up to date).
    Returns the installed type hashes. Raises InterfaceBuildError with what to do.
    """
    venv = venv.absolute()
    python = _venv_python(venv)
    stamp_path = venv / "share" / PACKAGE / STAMP_NAME
    build_dir = venv / "build" / PACKAGE
    digest = source_digest()
    with _lock(venv / "build" / f"{PACKAGE}.lock"):
        stamp = _read_stamp(stamp_path)
        if not force and stamp.get("sources_sha256") == digest:
            try:
                hashes = verify_import(venv)
            except InterfaceBuildError as exc:
                _say(f"stamp found but import failed, rebuilding ({exc})")
            else:
                _say(f"up to date in {venv} ({len(hashes)} types)")
                return hashes
        t0 = time.monotonic()
        tools = check_tools()
        check_generators(venv)
        if build_dir.exists():
            shutil.rmtree(build_dir)
        build_dir.mkdir(parents=True)
        log = build_dir / "build.log"
        env = _build_env(venv)
        site_rel = _site_packages_rel(python)
        _say(f"configuring with {tools['cmake']} ({tools['generator']}); log: {log}")
        _run(
            [
                tools["cmake"],
                "-S",
                str(SOURCE_DIR),
                "-B",
                str(build_dir),
                "-G",
                tools["generator"],
                f"-DCMAKE_C_COMPILER={tools['cc']}",
                f"-DCMAKE_CXX_COMPILER={tools['cxx']}",
                "-DCMAKE_BUILD_TYPE=Release",
                f"-DCMAKE_INSTALL_PREFIX={venv}",
                f"-DCMAKE_PREFIX_PATH={venv}",
                # The venv's interpreter (not the one it links to), so the generators run with
                # the venv's packages and the Python package lands in its site-packages.
                f"-DPython3_EXECUTABLE={python}",
                f"-DPYTHON_EXECUTABLE={python}",
                f"-DPYTHON_INSTALL_DIR={site_rel}",
                f"-DPython3_INCLUDE_DIR={sysconfig.get_paths()['include']}",
                "-DBUILD_TESTING=OFF",
            ],
            log,
            env,
        )
        _say(f"configured in {time.monotonic() - t0:.1f} s; compiling")
        build_cmd = [tools["cmake"], "--build", str(build_dir)]
        build_cmd += ["--parallel", str(jobs or os.cpu_count() or 2)]
        _run(build_cmd, log, env, progress=True)
        _say(f"compiled in {time.monotonic() - t0:.1f} s; installing into {venv}")
        _run([tools["cmake"], "--install", str(build_dir)], log, env)
        hashes = verify_import(venv)
        from drivers.ros.interfaces.typehash import compute_type_hashes

        definitions = {
            rel: (SOURCE_DIR / rel).read_text(encoding="utf-8")
            for rel in SOURCE_FILES
            if rel.endswith((".msg", ".action"))
        }
        # The hashes rosidl computes straight from the definitions must be the ones built in.
        expected = compute_type_hashes(PACKAGE, definitions, venv)
        if expected != hashes:
            differ = sorted(k for k in expected.keys() | hashes.keys()
                            if expected.get(k) != hashes.get(k))
            raise InterfaceBuildError(
                f"type hashes of the built control_msgs differ from the definitions': {differ}"
            )
        stamp_path.write_text(
            json.dumps(
                {
                    "sources_sha256": digest,
                    "python": sys.version,
                    "built_s": round(time.monotonic() - t0, 1),
                    "type_hashes": hashes,
                },
                indent=2,
            ),
            encoding="utf-8",
        )
        _say(
            f"installed and verified in {time.monotonic() - t0:.1f} s: "
            f"control_msgs/msg/GripperCommand {hashes.get('control_msgs/msg/GripperCommand')}"
        )
        return hashes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivers.ros.interfaces.build",
        description="Build control_msgs (gripper subset) against the ROS 2 wheels into a venv.",
    )
    parser.add_argument("--venv", type=Path, required=True, help="virtual environment folder")
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    parser.add_argument("--jobs", type=int, default=None, help="parallel compile jobs")
    args = parser.parse_args(argv)
    try:
        build(args.venv, force=args.force, jobs=args.jobs)
    except InterfaceBuildError as exc:
        print(f"[control_msgs] error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
