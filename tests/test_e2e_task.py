"""End to end, the fetch-and-deliver task (issue 18 section 3) on the simulated UR3 and Robotiq.

The robots run in their own processes (``edge-sim-robots``, real rclpy and Fast DDS between
them and this process); the runtime here is ``profiles/dev-camera-task.toml``'s task
(``app.task.TaskRunner`` over the ROS node), fed by a test-side recogniser
(``app.task.GestureFeed``) that reports a gesture and the hand's position 30 times a second,
as the camera pipeline would. The gripper simulator has an object between its fingers, so
closing stalls on it. The arm's own ``/joint_states`` (its 125 Hz samples, with the velocities
it moved at) and the robots' records are checked: the TCP reaches the pick position, the
gripper closes there, the TCP comes down over the hand and the gripper opens above it, the
approach is vertical, and the tool never moves faster than 0.5 m/s; then an object out of
reach is a refusal on the events topic and the arm does not move.

The second test runs ``edge-run`` itself as a process on a replay of two real photos (a
closed fist, then an open palm) through models/hand-shape: the accepted gesture and the hand's
base-frame position (edge.handpose through a calibration file written here, which puts the
camera above the table so that the palm is at ``HAND``) drive the task to the same delivery.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from test_e2e_run import edge_run_until, ros_probe

from app.profile import load_profile
from app.run import load_model
from app.task import GestureFeed, TaskRunner, fetch_task, simulated_cell
from drivers.camera.backends import RawFrame
from drivers.camera.camera import convert
from drivers.camera.config import ColorOrder
from edge.handeye import CALIBRATION_FORMAT
from edge.handpose import CameraIntrinsics, hand_pose
from edge.task import MAX_TCP_SPEED_M_S, TaskEvent, TaskObject

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera-task.toml"
CLOSED_RAD = 0.7929
HAND = (-0.30, -0.15, 0.05)  # an open palm held out beside the table (base frame, m)
FAR = (-0.60, 0.30, 0.03)  # 67 cm from the base axis: beyond the UR3's reach
# The arm settles a step to within the task's settle_rad (2 mrad): about 1 mm at the tool.
ARRIVAL_TOL_M = 2e-3
# Lateral wander of a vertical descent: the descent starts from a step settled to 2 mrad and
# each 2.7 cm step is a joint-space cubic between two points of the line (sub-millimetre bow).
DESCENT_TOL_M = 5e-3
# A velocity sample is the arm's step over its tick; ticks late under load show as a larger
# step over a longer tick, so the speed is exact in the simulator's own time up to rounding.
SPEED_TOL_M_S = 1e-3

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def wait_for(what: str, condition: Callable[[], bool], deadline_s: float) -> None:
    deadline = time.monotonic() + deadline_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {deadline_s:g} s")
        time.sleep(0.02)


def test_a_gesture_fetches_its_object_into_the_hand_and_an_unreachable_one_moves_nothing(
        tmp_path: Path) -> None:
    profile = load_profile(PROFILE)
    assert profile.task is not None
    task_settings = dataclasses.replace(profile.task, objects={
        **profile.task.objects, "far": TaskObject("crate", FAR)})
    profile = dataclasses.replace(profile, task=task_settings)
    bowl = np.asarray(task_settings.objects["closed_fist"].pick)
    release = np.add(HAND, [0.0, 0.0, task_settings.hand_clearance_m])

    samples: list[tuple[list[float], list[float]]] = []  # (positions, velocities)
    published: list[dict[str, Any]] = []

    def subscribe(node: Any) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from drivers.ros import qos

        node.create_subscription(
            JointState, profile.topics.joint_states,
            lambda m: samples.append((list(m.position), list(m.velocity))), qos.SENSOR_DATA)
        node.create_subscription(
            String, profile.topics.events, lambda m: published.append(json.loads(m.data)),
            qos.EVENTS)

    # Each event with the TCP when it happened and how many joint states had come by then.
    events: list[tuple[TaskEvent, np.ndarray, int]] = []
    stats = tmp_path / "robots.json"
    with ros_probe("e2e_task_probe", subscribe), \
            simulated_cell(profile, stats, ["--gripper-object-at", "150"]) as node:
        task = fetch_task(profile, node.config.arm_limits)
        planner = task.planner

        def on_event(event: TaskEvent) -> None:
            events.append((event, planner.tcp(node.joint_positions), len(samples)))

        wait_for("the probe's events subscription matched",
                 lambda: node.node.count_subscribers(profile.topics.events) >= 1, 20.0)
        with TaskRunner(task, node, on_event=on_event) as runner, GestureFeed(runner) as fake:
            fake.show("closed_fist", HAND)
            wait_for("the grasp started", lambda: any(
                e.kind == "stage" and e.stage == "grasp" for e, *_ in events), 10.0)
            fake.show(None, HAND)  # the fist opens into a palm held out for the bowl
            wait_for("the bowl delivered", lambda: any(
                e.kind in ("done", "aborted") for e, *_ in events), 40.0)
            assert runner.failure is None
            sent_before = node.counts()["trajectories"]
            kinds = [f"{e.kind}:{e.stage.value}" for e, *_ in events]
            assert kinds == ["stage:recognised", "stage:wait", "stage:grasp", "gripper:grasp",
                             "stage:deliver", "gripper:deliver", "stage:home", "done:idle"], \
                [e.to_json() for e, *_ in events]
            done = len(samples)

            fake.show("far", HAND)
            wait_for("the crate refused", lambda: any(e.kind == "refused" for e, *_ in events),
                     10.0)
            refused = next(e for e, *_ in events if e.kind == "refused")
            fake.show(None, HAND)
            # The arm stands still after the refusal: 50 more samples of it (0.4 s at 125 Hz).
            after = len(samples)
            wait_for("joint states after the refusal", lambda: len(samples) >= after + 50, 10.0)
            wait_for("the refusal on the events topic", lambda: any(
                p.get("type") == "task" and p.get("kind") == "refused" for p in published), 5.0)
        assert node.counts()["trajectories"] == sent_before
        assert node.counts()["refused"] == 0 and node.counts()["clamped"] == 0

    # The delivery: closed at the bowl's pick position, opened at the clearance above the hand.
    by_kind = {(e.kind, e.stage.value): (tcp, n) for e, tcp, n in events}
    assert np.linalg.norm(by_kind[("gripper", "grasp")][0] - bowl) <= ARRIVAL_TOL_M
    assert np.linalg.norm(by_kind[("gripper", "deliver")][0] - release) <= ARRIVAL_TOL_M
    delivery = task.deliveries[0]
    assert delivery["object"] == "bowl" and delivery["delivery_s"] > 0
    print(f"\ndelivery {delivery['delivery_s']} s (gesture seen -> gripper open), cycle"
          f" {delivery['cycle_s']} s (-> home), {len(samples)} joint states")

    # The executed motion, from the arm's own samples: tool speed, vertical approaches.
    moving = [(np.asarray(q), np.asarray(v)) for q, v in samples[:done] if any(v)]
    assert len(moving) > 200, "the probe saw the arm move"
    h = 1e-5
    speeds = [float(np.linalg.norm(planner.tcp(q + v * h) - planner.tcp(q)) / h)
              for q, v in moving]
    assert max(speeds) <= MAX_TCP_SPEED_M_S + SPEED_TOL_M_S, max(speeds)
    print(f"tool speed at most {max(speeds):.3f} m/s over {len(moving)} moving samples")
    tcp = np.array([planner.tcp(q) for q, _ in samples[:done]])
    for stage, target in (("grasp", bowl), ("deliver", release)):
        # From where the tool is over its target at the hover height to the gripper's answer,
        # it goes straight down.
        leg = tcp[by_kind[("stage", stage)][1]:by_kind[("gripper", stage)][1]]
        hover = np.add(target, [0.0, 0.0, task_settings.approach_m])
        at = np.flatnonzero(np.linalg.norm(leg - hover, axis=1) <= ARRIVAL_TOL_M)
        assert len(at) > 0, f"{stage}: the tool never came to {hover.round(3)}"
        descent = leg[at[0]:]
        assert descent[-1, 2] == pytest.approx(target[2], abs=ARRIVAL_TOL_M)
        side = np.linalg.norm(descent[:, :2] - target[:2], axis=1)
        assert float(side.max()) <= DESCENT_TOL_M, f"{stage}: the approach is straight down"
    assert min(tcp[:, 2]) >= bowl[2] - ARRIVAL_TOL_M  # never below the object

    # The refusal: said why, nothing moved.
    assert "crate" in refused.detail or refused.data["object"] == "crate"
    assert "beyond the 500 mm reach" in refused.detail
    still = np.array([q for q, _ in samples[after:]])
    assert np.abs(still - still[0]).max() < 1e-9
    assert np.abs(still[0] - np.asarray(task_settings.home)).max() < task_settings.settle_rad

    robots = json.loads(stats.read_text())
    assert robots["violations"] == 0
    goals = [(g["goal_rad"], g["stalled"]) for g in robots["robotiq"]["history"]]
    assert goals == [(CLOSED_RAD, True), (0.0, False)], goals  # closed on the bowl, opened
    # What the arm received: the task's steps, and the hold the node sends as it closes.
    assert robots["ur3"]["trajectories"] == sent_before + 1
    assert np.abs(np.subtract(robots["ur3"]["positions"], task_settings.home)).max() < \
        task_settings.settle_rad


# ---- edge-run as a process: replayed photos -> hand-shape model -> task -> robots ----------

FIST_PHOTO = "1528664299.56_pic00087.jpg"  # 0 fingers: closed fist -> the bowl
PALM_PHOTO = "2_pic00027.jpg"  # 5 fingers: an open palm held out for it
# A pinhole camera for the replayed 640x480 photos (they come from no calibrated camera).
CAMERA = CameraIntrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
# The camera looks straight down: its x along the base's x, its y along -y, its z along -z.
DOWN = np.diag([1.0, -1.0, -1.0])
# The palm's position varies by up to a centimetre from frame to frame (depth from its width).
HAND_TOL_M = 0.03


def hand_in_camera(model: Any, image_bgr: np.ndarray, frames: int = 15) -> tuple[str, np.ndarray]:
    """The recogniser's class and the palm's mean camera-frame position over ``frames`` frames
    of one photo, converted as the camera replay converts it."""
    model.classifier.tracker.reset()
    positions, label = [], ""
    for k in range(frames):
        frame = convert(RawFrame(image_bgr, ColorOrder.BGR, index=k, t_ns=k, label=None),
                        (CAMERA.width, CAMERA.height), ColorOrder.RGB)
        label = model.labels[int(np.argmax(model.classifier.predict(frame)))]
        hand = model.classifier.last_hand[1]
        if hand is not None:
            positions.append(hand_pose(hand.landmarks, CAMERA, handedness=hand.handedness,
                                       palm_width_m=0.08).position)
    assert positions, "no hand found in the photo"
    return label, np.mean(positions, axis=0)


def test_edge_run_fetches_on_a_replayed_fist_and_delivers_to_the_palm(
        tmp_path: Path, shared_data: Path) -> None:
    photos = shared_data / "hand-photos"
    profile = load_profile(PROFILE)
    assert profile.task is not None
    model = load_model(profile)
    fist, fist_cam = hand_in_camera(model, cv2.imread(str(photos / "images" / FIST_PHOTO)))
    palm, palm_cam = hand_in_camera(model, cv2.imread(str(photos / "images" / PALM_PHOTO)))
    if (fist, palm) != ("closed_fist", "open_palm"):
        pytest.fail(f"models/hand-shape calls the photos {fist!r} and {palm!r} in process, not"
                    " closed_fist and open_palm: the model changed; choose other photos")
    # The calibration puts the camera above the table so that the palm is where HAND is.
    base_T_cam = np.eye(4)
    base_T_cam[:3, :3] = DOWN
    base_T_cam[:3, 3] = np.asarray(HAND) - DOWN @ palm_cam
    (tmp_path / "camera-calibration.json").write_text(json.dumps({
        "format": CALIBRATION_FORMAT, "image_size": [CAMERA.width, CAMERA.height],
        "camera_matrix": CAMERA.matrix.tolist(), "dist_coeffs": [0.0] * 5,
        "base_T_camera": base_T_cam.tolist()}))
    script = tmp_path / "photos.toml"
    script.write_text(f'root = "{photos}"\nfps = 15\n'
                      f'[[segment]]\nfile = "images/{FIST_PHOTO}"\nseconds = 3.0\nlabel = "0"\n'
                      f'[[segment]]\nfile = "images/{PALM_PHOTO}"\nseconds = 15.0\nlabel = "5"\n')
    text = PROFILE.read_text().replace('manifest = "../', f'manifest = "{REPO}/')
    text = text.replace('replay = "camera-demo-script.toml"', f'replay = "{script}"')
    run_profile = tmp_path / "task.toml"  # the calibration beside it is the one it uses
    run_profile.write_text(text)

    proc, records, robots = edge_run_until(
        tmp_path, run_profile, lambda out: "task idle done:" in out or "task aborted" in out,
        deadline_s=90.0)
    task = [r for r in records if r.get("type") == "task"]
    kinds = [f"{r['kind']}:{r['stage']}" for r in task]
    assert kinds == ["stage:recognised", "stage:wait", "stage:grasp", "gripper:grasp",
                     "stage:deliver", "gripper:deliver", "stage:home", "done:idle"], \
        proc.stdout[-3000:]
    assert task[0]["gesture"] == "closed_fist" and task[-1]["object"] == "bowl"
    deliver = next(r for r in task if r["kind"] == "stage" and r["stage"] == "deliver")
    assert np.linalg.norm(np.subtract(deliver["hand"], HAND)) <= HAND_TOL_M, deliver
    assert robots["violations"] == 0
    assert [g["goal_rad"] for g in robots["robotiq"]["history"]] == [CLOSED_RAD, 0.0]
    assert np.abs(np.subtract(robots["ur3"]["positions"], profile.task.home)).max() < \
        profile.task.settle_rad
