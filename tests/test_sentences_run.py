"""Sign sentences wired into the runtime (issue 14): the profile section, the run's output and,
end to end, ``edge-run`` with the simulated armband replaying real EMG that spells sentences.

The end-to-end test runs everything as processes: the armband simulator (bumble, HCI over
TCP), ``edge-run`` with the shipped int8 model, the sentence layer of
``profiles/dev-2core-sentences.toml`` and the ROS node, the simulated UR3 and Robotiq
(``edge-sim-robots``), and a ROS node of this test process listening on the events topic.
The sentences it must give are the ``[[expect]]`` tables of ``demo-sentences.toml``.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomllib
from test_e2e_run import edge_run, ros_probe

from app.profile import load_profile
from app.report import Reporter
from edge.sentences import SentenceEvent, sentence_settings_from_dict

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-2core-sentences.toml"
SENTENCES = REPO / "profiles" / "sentences"
DEMO = SENTENCES / "demo-sentences.toml"
MANIFEST = REPO / "models" / "emg-raw" / "manifest.json"
EXPECT_KEYS = ("sentence", "signs", "corrected", "next_state", "repeat")


def test_the_sentence_profile_carries_the_emg_section_of_emg_signs() -> None:
    """dev-2core-sentences.toml repeats emg-signs.toml's [sentences] (where its numbers are
    explained); the two must name the same files and the same settings."""
    profile = load_profile(PROFILE)
    table = tomllib.loads((SENTENCES / "emg-signs.toml").read_text(encoding="utf-8"))
    alone = sentence_settings_from_dict(table["sentences"])
    ours = profile.sentences
    assert ours is not None
    assert ours.resolve(ours.codebook, PROFILE.parent).resolve() == \
        alone.resolve(alone.codebook, SENTENCES).resolve()
    assert ours.confusion is not None and alone.confusion is not None
    assert ours.resolve(ours.confusion, PROFILE.parent).resolve() == \
        alone.resolve(alone.confusion, SENTENCES).resolve()
    assert {**vars(ours), "codebook": "", "confusion": ""} == \
        {**vars(alone), "codebook": "", "confusion": ""}
    assert profile.signs_only
    # While spelling, only the stop gestures command (shared7 has none).
    assert profile.mapper(stops_only=True).actions == {}


def test_a_profile_without_sentences_keeps_gesture_commands() -> None:
    profile = load_profile(REPO / "profiles" / "dev-2core.toml")
    assert profile.sentences is None and not profile.signs_only
    assert profile.sentence_layer() is None


def test_a_bad_sentences_section_fails_at_load_naming_the_field(tmp_path: Path) -> None:
    from edge.errors import ConfigError

    text = PROFILE.read_text(encoding="utf-8")
    # The map preset names the labels, so the codebook is read when the profile loads.
    with pytest.raises(ConfigError, match="nowhere.toml"):
        load_profile_text(tmp_path, text.replace('codebook = "sentences/codebook.toml"',
                                                 'codebook = "nowhere.toml"'))
    with pytest.raises(ConfigError, match="sentences.min_ratio = 0.5"):
        load_profile_text(tmp_path, text.replace("min_ratio = 4.0", "min_ratio = 0.5"))
    with pytest.raises(ConfigError, match="unknown field 'colour'"):
        load_profile_text(tmp_path, text.replace("speak = false", "speak = false\ncolour = 1"))


def load_profile_text(tmp_path: Path, text: str) -> Any:
    path = tmp_path / "q.toml"
    path.write_text(text, encoding="utf-8")
    return load_profile(path)


def test_the_reporter_prints_a_sentence_line_and_writes_its_record() -> None:
    out, events = io.StringIO(), io.StringIO()
    reporter = Reporter(out, events, quiet=True, t0_ns=0)
    event = SentenceEvent(2_500_000_000, 1_000_000_000, "no", "no", ("5",), True, 0.95,
                          (("no", 0.95), ("yes", 0.01)), False, "offered", "idle", "", "rest",
                          "understood")
    reporter.on_sentence(event)
    assert out.getvalue() == f"   2.500 s  {event.line()}\n"  # printed even when quiet
    assert json.loads(events.getvalue()) == event.to_json()
    assert "sentences no 1" in reporter.summary({}, {})


# ---- end to end ----------------------------------------------------------------------------


def expected_sentences() -> list[dict[str, Any]]:
    return [{k: ex.get(k, False if k in ("corrected", "repeat") else None) for k in EXPECT_KEYS}
            for ex in tomllib.loads(DEMO.read_text(encoding="utf-8"))["expect"]]


def sentence_view(record: dict[str, Any]) -> dict[str, Any]:
    return {k: record[k] for k in EXPECT_KEYS}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(not MANIFEST.is_file(), reason="no exported model in models/emg-raw")
def test_edge_run_spells_the_demo_sentences_and_only_the_sentence_moves_a_robot(
    tmp_path: Path, shared_data: Path
) -> None:
    from std_msgs.msg import String

    from drivers.ros import qos

    expected = expected_sentences()
    on_topic: list[dict[str, Any]] = []

    def subscribe(node: Any) -> None:
        topic = load_profile(PROFILE).topics.events
        node.create_subscription(String, topic, lambda m: on_topic.append(json.loads(m.data)),
                                 qos.EVENTS)

    with ros_probe("sentence_events_probe", subscribe):
        proc, records, robots = edge_run(tmp_path, PROFILE, "--data", str(shared_data))
        # edge-run has ended; what it published may still be on its way to this process.
        deadline = time.monotonic() + 20.0
        while (sum(r.get("type") == "sentence" for r in on_topic) < len(expected)
               and time.monotonic() < deadline):
            time.sleep(0.05)
        received = list(on_topic)

    # The --events file: one record per sentence, as the script expects, in order.
    sentences = [r for r in records if r.get("type") == "sentence"]
    assert [sentence_view(r) for r in sentences] == expected, proc.stdout[-3000:]
    corrected = next(r for r in sentences if r["corrected"])
    assert corrected["sentence"] == "no" and corrected["candidates"][0]["sentence"] == "no"
    garbled = sentences[-1]
    assert garbled["repeat"] and garbled["sentence"] is None
    # The events topic carries the same sentences.
    assert [sentence_view(r) for r in received if r.get("type") == "sentence"] == expected
    # The decision lines print them.
    assert proc.stdout.count(" sentence [") == len(expected)
    assert "please repeat" in proc.stdout

    # Only the sentence "place it in my hand" commanded, through the ordinary command path:
    # the sign gestures' own commands (wrist flexion / extension jog the arm in shared7)
    # never left the pipeline.
    commands = [r for r in records if r.get("type") != "sentence" and r["command"] is not None]
    assert [(r["gesture"], r["command"]["type"]) for r in commands] == [
        ("sentence:place_hand", "GripperCommand")]
    place = next(r for r in sentences if r["sentence"] == "place_hand")
    assert commands[0]["t_ns"] == place["t_ns"]
    assert [(r["gesture"], r["command"]["type"]) for r in received
            if r.get("type") != "sentence" and r.get("command")] == [
        ("sentence:place_hand", "GripperCommand")]
    # The robots' own records: the gripper got one goal, open; the arm stayed at home.
    from firmware_sim.robots.ur3 import HOME

    assert robots["violations"] == 0
    assert [h["goal_rad"] for h in robots["robotiq"]["history"]] == [0.0]
    for got, home in zip(robots["ur3"]["positions"], HOME, strict=True):
        assert got == pytest.approx(home, abs=1e-3)


@pytest.mark.parametrize(("profile", "missing"), [
    ("dev-2core.toml", "--sentences, --script required"),
    # A profile with a [sentences] section supplies it.
    ("dev-2core-sentences.toml", "edge-eval --pipeline sentences: --script required"),
])
def test_edge_eval_hands_the_sentences_pipeline_to_the_sentence_evaluator(
    profile: str, missing: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from export.evaluate import main

    status = main(["--pipeline", "sentences", "--model", str(MANIFEST.parent), "--dataset",
                   "unused", "--profile", str(REPO / "profiles" / profile)])
    assert status == 2
    assert missing in capsys.readouterr().err


def test_a_sweep_names_a_grid_field_that_is_no_sentence_setting() -> None:
    from edge.errors import ConfigError
    from export.sentences_eval import sweep_sentences

    profile = load_profile(PROFILE)
    assert profile.sentences is not None
    with pytest.raises(ConfigError, match=r"grid names \['colour'\]"):
        # The grid is checked before anything is read (the dataset is not needed).
        sweep_sentences(MANIFEST.parent, None, [],  # type: ignore[arg-type]
                        profile.sentences, PROFILE.parent, PROFILE,
                        SENTENCES / "eval-script.toml", {"colour": [1]})


def test_the_sweep_never_chooses_more_wrong_commands_than_the_current_settings() -> None:
    from export.sentences_eval import choose_setting

    def row(name: str, right: float, wrong: float, repeat: float) -> dict[str, Any]:
        return {"settings": {"x": name}, "sentence_accuracy": right,
                "wrong_command_rate": wrong, "repeat_rate": repeat}

    current = row("current", 0.93, 0.003, 0.06)
    riskier, better, fewer_repeats = (row("riskier", 0.97, 0.008, 0.02),
                                      row("better", 0.95, 0.003, 0.04),
                                      row("fewer repeats", 0.95, 0.0, 0.03))
    assert choose_setting([riskier, better, fewer_repeats], current) is fewer_repeats
    assert choose_setting([riskier], current) is current
    assert choose_setting([row("same", 0.93, 0.0, 0.06)], current) is current


def test_prepare_person_calibrates_counts_confusions_inside_calibration_and_spells(
        myo_root: Path, tmp_path: Path) -> None:
    """The evaluator's per-person step on real EMG: the confusions are counted on the
    calibration cycles only (each window once, the cycle left out of each calibration), and
    the model runs over the spelled test stream."""
    from edge.manifest import load_manifest
    from edge.sentences import load_codebook
    from export.data import load_dataset, windows_of
    from export.sentences_eval import load_script, prepare_person

    manifest = load_manifest(MANIFEST)
    ds = load_dataset(myo_root, channels=manifest.preprocessing.channels)
    table = tomllib.loads((SENTENCES / "emg-signs.toml").read_text(encoding="utf-8"))
    settings = sentence_settings_from_dict(table["sentences"])
    codebook = load_codebook(SENTENCES / settings.codebook)
    script_file = tmp_path / "script.toml"
    script_file.write_text('[[sentence]]\ncommand = "get_T"\nstate = "idle"\n', encoding="utf-8")
    script = load_script(script_file, codebook)
    stream = prepare_person(manifest, ds, "Female2", settings, codebook, script, tmp_path,
                            calibration_cycles=(0, 1), calibration_session=None,
                            variant="int8", confusion_source="calibration-cv", threads=1)
    _, y, _ = windows_of(ds.select(["Female2"], None, [0, 1]), manifest.preprocessing)
    assert stream.confusion is not None
    assert stream.confusion.counts.sum() == len(y)
    assert stream.confusion.counts.sum(axis=1).tolist() == np.bincount(y, minlength=7).tolist()
    (sentence,) = stream.sentences
    assert sentence.command == "get_T"
    assert stream.probabilities.shape == (len(stream.t_ns), 7)


def test_cross_validation_exposes_a_choice_that_only_fits_the_persons_it_was_made_on() -> None:
    from export.sentences_eval import cross_validate_choice

    def row(name: str, per_person: dict[str, tuple[int, int, int]]) -> dict[str, Any]:
        return {"settings": {"x": name} if name else {},
                "per_person": {p: {"right": r, "wrong": w, "repeat": q, "missed": 0}
                               for p, (r, w, q) in per_person.items()}}

    current = row("", {p: (90, 0, 10) for p in ("P1", "P2", "P3", "P4")})
    # Better on P1-P3, but it guesses on P4: chosen only when P4 is the held-out person.
    fitted = row("fitted", {"P1": (95, 0, 5), "P2": (95, 0, 5), "P3": (95, 0, 5),
                            "P4": (50, 20, 30)})
    cv = cross_validate_choice([fitted], current, 4)
    assert [f["choice"] for f in cv["folds"]] == [{}, {}, {}, {"x": "fitted"}]
    assert cv["chosen"]["sentence_accuracy"] == 320 / 400
    assert cv["chosen"]["wrong_command_rate"] == 20 / 400
    assert cv["current"]["sentence_accuracy"] == 360 / 400
    assert cv["current"]["wrong_command_rate"] == 0.0


def test_a_person_stream_replays_cached_verdicts_like_a_fresh_decision_layer() -> None:
    from edge.decision import DecisionLayer
    from edge.sentences import ScriptedSentence, build_layer, replay_sentences
    from export.sentences_eval import PersonStream, profile_decision_config

    labels = ("neutral", "radial_deviation", "wrist_flexion", "ulnar_deviation",
              "wrist_extension", "hand_close", "hand_open")
    decision_cfg = profile_decision_config(REPO / "profiles" / "dev-2core.toml", labels)
    # Rest, sign 2 then sign 1 (get_T) for 1.5 s each, rest: windows every 25 ms.
    runs = [(0, 60), (2, 60), (1, 60), (0, 100)]
    probs = np.concatenate([np.tile(np.eye(7)[k] * 0.94 + 0.01, (n, 1)) for k, n in runs])
    t = np.arange(len(probs), dtype=np.int64) * 25_000_000
    script = [ScriptedSentence("get_T", "idle", 60 * 25_000_000, len(probs) * 25_000_000)]
    table = tomllib.loads((SENTENCES / "emg-signs.toml").read_text(encoding="utf-8"))
    settings = sentence_settings_from_dict(table["sentences"])
    stream = PersonStream("P", "test", None, t, probs, script)
    first = stream.events(settings, SENTENCES, decision_cfg)
    fresh = replay_sentences(t, probs, build_layer(settings, labels, base=SENTENCES,
                                                   decision=decision_cfg),
                             DecisionLayer(decision_cfg), script)
    assert [e.sentence for e in first] == ["get_T"]
    assert first == fresh
    cached = stream.verdicts(decision_cfg)
    assert stream.verdicts(decision_cfg) is cached  # computed once per decision setting
    assert stream.events(settings, SENTENCES, decision_cfg) == first


def test_the_sweep_file_leaves_out_the_per_person_counts_only() -> None:
    from export.sentences_eval import _without_per_person

    counts = {"P1": {"right": 1, "wrong": 0, "repeat": 0, "missed": 0}}
    row = {"settings": {"x": 1}, "sentence_accuracy": 1.0, "per_person": counts}
    current = {"settings": {}, "sentence_accuracy": 0.5, "per_person": counts}
    sweep = {"persons": ["P1"], "rows": [row], "current": current, "choice": row,
             "grid": {"x": [1]}, "cross_validation": {"folds": []}}
    out = _without_per_person(sweep)
    assert out["rows"] == [{"settings": {"x": 1}, "sentence_accuracy": 1.0}]
    assert out["current"] == {"settings": {}, "sentence_accuracy": 0.5}
    assert out["choice"] == out["rows"][0]
    assert {k: out[k] for k in ("persons", "grid", "cross_validation")} == {
        k: sweep[k] for k in ("persons", "grid", "cross_validation")}
    assert "per_person" in row  # the sweep itself is not changed
