"""edge-profile's measurement: known delays and known CPU come out as themselves, and the report
has the schema issue 12 names. No speed is asserted; upper bounds only catch a wrong span."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.affinity import CpuQuota, StressLoad, parse_cores
from app.benchreport import goals, run_entry, write_report
from app.benchrun import SystemRun, _children, _measure, parse_summary
from app.benchstats import (
    Percentiles,
    lost_windows,
    match_receipts,
    missed_deadlines,
    stage_series,
)
from edge.acquisition import RingWindows
from edge.cputime import CLOCK_TICK_S, ThreadTime, compare, read_thread_times
from edge.decision import DecisionConfig, DecisionLayer
from edge.mapping import DEFAULT_MAPS, SHARED7_LABELS, DriveLimits, GestureMapper
from edge.pipeline import Pipeline, RecordingSink
from edge.ringbuffer import SampleRing

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

W, STRIDE, RATE_HZ = 10, 5, 200.0
PERIOD_NS = round(STRIDE / RATE_HZ * 1e9)
SLEEP_S = 0.003
WAIT_S = 30.0  # how long a condition may take on a loaded machine; never a speed bound


class SleepingRecogniser:
    """Sleeps 3 ms per window (a known inference delay), then answers 'neutral'; keeps how long
    each call took by its own clock (longer than 3 ms when the machine is busy)."""

    def __init__(self) -> None:
        self.own_ns: list[int] = []

    def predict(self, window: np.ndarray) -> np.ndarray:
        t = time.monotonic_ns()
        time.sleep(SLEEP_S)
        self.own_ns.append(time.monotonic_ns() - t)
        p = np.full(len(SHARED7_LABELS), 0.01)
        p[0] = 0.94
        return p


def _synthetic_run(decisions_wanted: int, recogniser: SleepingRecogniser | None = None
                   ) -> list[dict[str, int]]:
    """A real Pipeline fed at 200 Hz in strides; the stage stamps of its decisions."""
    ring = SampleRing(4096, 2)
    cfg = DecisionConfig(labels=SHARED7_LABELS, rest=("neutral",), vote_window=3)
    sink = RecordingSink()
    pipe = Pipeline(RingWindows(ring, window=W, stride=STRIDE, reset_after_ns=10**9),
                    recogniser or SleepingRecogniser(), DecisionLayer(cfg),  # type: ignore[arg-type]
                    GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()), sink)
    stop = threading.Event()

    def feed() -> None:
        while not stop.is_set():
            now = time.monotonic_ns()
            stamps = now - np.arange(STRIDE - 1, -1, -1, dtype=np.int64) * 5_000_000
            ring.write(np.zeros((STRIDE, 2), dtype=np.int8), stamps)
            time.sleep(PERIOD_NS / 1e9)

    feeder = threading.Thread(target=feed, daemon=True)
    pipe.start()
    feeder.start()
    deadline = time.monotonic() + WAIT_S
    while len(sink.decisions) < decisions_wanted and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    feeder.join(2.0)
    pipe.stop(drain=True)
    assert len(sink.decisions) >= decisions_wanted, "the synthetic pipeline did not decide"
    return [dict(d.stage_ns) for d in sink.decisions]


def test_a_stage_that_sleeps_3_ms_shows_about_3_ms_in_that_stage_only() -> None:
    recogniser = SleepingRecogniser()
    stamps = _synthetic_run(60, recogniser)
    lat = {k: Percentiles.from_ns(v) for k, v in stage_series(stamps).items()}
    inference = lat["inference"]
    assert inference.count >= 60
    # time.sleep never returns early, so the stage is at least 3 ms; and it is the sleep, as
    # the recogniser's own clock saw it (however long a busy machine made it), not more: the
    # stamps around the call add only the queue hand-over, far below one sleep.
    own = Percentiles.from_ns(recogniser.own_ns)
    assert inference.p50 >= 3000
    assert inference.p50 - own.p50 < SLEEP_S * 1e6 / 3
    assert lat["decision"].p50 < own.p50 and lat["publish"].p50 < own.p50
    assert lat["window_to_publish"].p50 >= 3000
    # window_to_publish is the sum of its stages, sample by sample.
    s = stage_series(stamps)
    assert s["window_to_publish"] == [a + b + c for a, b, c in
                                      zip(s["inference"], s["decision"], s["publish"],
                                          strict=True)]


def test_percentiles_of_a_known_series() -> None:
    p = Percentiles.from_ns([1000 * i for i in range(1, 10_001)])  # 1 .. 10 000 us
    assert p.count == 10_000
    assert p.p50 == pytest.approx(5000, rel=0.002) and p.p999 == pytest.approx(9990, rel=0.002)
    assert p.max == pytest.approx(10_000, rel=0.002)
    assert Percentiles.from_ns([]).count == 0


def test_missed_deadlines_count_late_and_lost_windows() -> None:
    ok = {"sample": 0, "acquired": 1, "recognised": 2, "decided": 3, "sent": PERIOD_NS}
    late = {"sample": 100, "acquired": 101, "recognised": 102, "decided": 103,
            "sent": 100 + PERIOD_NS + 1}
    got = missed_deadlines([ok, late, ok], PERIOD_NS, [7, 8])
    assert (got["count"], got["late"], got["windows"]) == (3, 1, 5)
    assert got["missed_pct"] == pytest.approx(60.0)
    assert got["times_ns"] == [7, 8, 100]
    # Windows every period, then one gap of three periods: two windows never decided.
    stamps = [{"sample": k * PERIOD_NS} for k in (0, 1, 2, 5, 6)]
    assert lost_windows(stamps, PERIOD_NS) == [3 * PERIOD_NS, 4 * PERIOD_NS]


def test_receipts_match_the_newest_command_decided_before_them() -> None:
    commands = [{"acquired": 10, "decided": 100}, {"acquired": 1000, "decided": 1100}]
    # 50: before any command (a start-up message); 105 and 1150 match; 1200 finds 1100 used.
    got, unmatched = match_receipts(commands, [1150, 50, 105, 1200])
    assert got == [95, 150] and unmatched == 2


class Burner:
    """A process that burns a known CPU time after ``go`` and reports it, and a child doing
    the same: the runtime and a simulator, as the profile's process tree has them."""

    CODE = (
        "import os, subprocess, sys, time\n"
        "role, go, done, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])\n"
        "kid = None\n"
        "if role == 'parent':\n"
        "    kid = subprocess.Popen([sys.executable, '-c', sys.argv[5], 'child', go,\n"
        "                            done + '.child', str(seconds / 2), sys.argv[5]])\n"
        "open(done + '.ready', 'w').close()\n"
        "while not os.path.exists(go): time.sleep(0.01)\n"
        "t = time.process_time()\n"
        "while time.process_time() - t < seconds: sum(range(1000))\n"
        "open(done + '.tmp', 'w').write(str(time.process_time() - t))\n"
        "os.replace(done + '.tmp', done)\n"
        "time.sleep(120)\n"
    )

    def __init__(self, tmp: Path, seconds: float) -> None:
        self.go, self.done = tmp / "go", tmp / "done"
        self.proc = subprocess.Popen([sys.executable, "-c", self.CODE, "parent", str(self.go),
                                      str(self.done), str(seconds), self.CODE])

    def until(self) -> bool:
        self.go.touch()  # the first call opens the window's work; the readings came before
        return self.done.exists() and Path(f"{self.done}.child").exists()

    def close(self) -> None:
        for pid in _children(self.proc.pid):
            subprocess.run(["kill", str(pid)], check=False)
        self.proc.kill()
        self.proc.wait()


def test_a_known_busy_loop_shows_its_cpu_share_in_its_own_process(tmp_path: Path) -> None:
    burner = Burner(tmp_path, 0.4)
    try:
        # Both interpreters started (their start-up CPU is before the window), waiting for go.
        ready = [Path(f"{burner.done}.ready"), Path(f"{burner.done}.child.ready")]
        deadline = time.monotonic() + WAIT_S
        while not all(p.exists() for p in ready) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(p.exists() for p in ready), "the burner processes did not start"
        m = _measure(burner.proc.pid, tmp_path / "no-names.json", 0.0, burner.until)
        burnt = float(burner.done.read_text())
        burnt_child = float(Path(f"{burner.done}.child").read_text())
    finally:
        burner.close()
    report = m["runtime_cpu"]
    runtime_cpu_s = sum(t.cpu_s for t in report.threads)
    tick = 2 * CLOCK_TICK_S  # /proc counts in clock ticks: one at each end of the window
    assert runtime_cpu_s == pytest.approx(burnt, abs=tick + 0.05)
    assert report.total_percent == pytest.approx(100 * runtime_cpu_s / report.wall_s)
    (child_pct,) = m["simulators_cpu"].values()
    assert child_pct / 100 * report.wall_s == pytest.approx(burnt_child, abs=tick + 0.05)
    assert m["rss_mb"] > 0


def _fake_run() -> SystemRun:
    stamps = _synthetic_run(30)
    t0 = stamps[0]["sample"]
    cpu = compare({1: ThreadTime(1, "edge-recognition", 0.0)},
                  {1: ThreadTime(1, "edge-recognition", 0.05)}, 1.0)
    commands = stamps[5:7]
    return SystemRun(
        started_ns=t0 - 10**9, window_ns=(t0, stamps[-1]["sent"] + 1), stage_ns=stamps,
        command_ns=commands, receipts_ns=[c["decided"] + 500_000 for c in commands],
        first_decision_ns=stamps[0]["sent"], first_command_ns=commands[0]["sent"],
        first_receipt_ns=commands[0]["decided"] + 500_000, runtime_cpu=cpu,
        simulators_cpu={"firmware_sim.myo": 6.0}, timeline=[{"t_s": 1.0, "runtime_pct": 5.0,
                                                              "simulators_pct": 6.0}],
        rss_mb=100.0, peak_rss_mb=110.0, simulators_rss_mb=200.0,
        counters=parse_summary("  windows 30  decisions 30  commands 2  refused 0\n  dropped"
                               " recognition 0, decision 1, transmission 0; skipped windows"
                               " 3; windows with lost samples 0"),
        load_before=[1.0, 1.0, 1.0], load_after=[1.0, 1.0, 1.0], machine_busy_pct=50.0,
        exit_status=0)


@pytest.mark.parametrize("pipeline", ["emg-window", "camera-frame"])
def test_the_report_has_the_issue_schema(tmp_path: Path, pipeline: str) -> None:
    """One code path for every acquisition: the same keys, the acquisition's own words."""
    run = _fake_run()
    entry = run_entry("fp32/1t", "fp32", 1, run, PERIOD_NS,
                      {"kind": "crnn", "fit": True, "accuracy_pct": 75.0,
                       "accuracy_worst_pct": 58.0})
    report = {
        "schema": 1, "profile": "test", "command": "edge-profile --profile p.toml",
        "generated_utc": "now",
        "machine": {"cpu": "x", "cpus": 2, "python": "3.11", "onnxruntime": "1", "numpy": "2"},
        "settings": {"cores": [0, 1], "duration_s": 1.0, "warmup_s": 0.0, "stress": 2,
                     "pipeline": pipeline, "rate_hz": RATE_HZ, "stride": STRIDE,
                     "period_us": PERIOD_NS / 1000, "replay": "demo.toml",
                     "quota": {"requested_cpus": None, "applied": False, "reason": "none"}},
        "load_before": [1.0, 1.0, 1.0], "load_after": [1.0, 1.0, 1.0], "runs": [entry],
        "models": {"fp32": {"kind": "crnn", "fit": True, "accuracy_pct": 75.0,
                            "accuracy_worst_pct": 58.0, "load_time_us": 20_000,
                            "heaviest_ops": [{"op": "Conv", "total_us": 9.0, "share_pct": 90.0,
                                              "calls": 3}]}},
        "recommended": "fp32/1t", "recommendation_reasons": ["only one"], "notes": [],
    }
    if pipeline == "camera-frame":
        frame = {"p50": 8000.0, "p90": 9000.0, "p95": 9500.0, "p99": 12_000.0, "p999": 13_000.0,
                 "max": 13_000.0, "count": 900}
        report["models"]["fp32"]["cpu_per_frame_us"] = {
            "tracking": frame,
            "detection": {**frame, "p99": 25_000.0, "p999": 26_000.0, "max": 26_000.0,
                          "count": 40}}
    report["goals"] = goals([entry], "fp32/1t", 2, pipeline, report["models"])
    written = write_report(tmp_path, report, {"fp32/1t": run.stage_ns})
    data = json.loads((tmp_path / "report.json").read_text())
    (only,) = data["runs"]
    assert data["recommended"] == only["id"]
    for key in ("model", "threads", "latency_us", "missed_deadlines", "cpu_pct_of_one_core",
                "rss_mb"):
        assert key in only
    spans = {"window_ready", "inference", "decision", "publish", "window_to_publish",
             "window_to_receive"}
    assert spans <= set(only["latency_us"])
    for value in only["latency_us"].values():
        assert set(value) == {"p50", "p90", "p95", "p99", "p999", "max", "count"}
    assert only["latency_us"]["window_to_receive"]["count"] == 2
    assert only["queue_drops_whole_run"] == {"recognition": 0, "decision": 1, "transmission": 0}
    assert only["skipped_windows_whole_run"] == 3
    assert only["start_to_first_decision_us"] > 10**6
    text = (tmp_path / "report.md").read_text()
    assert "| fp32/1t | window_to_publish |" in text and "**Run `fp32/1t`**" in text
    unit = "frame" if pipeline == "camera-frame" else "window"
    assert f"a {unit} every {PERIOD_NS / 1e6:g} ms" in text
    assert f"missed deadlines with --stress 2 | {only['missed_deadlines_pct']:.2f} % of {unit}s" \
        in text
    figures = {g["figure"]: g for g in data["goals"]}
    if pipeline == "camera-frame":
        # The camera issues' goal is the whole frame: from the frame's stamp to published.
        (whole,) = [g for name, g in figures.items() if name.startswith("frame arrival")]
        assert whole["value"] == only["latency_us"]["sample_to_publish"]["p99"]
        assert whole["goal"] == 33_000
        # The hand issue's per-frame CPU goals, from the recommended variant's in-process runs.
        (tracking,) = [g for name, g in figures.items() if name.startswith("tracking frame")]
        (detection,) = [g for name, g in figures.items() if name.startswith("detection frame")]
        assert (tracking["value"], tracking["goal"], tracking["met"]) == (12_000, 10_000, False)
        assert (detection["value"], detection["goal"], detection["met"]) == (25_000, 30_000, True)
        assert "| fp32 | detection | 8.00 | 9.00 | 25.00 | 26.00 | 40 |" in text
    else:
        assert figures["window ready -> published p99"]["value"] == \
            only["latency_us"]["window_to_publish"]["p99"]
    pngs = [p for p in written if p.suffix == ".png"]
    pytest.importorskip("matplotlib")
    assert {p.name for p in pngs} == {"latency_cdf.png", "end_to_end_hist.png", "timeline.png"}
    assert all(p.stat().st_size > 0 for p in pngs)


def test_stress_processes_spin_on_the_given_cores_until_stopped() -> None:
    cores = sorted(os.sched_getaffinity(0))[:1]
    load = StressLoad(2, cores)
    load.start()
    try:
        deadline = time.monotonic() + WAIT_S
        pids = load.pids
        # Each pins itself first thing; wait for that, then for CPU time to accrue.
        while time.monotonic() < deadline and not all(
                os.sched_getaffinity(p) == set(cores) and read_thread_times(p)[p].cpu_s > 0.05
                for p in pids):
            time.sleep(0.05)
        assert all(os.sched_getaffinity(p) == set(cores) for p in pids)
        load.check()
    finally:
        load.stop()
    assert load.pids == []
    assert all(not Path(f"/proc/{p}").exists() or "Z" in Path(f"/proc/{p}/stat").read_text()
               for p in pids)


def test_cores_and_quota_say_what_is_wrong() -> None:
    assert parse_cores("1,0,1") == [0, 1]
    with pytest.raises(Exception, match="comma-separated"):
        parse_cores("a,b")
    quota = CpuQuota.open(1.5, root=Path("/nonexistent-cgroup"))
    assert quota.path is None and quota.reason
