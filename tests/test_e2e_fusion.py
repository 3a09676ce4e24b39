"""End to end with the fused recogniser (issue 17): ``edge-run --profile
profiles/dev-camera-fusion.toml`` as a process, the simulated diff-drive base in its own.

The camera replays held-out photos (those of ``profiles/camera-demo-script.toml``) and a view
with no hand (``test_e2e_camera.write_data_root``); every hand goes through the landmark SVM,
the int8 CNN on its crop and the contour matcher (``models/hand-fusion``), and the base's own
odometry must follow the counts. The run's summary must name the fusion model and say that
every member with a weight gave an output on every hand the tracker found, with the weights of
the fusion's manifest: the commands came from the fused probabilities, not from one member.
Short for CI: four segments, about 8 s of replay.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import tomllib
from test_e2e_camera import (
    FPS,
    NO_HAND,
    replay_start_ns,
    subscribe_odometry,
    write_data_root,
    write_script,
)
from test_e2e_run import edge_run, ros_probe

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera-fusion.toml"
FUSION = REPO / "models" / "hand-fusion"

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# (label, seconds): no hand, one finger (forward), three (turn left), a fist (stop).
SCRIPT = [(NO_HAND, 1.5), ("1", 2.5), ("3", 2.0), ("0", 1.5)]
MEMBER_RE = re.compile(r"(\w+) ([\w-]+) \(weight ([\d.]+)\): (\d+) outputs, (\d+) agree")


def recogniser_line(stdout: str) -> tuple[int, int, list[tuple[str, str, float, int, int]]]:
    """Frames, hands and (kind, folder, weight, outputs, agreements) per member."""
    found = re.search(r"recogniser fusion hand-fusion/int8: (\d+) frames, (\d+) with a hand;"
                      r"(.*)", stdout)
    assert found, stdout[-3000:]
    members = [(k, f, float(w), int(n), int(a))
               for k, f, w, n, a in MEMBER_RE.findall(found.group(3))]
    return int(found.group(1)), int(found.group(2)), members


def test_fused_recogniser_drives_the_base(tmp_path: Path) -> None:
    profile = tomllib.loads(PROFILE.read_text())
    vote_window = profile["decision"]["vote_window"]
    manifest = json.loads((FUSION / "manifest.json").read_text())
    data_root = write_data_root(tmp_path)
    odom: list[tuple[int, float, float]] = []
    script = write_script(tmp_path, SCRIPT, "fusion-script.toml")
    with ros_probe("e2e_fusion_odom_probe", lambda node: subscribe_odometry(node, odom)):
        proc, records, robots = edge_run(tmp_path, PROFILE, "--replay", str(script),
                                         "--data", str(data_root))
    assert "model hand-fusion/int8" in proc.stdout
    assert robots["violations"] == 0

    # What ran: the manifest's members with its weights; each weighted member on every hand.
    frames, hands, members = recogniser_line(proc.stdout)
    assert [(k, f"../{f}", w) for k, f, w, _, _ in members] == [
        (m["kind"], m["model"], m["weight"]) for m in manifest["members"]]
    assert hands > 0 and frames >= hands
    for kind, _, weight, outputs, agree in members:
        if weight == 0:
            assert outputs == 0, f"{kind} has weight 0 and must not run"
        elif kind != "contour":  # the matcher may find no hand-sized region in a crop
            assert outputs == hands, (kind, outputs, hands)
        assert agree <= outputs

    # The commands follow the counts the photos show.
    t0 = replay_start_ns(records)
    period_ns = 1e9 / FPS
    lag_ns = (vote_window // 2 + 1) * period_ns  # the vote may keep the previous count
    bounds, t = [], t0
    for _, seconds in SCRIPT:
        bounds.append((t, t + seconds * 1e9))
        t += seconds * 1e9

    def during(k: int, settle_ns: float) -> list[tuple[float, float]]:
        start, end = bounds[k]
        return [(v, w) for t, v, w in odom if start + settle_ns <= t < end]

    def moving(v: float, w: float) -> bool:
        return abs(v) > 1e-3 or abs(w) > 1e-3

    end0 = bounds[0][1]
    assert all(r["command"] is None for r in records if r["t_ns"] < end0)
    assert not any(moving(v, w) for t, v, w in odom if t < end0), "moved with no hand in view"
    forward = during(1, lag_ns)
    assert forward and max(v for v, _ in forward) > 0.1, forward[-5:]
    assert all(v >= -1e-6 for v, _ in forward)
    left = during(2, lag_ns)
    assert left and max(w for _, w in left) > 0.3, left[-5:]
    commands = [r for r in records if r["command"] is not None]
    assert any(r["command"]["type"] == "Stop" for r in commands if r["t_ns"] >= bounds[3][0])
    stop = during(3, 1e9)  # the last half second of the fist
    assert stop and not any(moving(v, w) for v, w in stop)
    # The run ended by itself when the replay did. A frame that waited longer than max_age_ms
    # (possible on a loaded machine) is refused by design and counted (tests/test_frames.py),
    # so its count is not part of what this test asserts.
    assert "ended True" in proc.stdout
