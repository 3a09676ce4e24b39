"""``app.startup``: the start-up trace edge-run writes with ``--startup-trace``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from app.startup import CLOCK_TICK_NS, StartupTrace, process_start_ns


def test_phases_are_the_time_between_marks_from_the_start() -> None:
    now = iter([1_500_000_000, 2_000_000_000, 4_250_000_000]).__next__
    trace = StartupTrace(start_ns=1_000_000_000, clock=now)
    trace.mark("imports")
    trace.mark("model")
    trace.mark("first_decision")
    assert trace.phases_s() == {"imports": 0.5, "model": 0.5, "first_decision": 2.25}
    assert trace.since_start_s("first_decision") == 3.25
    assert trace.describe("first_decision") == (
        "first_decision 3.25 s after the process started (imports 0.50, model 0.50,"
        " first_decision 2.25 s)")
    assert trace.describe("sensor_streaming") == "never reached sensor_streaming"


def test_a_phase_marked_twice_keeps_its_first_time() -> None:
    now = iter([10, 20]).__next__
    trace = StartupTrace(start_ns=0, clock=now)
    assert trace.mark("model") == 10
    assert trace.mark("model") == 10
    assert trace.marks_ns == {"model": 10}


def test_the_trace_file_holds_the_stamps(tmp_path: Path) -> None:
    now = iter([5, 9]).__next__
    trace = StartupTrace(start_ns=1, clock=now)
    trace.mark("imports")
    trace.mark("first_decision")
    out = tmp_path / "startup.json"
    trace.write(out)
    assert json.loads(out.read_text()) == {
        "start_ns": 1, "marks_ns": {"imports": 5, "first_decision": 9},
        "phases_s": {"imports": 0.0, "first_decision": 0.0}}


def test_an_unwritable_trace_file_is_reported_not_raised(tmp_path: Path, capsys) -> None:
    StartupTrace(start_ns=0).write(tmp_path / "no-such-folder" / "startup.json")
    assert "--startup-trace" in capsys.readouterr().err


def test_this_process_started_before_now_on_the_monotonic_clock(tmp_path: Path) -> None:
    started = process_start_ns()
    assert started is not None
    assert started <= time.monotonic_ns() + CLOCK_TICK_NS
    # a stat line of a process that started 250 ticks after boot
    fake = tmp_path / "stat"
    fields = ["S"] + ["0"] * 18 + ["250"] + ["0"] * 10
    fake.write_text(f"{os.getpid()} (a (strange) name) " + " ".join(fields) + "\n")
    suspended = time.clock_gettime_ns(time.CLOCK_BOOTTIME) - time.monotonic_ns()
    got = process_start_ns(fake)
    assert got is not None
    assert abs(got - (250 * CLOCK_TICK_NS - suspended)) < 1_000_000  # read a moment apart
    assert process_start_ns(tmp_path / "missing") is None


def test_an_emg_run_loads_no_camera_stack_and_the_camera_kind_still_resolves() -> None:
    """Start-up cost: edge-run with the EMG profile imports neither OpenCV nor the hand or
    view stacks (a fresh interpreter, as edge-run starts); naming the camera sensor does."""
    code = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "import app.run\n"
        "from app.profile import load_profile\n"
        "app.run.load_model(load_profile(Path('profiles/dev-2core.toml')))\n"
        "emg = sorted(m for m in ('cv2', 'mediapipe', 'rerun', 'mcap') if m in sys.modules)\n"
        "import drivers.camera\n"
        "kind_ok = drivers.camera.CameraSensor.kind == drivers.camera.KIND\n"
        "print(json.dumps({'emg': emg, 'kind_ok': kind_ok, 'cv2': 'cv2' in sys.modules}))\n"
    )
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(repo)})
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == {"emg": [], "kind_ok": True, "cv2": True}
