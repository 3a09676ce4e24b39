"""ROS 2 type hashes (RIHS01) computed by rosidl from interface definition text.

The hash a robot's driver advertises depends only on the field names, types and defaults of
its interfaces; computing it from the definition text with rosidl's own code lets a test or
the build compare what was built with what the reference definitions imply, without a robot.
Needs the ros-build group (rosidl_adapter, rosidl_parser, rosidl_generator_type_description).
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from collections.abc import Mapping
from pathlib import Path

# RIHS01 hashes rosidl (Jazzy, rosidl 4.6.6) computes for the control_msgs definitions the robots'
# drivers were built from (shared/reference/ros-interfaces.md; the files in this folder). A peer
# whose hash differs has other fields: edge-doctor compares the installed control_msgs with
# these, and tests/test_ros_interfaces.py checks the definitions still give them.
REFERENCE_HASHES = {
    "control_msgs/msg/GripperCommand":
        "RIHS01_57eb8f326c9889ca8bb34ead82cc94cc09bf6bc5c3b6c09546dca3a00b589890",
    "control_msgs/action/GripperCommand":
        "RIHS01_e17c0e644eccf14bea84a0a93e0977182872c2eb7873ca6694900059b46dbc84",
    "control_msgs/action/GripperCommand_Goal":
        "RIHS01_607d9f41eb241e1922e90f02125e87ae6bfb78f7f64a71dc92630263d01f8b6d",
    "control_msgs/action/GripperCommand_FeedbackMessage":
        "RIHS01_392ff03fcd872f9dc2405cbeb2897fcf011ad9998458b6aa85c603b8a49e431d",
    "control_msgs/action/ParallelGripperCommand":
        "RIHS01_adfd3c1ebe8abc38ebcc0e454b6423d291d4010dd5697d14eca5b9be4726ae18",
    "control_msgs/action/ParallelGripperCommand_Goal":
        "RIHS01_412807b6b6acf2bf406fb0cf3b5c8f84286cd4e4d425734155aa1ff41caa0063",
    "control_msgs/action/ParallelGripperCommand_FeedbackMessage":
        "RIHS01_c61f4cf99d06c5a3e24bed17c2910bdf66a30d89461e2ac7b5fd538a34b022cc",
}


def dependency_share_dirs(prefix: Path) -> dict[str, Path]:
    """Every interface package under ``prefix/share`` that has type description JSON files."""
    share = prefix / "share"
    found: dict[str, Path] = {}
    for pkg in sorted(p for p in share.iterdir() if p.is_dir()):
        if any((pkg / kind).glob("*.json") for kind in ("msg", "srv", "action")):
            found[pkg.name] = pkg
    return found


def compute_type_hashes(
    package: str, definitions: Mapping[str, str], prefix: Path
) -> dict[str, str]:
    """Type hashes of ``definitions`` ({"msg/X.msg": text, "action/Y.action": text}).

    Dependencies (sensor_msgs, action_msgs, ...) are read from their installed type
    description JSON under ``prefix/share``. Returns {"pkg/msg/X": "RIHS01_...", ...} for every
    type the definitions produce (an action gives its goal, result, feedback and service types).
    Pure file work in a temporary folder; takes well under a second.
    """
    # Imported here: these are build-time packages, absent from a runtime-only install.
    from rosidl_adapter.action import convert_action_to_idl
    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_generator_type_description import generate_type_hash

    with tempfile.TemporaryDirectory(prefix="typehash-") as tmp:
        root = Path(tmp)
        src = root / "src"
        idl_dir = root / "idl"
        out = root / "out"
        idl_tuples: list[str] = []
        for rel, text in definitions.items():
            rel_path = Path(rel)
            (src / rel_path.parent).mkdir(parents=True, exist_ok=True)
            (src / rel_path).write_text(text, encoding="utf-8")
            (idl_dir / rel_path.parent).mkdir(parents=True, exist_ok=True)
            # rosidl_adapter prints every file it reads and writes; keep callers' output clean.
            with contextlib.redirect_stdout(io.StringIO()):
                if rel_path.suffix == ".msg":
                    convert_msg_to_idl(src, package, rel_path, idl_dir / rel_path.parent)
                elif rel_path.suffix == ".action":
                    convert_action_to_idl(src, package, rel_path, idl_dir / rel_path.parent)
                else:
                    raise ValueError(f"{rel}: only .msg and .action definitions are supported")
            idl_tuples.append(f"{idl_dir}:{rel_path.with_suffix('.idl').as_posix()}")
        includes = [
            f"{name}:{path}"
            for name, path in dependency_share_dirs(prefix).items()
            if name != package
        ]
        args_file = root / "args.json"
        args_file.write_text(
            json.dumps(
                {
                    "package_name": package,
                    "output_dir": str(out),
                    "idl_tuples": idl_tuples,
                    "include_paths": includes,
                }
            ),
            encoding="utf-8",
        )
        generated = generate_type_hash(str(args_file))
        return collect_hashes([Path(p) for p in generated], package)


def collect_hashes(json_files: list[Path], package: str) -> dict[str, str]:
    """Every hash of a ``package`` type named in rosidl type description JSON files."""
    hashes: dict[str, str] = {}
    for path in json_files:
        content = json.loads(path.read_text(encoding="utf-8"))
        for entry in content["type_hashes"]:
            if entry["type_name"].startswith(f"{package}/"):
                hashes[entry["type_name"]] = entry["hash_string"]
    return dict(sorted(hashes.items()))


def installed_hashes(package: str, prefix: Path) -> dict[str, str]:
    """Type hashes of an installed interface package, from its share/PKG/*/*.json files."""
    share = prefix / "share" / package
    return collect_hashes(sorted(share.glob("*/*.json")), package)
