"""End to end, camera to base: ``edge-run --profile profiles/dev-camera.toml --data ROOT`` as a
process, the simulated diff-drive base (``edge-sim-robots``) in its own processes.

The camera replays real photos of the held-out test part of the hand-photos split (the ones
``profiles/camera-demo-script.toml`` names) and frames with no hand in view (the real background
of one of those photos, right of its hand box, stretched to 640x480), MediaPipe's networks on
onnxruntime find the hand, the shipped finger-count SVM classifies it, and the base's own
odometry is checked against the script's labels: nothing moves while no hand is in view, the
base drives as each count says, and a hand lost while driving brings it to zero within the
dead-man time of the last command (the decision layer's vote may still give the count for half
its window of decisions after the hand has gone; never later).
"""

from __future__ import annotations

import csv
import os
import re
import time
from pathlib import Path
from typing import Any

import cv2
import pytest
import tomllib
from test_e2e_run import edge_run, edge_run_until, ros_probe

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera.toml"
DEMO = REPO / "profiles" / "camera-demo-script.toml"
DATA = Path(os.environ.get("GESTURE_EDGE_DATA", REPO.parent / "shared" / "data"))
PHOTOS = DATA / "hand-photos"
FPS = 15
NO_HAND = "none"

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# (label, seconds): the finger count shown, or no hand. The counts map (dev-camera.toml) to
# 1 forward, 2 backward, 3 left, 4 right, 0 stop.
SCRIPT = [(NO_HAND, 2.0), ("1", 3.0), (NO_HAND, 2.0), ("2", 2.5), ("3", 2.5), ("4", 2.5),
          ("0", 1.5)]


def demo_photos() -> dict[str, str]:
    """One held-out photo per finger count, from the demo script (label -> file)."""
    table = tomllib.loads(DEMO.read_text())
    return {seg["label"]: seg["file"] for seg in table["segment"]}


def write_data_root(tmp_path: Path) -> Path:
    """A data root whose hand-photos/images links the real photos (never copies them) and holds
    one frame with no hand: the background right of the first photo's hand box."""
    if not (PHOTOS / "labels.csv").is_file():
        pytest.fail(f"hand photos not found at {PHOTOS}; set GESTURE_EDGE_DATA to the shared data")
    images = tmp_path / "data" / "hand-photos" / "images"
    images.mkdir(parents=True)
    for file in demo_photos().values():
        (images / Path(file).name).symlink_to(PHOTOS / file)
    source = demo_photos()["5"]
    with (PHOTOS / "labels.csv").open() as f:
        box = next(r for r in csv.DictReader(f) if r["filename"] == Path(source).name)
    photo = cv2.imread(str(PHOTOS / source))
    background = photo[:, int(box["xmax"]) + 20:]
    assert background.shape[1] >= 200, "the background strip is too narrow to stand for a view"
    cv2.imwrite(str(images / "no_hand.png"), cv2.resize(background, (640, 480)))
    return tmp_path / "data"


def write_script(tmp_path: Path, script: list[tuple[str, float]] | None = None,
                 filename: str = "camera-script.toml") -> Path:
    """A camera replay script of ``script``'s (label, seconds) segments (default ``SCRIPT``),
    each the held-out photo of its count or the view with no hand."""
    photos = demo_photos()
    lines = ['root = "unused: edge-run --data replaces it"', f"fps = {FPS}"]
    for label, seconds in SCRIPT if script is None else script:
        name = "no_hand.png" if label == NO_HAND else Path(photos[label]).name
        lines += ["[[segment]]", f'file = "images/{name}"', f"seconds = {seconds}",
                  f'label = "{label}"']
    path = tmp_path / filename
    path.write_text("\n".join(lines) + "\n")
    return path


def segment_times(t0_ns: int) -> list[tuple[str, int, int]]:
    out, t = [], 0.0
    for label, seconds in SCRIPT:
        out.append((label, t0_ns + round(t * 1e9), t0_ns + round((t + seconds) * 1e9)))
        t += seconds
    return out


def replay_start_ns(records: list[dict]) -> int:
    """When the replay's frame 0 was due: frame k is stamped with its deadline
    t0 + floor(k * 1e9 / fps), and each decision names its frame (``index``)."""
    first = records[0]
    return first["t_ns"] - first["index"] * 10**9 // FPS


def test_camera_replay_drives_the_base_as_the_hand_says(tmp_path: Path) -> None:
    profile = tomllib.loads(PROFILE.read_text())
    watchdog_ms = profile["robots"]["watchdog_ms"]
    vote_window = profile["decision"]["vote_window"]
    data_root = write_data_root(tmp_path)
    script = write_script(tmp_path)
    odom: list[tuple[int, float, float]] = []
    with ros_probe("e2e_camera_odom_probe", lambda node: subscribe_odometry(node, odom)):
        proc, records, robots = edge_run(tmp_path, PROFILE, "--replay", str(script),
                                         "--data", str(data_root))
    assert "hand-fingers/fp32" in proc.stdout
    assert robots["violations"] == 0
    t0 = replay_start_ns(records)
    segs = segment_times(t0)
    period_ns = 1e9 / FPS
    # The vote may keep the previous count for half its window after the view changes.
    lag_ns = (vote_window // 2 + 1) * period_ns
    commands = [r for r in records if r["command"] is not None]
    assert commands, proc.stdout[-2000:]

    def moving(v: float, w: float) -> bool:
        return abs(v) > 1e-3 or abs(w) > 1e-3

    def during(label_index: int, settle_ns: float) -> list[tuple[float, float]]:
        _, start, end = segs[label_index]
        return [(v, w) for t, v, w in odom if start + settle_ns <= t < end]

    # No hand in view: no command at all, and the base stands still until the first count.
    _, start, end = segs[0]
    assert all(r["command"] is None for r in records if r["t_ns"] < end)
    assert all(r["gesture"] in (None, NO_HAND) for r in records if r["t_ns"] < end)
    assert not any(moving(v, w) for t, v, w in odom if t < end), "moved with no hand in view"

    # One finger: forward (the limiter ramps to 0.15 m/s), never backwards or turning.
    forward = during(1, lag_ns)
    assert forward and max(v for v, _ in forward) > 0.1, forward[-5:]
    assert all(v >= -1e-6 and abs(w) < 1e-3 for v, w in forward)

    # The hand leaves the view while driving: once the vote has turned (it may still give the
    # count for half its window of decisions), no command; the base at zero within the
    # dead-man time of the last one.
    _, t_lost, end = segs[2]
    after = sorted((r for r in records if t_lost <= r["t_ns"] < end), key=lambda r: r["t_ns"])
    assert len(after) > vote_window and all(r["command"] is None
                                            for r in after[vote_window // 2 + 1:])
    zero = next((t for t, v, w in odom if t >= t_lost and not moving(v, w)), None)
    assert zero is not None and zero < end, "the base did not stop after the hand left"
    last_cmd = max(r["stage_ns"]["sent"] for r in commands if r["t_ns"] < end)
    print(f"\nbase at zero {(zero - t_lost) / 1e6:.0f} ms after the hand left the view,"
          f" {(zero - last_cmd) / 1e6:.0f} ms after the last command")
    assert zero - last_cmd <= (watchdog_ms + 100) * 1e6
    assert not any(moving(v, w) for t, v, w in odom if zero <= t < end)

    # Two fingers: backward; three: turn left; four: turn right; a fist: stop.
    backward = during(3, lag_ns)
    assert backward and min(v for v, _ in backward) < -0.05
    assert all(v <= 1e-6 for v, _ in backward[len(backward) // 2:])
    left, right = during(4, lag_ns), during(5, lag_ns)
    assert left and max(w for _, w in left) > 0.3
    assert right and min(w for _, w in right) < -0.3
    stop = during(6, 1e9)  # the last half second of the fist
    assert stop and not any(moving(v, w) for v, w in stop)
    assert any(r["command"]["type"] == "Stop" for r in commands if r["t_ns"] >= segs[6][1])
    # The run ended by itself when the replay did. A frame that waited longer than max_age_ms
    # (possible on a loaded machine) is refused by design and counted (tests/test_frames.py),
    # so its count is not part of what this test asserts.
    assert "ended True" in proc.stdout


def subscribe_odometry(node: Any, odom: list[tuple[int, float, float]]) -> None:
    """Record (arrival time, forward velocity, angular velocity) of every base odometry message."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data

    node.create_subscription(
        Odometry, "/diff_drive_controller/odom",
        lambda m: odom.append((time.monotonic_ns(), m.twist.twist.linear.x,
                               m.twist.twist.angular.z)),
        qos_profile_sensor_data)


@pytest.mark.parametrize(("fault", "state"), [("disconnect_after_s", "disconnected"),
                                              ("stall_after_s", "stalled")])
def test_a_camera_fault_while_driving_stops_the_base(tmp_path: Path, fault: str,
                                                     state: str) -> None:
    """The camera unplugged (or frozen) while the hand drives the base forward: the sensor-link
    interlock stops the base, without waiting for the dead-man."""
    watchdog_ms = tomllib.loads(PROFILE.read_text())["robots"]["watchdog_ms"]
    data_root = write_data_root(tmp_path)
    script = tmp_path / "forward.toml"
    script.write_text(f'fps = {FPS}\n[[segment]]\nfile = "images/{Path(demo_photos()["1"]).name}"'
                      '\nseconds = 30.0\nlabel = "1"\n')
    text = PROFILE.read_text().replace('manifest = "../models/',
                                       f'manifest = "{REPO / "models"}/')
    profile = tmp_path / "camera-fault.toml"
    # A sub-table of [sensor] may follow the other tables; the fault comes 4 s into the replay.
    profile.write_text(text + f"\n[sensor.faults]\n{fault} = 4.0\n")
    odom: list[tuple[int, float, float]] = []
    link_down = re.compile(rf"sensor link streaming -> {state} \(t_ns (\d+)\)")

    def stopped_after_fault(stdout: str) -> bool:
        found = link_down.search(stdout)
        return bool(found) and any(t >= int(found.group(1)) + 0.5e9 for t, _, _ in list(odom))

    with ros_probe("e2e_camera_fault_probe", lambda node: subscribe_odometry(node, odom)):
        proc, records, robots = edge_run_until(tmp_path, profile, stopped_after_fault,
                                               "--replay", str(script), "--data", str(data_root))
    found = link_down.search(proc.stdout)
    assert found, proc.stdout[-2000:]
    t_down = int(found.group(1))
    before = [v for t, v, _ in odom if t_down - 300_000_000 <= t < t_down]
    assert before and max(before) > 0.1, "the base was not driving when the camera failed"
    zero = next((t for t, v, w in odom if t >= t_down and abs(v) < 1e-3 and abs(w) < 1e-3),
                None)
    assert zero is not None, "the base never stopped"
    print(f"\nbase at zero {(zero - t_down) / 1e6:.1f} ms after the camera turned {state}")
    assert zero - t_down <= (watchdog_ms + 100) * 1e6
    assert not any(abs(v) > 1e-3 for t, v, _ in odom if zero <= t < t_down + 0.5e9)
    assert robots["violations"] == 0
