"""End to end: ``edge-run --record`` on the EMG demo (simulated armband and robots, as
processes), the file read back, ``edge-run`` stopped by SIGTERM, and ``edge-replay``.

The recogniser is test_e2e_run's nearest-centroid model fitted on the replayed person: what is
checked is the recording and the replay, not how well a trained model generalises.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from test_e2e_run import (  # noqa: F401 (centroid_manifest is a fixture)
    REPO,
    centroid_manifest,
    collapse,
    edge_run,
    edge_run_until,
    make_profile,
)

from app.recording import DECISIONS_TOPIC, EMG_TOPIC, METADATA, STATS_METADATA

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EVENTS = "/gesture_edge/events"
TRAJECTORY = "/scaled_joint_trajectory_controller/joint_trajectory"
GOALS = "/robotiq_gripper_controller/gripper_cmd/goal"
SCHEMAS = {
    EMG_TOPIC: "gesture_edge_msgs/msg/EmgSamples",
    DECISIONS_TOPIC: "std_msgs/msg/String",
    EVENTS: "std_msgs/msg/String",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    TRAJECTORY: "trajectory_msgs/msg/JointTrajectory",
    GOALS: "control_msgs/action/GripperCommand_Goal",
}


def read_back(path: Path) -> dict[str, Any]:
    """Every message of the file decoded with mcap_ros2 from the schemas it carries, plus its
    summary's channels, schemas and counts, and its metadata."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        assert summary is not None, "no summary: the file was not closed"
        by_topic: dict[str, list[Any]] = {}
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(msg)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    channels = {c.topic: c for c in summary.channels.values()}
    return {
        "profile": header.profile,
        "schemas": {t: summary.schemas[c.schema_id].name for t, c in channels.items()},
        "encodings": {(summary.schemas[c.schema_id].encoding, c.message_encoding)
                      for c in channels.values()},
        "counts": {t: summary.statistics.channel_message_counts[c.id]
                   for t, c in channels.items()},
        "messages": by_topic,
        "metadata": meta,
        "qos": {t: yaml.safe_load(c.metadata["offered_qos_profiles"])[0]
                for t, c in channels.items()},
    }


def summary_value(stdout: str, key: str) -> str:
    found = re.search(rf"^  {key} (.*)$", stdout, flags=re.MULTILINE)
    assert found, f"no {key!r} line in the summary:\n{stdout[-2000:]}"
    return found.group(1)


def edge_replay(*argv: str) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "app.replay", *argv], capture_output=True,
                          text=True, cwd=REPO, timeout=300)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return proc


def test_record_the_demo_read_it_back_and_replay_it_with_no_difference(
    tmp_path: Path, shared_data: Path, centroid_manifest: Path  # noqa: F811
) -> None:
    mcap = tmp_path / "run.mcap"
    profile = make_profile(tmp_path, centroid_manifest)
    proc, records, _robots = edge_run(tmp_path, profile, "--data", str(shared_data),
                                      "--record", str(mcap))
    got = read_back(mcap)
    assert got["profile"] == "ros2"
    assert got["encodings"] == {("ros2msg", "cdr")}
    assert got["schemas"] == SCHEMAS  # no twist: this profile has no base
    # rosbag2's QoS description, as the node offered each topic (drivers.ros.qos.COMMANDS).
    assert {k: got["qos"][TRAJECTORY][k] for k in ("history", "depth", "reliability",
                                                   "durability")} == {
        "history": "keep_last", "depth": 1, "reliability": "reliable", "durability": "volatile"}
    counts = got["counts"]
    assert counts[DECISIONS_TOPIC] == counts[EVENTS] == len(records) > 500
    robots = ast.literal_eval(summary_value(proc.stdout, "robots"))
    assert counts[TRAJECTORY] == robots["trajectories"] > 0
    assert counts[GOALS] == robots["gripper_goals"] >= 2
    assert counts["/diagnostics"] >= 1
    for topic, n in counts.items():
        assert len(got["messages"][topic]) == n, topic  # each one decodes
    # The decisions are the --events records, in order, with the exact confidence.
    decided = [json.loads(m.data) for m in got["messages"][DECISIONS_TOPIC]]
    assert [d["t_ns"] for d in decided] == [r["t_ns"] for r in records]
    assert [d["gesture"] for d in decided] == [r["gesture"] for r in records]
    assert [d["command"] for d in decided] == [r["command"] for r in records]
    assert [round(d["confidence"], 4) for d in decided] == [r["confidence"] for r in records]
    goals = collapse([round(m.command.position, 4) for m in got["messages"][GOALS]])
    assert goals == [0.7929, 0.0]  # closed, then open: what the simulated gripper was sent
    # Every sample the driver delivered, each index once, stamps never going back.
    emg = sorted(got["messages"][EMG_TOPIC], key=lambda m: m.first_index)
    samples = int(summary_value(proc.stdout, "sensor").split()[0])
    assert sum(len(m.t_ns) for m in emg) == samples
    index = 0
    for m in emg:
        assert m.first_index == index and m.channels == 8
        assert len(m.data) == 8 * len(m.t_ns)
        assert list(m.t_ns) == sorted(m.t_ns)
        index += len(m.t_ns)
    assert "dropped none" in summary_value(proc.stdout, "recording")
    stats = got["metadata"][STATS_METADATA]
    assert json.loads(stats["dropped"]) == {}
    assert got["metadata"][METADATA]["profile"] == str(profile.resolve())

    # The same model and profile, every window judged: the same decisions.
    same = edge_replay(str(mcap), "--fast", "--json", str(tmp_path / "same.json"))
    assert same.returncode == 0, same.stdout + same.stderr
    assert "no differences" in same.stdout
    doc = json.loads((tmp_path / "same.json").read_text())
    assert doc["recorded"] == doc["replayed"] == len(records)

    # A changed profile (another preset maps the same gestures to the base): differences.
    changed = tmp_path / "changed.toml"
    changed.write_text(profile.read_text().replace('preset = "shared7"',
                                                   'preset = "shared7_base"'))
    other = edge_replay(str(mcap), "--fast", "--profile", str(changed), "--json",
                        str(tmp_path / "changed.json"))
    assert other.returncode == 1, other.stdout + other.stderr
    diff = json.loads((tmp_path / "changed.json").read_text())
    assert diff["by_field"].get("command", 0) >= 2
    assert "gesture" not in diff["by_field"]  # the model is the same: only the commands moved


def test_sigterm_during_a_recording_leaves_a_closed_readable_file(
    tmp_path: Path, shared_data: Path, centroid_manifest: Path  # noqa: F811
) -> None:
    mcap = tmp_path / "cut.mcap"

    def first_command(stdout: str) -> bool:
        return "GripperCommand" in stdout  # --quiet prints the decisions with a command

    proc, records, _ = edge_run_until(tmp_path, make_profile(tmp_path, centroid_manifest),
                                      first_command, "--data", str(shared_data),
                                      "--record", str(mcap))
    assert proc.returncode == 130, proc.stderr[-2000:]  # stopped, not ended by itself
    got = read_back(mcap)  # has its summary: closed cleanly
    assert got["counts"][DECISIONS_TOPIC] == len(records) > 0
    assert STATS_METADATA in got["metadata"]
    assert got["counts"][GOALS] >= 1
    replay = edge_replay(str(mcap), "--fast")
    assert replay.returncode == 0, replay.stdout + replay.stderr


def test_a_camera_run_records_every_frame_and_replays_with_the_same_decisions(
    tmp_path: Path, shared_data: Path
) -> None:
    import cv2
    import numpy as np

    from app.recording import CAMERA_TOPIC

    mcap = tmp_path / "camera.mcap"
    proc, records, _ = edge_run(tmp_path, REPO / "profiles" / "dev-camera.toml", "--data",
                                str(shared_data), "--record", str(mcap))
    got = read_back(mcap)
    assert got["schemas"][CAMERA_TOPIC] == "sensor_msgs/msg/CompressedImage"
    assert got["schemas"]["/diff_drive_controller/cmd_vel"] == "geometry_msgs/msg/TwistStamped"
    robots = ast.literal_eval(summary_value(proc.stdout, "robots"))
    assert got["counts"]["/diff_drive_controller/cmd_vel"] == robots["twists"] > 0
    assert got["counts"][DECISIONS_TOPIC] == len(records) > 100
    delivered = int(re.search(r"frames (\d+)", summary_value(proc.stdout, "sensor")).group(1))
    frames = got["messages"][CAMERA_TOPIC]
    assert len(frames) == delivered  # every frame the camera put into its slot
    assert frames[0].format == "rgb8; jpeg compressed bgr8"
    image = cv2.imdecode(np.frombuffer(bytes(frames[0].data), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (480, 640, 3)
    same = edge_replay(str(mcap), "--fast", "--json", str(tmp_path / "same.json"))
    assert same.returncode == 0, same.stdout + same.stderr
    doc = json.loads((tmp_path / "same.json").read_text())
    assert doc["recorded"] == doc["replayed"] == len(records)
    assert "confidence" not in doc["compared"]  # JPEG frames: reported, not compared
