"""Complete ROS 2 message definitions (``ros2msg``) from the installed interface files.

A recording (MCAP, rosbag2's storage) carries, per topic, the complete definition of its
message type: the type's own ``.msg`` text first, then every type it uses, recursively, each
after a line of 80 ``=`` and a line ``MSG: pkg/msg/Type`` (rosbag2's
``docs/message_definition_encoding.md``). Tools that know no ROS types (Foxglove, mcap_ros2)
decode the messages from it.

The text is read from the ``.msg`` / ``.action`` files the ROS packages install beside their
Python modules (``<prefix>/share/<pkg>/msg/<Type>.msg``: the PyPI wheels' prefix is the venv,
a system ROS 2's is ``/opt/ros/<distro>``), so it is exactly the definition the node publishes
with. An action's goal (``pkg/action/Name_Goal``) is the first section of its ``.action`` file.
Pure file reading: no rclpy needed, nothing imported at module load.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from functools import cache
from pathlib import Path
from typing import Any

from edge.errors import ConfigError

SEPARATOR = "=" * 80
# The primitive types of the ROS 2 interface language (no definition of their own).
PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})
_ACTION_PARTS = {"Goal": 0, "Result": 1, "Feedback": 2}


def type_name(message: Any) -> str:
    """``pkg/msg/Type`` (or ``pkg/action/Name_Goal``) of a generated ROS 2 message or class."""
    cls = message if isinstance(message, type) else type(message)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise ConfigError(f"{cls.__module__}.{cls.__name__} is not a generated ROS 2 message"
                          " type (its module is not <pkg>.msg|srv|action)")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


def _prefixes(package: str) -> list[Path]:
    """Install prefixes that may hold ``share/<package>``: the one beside the package's
    Python module first, then ``AMENT_PREFIX_PATH`` (a sourced ROS 2), then this Python's."""
    out: list[Path] = []
    spec = importlib.util.find_spec(package)
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<package>/__init__.py
        out.append(Path(spec.origin).resolve().parents[4])
    out += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    out.append(Path(sys.prefix))
    return out


def _interface_file(package: str, kind: str, name: str) -> Path:
    tried = []
    for prefix in _prefixes(package):
        path = prefix / "share" / package / kind / f"{name}.{kind}"
        if path.is_file():
            return path
        tried.append(str(path))
    raise ConfigError(f"no definition of {package}/{kind}/{name}: none of {tried} exists;"
                      f" install the ROS 2 package {package} (its wheel or apt package)")


@cache
def own_definition(full_name: str) -> str:
    """The ``.msg`` text of one type (``pkg/msg/Type`` or ``pkg/action/Name_Goal``), as
    installed. ``ConfigError`` naming the files tried when it is not installed."""
    package, kind, name = _split(full_name)
    if kind == "action":
        base, _, part = name.rpartition("_")
        if part not in _ACTION_PARTS:
            raise ConfigError(f"{full_name}: an action's message is <Name>_Goal, _Result or"
                              " _Feedback")
        text = _interface_file(package, "action", base).read_text(encoding="utf-8")
        sections = re.split(r"^---\s*$", text, flags=re.MULTILINE)
        return sections[_ACTION_PARTS[part]].strip("\n") + "\n"
    return _interface_file(package, kind, name).read_text(encoding="utf-8")


def _split(full_name: str) -> tuple[str, str, str]:
    parts = full_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ConfigError(f"{full_name!r} is not a ROS 2 type name (pkg/msg/Type)")


def field_types(text: str, package: str) -> list[str]:
    """The non-primitive field types of one ``.msg`` text, as ``pkg/msg/Type``, in order."""
    out: list[str] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        words = line.split()
        if len(words) < 2 or "=" in words[1]:
            continue  # not a field, or a constant (constants are primitives)
        base = re.sub(r"\[.*\]$", "", words[0])  # arrays: T[], T[N], T[<=N]
        base = base.split("<=", 1)[0]  # bounded strings: string<=N
        if base in PRIMITIVES:
            continue
        if "/" in base:
            pkg, _, name = base.rpartition("/")
            pkg = pkg.split("/")[0]
        else:
            pkg, name = package, base  # a type of the same package
        full = f"{pkg}/msg/{name}"
        if full not in out:
            out.append(full)
    return out


@cache
def message_definition(full_name: str) -> str:
    """The complete ``ros2msg`` definition of ``full_name``: its own text, then each type it
    uses (depth first, each once) after the two-line delimiter. Reads a few small files."""
    package = _split(full_name)[0]
    top = own_definition(full_name)
    seen: list[str] = []

    def visit(text: str, pkg: str) -> None:
        for dep in field_types(text, pkg):
            if dep in seen:
                continue
            seen.append(dep)
            visit(own_definition(dep), dep.split("/")[0])

    visit(top, package)
    parts = [top.rstrip("\n")]
    for dep in seen:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{own_definition(dep).rstrip()}")
    return "\n".join(parts) + "\n"


def _duration_yaml(d: Any) -> str:
    ns = int(getattr(d, "nanoseconds", 0))
    return f"\n    sec: {ns // 1_000_000_000}\n    nsec: {ns % 1_000_000_000}"


def offered_qos_yaml(qos: Any | None) -> str:
    """rosbag2's ``offered_qos_profiles`` of one channel: a YAML list of one profile, in the
    string form rosbag2 writes since Jazzy (version 9: ``keep_last``, ``reliable``, ...).

    ``qos`` is the publisher's ``rclpy.qos.QoSProfile``; None for a channel the runtime never
    published over DDS (its sensor stream, its decisions), described as rclpy's default
    publisher profile (keep last 10, reliable, volatile) for a ``ros2 bag play``.
    """
    def name(policy: Any, default: str) -> str:
        return default if policy is None else str(policy.name).lower()

    depth = 10 if qos is None else int(qos.depth)
    return (f"- history: {name(getattr(qos, 'history', None), 'keep_last')}\n"
            f"  depth: {depth}\n"
            f"  reliability: {name(getattr(qos, 'reliability', None), 'reliable')}\n"
            f"  durability: {name(getattr(qos, 'durability', None), 'volatile')}\n"
            f"  deadline:{_duration_yaml(getattr(qos, 'deadline', None))}\n"
            f"  lifespan:{_duration_yaml(getattr(qos, 'lifespan', None))}\n"
            f"  liveliness: {name(getattr(qos, 'liveliness', None), 'system_default')}\n"
            f"  liveliness_lease_duration:"
            f"{_duration_yaml(getattr(qos, 'liveliness_lease_duration', None))}\n"
            f"  avoid_ros_namespace_conventions:"
            f" {str(bool(getattr(qos, 'avoid_ros_namespace_conventions', False))).lower()}\n")
