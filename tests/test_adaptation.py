"""Adaptation without labels (``model.adaptation``, ``edge-eval --adaptation``): the
normalisation re-estimated on a wearer's first seconds, the runtime's adapter and recogniser,
how it works with the orientation detector, and what edge-run and edge-eval say. Real
recordings of a person the release model never saw, with electrode gains a different skin
or a tighter band would give."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from fake_models import write_model_folder
from test_orientation import RELEASE, REPO, needs_release
from test_run_cli import assert_clean_error, dev_profile, profile, run_cli

from app.report import Reporter
from edge.adaptation import (
    ADAPT_METHODS,
    AdaptedRecogniser,
    NormalisationAdapter,
    adapted,
    check_method,
    pattern_gains,
)
from edge.errors import ConfigError
from edge.inference import Classifier
from edge.manifest import load_manifest
from edge.orientation import Orientation, OrientedRecogniser, PatternDetector, template_of
from edge.preprocess import PreprocessConfig, channel_spread, network_input
from export.data import first_seconds, load_dataset, stream_order, windows_of
from export.evaluate import main as eval_main

PERSON = "Female4"
#: Electrode gains of a different wearer: up to a factor 5 between channels.
GAINS = np.array([2.0, 0.6, 1.5, 0.8, 2.5, 1.0, 0.5, 1.2])
WEAK = np.array([1.0, 0.3, 0.8, 0.25, 1.0, 0.5, 0.2, 0.6])


@pytest.fixture(scope="module")
def recordings(myo_root: Path) -> list:
    m = load_manifest(RELEASE)
    assert PERSON in m.raw["evaluation"]["persons"]   # a test person: never trained on
    return load_dataset(myo_root, persons=[PERSON]).recordings


def gained(x: np.ndarray, gains: np.ndarray = GAINS) -> np.ndarray:
    """Windows as a wearer with these electrode gains records them (int16 like the band)."""
    return np.clip(np.rint(x * gains), -128, 127).astype(np.int16)


def toy_cfg() -> PreprocessConfig:
    return PreprocessConfig.for_mode("raw").with_constants([0.0] * 8, [10.0] * 8)


def test_every_method_is_named_and_a_bad_one_is_refused() -> None:
    assert ADAPT_METHODS == ("none", "gain", "channel", "channel-half", "channel-quarter",
                             "pattern", "pattern-half")
    with pytest.raises(ConfigError, match=r"adaptation: 'batchnorm' is not one of"):
        check_method("batchnorm")


def test_none_keeps_the_training_constants_and_unfitted_is_refused() -> None:
    cfg = toy_cfg()
    x = np.random.default_rng(0).normal(0, 30, (20, 52, 8))
    assert adapted(cfg, x, "none") is cfg
    with pytest.raises(ConfigError, match="no fitted constants"):
        adapted(PreprocessConfig.for_mode("raw"), x, "channel")


def test_channel_adaptation_undoes_electrode_gains(recordings: list) -> None:
    cfg = load_manifest(RELEASE).preprocessing
    head = first_seconds(recordings, cfg, 20.0)
    x, _, _ = windows_of(recordings[:3], cfg, stride=50)
    a = network_input(x, adapted(cfg, head, "channel"))
    b = network_input(gained(x), adapted(cfg, gained(head), "channel"))
    # The gained stream, normalised on itself, is the stream as recorded (up to the int16
    # rounding of the gained samples).
    assert np.abs(a - b).max() < 0.05 * np.abs(a).max()
    # The training constants do not undo them.
    c = network_input(gained(x), cfg)
    assert np.abs(a - c).max() > 0.5 * np.abs(a).max()


def test_gain_adaptation_is_one_factor_and_channel_half_is_halfway(recordings: list) -> None:
    cfg = load_manifest(RELEASE).preprocessing
    head = gained(first_seconds(recordings, cfg, 20.0))
    _, s = channel_spread(head, cfg)
    ratio = s / np.asarray(cfg.scale)
    g = np.asarray(adapted(cfg, head, "gain").scale) / np.asarray(cfg.scale)
    np.testing.assert_allclose(g, np.exp(np.log(ratio).mean()), rtol=1e-9)
    h = np.asarray(adapted(cfg, head, "channel-half").scale) / np.asarray(cfg.scale)
    np.testing.assert_allclose(h, np.sqrt(ratio), rtol=1e-9)
    ch = np.asarray(adapted(cfg, head, "channel").scale)
    np.testing.assert_allclose(ch, s, rtol=1e-9)


@needs_release
def test_pattern_gains_find_the_electrode_gains_from_the_gesture_patterns(
        recordings: list) -> None:
    m = load_manifest(RELEASE)
    template = template_of(m.raw)
    assert template is not None
    head = first_seconds(recordings, m.preprocessing, 60.0)
    base = pattern_gains(template, head)
    found = pattern_gains(template, gained(head, WEAK))
    assert base is not None and found is not None
    want = np.log(WEAK) - np.log(WEAK).mean()
    # The nearest-gesture assignment takes part of a gain for the wearer's own pattern:
    # the direction is found, most of the size.
    assert np.corrcoef(found - base, want)[0, 1] > 0.95
    size = float(np.dot(found - base, want) / np.dot(want, want))
    assert 0.5 < size < 1.1, size
    cfg = adapted(m.preprocessing, gained(head, WEAK), "pattern", template)
    np.testing.assert_allclose(np.log(np.asarray(cfg.scale) / np.asarray(m.preprocessing.scale)),
                               found, atol=1e-9)
    assert cfg.offset == m.preprocessing.offset
    half = adapted(m.preprocessing, gained(head, WEAK), "pattern-half", template)
    np.testing.assert_allclose(np.asarray(half.scale) ** 2,
                               np.asarray(cfg.scale) * np.asarray(m.preprocessing.scale),
                               rtol=1e-9)


@needs_release
def test_pattern_methods_need_activity_and_the_template(recordings: list) -> None:
    m = load_manifest(RELEASE)
    template = template_of(m.raw)
    rest = np.zeros((40, 52, 8), np.int16)
    assert pattern_gains(template, rest) is None
    assert adapted(m.preprocessing, rest, "pattern", template) is m.preprocessing
    with pytest.raises(ConfigError, match="needs the model's orientation template"):
        adapted(m.preprocessing, rest, "pattern")
    with pytest.raises(ConfigError, match="needs the model's orientation template"):
        NormalisationAdapter(m.preprocessing, "pattern-half")


def test_a_dead_electrode_keeps_its_training_constants(recordings: list) -> None:
    cfg = load_manifest(RELEASE).preprocessing
    head = first_seconds(recordings, cfg, 10.0).copy()
    head[:, :, 3] = 0
    new = adapted(cfg, head, "channel")
    assert new.scale[3] == cfg.scale[3] and new.offset[3] == cfg.offset[3]
    assert all(np.isfinite(new.scale)) and new.scale[0] != cfg.scale[0]


def test_first_seconds_follows_the_recorded_order(recordings: list) -> None:
    cfg = load_manifest(RELEASE).preprocessing
    order = stream_order(recordings)
    keys = [(r.session, r.cycle, r.index) for r in order]
    assert keys == sorted(keys) and order[0].cycle == 0
    shuffled = [recordings[i] for i in np.random.default_rng(0).permutation(len(recordings))]
    assert stream_order(shuffled) == order
    head = first_seconds(shuffled, cfg, 3.0)
    assert head.shape == (round(3.0 * 200 / 52), 52, 8)
    np.testing.assert_array_equal(head[0], order[0].data[:52])
    np.testing.assert_array_equal(head[1], order[0].data[52:104])


def test_adapter_keeps_one_window_in_ten_adapts_once_and_starts_over_on_request() -> None:
    cfg = toy_cfg()
    seen: list[dict] = []
    # 52 // 5: one window in ten is kept, 50 new samples each; 0.25 s is one of them.
    ad = NormalisationAdapter(cfg, "channel", seconds=0.25, on_adapted=seen.append)
    assert (ad.every, ad.need) == (10, 1)
    rng = np.random.default_rng(1)
    windows = rng.normal(0, 40, (25, 52, 8))
    results = [ad.observe(w) for w in windows]
    assert results[0] is not None and all(r is None for r in results[1:])
    assert ad.adapted and ad.current is results[0]
    assert seen and seen[0]["adapted"] and seen[0]["collected_s"] == pytest.approx(0.25)
    assert len(seen[0]["scale"]) == 8 and seen[0]["scale"] != list(cfg.scale)
    fresh = NormalisationAdapter(cfg, "channel", seconds=0.25)
    fresh.request_reset()                        # before any window: nothing to redo
    fresh.observe(windows[0])
    assert fresh.resets == 0 and fresh.adapted
    ad.request_reset()
    assert ad.current is results[0]              # takes effect at the next window
    assert ad.observe(windows[0]) is not None    # need 1: adapted again at once
    assert ad.resets == 1 and len(seen) == 2

    slow = NormalisationAdapter(cfg, "gain", seconds=2.5)
    assert slow.need == 10
    for w in np.concatenate([windows] * 4)[:90]:
        assert slow.observe(w) is None           # windows 0, 10, ..., 80: 9 kept
    assert slow.diagnostics()["collected_s"] == pytest.approx(2.25) and not slow.adapted
    assert slow.observe(windows[0]) is not None  # window 90: the tenth
    assert slow.adapted and slow.diagnostics()["collected_s"] == pytest.approx(2.5)


def test_method_none_never_adapts_and_bad_seconds_are_refused() -> None:
    ad = NormalisationAdapter(toy_cfg(), "none")
    assert ad.observe(np.ones((52, 8))) is None and not ad.adapted
    ad.request_reset()
    assert ad.observe(np.ones((52, 8))) is None and ad.resets == 0
    with pytest.raises(ConfigError, match="must be > 0, got 0"):
        NormalisationAdapter(toy_cfg(), "gain", seconds=0)


@needs_release
def test_adapted_recogniser_undoes_another_wearers_electrode_gains(recordings: list) -> None:
    """The recorded stream, and the same stream through weaker electrodes (gains 0.2-1):
    adapted on its own first minute, the model decides on the weak stream as it does on the
    recorded one; with the training constants it does not."""
    clf = Classifier.from_manifest(RELEASE, "fp32", threads=1)
    cfg = clf.preprocessing
    x, y, _ = windows_of(stream_order(recordings), cfg)       # the manifest's stride
    weak = gained(x, WEAK)
    rec = AdaptedRecogniser(clf, NormalisationAdapter(cfg, "channel", seconds=60.0))
    assert rec.classes == clf.classes
    got = np.stack([rec.predict(w) for w in weak]).argmax(1)
    assert rec.adapter.adapted and clf.preprocessing is rec.adapter.current
    assert "adaptation channel (adapted, 0 restarts)" in rec.run_summary()
    ref = Classifier.from_manifest(RELEASE, "fp32", threads=1)
    same = AdaptedRecogniser(ref, NormalisationAdapter(cfg, "channel", seconds=60.0))
    want = np.stack([same.predict(w) for w in x]).argmax(1)
    plain = Classifier.from_manifest(RELEASE, "fp32", threads=1)
    none_weak, none = plain.predict_batch(weak).argmax(1), plain.predict_batch(x).argmax(1)
    after = slice(rec.adapter.need * rec.adapter.every, None)   # once it has adapted
    assert (got[after] == want[after]).mean() > 0.95
    assert (none_weak[after] == none[after]).mean() < 0.85
    assert (got[after] == y[after]).mean() > (none_weak[after] == y[after]).mean() + 0.1
    rec.reset_adaptation()
    rec.predict(weak[0])
    assert clf.preprocessing is cfg                # the training constants until re-adapted
    assert "collecting (" in rec.run_summary() and "1 restarts" in rec.run_summary()


@needs_release
def test_a_new_orientation_restarts_the_adaptation(recordings: list) -> None:
    clf = Classifier.from_manifest(RELEASE, "fp32", threads=1)
    template = template_of(clf.manifest.raw)
    assert template is not None
    x, _, _ = windows_of(stream_order(recordings), clf.preprocessing, stride=20)
    worn = Orientation(3, True)
    rec = OrientedRecogniser(AdaptedRecogniser(clf, NormalisationAdapter(
        clf.preprocessing, "channel", seconds=5.0)), PatternDetector(template, first=50,
                                                                        last=100))
    for w in worn.wear(x):
        rec.predict(w)
    assert rec.detector.orientation == worn
    assert rec.adapter.resets >= 1       # it collected as-worn, then the turn changed
    assert rec.adapter.adapted
    summary = rec.run_summary()
    assert summary.startswith("orientation reversed rot+3 (channel-pattern, settled")
    assert "; adaptation channel (adapted, " in summary


def test_reporter_prints_and_records_the_adaptation() -> None:
    out, events = io.StringIO(), io.StringIO()
    reporter = Reporter(out, events, quiet=False, t0_ns=0)
    ad = NormalisationAdapter(toy_cfg(), "channel", seconds=0.5,
                              on_adapted=reporter.on_adaptation)
    for w in np.random.default_rng(2).normal(0, 30, (11, 52, 8)):
        ad.observe(w)
    assert "adaptation channel: normalisation re-estimated on 0.5 s of the wearer's stream" \
        in out.getvalue()
    record = json.loads(events.getvalue())
    assert record["type"] == "adaptation" and record["adapted"] is True
    assert len(record["scale"]) == 8 and record["t_ns"] > 0


def test_adaptation_model_without_a_recorded_choice_is_a_clean_error(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    proc = run_cli("--profile", str(profile(tmp_path, manifest, model='adaptation = "model"\n')))
    assert proc.returncode == 2
    assert_clean_error(proc, "records no adaptation choice", "export.adapt_cv")


@pytest.mark.parametrize("method", ["model", *ADAPT_METHODS])
def test_the_profile_takes_every_adaptation_method(tmp_path: Path, method: str) -> None:
    from app.profile import load_profile

    p = profile(tmp_path, tmp_path / "m.json", model=f'adaptation = "{method}"\n')
    assert load_profile(p).model.adaptation == method


def test_bad_adaptation_settings_name_the_field(tmp_path: Path) -> None:
    manifest = write_model_folder(tmp_path / "m")
    proc = run_cli("--profile", str(profile(tmp_path, manifest, model='adaptation = "adabn"\n')))
    assert_clean_error(proc, "model.adaptation", "adabn")
    proc = run_cli("--profile", str(profile(tmp_path, manifest,
                                            model='adaptation = "gain"\nadaptation_s = 0.5\n')))
    assert_clean_error(proc, "model.adaptation_s", "0.5")


@needs_release
def test_edge_eval_adapts_each_person_and_says_so(myo_root: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc = eval_main(["--model", str(RELEASE), "--dataset", str(myo_root), "--protocol",
                    "cross-subject", "--persons", PERSON, "--adaptation", "channel",
                    "--adapt-seconds", "30", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["fp32"]["adaptation"] == {"method": "channel", "seconds": 30.0}
    assert "adaptation channel on the first 30 s" in result["protocols"][PERSON]
    assert 0.0 < result["int8"]["per_person"][PERSON] <= 1.0


def test_edge_eval_adaptation_model_needs_a_recorded_choice(
        tmp_path: Path, myo_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    manifest = write_model_folder(tmp_path / "m")
    rc = eval_main(["--model", str(manifest), "--dataset", str(myo_root), "--protocol",
                    "cross-subject", "--persons", PERSON, "--adaptation", "model"])
    assert rc == 2
    assert "records no adaptation choice" in capsys.readouterr().err


@needs_release
def test_edge_run_with_adaptation_re_estimates_and_reports_it(
        tmp_path: Path, shared_data: Path) -> None:
    """The dev profile adapting on its first 2 s: edge-run says when, the summary and the
    diagnostics say what."""
    p = dev_profile(tmp_path, 'adaptation = "none"', 'adaptation = "channel"\nadaptation_s = 2.0')
    events = tmp_path / "events.jsonl"
    proc = run_cli("--profile", str(p), "--data", str(shared_data), "--no-robots",
                   "--duration", "5", "--events", str(events))
    assert proc.returncode == 0, proc.stderr
    assert "adaptation channel: normalisation re-estimated on 2.0 s" in proc.stdout, \
        proc.stdout[-2000:]
    assert "adaptation channel (adapted, 0 restarts)" in proc.stdout
    records = [json.loads(line) for line in events.read_text().splitlines()]
    adapt = [r for r in records if r.get("type") == "adaptation"]
    assert len(adapt) == 1 and adapt[0]["method"] == "channel"


def _cv(mean: float, folds: list[float]) -> dict[str, object]:
    return {"mean": mean, "min": min(folds), "fold_means": folds, "worse_than_none": 0}


def test_the_cv_choice_must_beat_none_on_every_fold() -> None:
    from export.adapt_cv import candidate, choose

    assert candidate("none", 60) == "none" and candidate("pattern-half", 60.0) == "pattern-half@60"
    results = {"none": _cv(0.80, [0.8, 0.8]),
               "channel@60": _cv(0.86, [0.95, 0.77]),      # best mean, loses a fold
               "pattern-half@60": _cv(0.83, [0.84, 0.82]),
               "gain@60": _cv(0.81, [0.81, 0.81])}
    assert choose(results, 0.0) == "pattern-half@60"
    assert choose(results, 0.05) == "channel@60"            # a tolerance lets it in
    assert choose({"none": _cv(0.8, [0.8]), "gain@60": _cv(0.7, [0.7])}, 0.0) == "none"
    # A tie keeps none.
    assert choose({"none": _cv(0.8, [0.8]), "gain@60": _cv(0.8, [0.8])}, 0.0) == "none"


def test_the_report_section_is_replaced_or_inserted_before_the_targets() -> None:
    from export.report import ADAPTATION_HEADING, adaptation_section, replace_section

    record = {"method": "pattern-half", "seconds": 60.0, "chosen_by": "python -m export.adapt_cv",
              "cv_people": ["a", "b"],
              "cv": {"none": _cv(0.80, [0.8, 0.8]), "pattern-half@60": _cv(0.83, [0.84, 0.82])}}
    res = {"fp32": {"mean": 0.75, "min": 0.5}, "int8": {"mean": 0.74, "min": 0.5}}
    figures = {"as-worn": {"as-worn": res, "as-worn+adapted": res, "auto": res,
                           "auto+adapted": res}}
    lines = adaptation_section(record, figures, 6)
    assert lines[0] == ADAPTATION_HEADING
    assert "83.0 % against 80.0 % without" in lines[2]
    assert lines[-2] == "| as-worn | 75.0 | 75.0 | 75.0 | 75.0 | 74.0 | 74.0 | 74.0 | 50.0 |"
    text = "# r\n\n## Orientation\n\nx\n\n## Targets\n\nt\n"
    once = replace_section(text, ADAPTATION_HEADING, lines)
    assert once.index(ADAPTATION_HEADING) < once.index("## Targets")
    assert once.index("## Orientation") < once.index(ADAPTATION_HEADING)
    again = replace_section(once, ADAPTATION_HEADING, lines)
    assert again == once and again.count(ADAPTATION_HEADING) == 1
    assert replace_section("# r\n", ADAPTATION_HEADING, ["## X", "y"]) == "# r\n\n## X\ny\n\n"
    smoothed = "# r\n\n## How the choices were made\n\nc\n"   # no targets table
    assert replace_section(smoothed, ADAPTATION_HEADING, lines).index(ADAPTATION_HEADING) < \
        replace_section(smoothed, ADAPTATION_HEADING, lines).index("## How the choices")


@needs_release
def test_adaptation_model_takes_the_manifests_cross_validated_choice() -> None:
    from app.run import adapting

    clf = Classifier.from_manifest(RELEASE, "int8", threads=1)
    choice = clf.manifest.raw["adaptation"]
    assert choice["method"] in ADAPT_METHODS and choice["seconds"] == 60.0
    # The choice beat no adaptation on every fold of the training people.
    cv = choice["cv"]
    picked = cv[f"{choice['method']}@60"]
    assert all(a >= b for a, b in zip(picked["fold_means"], cv["none"]["fold_means"],
                                      strict=True))
    assert not set(choice["cv_people"]) & set(clf.manifest.raw["evaluation"]["persons"])
    rec = adapting(clf, RELEASE / "manifest.json", "model", 45.0)
    assert rec.adapter.method == choice["method"] and rec.adapter.seconds == 45.0
    assert rec.adapter.template is not None       # the pattern methods' gesture patterns
    for name in ("rpi4.toml", "jetson-nano.toml"):
        assert 'adaptation = "model"' in (REPO / "profiles" / name).read_text()
