"""End to end, camera to UR3 and gripper: ``edge-run --profile profiles/dev-camera-arm.toml`` as a
process, the simulated UR3 and Robotiq (``edge-sim-robots``) in their own processes, real
rclpy / Fast DDS between them.

The camera replays a script of rendered gesture clips (``edge-render-gestures``, two seeds,
made here), 640x480 at 30 fps; the shipped MHI CNN (models/mhi, int8) fires at each gesture's
end; the decision layer passes the firings on and the ``mhi10`` map sends: ``start`` the arm to
the profile's home pose, ``up`` a 5 cm step in +z, ``close`` / ``open`` the gripper,
``outward`` a 5 cm step in -x which the workspace edge refuses (the test narrows the profile's
reach to just short of it), ``stop`` a hold; a clip of invalid movement sends nothing. The
robots' own records and the trajectories on the wire are checked against that.

The CNN scores 97-98 % of held-out renders, not all, so the clips are fixed (seed and number)
and first run through the same recogniser in this process, frame by frame as the camera gives
them: if the model no longer fires these labels the test says so before it starts anything,
and a difference across processes is the runtime's.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import tomllib
from test_e2e_run import edge_run, ros_probe

from app.profile import load_profile
from drivers.camera.backends import RawFrame
from drivers.camera.camera import convert
from drivers.camera.config import ColorOrder
from drivers.ros.config import node_config
from edge.commands import CartesianStep
from edge.kinematics import cartesian_step_target, forward, wrist_reach
from edge.mhi import MhiRecogniser
from export.render_gestures import FPS, read_clip, read_labels, write_dataset
from firmware_sim.robots.ur3 import HOME

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera-arm.toml"
MODEL = REPO / "models" / "mhi"
CLOSED_RAD = 0.7929
# The simulated arm follows a trajectory to within this of its goal (it interpolates to it).
JOINT_TOL_RAD = 1e-3

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# (seed, clip number, gesture): 11 clips are rendered per seed; these are the ones the script
# plays, in this order.
SCRIPT = [(52, 0, "start"), (52, 5, "up"), (52, 3, "close"), (52, 4, "none"),
          (50, 6, "outward"), (50, 2, "open"), (50, 4, "stop")]
CLIPS_PER_SEED = 11


def write_script(tmp_path: Path) -> tuple[Path, list[tuple[Path, Any]]]:
    """Render the seeds, write a replay script of SCRIPT's clips; (script, [(root, clip)])."""
    clips = []
    for seed in sorted({s for s, _, _ in SCRIPT}):
        write_dataset(tmp_path / f"s{seed}", seed, CLIPS_PER_SEED)
    lines = ['root = "."', f"fps = {FPS}"]
    for seed, number, gesture in SCRIPT:
        root = tmp_path / f"s{seed}"
        info = read_labels(root)[number]
        assert info.label == gesture, f"seed {seed} clip {number} is {info.label}"
        clips.append((root, info))
        lines += ["[[segment]]", f'folder = "s{seed}/clips/{info.clip}"',
                  f"seconds = {info.frames / FPS!r}", f'label = "{gesture}"']
    script = tmp_path / "arm-script.toml"
    script.write_text("\n".join(lines) + "\n")
    return script, clips


def labels_in_process(clips: list[tuple[Path, Any]], variant: str) -> list[str]:
    """What the recogniser fires on the script's frames, converted as the camera converts them."""
    rec = MhiRecogniser.from_manifest(MODEL, variant, threads=1, color="rgb")
    fired, k = [], 0
    for root, info in clips:
        for image in read_clip(root, info):
            frame = convert(RawFrame(image, ColorOrder.BGR, index=k, t_ns=k, label=None),
                            (640, 480), ColorOrder.RGB)
            r = rec.push(frame, k)
            k += 1
            if r is not None and r.label is not None:
                fired.append(r.label)
    return fired


def test_rendered_gestures_drive_the_ur3_and_the_gripper(tmp_path: Path) -> None:
    table = tomllib.loads(PROFILE.read_text())
    variant = table["model"]["variant"]
    script, clips = write_script(tmp_path)
    expected = [g for _, _, g in SCRIPT if g != "none"]
    got = labels_in_process(clips, variant)
    if got != expected:
        pytest.fail(f"the MHI model ({MODEL.name}/{variant}) fires {got} on the script's clips "
                    f"in process, not {expected}: the model or the renderer changed; choose "
                    "other clips (this is not a runtime fault)")

    # Where the arm must end: at home after start, one 5 cm step up, the outward step refused.
    loaded = load_profile(PROFILE)
    home = loaded.mapper().actions["start"].positions
    arm = node_config(loaded.robots, loaded.topics).arm_limits
    # As edge-run's RosSink resolves a step: the profile's [arm], inside the node's limits.
    limits = loaded.arm.step_limits().within(arm.max_step_rad, arm.position_margin_rad)
    q_up = cartesian_step_target(home, CartesianStep("z", 0.05), limits).positions
    r_up = wrist_reach(forward(q_up))
    r_out = wrist_reach(forward(cartesian_step_target(q_up, CartesianStep("x", -0.05),
                                                      limits).positions))
    assert r_out > r_up + 0.01, "outward must take the wrist further out for this check"
    reach = round((r_up + r_out) / 2, 4)
    text = PROFILE.read_text().replace('manifest = "../models/', f'manifest = "{REPO}/models/')
    text = re.sub(r"(?m)^reach_m = .*$", f"reach_m = {reach}", text)
    profile = tmp_path / "camera-arm.toml"
    profile.write_text(text)

    trajectories: list[tuple[int, list[float], int]] = []

    def subscribe(node: Any) -> None:
        import time

        from trajectory_msgs.msg import JointTrajectory

        from drivers.ros import qos

        node.create_subscription(
            JointTrajectory, table["topics"]["trajectory"],
            lambda m: trajectories.append((time.monotonic_ns(), list(m.points[-1].positions),
                                           len(m.points))),
            qos.COMMANDS)

    with ros_probe("e2e_camera_arm_probe", subscribe):
        proc, records, robots = edge_run(tmp_path, profile, "--replay", str(script))
    assert "mhi/int8" in proc.stdout
    # The run ended by itself with the replay. A frame the reader was late for is skipped, as
    # a real camera's would be (printed; the recogniser counts lost frames by their numbers).
    assert "ended True" in proc.stdout, proc.stdout[-1500:]
    lost = re.search(r"frames (\d+), lost (\d+)", proc.stdout)
    assert lost, proc.stdout[-1500:]
    print(f"\n{lost.group(1)} frames read, {lost.group(2)} lost")

    commands = [r for r in records if r["command"] is not None]
    assert [r["gesture"] for r in commands] == expected, proc.stdout[-3000:]
    by = {r["gesture"]: r for r in commands}
    assert by["start"]["command"]["type"] == "JointTarget"
    assert by["start"]["command"]["positions"] == pytest.approx(list(home))
    assert by["up"]["command"] == {"type": "CartesianStep", "axis": "z", "metres": 0.05}
    assert by["outward"]["command"] == {"type": "CartesianStep", "axis": "x", "metres": -0.05}
    assert "beyond the" in (by["outward"]["refused"] or ""), by["outward"]
    assert [by[g]["command"]["position"] for g in ("close", "open")] == [1.0, 0.0]
    assert by["stop"]["command"] == {"type": "Stop"}
    assert all(r["refused"] is None for r in commands if r["gesture"] != "outward")

    # On the wire (the probe matches edge-run's publisher some time after both start, so only
    # what comes late in the run is checked here): nothing for the refused step, then the hold
    # at the positions the step up reached.
    # (Stamps before the publish: "decided" precedes the sink's send, "sent" follows it.)
    refused_at, stop_at = by["outward"]["stage_ns"]["decided"], by["stop"]["stage_ns"]["decided"]
    assert [q for t, q, _ in trajectories if refused_at <= t < stop_at] == []
    holds = [(q, n) for t, q, n in trajectories if t >= stop_at]
    assert holds and holds[0][1] == 1, "a stop holds with one point at the current positions"
    assert holds[0][0] == pytest.approx(list(q_up), abs=JOINT_TOL_RAD)

    # The robots' own records: the arm went home and stands one step above it (q_up is the
    # step from home), the gripper closed and opened.
    assert robots["violations"] == 0
    q = robots["ur3"]["positions"]
    assert q == pytest.approx(list(q_up), abs=JOINT_TOL_RAD)
    assert forward(q)[2, 3] - forward(home)[2, 3] == pytest.approx(0.05, abs=1e-3)
    assert any(abs(a - b) > 0.1 for a, b in zip(home, HOME, strict=True))  # it did move home
    goals = [h["goal_rad"] for h in robots["robotiq"]["history"]]
    assert goals == [CLOSED_RAD, 0.0], goals
    assert robots["robotiq"]["position_rad"] < 0.05
