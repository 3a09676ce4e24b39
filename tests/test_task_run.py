"""The task in edge-run (app.task): the hand's base-frame position from a recogniser's newest
hand and the calibration file, the runner over a node, and the profile errors edge-run gives."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from test_handpose import CAMERA, PALM_WIDTH_M, camera_T_hand, project, right_hand, truth
from test_run_cli import assert_clean_error, run_cli
from test_task import HAND, cell

from app.task import HandLocator, TaskRunner, TaskSink, gripper_feedback
from edge.commands import GripperCommand, JointTarget
from edge.decision import Decision
from edge.errors import ConfigError
from edge.handeye import CALIBRATION_FORMAT

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera-task.toml"


def write_calibration(path: Path, base_T_cam: np.ndarray, dist: list[float]) -> Path:
    path.write_text(json.dumps({
        "format": CALIBRATION_FORMAT, "image_size": [CAMERA.width, CAMERA.height],
        "camera_matrix": CAMERA.matrix.tolist(), "dist_coeffs": dist,
        "base_T_camera": base_T_cam.tolist()}))
    return path


def test_the_hand_is_located_in_the_base_frame_through_the_calibration(tmp_path: Path) -> None:
    base_T_cam = np.eye(4)
    base_T_cam[:3, :3] = cv2.Rodrigues(np.array([2.5, 0.1, -0.2]))[0]
    base_T_cam[:3, 3] = (-0.5, -0.2, 0.7)
    calibration = write_calibration(tmp_path / "cal.json", base_T_cam, [0.0] * 5)
    t = camera_T_hand(0.55, 15.0, (1, 0, 0))
    hand = SimpleNamespace(landmarks=project(t, right_hand()), handedness="right")
    frame = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    # The recogniser's newest hand: edge.hand_models keeps (frame, hand), edge.image_models
    # the hand alone.
    for last in ((frame, hand), hand):
        recogniser = SimpleNamespace(last_hand=last)
        locate = HandLocator(recogniser, calibration, (CAMERA.width, CAMERA.height),
                             PALM_WIDTH_M)
        centre_cam, _ = truth(t)
        expected = (base_T_cam @ np.append(centre_cam, 1.0))[:3]
        assert locate() == pytest.approx(expected, abs=1e-6)
    recogniser.last_hand = (frame, None)
    assert HandLocator(recogniser, calibration, (640, 480), PALM_WIDTH_M)() is None


def test_the_locator_undistorts_the_landmarks_first(tmp_path: Path) -> None:
    dist = np.array([-0.25, 0.08, 0.0, 0.0, 0.0])
    calibration = write_calibration(tmp_path / "cal.json", np.eye(4), dist.tolist())
    t = camera_T_hand(0.5, 0.0, (1, 0, 0), offset=(0.12, 0.08))
    ideal = project(t, right_hand())
    # What the lens shows: the ideal pixels pushed through the distortion model.
    rays = cv2.undistortPoints(ideal[:, None, :2], CAMERA.matrix, None).reshape(-1, 2)
    seen = cv2.projectPoints(np.c_[rays, np.ones(len(rays))], np.zeros(3), np.zeros(3),
                             CAMERA.matrix, dist)[0].reshape(-1, 2)
    assert np.abs(seen - ideal[:, :2]).max() > 3.0  # the distortion matters here
    hand = SimpleNamespace(landmarks=np.c_[seen, ideal[:, 2]], handedness="right")
    locate = HandLocator(SimpleNamespace(last_hand=hand), calibration, (640, 480), PALM_WIDTH_M)
    assert locate() == pytest.approx(truth(t)[0], abs=2e-3)


def test_a_recogniser_that_finds_no_hand_is_refused(tmp_path: Path) -> None:
    calibration = write_calibration(tmp_path / "cal.json", np.eye(4), [0.0] * 5)
    with pytest.raises(ConfigError, match="finds no hand; use a hand-landmark model"):
        HandLocator(SimpleNamespace(), calibration, (640, 480), PALM_WIDTH_M)


def test_gripper_feedback_reads_the_nodes_goal_record() -> None:
    assert gripper_feedback({}) is None
    assert not gripper_feedback({"t_sent_ns": 5, "accepted": None, "result": None}).done
    rejected = gripper_feedback({"t_sent_ns": 5, "accepted": False, "result": None})
    assert rejected.done and rejected.failed
    done = gripper_feedback({"t_sent_ns": 5, "accepted": True, "result": {
        "position": 0.41, "reached_goal": False, "stalled": True}})
    assert done.done and not done.failed and "stalled True" in done.detail
    aborted = gripper_feedback({"t_sent_ns": 5, "accepted": True, "result": {
        "position": 0.2, "reached_goal": False, "stalled": False}})
    assert aborted.done and aborted.failed


class FakeNode:
    """EdgeRosNode's surface the runner uses; the arm is where it was sent, the gripper answers."""

    def __init__(self, joints: tuple[float, ...]) -> None:
        self.joint_positions = joints
        self.published: list[Any] = []
        self.events: list[dict[str, Any]] = []
        self.heartbeats = 0
        self._gripper: dict[str, Any] = {}
        self.t_ns = 0

    def publish(self, command: Any) -> Any:
        self.published.append(command)
        if isinstance(command, JointTarget):
            self.joint_positions = command.positions
        elif isinstance(command, GripperCommand):
            self._gripper = {"t_sent_ns": self.t_ns, "accepted": True, "result": {
                "position": command.position, "reached_goal": True, "stalled": False}}
        return SimpleNamespace(status="sent", detail="")

    def gripper_status(self) -> dict[str, Any]:
        return dict(self._gripper)

    def heartbeat(self) -> None:
        self.heartbeats += 1

    def report_event(self, record: dict[str, Any]) -> None:
        self.events.append(record)

    def stop(self, reason: str) -> None:
        raise AssertionError(f"stopped: {reason}")


def test_the_runner_carries_the_task_over_the_node_and_the_sink_feeds_it() -> None:
    c = cell()
    node = FakeNode(c.joints)
    clock = {"t": 0}

    def now() -> int:
        return clock["t"]

    runner = TaskRunner(c.task, node, clock=now)
    forwarded: list[Decision] = []
    sink = TaskSink(runner, SimpleNamespace(send=forwarded.append), lambda d: HAND)
    for _ in range(2000):
        clock["t"] += 20_000_000
        node.t_ns = clock["t"]
        # The window's own best class is noise; the accepted (voted) gesture is what counts.
        sink.send(Decision(clock["t"], "far", 0.9, None, {}, accepted="fist"))
        runner.tick_once()
        if c.task.deliveries:
            break
    assert c.task.deliveries and len(forwarded) > 25
    kinds = [e["kind"] for e in node.events if e["type"] == "task"]
    assert kinds[0] == "stage" and kinds[-1] == "done"
    assert [g.position for g in node.published if isinstance(g, GripperCommand)] == [1.0, 0.0]
    assert c.task.planner.tcp(node.joint_positions) == pytest.approx(
        c.task.planner.tcp(c.task.settings.home), abs=1e-6)


def test_edge_run_refuses_a_task_without_its_calibration_naming_the_file(tmp_path: Path) -> None:
    proc = run_cli("--profile", str(PROFILE), "--no-robots")
    assert_clean_error(proc, "[task] fetches objects with the UR3", "--no-robots")
    proc = run_cli("--profile", str(PROFILE))
    assert proc.returncode == 2
    assert_clean_error(proc, "camera-calibration.json", "run edge-calibrate-camera")
    text = PROFILE.read_text()
    other = tmp_path / "task.toml"
    other.write_text(re.sub(r'(?m)^targets = .*$', 'targets = ["base"]', text).replace(
        'manifest = "../', f'manifest = "{REPO}/'))
    assert_clean_error(run_cli("--profile", str(other)), "needs robots.targets with 'ur3' and"
                                                         " 'gripper' (has ['base'])")


@pytest.mark.parametrize("name", ["dev-camera-task", "rpi4-camera-task"])
def test_the_task_profiles_load_with_their_model_and_map_the_papers_gestures(name: str) -> None:
    from app.profile import load_profile
    from app.run import load_model

    profile = load_profile(REPO / "profiles" / f"{name}.toml")
    model = load_model(profile)  # runs the chain once on a black frame of the camera's size
    assert profile.decision_config(model.labels).labels == model.labels
    assert hasattr(model.classifier, "last_hand")  # the hand locator's source
    assert profile.task is not None and profile.mapper().actions.get("closed_fist") is None
    objects = {label: o.name for label, o in profile.task.objects.items()}
    assert objects == {"closed_fist": "bowl", "pointing": "banana", "waving": "can",
                       "beckoning": "cup"}
    assert {"closed_fist", "pointing"} <= set(model.labels)  # the static ones, usable now
