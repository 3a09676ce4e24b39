"""End to end: ``edge-run`` with the simulated armband and the simulated robots, as processes.

The armband simulator replays real recordings over HCI/TCP, the Myo driver streams them into
the ring, the pipeline decides, the ROS node commands the simulated UR3 and Robotiq in their
own processes, and the robots' own records (``edge-sim-robots --stats``) are checked.

The recogniser here is a nearest-centroid model fitted on the replayed person's own
recordings (tests/fake_models.py): it makes the outcome depend on the runtime, not on how
well a trained model generalises. When an exported model exists (models/emg-raw), the same
replay also runs with it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import tomllib
from fake_models import write_centroid_folder

from drivers.ros.discovery import PROFILE_VARIABLES
from firmware_sim.robots.ur3 import HOME

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "profiles" / "demo-script.toml"
EXPORTED = REPO / "models" / "emg-raw" / "manifest.json"
SAMPLE_S = 0.005
CLOSED_RAD = 0.7929

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def demo_person() -> str:
    table = tomllib.loads(DEMO.read_text())
    return str(table["segment"][0]["file"]).split("/")[0]


def drive_base_profile(tmp_path: Path, myo_root: Path, manifest: Path, seconds: float,
                       watchdog_ms: int) -> Path:
    """A profile that drives only the base forward while the replay of radial deviation lasts."""
    script = tmp_path / "drive.toml"
    script.write_text(f'root = "{myo_root}"\n[[segment]]\nfile = "{demo_person()}/training0/'
                      f'classe_1.dat"\nseconds = {seconds}\nlabel = "radial_deviation"\n')
    profile = tmp_path / "base.toml"
    profile.write_text(
        f'[model]\nmanifest = "{manifest}"\nvariant = "int8"\n'
        f'[sensor]\nsource = "sim"\nreplay = "{script}"\n'
        '[decision]\nrepeat_s = 0.1\nrefractory_s = 0.1\nmin_hold_s = 0.2\n'
        '[map]\npreset = "shared7_base"\n'  # radial deviation drives forward
        '[robots]\ntargets = ["base"]\nbase_topic_type = "TwistStamped"\n'
        f"watchdog_ms = {watchdog_ms}\n"
    )
    return profile


@contextlib.contextmanager
def ros_probe(name: str, subscribe: Callable[[Any], None]) -> Iterator[None]:
    """A node of this test process spun in a thread; ``subscribe(node)`` runs before spinning."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(name, context=ctx)
    subscribe(node)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    done = threading.Event()

    def spin() -> None:
        while not done.is_set():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        yield
    finally:
        done.set()
        spinner.join(2.0)
        executor.shutdown()
        node.destroy_node()
        ctx.try_shutdown()


def subscribe_odometry(node: Any, samples: list[tuple[int, float]]) -> None:
    """Record (arrival time, forward velocity) of every base odometry message."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data

    node.create_subscription(
        Odometry, "/diff_drive_controller/odom",
        lambda m: samples.append((time.monotonic_ns(), m.twist.twist.linear.x)),
        qos_profile_sensor_data,
    )


def make_profile(tmp_path: Path, manifest: Path, variant: str = "int8",
                 base: str = "dev-2core.toml") -> Path:
    """The profile ``base`` (dev-2core.toml) with its model and replay at absolute paths."""
    text = (REPO / "profiles" / base).read_text()
    lines = []
    for line in text.splitlines():
        if line.startswith("manifest = "):
            line = f'manifest = "{manifest}"'
        elif line.startswith("replay = "):
            line = f'replay = "{DEMO}"'
        elif line.startswith("variant = "):
            line = f'variant = "{variant}"'
        lines.append(line)
    path = tmp_path / "profile.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def child_env() -> dict[str, str]:
    """This process's environment without the test harness's own Fast DDS profile
    (tests/conftest.py), so a child edge-run writes and reports its own, as for a user; a
    profile the user set stays."""
    env = dict(os.environ)
    harness = env.pop("GESTURE_EDGE_TEST_DDS_PROFILE", None)
    for name in PROFILE_VARIABLES:
        if harness is not None and env.get(name) == harness:
            del env[name]
    return env


def edge_run(tmp_path: Path, profile: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str],
                                                                  list[dict], dict]:
    events, stats = tmp_path / "events.jsonl", tmp_path / "robots.json"
    argv = [sys.executable, "-m", "app.run", "--profile", str(profile), "--quiet",
            "--events", str(events), "--sim-robot-stats", str(stats), *extra]
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          cwd=REPO, env=child_env()) as p:
        try:
            out, err = p.communicate(timeout=150)
        except subprocess.TimeoutExpired:
            p.terminate()  # edge-run stops its simulators on SIGTERM
            out, err = p.communicate(timeout=30)
            pytest.fail(f"edge-run did not end by itself within 150 s:\n{err[-3000:]}")
    proc = subprocess.CompletedProcess(argv, p.returncode, out, err)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    records = [json.loads(line) for line in events.read_text().splitlines()]
    return proc, records, json.loads(stats.read_text())


def edge_run_until(tmp_path: Path, profile: Path, done: Callable[[str], bool], *extra: str,
                   deadline_s: float = 120.0) -> tuple[subprocess.CompletedProcess[str],
                                                       list[dict], dict]:
    """``edge-run`` until ``done(stdout so far)`` holds, then SIGTERM (or until it ends).

    For conditions that take as long as the machine needs: the test waits for them with a
    deadline instead of counting what happened in a fixed run. Exit 0 (ended by itself) and
    130 (stopped here) are both a clean end.
    """
    import signal

    events, stats = tmp_path / "events.jsonl", tmp_path / "robots.json"
    argv = [sys.executable, "-m", "app.run", "--profile", str(profile), "--quiet",
            "--events", str(events), "--sim-robot-stats", str(stats), *extra]
    err_log = (tmp_path / "stderr.txt").open("w")
    out: list[str] = []
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err_log, text=True,
                          cwd=REPO, env=child_env()) as p:
        def pump() -> None:
            assert p.stdout is not None
            for line in p.stdout:
                out.append(line)

        pumper = threading.Thread(target=pump, daemon=True)
        pumper.start()
        deadline = time.monotonic() + deadline_s
        try:
            while p.poll() is None and not done("".join(out)):
                if time.monotonic() > deadline:
                    pytest.fail(f"edge-run did not reach the condition within {deadline_s:g} s:"
                                f"\n{''.join(out)[-2000:]}")
                time.sleep(0.05)
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            p.wait(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(10)
            pumper.join(5.0)
            err_log.close()
    err = (tmp_path / "stderr.txt").read_text()
    proc = subprocess.CompletedProcess(argv, p.returncode, "".join(out), err)
    assert proc.returncode in (0, 130), err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    records = [json.loads(line) for line in events.read_text().splitlines()]
    return proc, records, json.loads(stats.read_text())


def segments(script: Path) -> list[tuple[str, float, float]]:
    """(label, start s, end s) of each segment, from the first sample."""
    out, t = [], 0.0
    for seg in tomllib.loads(script.read_text())["segment"]:
        out.append((seg["label"], t, t + seg["seconds"]))
        t += seg["seconds"]
    return out


def collapse(items: list[object]) -> list[object]:
    out: list[object] = []
    for item in items:
        if not out or out[-1] != item:
            out.append(item)
    return out


@pytest.fixture(scope="module")
def centroid_manifest(tmp_path_factory: pytest.TempPathFactory, myo_root: Path) -> Path:
    return write_centroid_folder(tmp_path_factory.mktemp("centroid"),
                                 myo_root / demo_person() / "training0")


def check_demo_outcome(records: list[dict], robots: dict, stdout: str) -> None:
    assert "summary" in stdout and "p99" in stdout
    # edge-run's discovery profile for its node and simulators, unless the environment
    # brings a Fast DDS profile of its own (drivers.ros.discovery).
    theirs = any(child_env().get(name) for name in PROFILE_VARIABLES)
    assert ("your Fast DDS profile" if theirs else "announcements every 0.25 s") in stdout
    for r in records:
        assert {"t_ns", "index", "gesture", "confidence", "command", "latency_ms"} <= set(r)
    # Each decision names its window's first sample: a window every stride samples.
    steps = {b["index"] - a["index"] for a, b in zip(records, records[1:], strict=False)}
    assert min(steps) > 0 and all(step % 5 == 0 for step in steps), sorted(steps)
    commands = [r for r in records if r["command"] is not None]
    kinds = collapse([(c["command"]["type"], c["command"].get("position"),
                       c["command"].get("joint")) for c in commands])
    assert kinds == [("GripperCommand", 1.0, None), ("GripperCommand", 0.0, None),
                     ("JointJog", None, "shoulder_pan_joint")], kinds
    assert all(c["command"]["delta_rad"] > 0 for c in commands
               if c["command"]["type"] == "JointJog")  # wrist flexion: counter-clockwise
    # Nothing is commanded in a rest segment (beyond the window and vote delay after a
    # gesture segment ends: a 260 ms window still holds the gesture, the vote needs more).
    t0 = records[0]["t_ns"] - 51 * SAMPLE_S * 1e9  # the first decision ends at sample 51
    expected = {"GripperCommand": ("hand_close", "hand_open"), "JointJog": ("wrist_flexion",)}
    for c in commands:
        t = (c["t_ns"] - t0) / 1e9
        owners = [(label, a, b) for label, a, b in segments(DEMO) if a <= t <= b + 0.6
                  and label in expected[c["command"]["type"]]]
        assert owners, f"command {c['command']} at {t:.2f} s falls in a rest segment"
    # The robots' own records.
    assert robots["violations"] == 0
    goals = [h["goal_rad"] for h in robots["robotiq"]["history"]]
    assert collapse(goals) == [CLOSED_RAD, 0.0], goals
    assert robots["robotiq"]["position_rad"] < 0.05  # open at the end
    q = robots["ur3"]["positions"]
    assert q[0] - HOME[0] > math.radians(4)  # the base joint turned counter-clockwise
    for got, home in zip(q[1:], HOME[1:], strict=True):
        assert got == pytest.approx(home, abs=1e-3)


def test_demo_replay_closes_then_opens_the_gripper_and_turns_the_base_joint(
    tmp_path: Path, shared_data: Path, centroid_manifest: Path
) -> None:
    proc, records, robots = edge_run(tmp_path, make_profile(tmp_path, centroid_manifest),
                                     "--data", str(shared_data))
    check_demo_outcome(records, robots, proc.stdout)


@pytest.mark.skipif(not EXPORTED.is_file(), reason="no exported model in models/emg-raw yet")
def test_demo_replay_with_the_exported_model(tmp_path: Path, shared_data: Path) -> None:
    proc, records, robots = edge_run(tmp_path, make_profile(tmp_path, EXPORTED),
                                     "--data", str(shared_data))
    check_demo_outcome(records, robots, proc.stdout)


def test_rest_only_replay_moves_nothing(tmp_path: Path, myo_root: Path,
                                        centroid_manifest: Path) -> None:
    person = demo_person()
    script = tmp_path / "rest.toml"
    script.write_text(
        f'root = "{myo_root}"\n'
        + "".join(f'[[segment]]\nfile = "{person}/training0/classe_{i}.dat"\nseconds = 2.0\n'
                  f'label = "neutral"\n' for i in (0, 7, 14))
    )
    proc, records, robots = edge_run(tmp_path, make_profile(tmp_path, centroid_manifest),
                                     "--replay", str(script))
    assert len(records) > 150  # about 6 s of decisions every 25 ms
    assert [r for r in records if r["command"] is not None] == []
    assert robots["violations"] == 0
    assert robots["robotiq"]["history"] == []
    assert robots["ur3"]["positions"] == pytest.approx(list(HOME), abs=1e-6)


def test_armband_disconnect_stops_the_driving_base_within_the_watchdog_time(
    tmp_path: Path, myo_root: Path, centroid_manifest: Path
) -> None:
    import re

    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String

    from drivers.ros import qos

    watchdog_ms = 300
    # A replay long enough for every condition below on a loaded machine; the run is stopped
    # once they all hold.
    profile = drive_base_profile(tmp_path, myo_root, centroid_manifest, 30.0, watchdog_ms)
    samples: list[tuple[int, float]] = []
    diagnostics: list[tuple[int, dict[str, dict[str, str]]]] = []
    ros_events: list[dict] = []

    def subscribe(node: Any) -> None:
        subscribe_odometry(node, samples)
        node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diagnostics.append((time.monotonic_ns(), {
                s.name: {kv.key: kv.value for kv in s.values} for s in m.status})),
            qos.EVENTS,
        )
        node.create_subscription(String, "/gesture_edge/events",
                                 lambda m: ros_events.append(json.loads(m.data)), qos.EVENTS)

    link_down = re.compile(r"sensor link streaming -> disconnected \(t_ns (\d+)\)")

    def seen_everything(stdout: str) -> bool:
        """The link dropped, the base stopped after it, and diagnostics came for 1.5 s+."""
        found = link_down.search(stdout)
        if not found or len(diagnostics) < 3:
            return False
        t_down = int(found.group(1))
        stopped = any(t >= t_down and abs(v) < 1e-3 for t, v in list(samples))
        return stopped and (diagnostics[-1][0] - diagnostics[0][0]) / 1e9 >= 1.5

    with ros_probe("e2e_odom_probe", subscribe):
        proc, records, robots = edge_run_until(tmp_path, profile, seen_everything,
                                               "--sim-myo-arg=--disconnect-after=2.5")
    found = link_down.search(proc.stdout)
    assert found, proc.stdout[-2000:]
    t_down = int(found.group(1))
    before = [v for t, v in samples if t_down - 200_000_000 <= t < t_down]
    assert before and max(before) > 0.05, "the base was not driving when the link dropped"
    zero = next((t for t, v in samples if t >= t_down and abs(v) < 1e-3), None)
    assert zero is not None, "the base never stopped"
    delay_ms = (zero - t_down) / 1e6
    print(f"base at zero {delay_ms:.1f} ms after the armband link dropped")
    assert delay_ms <= watchdog_ms + 100
    assert robots["violations"] == 0
    # While it ran, edge-run published gesture events and diagnostics on their topics:
    # an event per decision (as in --events), diagnostics about once a second, not once.
    assert len(ros_events) >= len(records) // 2, (len(ros_events), len(records))
    assert any(e["command"] and e["command"]["type"] == "BaseVelocity" for e in ros_events)
    assert {"t_ns", "gesture", "confidence", "command", "latency_ms"} <= set(ros_events[0])
    assert len(diagnostics) >= 3, diagnostics
    span_s = (diagnostics[-1][0] - diagnostics[0][0]) / 1e9
    assert span_s >= 1.5, f"diagnostics only over {span_s:.2f} s"
    last = diagnostics[-1][1]
    assert set(last) == {"gesture_edge: sensor", "gesture_edge: pipeline",
                         "gesture_edge: model", "gesture_edge: robots"}
    sensor = last["gesture_edge: sensor"]
    assert {"state", "lost_notifications", "reconnects"} <= set(sensor), sensor
    assert "model" in last["gesture_edge: model"]


def test_sigterm_stops_the_driving_base_before_edge_run_exits(
    tmp_path: Path, myo_root: Path, centroid_manifest: Path
) -> None:
    import signal

    # The longest watchdog a profile allows, so that only the signal can stop the base within
    # the time asserted below (the watchdog and the base's own brake both take 0.5 s).
    profile = drive_base_profile(tmp_path, myo_root, centroid_manifest, 20.0, watchdog_ms=500)
    samples: list[tuple[int, float]] = []
    with ros_probe("e2e_sigterm_probe", lambda node: subscribe_odometry(node, samples)):
        stats = tmp_path / "robots.json"
        argv = [sys.executable, "-m", "app.run", "--profile", str(profile), "--quiet",
                "--sim-robot-stats", str(stats)]
        err_log = (tmp_path / "stderr.txt").open("w")
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err_log, text=True, cwd=REPO,
                                env=child_env())
        try:
            assert proc.stdout is not None
            out: list[str] = []

            def pump() -> None:
                assert proc.stdout is not None
                for line in proc.stdout:
                    out.append(line)

            pumper = threading.Thread(target=pump, daemon=True)
            pumper.start()
            deadline = time.monotonic() + 90
            while True:  # wait until edge-run commands the base and the base drives
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.fail("the base never drove:\n" + "".join(out)[-2000:]
                                + (tmp_path / "stderr.txt").read_text()[-2000:])
                if any(v > 0.05 for _, v in samples[-20:]):
                    break
                time.sleep(0.05)
            time.sleep(0.3)  # driving steadily
            t_sig = time.monotonic_ns()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=30)
            t_exit = time.monotonic_ns()
            pumper.join(5.0)  # the rest of stdout (the summary)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            if proc.stdout is not None:
                proc.stdout.close()
            err_log.close()
    stderr = (tmp_path / "stderr.txt").read_text()
    assert code == 130, stderr[-3000:]
    assert "stopped by SIGTERM" in stderr and "Traceback" not in stderr, stderr[-3000:]
    assert "summary" in "".join(out)
    zero = next((t for t, v in samples if t >= t_sig and abs(v) < 1e-3), None)
    assert zero is not None, "the base never stopped after SIGTERM"
    assert zero < t_exit
    delay_s = (zero - t_sig) / 1e9
    print(f"\nbase at zero {delay_s * 1e3:.1f} ms after SIGTERM to edge-run")
    assert delay_s < 0.4
    robots = json.loads(stats.read_text())
    assert robots["base"]["velocity"] == [0.0, 0.0]
    assert robots["violations"] == 0
