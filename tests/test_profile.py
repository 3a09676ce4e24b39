"""``edge-profile``: the variant choice rule, and a short real run writing a report."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from app.bench import LATENCY_BUDGET, Latency, VariantResult, _time, choose, main
from app.benchreport import GOAL_CAMERA_FRAME_P99_US
from app.benchwork import workload
from app.profile import load_profile

REPO = Path(__file__).resolve().parents[1]


def result(variant: str, p90: float, threads: int = 1, fit: bool = True,
           accuracy: float | None = None, worst: float | None = None,
           p99: float | None = None) -> VariantResult:
    lat = Latency(p50=p90 * 0.9, p90=p90, p99=p99 or p90 * 1.2, max=p90 * 2, mean=p90 * 0.9,
                  count=1024)
    return VariantResult(variant, threads, "crnn", fit, accuracy, lat, lat, worst)


def test_the_faster_of_equally_accurate_variants_wins() -> None:
    best, reasons = choose([result("fp32", 400, accuracy=87.0), result("int8", 600,
                                                                       accuracy=86.5)])
    assert best.variant == "fp32"
    assert any("600" in r for r in reasons)


def test_accuracy_comes_before_speed() -> None:
    best, _ = choose([result("fp32", 400, accuracy=87.0), result("baseline", 80,
                                                                 accuracy=70.0)])
    assert best.variant == "fp32"


def test_the_worst_person_breaks_a_tie_of_means() -> None:
    best, reasons = choose([result("baseline", 150, accuracy=69.8, worst=43.9),
                            result("fp32", 210, accuracy=69.5, worst=49.3)])
    assert best.variant == "fp32"
    assert any("worst person" in r for r in reasons)


def test_too_slow_for_the_period_is_not_a_candidate() -> None:
    best, reasons = choose([result("fp32", 4000, accuracy=90.0, p99=9000),
                            result("baseline", 100, accuracy=80.0)], period_us=25_000)
    assert best.variant == "baseline"
    assert any("p99 above 5.0 ms" in r for r in reasons)


def test_when_no_candidate_is_within_the_budget_the_report_says_so() -> None:
    best, reasons = choose([result("fp32", 30_000, accuracy=98.0, p99=60_000),
                            result("int8", 12_000, accuracy=98.0, p99=50_000)],
                           period_us=66_667, budget_us=33_000)
    assert best.variant == "int8"
    assert any("none meets that budget" in r for r in reasons)


def test_unfit_int8_is_never_chosen() -> None:
    best, reasons = choose([result("fp32", 400), result("int8", 100, fit=False)])
    assert best.variant == "fp32"
    assert any("unfit" in r for r in reasons)


def test_speed_ties_go_to_the_profile_variant_then_fewer_threads() -> None:
    rs = [result("fp32", 400, accuracy=87.0), result("int8", 405, accuracy=87.0),
          result("int8", 401, threads=2, accuracy=87.0)]
    best, _ = choose(rs, preferred="int8")
    assert (best.variant, best.threads) == ("int8", 1)


def test_latency_percentiles_from_the_histogram() -> None:
    lat = Latency.from_ns([1000 * i for i in range(1, 1001)])  # 1 .. 1000 us
    assert lat.count == 1000
    assert lat.p50 == pytest.approx(500, abs=1) and lat.p99 == pytest.approx(990, abs=1)


@pytest.mark.ros
@pytest.mark.slow
def test_a_short_system_profile_writes_json_markdown_and_plots(tmp_path: Path,
                                                               shared_data: Path) -> None:
    """One setting of the real system (edge-run, simulated armband and robots), briefly."""
    out = tmp_path / "report"
    before = os.sched_getaffinity(0)
    try:
        assert main(["--profile", str(REPO / "profiles" / "dev-2core.toml"), "--data",
                     str(shared_data), "--settings", "baseline:1", "--duration", "3",
                     "--warmup", "0.5", "--queries", "1024", "--out", str(out)]) == 0
    finally:
        os.sched_setaffinity(0, before)  # the profiler pins the process; undo for other tests
    data = json.loads((out / "report.json").read_text())
    (run,) = data["runs"]
    assert data["recommended"] == run["id"] == "baseline/1t"
    assert run["latency_us"]["window_to_publish"]["count"] > 0
    assert run["cpu_pct_of_one_core"] > 0 and run["rss_mb"] > 0
    assert "firmware_sim.myo" in run["simulators_cpu_pct_of_one_core"]
    assert set(data["models"]) >= {"fp32", "int8", "baseline"}
    assert all(m["heaviest_ops"] for m in data["models"].values())
    text = (out / "report.md").read_text()
    for fragment in ("# Latency profile: dev-2core", "## Goals", "## Recommendation",
                     "| baseline/1t | inference |"):
        assert fragment in text, fragment


def test_the_camera_workload_is_one_pass_of_the_replay_with_its_variants(
        shared_data: Path) -> None:
    """The in-process figures of a camera profile run on the replay's own frames, in order."""
    profile = load_profile(REPO / "profiles" / "dev-camera.toml")
    work = workload(profile, shared_data, None, LATENCY_BUDGET, GOAL_CAMERA_FRAME_P99_US)
    assert (work.pipeline, work.rate_hz, work.stride) == ("camera-frame", 15.0, 1)
    assert work.period_us == pytest.approx(1e6 / 15)
    # camera-demo-script.toml: eight photos of 2 s each at 15 fps; a photo is one array.
    assert len(work.inputs) == 8 * 30
    assert len({id(f) for f in work.inputs}) == 8
    assert work.inputs[0].shape == (480, 640, 3) and work.inputs[0] is work.inputs[29]
    assert work.inputs[29] is not work.inputs[30]
    assert set(work.variants) == {"fp32", "int8"}
    assert work.variants["fp32"]["accuracy_pct"] == pytest.approx(98.2)
    # The int8 landmark network has a gate, not a held-out figure of its own.
    assert work.variants["int8"]["accuracy_pct"] is None
    assert work.variants["int8"]["gate"]["fit"] is True
    assert work.budget_us == GOAL_CAMERA_FRAME_P99_US


def test_a_variant_without_held_out_accuracy_is_chosen_by_the_gate_and_latency() -> None:
    best, reasons = choose([result("fp32", 9000, accuracy=98.2, p99=20_000),
                            result("int8", 6000, p99=15_000)],
                           period_us=66_667, budget_us=33_000)
    assert best.variant == "int8"
    assert any("no held-out accuracy for int8" in r for r in reasons)


@pytest.mark.ros
@pytest.mark.slow
def test_a_short_camera_profile_writes_the_same_report(tmp_path: Path,
                                                       shared_data: Path) -> None:
    """One setting of the real camera system (edge-run, camera replay, simulated base), briefly."""
    out = tmp_path / "report"
    before = os.sched_getaffinity(0)
    try:
        assert main(["--profile", str(REPO / "profiles" / "dev-camera.toml"), "--data",
                     str(shared_data), "--settings", "int8:1", "--duration", "3",
                     "--warmup", "0.5", "--queries", "1024", "--out", str(out)]) == 0
    finally:
        os.sched_setaffinity(0, before)  # the profiler pins the process; undo for other tests
    data = json.loads((out / "report.json").read_text())
    assert data["settings"]["pipeline"] == "camera-frame"
    assert data["settings"]["rate_hz"] == 15.0
    (run,) = data["runs"]
    assert data["recommended"] == run["id"] == "int8/1t"
    lat = run["latency_us"]
    assert lat["sample_to_publish"]["count"] > 0 and lat["inference"]["count"] > 0
    # Fingers 5 and 0 open the replay: stops, which the base receives and stamps.
    assert lat["window_to_receive"]["count"] > 0
    assert run["cpu_pct_of_one_core"] > 0 and run["rss_mb"] > 0
    assert "camera-reader" in run["cpu_pct_of_one_core_by_thread"]
    assert "firmware_sim.robots:base" in run["simulators_cpu_pct_of_one_core"]
    assert set(data["models"]) == {"fp32", "int8"}
    assert all(m["heaviest_ops"] for m in data["models"].values())
    assert data["models"]["int8"]["predict_1_thread_us"]["count"] == 1024
    # The whole frame, then the hand issue's tracking and detection frames (CPU, in-process).
    assert [g["goal"] for g in data["goals"]] == [GOAL_CAMERA_FRAME_P99_US, 10_000, 30_000]
    per_frame = data["models"]["int8"]["cpu_per_frame_us"]
    assert per_frame["tracking"]["count"] + per_frame["detection"]["count"] == 1024
    assert per_frame["detection"]["count"] > 0 and per_frame["tracking"]["count"] > 0
    text = (out / "report.md").read_text()
    for fragment in ("# Latency profile: dev-camera", "camera replay", "15 frames/s",
                     "| int8/1t | inference |", "## Recommendation"):
        assert fragment in text, fragment


def test_edge_run_loop_replays_a_camera_script_until_the_duration(
        tmp_path: Path, shared_data: Path) -> None:
    """The profile runs loop the replay (`edge-run --loop`); without it a pass ends the run."""
    from app.run import main as edge_run

    script = tmp_path / "one-photo.toml"
    root = shared_data / "hand-photos"
    script.write_text(f'root = "{root}"\nfps = 15\n[[segment]]\n'
                      'file = "images/2_pic00510.jpg"\nseconds = 0.2\nlabel = "1"\n')
    counts = {}
    for loop in (False, True):
        events = tmp_path / f"events-{loop}.jsonl"
        args = ["--profile", str(REPO / "profiles" / "dev-camera.toml"), "--replay", str(script),
                "--no-robots", "--quiet", "--duration", "2", "--events", str(events)]
        assert edge_run([*args, "--loop"] if loop else args) == 0
        counts[loop] = len(events.read_text().splitlines())
    assert counts[False] <= 3  # one pass: 0.2 s at 15 fps
    assert counts[True] > 3


class TwoKindRecogniser:
    """Every fourth call is the expensive kind (as a hand tracker's detection frames)."""

    def __init__(self) -> None:
        self.calls = 0
        self.detections = 0

    def predict(self, frame: object) -> None:
        self.calls += 1
        if self.calls % 4 == 0:
            self.detections += 1


def test_per_call_cpu_is_split_by_the_recognisers_own_counter() -> None:
    rec = TwoKindRecogniser()
    wall, cpu_us, kinds = _time(rec.predict, [None], 3, 400, lambda: rec.detections)
    assert len(wall) == 400 and cpu_us >= 0
    # Calls 4, 8, ... of 3 + 400: the ones after the warm-up that moved the counter.
    assert len(kinds["detection"]) == sum(1 for c in range(4, 404) if c % 4 == 0) == 100
    assert len(kinds["tracking"]) == 300
    assert _time(rec.predict, [None], 0, 10)[2] == {}


def test_too_few_queries_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--profile", str(tmp_path / "x.toml"), "--queries", "100"]) == 2
    assert "1024" in capsys.readouterr().err


def test_a_profile_with_real_robots_is_refused_without_real_robots(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = os.sched_getaffinity(0)
    try:
        status = main(["--profile", str(REPO / "profiles" / "rpi4.toml")])
    finally:
        os.sched_setaffinity(0, before)
    assert status == 2
    assert "--real-robots" in capsys.readouterr().err


def test_the_mhi_camera_profile_is_profiled_as_rendered_clips_with_their_held_out_figure(
        tmp_path: Path) -> None:
    """dev-camera-arm.toml on a replay of rendered clips: its own pipeline text (no hands, no
    photos), the manifest's held-out-render figure as the accuracy, the whole-frame goal."""
    from app.benchreport import PIPELINES, goals
    from export.render_gestures import write_dataset

    write_dataset(tmp_path / "clips", seed=5, clips=2)
    profile = load_profile(REPO / "profiles" / "dev-camera-arm.toml")
    work = workload(profile, None, tmp_path / "clips" / "replay.toml", LATENCY_BUDGET,
                    GOAL_CAMERA_FRAME_P99_US)
    assert (work.pipeline, work.rate_hz, work.stride) == ("camera-mhi", 30.0, 1)
    assert work.inputs[0].shape == (480, 640, 3)
    manifest = json.loads((REPO / "models" / "mhi" / "manifest.json").read_text())
    for v in ("fp32", "int8"):
        held_out = manifest["models"][v]["accuracy"]["held-out-renders"]["clips_scored"]
        assert work.variants[v]["accuracy_pct"] == pytest.approx(100 * held_out)
    text = PIPELINES[work.pipeline]
    assert "rendered gesture clips" in text.source and "hand" not in text.spans_note
    run = {"id": "int8/1t", "model": "int8", "latency_us": {"sample_to_publish": {"p99": 6000}}}
    (goal,) = goals([run], "int8/1t", 0, work.pipeline)
    assert goal["figure"].startswith("frame arrival -> published p99") and goal["met"]
    assert goal["goal"] == GOAL_CAMERA_FRAME_P99_US
