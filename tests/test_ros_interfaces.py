"""control_msgs built against the wheels: importable, and hashed as the robots' definitions are."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from drivers.ros.interfaces.typehash import REFERENCE_HASHES

pytestmark = pytest.mark.ros

VENV = Path(sys.prefix)

# The control_msgs definitions exactly as shared/reference/ros-interfaces.md gives them (the
# robot's driver was built from these). Kept here, apart from drivers/ros/interfaces, so a drift
# of the project's files from the reference shows up as a hash mismatch.
REFERENCE = {
    "msg/GripperCommand.msg": "float64 position\nfloat64 max_effort\n",
    "action/GripperCommand.action": (
        "GripperCommand command\n---\n"
        "float64 position\nfloat64 effort\nbool stalled\nbool reached_goal\n---\n"
        "float64 position\nfloat64 effort\nbool stalled\nbool reached_goal\n"
    ),
    "action/ParallelGripperCommand.action": (
        "sensor_msgs/JointState command\n---\n"
        "sensor_msgs/JointState state\nbool stalled\nbool reached_goal\n---\n"
        "sensor_msgs/JointState state\n"
    ),
}

# RIHS01 hashes rosidl (Jazzy, rosidl 4.6.6) computes for the reference definitions; recorded in
# the package (edge-doctor compares installed control_msgs with them) so a change in the
# definitions or the toolchain is seen.
PINNED = REFERENCE_HASHES


def test_control_msgs_imports_without_sourcing() -> None:
    from control_msgs.action import GripperCommand, ParallelGripperCommand
    from control_msgs.msg import GripperCommand as GripperCommandMsg

    goal = GripperCommand.Goal()
    goal.command.position = 0.5
    assert goal.command.max_effort == 0.0
    fb = ParallelGripperCommand.Feedback()
    assert fb.state.name == []
    assert GripperCommandMsg.get_fields_and_field_types() == {
        "position": "double",
        "max_effort": "double",
    }
    # Installed where the wheels put theirs.
    import control_msgs

    assert Path(control_msgs.__file__).is_relative_to(VENV)
    assert (VENV / "share/ament_index/resource_index/packages/control_msgs").exists()
    assert (VENV / "lib/libcontrol_msgs__rosidl_typesupport_fastrtps_c.so").exists()


def test_reference_definitions_hash_as_installed() -> None:
    from drivers.ros.interfaces.typehash import compute_type_hashes, installed_hashes

    expected = compute_type_hashes("control_msgs", REFERENCE, VENV)
    installed = installed_hashes("control_msgs", VENV)
    assert installed == expected
    for name, value in PINNED.items():
        assert expected[name] == value, name


def test_project_definitions_are_the_reference() -> None:
    from drivers.ros.interfaces import build

    for rel, text in REFERENCE.items():
        assert (build.SOURCE_DIR / rel).read_text(encoding="utf-8") == text, rel


def test_rmw_advertises_the_pinned_hash() -> None:
    """What goes on the wire: the type hash DDS discovery carries for a control_msgs topic."""
    import rclpy
    from control_msgs.msg import GripperCommand
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from drivers.ros import qos

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = Node("typehash_probe", context=context)
        node.create_publisher(GripperCommand, "/typehash_probe", qos.COMMANDS)
        deadline = time.monotonic() + 5.0
        infos = []
        while not infos and time.monotonic() < deadline:
            infos = node.get_publishers_info_by_topic("/typehash_probe")
            time.sleep(0.02)
        assert infos, "own publisher not discovered within 5 s"
        assert str(infos[0].topic_type_hash) == PINNED["control_msgs/msg/GripperCommand"]
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_build_is_idempotent(capsys: pytest.CaptureFixture[str]) -> None:
    from drivers.ros.interfaces import build

    t0 = time.monotonic()
    hashes = build.build(VENV)
    assert time.monotonic() - t0 < 20.0
    assert "up to date" in capsys.readouterr().out
    assert hashes["control_msgs/msg/GripperCommand"] == PINNED["control_msgs/msg/GripperCommand"]


def test_missing_cmake_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from drivers.ros.interfaces import build

    real_which = build.shutil.which
    monkeypatch.setattr(
        build.shutil, "which", lambda name: None if name in ("cmake", "g++", "c++") else
        real_which(name)
    )
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(build.InterfaceBuildError, match=r"missing cmake .*C\+\+ compiler"):
        build.check_tools()
