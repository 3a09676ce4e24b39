"""End to end in the armband's 50 Hz smoothed mode: ``edge-run --profile
profiles/dev-2core-smoothed.toml`` with the simulated armband streaming its smoothed-mode
envelope over HCI/TCP, the shipped smoothed-mode model (models/emg-smoothed) deciding, and
the simulated robots in their own processes.

rpi4-smoothed.toml needs a real armband over BlueZ; dev-2core-smoothed.toml is the same mode
and model on the simulated armband (tests/test_smoothed_mode.py checks that both pair the
smoothed mode with this model).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import tomllib
from test_e2e_run import CLOSED_RAD, collapse, edge_run, make_profile

from firmware_sim.robots.ur3 import HOME

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "emg-smoothed" / "manifest.json"
DEMO = REPO / "profiles" / "demo-script.toml"
#: The smoothed stream's rate and the model's window (manifest: 50 samples, stride 1).
RATE_HZ, WINDOW = 50, 50

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_smoothed_profile_runs_the_demo_to_decisions(tmp_path: Path, shared_data: Path) -> None:
    profile = make_profile(tmp_path, SHIPPED, "int8", base="dev-2core-smoothed.toml")
    proc, records, robots = edge_run(tmp_path, profile, "--data", str(shared_data))
    assert "summary" in proc.stdout
    # The replay plays to its end (edge-run then stops by itself): one decision per 50 Hz
    # sample once the first 1 s window is full, a few lost at most to the link's start.
    seconds = sum(seg["seconds"] for seg in tomllib.loads(DEMO.read_text())["segment"])
    expected = int(seconds * RATE_HZ) - WINDOW + 1
    assert 0.9 * expected <= len(records) <= expected, (len(records), expected)
    classes = json.loads(SHIPPED.read_text())["classes"]
    assert {r["gesture"] for r in records} <= {*classes, None}
    # The demo's person is one the model never trained on; the smoothed-mode model commands
    # what the raw one does on this replay: close, open, then turn the base joint.
    commands = [r["command"] for r in records if r["command"] is not None]
    kinds = collapse([(c["type"], c.get("position"), c.get("joint")) for c in commands])
    assert kinds == [("GripperCommand", 1.0, None), ("GripperCommand", 0.0, None),
                     ("JointJog", None, "shoulder_pan_joint")], kinds
    # The robots' own records.
    assert robots["violations"] == 0
    assert collapse([h["goal_rad"] for h in robots["robotiq"]["history"]]) == [CLOSED_RAD, 0.0]
    q = robots["ur3"]["positions"]
    assert q[0] - HOME[0] > math.radians(4)  # wrist flexion: the base joint turned
    assert q[1:] == pytest.approx(list(HOME[1:]), abs=1e-3)
