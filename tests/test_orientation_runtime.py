"""The channel-pattern orientation detector edge-run uses (``model.orientation = "auto"``):
its template, the streaming detector's decide / revise / settle / reset, the recogniser that
undoes the orientation, and what edge-run says about it. Real recordings of a person the
release model and its template never saw, worn rotated and reversed (channels permuted)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from fake_models import write_model_folder
from test_orientation import RELEASE, needs_release
from test_run_cli import assert_clean_error, dev_profile, profile, run_cli

from app.report import Reporter
from edge.errors import ConfigError
from edge.inference import Classifier
from edge.manifest import load_manifest
from edge.orientation import (
    ChannelTemplate,
    Orientation,
    OrientedRecogniser,
    PatternDetector,
    all_orientations,
    detect_pattern,
    template_of,
)
from export.data import load_dataset, windows_of

PERSON = "Female2"


@pytest.fixture(scope="module")
def template() -> ChannelTemplate:
    found = template_of(load_manifest(RELEASE).raw)
    assert found is not None, "the release manifest carries its orientation template"
    return found


@pytest.fixture(scope="module")
def windows(myo_root: Path) -> tuple[np.ndarray, np.ndarray]:
    m = load_manifest(RELEASE)
    assert PERSON in m.raw["evaluation"]["persons"]
    x, y, _ = windows_of(load_dataset(myo_root, persons=[PERSON]).recordings, m.preprocessing,
                         stride=20)
    return x, y


def toy_template() -> ChannelTemplate:
    return ChannelTemplate(np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]]), 2.0)


def test_template_round_trips_through_the_manifest_form() -> None:
    t = toy_template()
    back = ChannelTemplate.from_dict(json.loads(json.dumps(t.to_dict())))
    np.testing.assert_array_equal(back.patterns, t.patterns)
    assert (back.activity, back.mode, back.softness, back.channels) == (2.0, "raw", t.softness, 4)
    assert template_of({}) is None


@pytest.mark.parametrize(("change", "expected"), [
    ({"method": "confidence"}, "'confidence' is not 'channel-pattern'"),
    ({"activity": None}, "orientation"),
    ({"patterns": [[1.0, 2.0]]}, "shape (1, 2)"),
    ({"patterns": [[1.0, float("nan")], [0.0, 1.0]]}, "non-finite"),
    ({"mode": "filtered"}, "'filtered' is not raw or smoothed"),
    ({"softness": -1}, "softness >= 0"),
])
def test_a_bad_template_is_refused_naming_the_value(change: dict[str, object],
                                                     expected: str) -> None:
    data = {**toy_template().to_dict(), **change}
    with pytest.raises(ConfigError, match=expected.replace("(", r"\(").replace(")", r"\)")):
        ChannelTemplate.from_dict(data, "m/manifest.json.orientation")


def test_a_template_without_patterns_names_the_field() -> None:
    data = toy_template().to_dict()
    del data["patterns"]
    with pytest.raises(ConfigError, match="missing field 'patterns'"):
        template_of({"orientation": data}, "m/manifest.json")


@needs_release
def test_the_release_template_never_saw_the_test_people(template: ChannelTemplate) -> None:
    m = load_manifest(RELEASE)
    test_people = set(m.raw["evaluation"]["persons"])
    assert template.fitted_on and not test_people & set(template.fitted_on)
    assert template.channels == 8 and template.mode == "raw"


@needs_release
def test_detect_pattern_finds_every_one_of_the_sixteen_ways_to_wear_it(
        template: ChannelTemplate, windows: tuple[np.ndarray, np.ndarray]) -> None:
    """No model and no labels: the channel pattern of a whole session alone."""
    x, _ = windows
    for worn in all_orientations(8):
        found, scores = detect_pattern(template, worn.wear(x))
        assert found == worn, (worn.label(), sorted(scores.items(), key=lambda kv: kv[1])[:3])
        assert len(scores) == 16


def test_detect_pattern_on_rest_alone_keeps_as_worn() -> None:
    found, scores = detect_pattern(toy_template(), np.zeros((5, 10, 4)))
    assert found.is_identity and scores == {}


@needs_release
def test_streaming_detector_decides_revises_settles_and_starts_over_on_request(
        template: ChannelTemplate, windows: tuple[np.ndarray, np.ndarray]) -> None:
    x, _ = windows
    worn = Orientation(3, True)
    xw = worn.wear(x)
    active = template.active(xw)
    assert 0 < active.sum() < len(xw)       # the session holds rest and gestures
    events: list[dict[str, object]] = []
    det = PatternDetector(template, first=40, last=400, on_change=events.append)
    for w in xw[~active][:30]:
        assert det.observe(w) is None        # rest says nothing
    assert not det.decided and det.orientation.is_identity and not events
    act = xw[active]
    for w in act[:39]:
        det.observe(w)
    assert not det.decided and not events
    det.observe(act[39])
    assert det.decided and len(events) == 1 and events[0]["active_windows"] == 40
    # The first decision is what detect_pattern says on the same 40 windows.
    assert det.orientation == detect_pattern(template, act[:40])[0]
    for w in act[40:400]:
        det.observe(w)
    assert det.settled and det.orientation == worn == detect_pattern(template, act[:400])[0]
    last = events[-1]
    assert last["settled"] is True and last["active_windows"] == 400
    assert last["orientation"] == worn.to_dict()
    assert 1 + det.changes <= len(events) <= 2 + det.changes   # decided, changes, settled
    n = len(events)
    det.observe(act[401])                    # frozen: nothing changes, nothing reported
    assert det.diagnostics()["active_windows"] == 400 and len(events) == n
    det.request_reset()                      # a reconnection, from the sensor's thread
    assert det.decided                       # ... takes effect at the next window
    det.observe(xw[~active][0])
    d = det.diagnostics()
    assert (d["decided"], d["settled"], d["active_windows"], d["resets"]) == (False, False, 0, 1)
    assert det.orientation == worn           # the last decision until the new one


def test_detector_bounds_and_window_shape_are_checked() -> None:
    with pytest.raises(ConfigError, match="first 10, last 5"):
        PatternDetector(toy_template(), first=10, last=5)
    with pytest.raises(ValueError, match=r"\(W, 4\)"):
        PatternDetector(toy_template()).observe(np.zeros((10, 8)))


@needs_release
def test_oriented_recogniser_gives_the_model_the_windows_as_trained(
        template: ChannelTemplate, windows: tuple[np.ndarray, np.ndarray]) -> None:
    clf = Classifier.from_manifest(RELEASE, "fp32", threads=1)
    x, y = windows
    worn = Orientation(5)
    rec = OrientedRecogniser(clf, PatternDetector(template, first=100, last=300))
    assert rec.classes == clf.classes     # the wrapped recogniser's attributes pass through
    xw = worn.wear(x)
    got = np.stack([rec.predict(w) for w in xw])
    assert rec.detector.settled and rec.detector.orientation == worn
    # Once decided, every window reaches the model exactly as recorded.
    start = int(np.flatnonzero(np.cumsum(template.active(xw)) >= 300)[0]) + 1
    np.testing.assert_array_equal(got[start:].argmax(1), clf.predict_batch(x[start:]).argmax(1))
    assert "orientation rot+5 (channel-pattern, settled, " in rec.run_summary()
    rec.reset_orientation()
    rec.predict(np.zeros_like(xw[0]))
    assert "1 re-checks after a reconnection" in rec.run_summary()
    assert "orientation rot+5 (channel-pattern, not decided (0 of 100" in rec.run_summary()
    rec.reset_orientation()                 # again before any active window: nothing to redo
    rec.predict(np.zeros_like(xw[0]))
    assert "1 re-checks after a reconnection" in rec.run_summary()
    assert (got.argmax(1) == y).mean() > (clf.predict_batch(xw).argmax(1) == y).mean() + 0.3


def test_reporter_prints_and_records_the_orientation() -> None:
    out, events = io.StringIO(), io.StringIO()
    reporter = Reporter(out, events, quiet=False, t0_ns=0)
    det = PatternDetector(toy_template(), first=1, last=2)
    det.observe(np.tile([[9.0, 0.0, -9.0, 0.0], [-9.0, 0.0, 9.0, 0.0]], (5, 1)))
    reporter.on_orientation(det.diagnostics())
    assert "armband orientation as-worn (decided after 1 active windows, 0 changes)" \
        in out.getvalue()
    record = json.loads(events.getvalue())
    assert record["type"] == "orientation" and record["decided"] is True
    assert record["orientation"]["label"] == "as-worn" and record["t_ns"] > 0


def test_auto_orientation_with_a_model_without_template_is_a_clean_error(
        tmp_path: Path) -> None:
    p = profile(tmp_path, write_model_folder(tmp_path / "m"), model='orientation = "auto"\n')
    proc = run_cli("--profile", str(p))
    assert proc.returncode == 2
    assert_clean_error(proc, "no orientation template", "export.orientation_sweep")


def test_an_unknown_orientation_setting_names_the_choices(tmp_path: Path) -> None:
    p = profile(tmp_path, write_model_folder(tmp_path / "m"), model='orientation = "rotated"\n')
    proc = run_cli("--profile", str(p))
    assert_clean_error(proc, "model.orientation", "rotated")


@needs_release
def test_edge_run_with_auto_orientation_feeds_the_detector_and_says_so(
        tmp_path: Path, shared_data: Path) -> None:
    """The dev profile with ``orientation = "auto"``: the replayed armband's active windows
    reach the detector (a decision needs 20 s of activity; this run is shorter)."""
    p = dev_profile(tmp_path, 'orientation = "as-worn"', 'orientation = "auto"')
    proc = run_cli("--profile", str(p), "--data", str(shared_data), "--no-robots",
                   "--duration", "5")
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if "channel-pattern" in ln)
    assert "orientation as-worn (channel-pattern, not decided (" in line, line
    seen = int(line.split("not decided (")[1].split(" ")[0])
    assert 0 < seen < 800, line
    assert "0 re-checks after a reconnection" in line   # the first connection is not one
