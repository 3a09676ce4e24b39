"""Armband orientation: the 16 channel permutations, and the label-free detector on real
recordings rotated and reversed, with the shipped release model (``models/emg-raw``) on
people it never trained on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ConfigError
from edge.inference import Classifier
from edge.manifest import load_manifest
from edge.orientation import (
    Orientation,
    OrientationDetector,
    all_orientations,
    detect,
    window_activity,
)
from export import evaluate as evaluate_cli
from export.data import load_dataset, windows_of

REPO = Path(__file__).resolve().parents[1]
RELEASE = REPO / "models" / "emg-raw"
needs_release = pytest.mark.skipif(not (RELEASE / "manifest.json").is_file(),
                                   reason="no exported model in models/emg-raw")


def test_the_sixteen_orientations_are_distinct_and_undo_each_other() -> None:
    x = np.arange(3 * 5 * 8).reshape(3, 5, 8)
    orients = all_orientations(8)
    assert len(orients) == 16 and orients[0].is_identity
    perms = {tuple(o.permutation) for o in orients}
    assert len(perms) == 16
    for o in orients:
        assert sorted(o.permutation) == list(range(8))
        np.testing.assert_array_equal(o.apply(o.wear(x)), x)
        np.testing.assert_array_equal(o.wear(o.apply(x)), x)


def test_rotation_is_a_circular_shift_and_reversal_flips_the_ring() -> None:
    x = np.arange(8)[None, None, :]
    # Worn one electrode round: channel c records what training channel c - 1 recorded.
    np.testing.assert_array_equal(Orientation(1).wear(x)[0, 0], np.roll(np.arange(8), 1))
    np.testing.assert_array_equal(Orientation(0, True).wear(x)[0, 0],
                                  [0, 7, 6, 5, 4, 3, 2, 1])
    assert Orientation(3, True).label() == "reversed rot+3"
    assert Orientation().label() == "as-worn" and Orientation(2).label() == "rot+2"
    assert Orientation(5, True).to_dict() == {"rotation": 5, "reversed": True,
                                              "label": "reversed rot+5"}


@pytest.mark.parametrize("bad", [{"rotation": 8}, {"rotation": -1}, {"channels": 0}])
def test_bad_orientation_names_the_value(bad: dict[str, int]) -> None:
    with pytest.raises(ConfigError, match=str(next(iter(bad.values())))):
        Orientation(**bad)  # type: ignore[arg-type]


def test_detector_rejects_a_wrong_window_shape() -> None:
    det = OrientationDetector(lambda x: np.ones((len(x), 2)) / 2, channels=8)
    with pytest.raises(ValueError, match=r"\(W, 8\)"):
        det.observe(np.zeros((52, 4)))


@pytest.fixture(scope="module")
def release() -> Classifier:
    return Classifier.from_manifest(RELEASE, "fp32", threads=2)


def _test_person(myo_root: Path, person: str, stride: int = 10
                 ) -> tuple[np.ndarray, np.ndarray]:
    m = load_manifest(RELEASE)
    assert person in m.raw["evaluation"]["persons"], "tests use a person the model never saw"
    ds = load_dataset(myo_root, persons=[person])
    x, y, _ = windows_of(ds.recordings, m.preprocessing, stride=stride)
    return x, y


@needs_release
@pytest.mark.parametrize("worn", [Orientation(1), Orientation(4), Orientation(0, True),
                                  Orientation(3, True)], ids=lambda o: o.label())
def test_detect_finds_a_rotated_or_reversed_wearer_and_keeps_the_accuracy(
        release: Classifier, myo_root: Path, worn: Orientation) -> None:
    """A whole session of a person the model never saw, no labels, worn another way."""
    x, y = _test_person(myo_root, "Female2", stride=20)
    as_recorded = (release.predict_batch(x).argmax(1) == y).mean()
    xw = worn.wear(x)
    # Worn this way, the model is lost; undone by the detector (no labels), it is not.
    assert (release.predict_batch(xw).argmax(1) == y).mean() < as_recorded - 0.3
    found, scores = detect(release.predict_batch, xw)
    assert found == worn, scores
    turned = (release.predict_batch(found.apply(xw)).argmax(1) == y).mean()
    assert turned == as_recorded           # a permutation undone exactly: the same windows


@needs_release
def test_streaming_detector_votes_on_every_nth_active_window_and_starts_over_on_reset(
        release: Classifier, myo_root: Path) -> None:
    """The runtime's detector decides what ``detect`` decides on the windows it kept (one
    active window in ``every``), ignores rest, and starts over on a reconnection."""
    x, _ = _test_person(myo_root, "Female4", stride=5)
    worn = Orientation(2, True)
    xw = worn.wear(x)
    det = OrientationDetector(release.predict_batch, release.channels, windows_needed=12,
                              every=7)
    rest = xw[window_activity(xw) <= det.activity_mav][:50]
    assert len(rest) and all(det.observe(w) is None for w in rest) and not det.decided
    used = 0
    while not det.decided:
        det.observe(xw[used])
        used += 1
    active = xw[:used][window_activity(xw[:used]) > det.activity_mav]
    kept = active[::7]
    assert len(kept) == 12
    expected, scores = detect(release.predict_batch, kept, activity_mav=det.activity_mav)
    assert det.orientation == expected and det.observe(xw[0]) == expected
    assert det.scores == pytest.approx(scores, abs=1e-5)
    assert det.diagnostics()["decided"] is True
    det.reset()                             # reconnection: detection starts over
    assert not det.decided and det.orientation == expected   # last decision until a new one
    assert det.diagnostics()["scored_windows"] == 0


@needs_release
def test_edge_eval_auto_orientation_reports_and_undoes_it(
        tmp_path: Path, myo_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``edge-eval --orientation auto`` on a root where one person wore the armband reversed
    and another two electrodes round (their real recordings, channels permuted on disk).

    These two are test persons the model recognises well as recorded (95 % and 89 %); on
    the three test persons it recognises worst (58-76 %) the detector picks a wrong
    orientation even for the recordings as they were made (docs/orientation.md), which no
    test here hides."""
    worn = {"Female2": Orientation(0, True), "Female4": Orientation(2)}
    root = tmp_path / "worn"
    for person, o in worn.items():
        for rec in load_dataset(myo_root, persons=[person]).recordings:
            out = root / person / "Test0" / rec.path.name
            out.parent.mkdir(parents=True, exist_ok=True)
            o.wear(rec.data).astype("<i2").tofile(out)
    results = {}
    for mode in ("as-worn", "auto", "stream"):
        assert evaluate_cli.main(["--model", str(RELEASE), "--dataset", str(root),
                                  "--protocol", "cross-subject", "--orientation", mode,
                                  "--persons", "Female2,Female4", "--json"]) == 0
        results[mode] = json.loads(capsys.readouterr().out)
    auto, worn_res = results["auto"], results["as-worn"]
    m = load_manifest(RELEASE)
    for v in ("fp32", "int8"):
        for person, o in worn.items():
            assert auto[v]["orientation"][person]["orientation"]["label"] == o.label()
            assert auto[v]["per_person"][person] > worn_res[v]["per_person"][person] + 0.2
            # Undone exactly: the figure the model has on the person as recorded.
            assert auto[v]["per_person"][person] == pytest.approx(
                m.entry(v).accuracy["cross_subject"]["per_person"][person], abs=1e-3)
        assert 0.0 <= auto[v]["per_trial"]["mean"] <= 1.0
        # The streaming detector reports what it decided after its first minute of
        # activity, when it froze, and finds the same orientation.
        for person, o in worn.items():
            found = results["stream"][v]["orientation"][person]
            assert found["decided"] is True and found["settled"] is True
            assert found["active_windows"] == found["last"]
            assert found["orientation"]["label"] == o.label()
            # The first 20 s of activity go to the model as worn: a little below auto.
            assert (auto[v]["per_person"][person] - 0.15
                    < results["stream"][v]["per_person"][person]
                    <= auto[v]["per_person"][person] + 1e-9)
    assert "orientation" not in worn_res["fp32"]


def test_labelled_detection_picks_the_orientation_the_labels_agree_with() -> None:
    """With a calibration gesture's labels the orientation is the one under which the model
    gives the true class the highest mean probability; a fake model that only recognises
    class 0 when channel 0 is the loudest shows it."""
    from edge.orientation import detect_labelled

    def probabilities(x: np.ndarray) -> np.ndarray:
        loud = np.abs(x).mean(axis=1).argmax(axis=1)          # loudest channel per window
        p = np.full((len(x), 2), 0.1)
        p[loud == 0, 0], p[loud != 0, 1] = 0.9, 0.9
        return p / p.sum(axis=1, keepdims=True)

    x = np.ones((6, 52, 8))
    x[:, :, 0] = 10.0                                         # gesture 0: channel 0 loudest
    worn = Orientation(5, True)
    got, scores = detect_labelled(probabilities, worn.wear(x), np.zeros(6, int))
    assert worn.permutation[0] == got.permutation[0] and scores[got.label()] > 0.8


@needs_release
def test_report_section_compares_orientation_modes(myo_root: Path) -> None:
    """What the release export adds to its report: per constructed orientation, the figures
    as-worn and with each detector, and how many persons' orientation was found."""
    from export.data import Dataset
    from export.evaluate import evaluate_orientations
    from export.report import _orientation_section

    ds = load_dataset(myo_root, persons=["Female2"])
    small = Dataset(root=ds.root, classes=ds.classes, recordings=ds.select(cycles=[2]))
    res = evaluate_orientations(RELEASE, small, ["Female2"], worn=((0, False), (3, True)))
    assert set(res) == {"as-worn", "reversed rot+3"}
    turned = res["reversed rot+3"]
    for mode in ("auto", "stream", "confidence"):   # one cycle: found or not, counted truly
        label = turned[mode]["fp32"]["orientation"]["Female2"]["orientation"]["label"]
        assert turned["found"][mode]["fp32"] == int(label == "reversed rot+3")
    assert turned["as-worn"]["fp32"]["mean"] < res["as-worn"]["as-worn"]["fp32"]["mean"] - 0.3
    text = "\n".join(_orientation_section(res, 1))
    assert "| reversed rot+3 |" in text and "found auto, stream, confidence" in text
    assert "detect_pattern" in text


@needs_release
def test_edge_eval_text_shows_trials_timing_and_orientation(
        tmp_path: Path, myo_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "root" / "Newcomer" / "Test0"
    session.mkdir(parents=True)
    for i in range(7):                      # one cycle of a person the model never saw
        (session / f"classe_{i}.dat").symlink_to(myo_root / "Female2" / "training0"
                                                 / f"classe_{i}.dat")
    assert evaluate_cli.main(["--model", str(RELEASE), "--dataset", str(tmp_path / "root"),
                              "--protocol", "cross-subject", "--orientation", "stream",
                              "--timing"]) == 0
    text = capsys.readouterr().out
    assert "per trial" in text and "onset to first correct command: fp32 median" in text
    assert "detected orientation (no labels)" in text and "Newcomer" in text
