"""The sign-sentence layer: segmentation, the counter, correction, the dialogue, the codebook."""

from __future__ import annotations

import copy
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.commands import GripperCommand, JointJog, Stop
from edge.decision import Decision, DecisionConfig, DecisionLayer, gamma_for
from edge.errors import ConfigError
from edge.sentences import (
    Codebook,
    Confusion,
    Corrector,
    ScriptedSentence,
    Segmenter,
    SentenceEvent,
    SentenceLayer,
    SentenceSettings,
    SentenceSink,
    SignChannel,
    build_layer,
    codebook_from_dict,
    load_codebook,
    score_sentences,
    sentence_settings_from_dict,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
SENTENCES = ROOT / "profiles" / "sentences"
CODEBOOK = SENTENCES / "codebook.toml"
MS = 1_000_000
LABELS = ("neutral", "radial_deviation", "wrist_flexion", "ulnar_deviation", "wrist_extension",
          "hand_close", "hand_open")
SIGN_OF = {"radial_deviation": "1", "wrist_flexion": "2", "ulnar_deviation": "3",
           "wrist_extension": "4", "hand_close": "5"}


def settings(**kw: Any) -> SentenceSettings:
    base: dict[str, Any] = {"codebook": str(CODEBOOK), "signs": dict(SIGN_OF),
                            "end": "hand_open", "rest": ("neutral",), "min_sign_s": 0.0}
    base.update(kw)
    return SentenceSettings(**base)


@pytest.fixture(scope="module")
def codebook() -> Codebook:
    return load_codebook(CODEBOOK)


def paper_confusion() -> Confusion:
    """A recogniser that mixes signs 2 and 3 (as the paper's CNN did) and little else."""
    counts = np.eye(len(LABELS)) * 900.0
    i2, i3 = LABELS.index("wrist_flexion"), LABELS.index("ulnar_deviation")
    counts[i2, i3] = counts[i3, i2] = 80.0
    return Confusion(LABELS, counts, "test")


def corrector(codebook: Codebook, **kw: Any) -> Corrector:
    s = settings(**kw)
    channel = SignChannel.from_confusion(paper_confusion(), s.signs, codebook.symbols,
                                         s.insertion_p, s.deletion_p)
    return Corrector(codebook, channel, posterior_threshold=s.posterior_threshold,
                     min_ratio=s.min_ratio, garbage_prior=s.garbage_prior)


def layer(codebook: Codebook, **kw: Any) -> SentenceLayer:
    return SentenceLayer(settings(**kw), codebook, corrector(codebook, **kw), LABELS)


# ---- segmentation ----------------------------------------------------------------------------


def feed(lay: SentenceLayer | Segmenter, steps: list[tuple[str | None, int]], t0: int = 0,
         dt_ms: int = 25) -> tuple[list[Any], int]:
    """Feed (accepted label or None, windows) runs every 25 ms; return the outputs."""
    out, t = [], t0
    for label, n in steps:
        for _ in range(n):
            t += dt_ms * MS
            if isinstance(lay, SentenceLayer):
                r = lay.update(t, label, 0.9)
            else:
                r = lay.update(t, label, 0.9, rest=label is None)
            if r is not None:
                out.append(r)
    return out, t


def test_a_sentence_ends_after_end_rest_s_of_rest(codebook: Codebook) -> None:
    lay = layer(codebook, end_rest_s=1.0)
    out, _ = feed(lay, [("neutral", 10), ("wrist_flexion", 40), ("radial_deviation", 40),
                        ("neutral", 39)])
    assert out == []  # 39 windows = 0.975 s of rest: not yet
    out, _ = feed(lay, [("neutral", 2)], t0=(10 + 80 + 39) * 25 * MS)
    assert len(out) == 1 and out[0].signs == ("2", "1") and out[0].ended_by == "rest"
    assert out[0].sentence == "get_T"  # the paper's code: 2 then 1 = T


def test_a_held_sign_counts_once_even_across_a_flicker(codebook: Codebook) -> None:
    lay = layer(codebook)
    out, _ = feed(lay, [("neutral", 4), ("wrist_extension", 30), (None, 2),
                        ("wrist_extension", 30), ("ulnar_deviation", 30), ("neutral", 60)])
    assert [e.signs for e in out] == [("4", "3")]


def test_the_end_sign_ends_at_once_and_the_next_sentence_waits_for_rest(
        codebook: Codebook) -> None:
    lay = layer(codebook)
    lay.set_state("holding")
    out, _ = feed(lay, [("neutral", 4), ("wrist_extension", 20), ("ulnar_deviation", 20),
                        ("hand_open", 1)])
    assert [(e.signs, e.ended_by, e.sentence) for e in out] == [(("4", "3"), "end sign",
                                                                 "place_hand")]
    # A sign straight after the end sign, without rest, starts nothing.
    out, _ = feed(lay, [("hand_open", 5), ("radial_deviation", 20), ("neutral", 60)])
    assert out == []


def test_a_sign_must_be_held_min_sign_s() -> None:
    seg = Segmenter(end_rest_s=1.0, max_signs=4, min_sign_s=0.4)
    # A hold counts once it lasted 0.4 s: on its 17th window 25 ms apart.
    out, _ = feed(seg, [(None, 4), ("4", 20), ("1", 16), (None, 60)])
    assert [o.signs for o in out] == [("4",)]
    out, _ = feed(seg, [(None, 4), ("4", 20), ("1", 17), (None, 60)], t0=10**12)
    assert [o.signs for o in out] == [("4", "1")]


def test_a_twitch_shorter_than_min_sign_s_does_not_keep_the_sentence_open() -> None:
    """Real neutral recordings hold 0.1-0.3 s bursts of a gesture; the rest after a sentence
    must still end it, so the next sentence does not join it."""
    seg = Segmenter(end_rest_s=1.0, max_signs=4, min_sign_s=0.4)
    # Sign 4, then rest with a 0.3 s twitch of sign 2 every 0.7 s: no stretch of rest between
    # twitches is 1 s long, but no twitch is a sign either.
    steps: list[tuple[str | None, int]] = [(None, 4), ("4", 40)]
    steps += [(None, 16), ("2", 12)] * 4 + [(None, 4)]
    out, t = feed(seg, steps)
    assert [(o.signs, o.ended_by) for o in out] == [(("4",), "rest")]
    # 1 s after the last window of sign 4: 40 windows of it from t = 0.125 s.
    assert out[0].t_end_ns == (4 + 40) * 25 * MS + 1000 * MS
    # The next sentence starts on its own.
    out, _ = feed(seg, [("1", 40), (None, 60)], t0=t)
    assert [o.signs for o in out] == [("1",)]


def test_a_too_long_sequence_is_cut_and_asks_to_repeat(codebook: Codebook) -> None:
    lay = layer(codebook, max_signs=4)
    out, _ = feed(lay, [("neutral", 4)] + [(g, 20) for g in ("radial_deviation",
                  "wrist_extension", "ulnar_deviation", "radial_deviation", "hand_close")])
    assert len(out) == 1 and out[0].ended_by == "length" and out[0].repeat


# ---- the confidence counter ------------------------------------------------------------------


@pytest.mark.parametrize(("p", "gamma"), [(0.99, 1), (0.95, 1), (0.9, 2), (0.7, 3), (0.5, 5),
                                          (0.3, 9)])
def test_gamma_is_the_smallest_count_with_miss_probability_below_p(p: float,
                                                                   gamma: int) -> None:
    assert gamma_for(p, 0.05) == gamma
    assert (1 - p) ** gamma <= 0.05 * (1 + 1e-9)
    assert gamma == 1 or (1 - p) ** (gamma - 1) > 0.05


@pytest.mark.parametrize("windows", [4, 5])
def test_a_sign_enters_the_sentence_only_after_gamma_windows(codebook: Codebook,
                                                             windows: int) -> None:
    """p = 0.5 needs gamma = 5 consecutive results before the sign may enter."""
    cfg = DecisionConfig(labels=LABELS, threshold=0.4, vote_window=1, rest=("neutral",),
                         repeat_s=0.0, refractory_s=0.0)
    dec, lay = DecisionLayer(cfg), layer(codebook)
    lay.set_state("offered")
    p_sign = np.array([0.1, 0.5, 0.1, 0.1, 0.1, 0.05, 0.05])  # radial deviation = sign 1
    p_rest = np.array([0.9, 0.02, 0.02, 0.02, 0.02, 0.01, 0.01])
    events, t = [], 0
    for p in [p_rest] * 4 + [p_sign] * windows + [p_rest] * 50:
        t += 25 * MS
        e = lay.update_verdict(dec.update(t, p))
        if e is not None:
            events.append(e)
    assert [e.sentence for e in events] == (["yes"] if windows >= 5 else [])


# ---- correction and verification -------------------------------------------------------------


def test_a_likely_confusion_is_corrected_and_an_unlikely_one_is_not(codebook: Codebook) -> None:
    c = corrector(codebook)
    # "show me a place to put it" is 5 1 2; the recogniser mixes 2 and 3, so 5 1 3 (no code)
    # is that sentence with a likely confusion ...
    likely = c.correct(("5", "1", "3"), "holding")
    assert likely.command == "show_place" and not likely.repeat
    # ... while 5 1 4 would need a confusion the recogniser hardly makes: ask again.
    unlikely = c.correct(("5", "1", "4"), "holding")
    assert unlikely.repeat and unlikely.command is None
    assert likely.posterior > unlikely.posterior


def test_the_layer_marks_a_corrected_sentence(codebook: Codebook) -> None:
    lay = layer(codebook)
    lay.set_state("holding")
    out, _ = feed(lay, [("neutral", 4), ("hand_close", 20), ("radial_deviation", 20),
                        ("ulnar_deviation", 20), ("neutral", 60)])
    (e,) = out
    assert (e.sentence, e.signs, e.corrected, e.repeat) == ("show_place", ("5", "1", "3"),
                                                            True, False)
    record = e.to_json()
    assert record["type"] == "sentence" and record["corrected"] is True
    assert record["candidates"][0]["sentence"] == "show_place"
    assert 0.8 <= record["posterior"] <= 1.0 and len(record["candidates"]) <= 3


def test_a_garbled_sequence_asks_to_repeat(codebook: Codebook) -> None:
    c = corrector(codebook)
    for state in codebook.states:
        r = c.correct(("1", "4", "2", "5"), state)
        assert r.repeat and r.command is None, state
        assert len(r.candidates) == min(3, len(codebook.prior(state)))
    lay = layer(codebook)
    out, _ = feed(lay, [("neutral", 4)] + [(g, 20) for g in ("radial_deviation",
                  "wrist_extension", "wrist_flexion", "hand_close")] + [("neutral", 60)])
    (e,) = out
    assert e.repeat and e.sentence is None and e.to_json()["repeat"] is True
    assert e.state == e.next_state == "idle"


def test_two_close_candidates_ask_to_repeat(codebook: Codebook) -> None:
    # One sign 4 while the robot holds a piece: any of the four "place it" sentences lost
    # its second sign, equally likely.
    r = corrector(codebook).correct(("4",), "holding")
    assert r.repeat and "close" in r.reason or "posterior" in r.reason


# ---- the interaction state -------------------------------------------------------------------


def test_the_interaction_state_sets_the_prior(codebook: Codebook) -> None:
    c = corrector(codebook)
    # A lone sign 1 is "yes" when the robot asked a question ...
    assert c.correct(("1",), "offered").command == "yes"
    # ... but where no one-sign word 1 is expected, it is a pentomino missing a sign: repeat.
    assert c.correct(("1",), "idle").repeat
    # The robot asked: sign 3 is no answer, but a mixed-up 2 ("no") is far likelier than a
    # mixed-up 1 ("yes").
    ranked = dict(c.correct(("3",), "offered").candidates)
    assert ranked["no"] > 5 * ranked["yes"]
    assert c.correct(("3",), "idle").command == "get_next_piece"


def test_the_dialogue_moves_through_the_graph(codebook: Codebook) -> None:
    lay = layer(codebook)
    assert lay.state == "idle"
    steps = [("ulnar_deviation", "get_next_piece", "offered"),
             ("radial_deviation", "yes", "holding")]
    t = 0
    for gesture, sentence, state in steps:
        out, t = feed(lay, [("neutral", 4), (gesture, 20), ("neutral", 60)], t0=t)
        assert [(e.sentence, e.next_state) for e in out] == [(sentence, state)]
        assert lay.state == state
    lay.set_state("offered")  # the robot takes the initiative: "shall I bring the next one?"
    out, t = feed(lay, [("neutral", 4), ("wrist_flexion", 20), ("neutral", 60)], t0=t)
    assert [(e.sentence, lay.state) for e in out] == [("no", "idle")]
    with pytest.raises(ConfigError, match="no interaction state 'asleep'"):
        lay.set_state("asleep")


# ---- the codebook ----------------------------------------------------------------------------


def test_the_shipped_codebook_keeps_the_paper_s_rule(codebook: Codebook) -> None:
    pent = [c for c in codebook.commands.values() if c.group == "pentomino"]
    assert sorted(c.name[-1] for c in pent) == sorted("FILNPTUVWXYZ")
    assert all(len(c.signs) == 2 and c.signs[0] != c.signs[1] for c in pent)
    assert codebook.commands["get_T"].signs == ("2", "1")
    assert codebook.commands["get_T"].source == "paper"
    assert all(c.source == "assigned" for c in codebook.commands.values() if c.name != "get_T")
    assert sorted(codebook.prior("offered")) == ["no", "yes"]
    assert codebook.next_state("idle", "get_next_piece") == "offered"


def _doc() -> dict[str, Any]:
    return tomllib.loads(CODEBOOK.read_text(encoding="utf-8"))


def _command(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return next(c for c in doc["command"] if c["name"] == name)


def _edit(change: Any) -> dict[str, Any]:
    doc = copy.deepcopy(_doc())
    change(doc)
    return doc


@pytest.mark.parametrize(("change", "message"), [
    (lambda d: _command(d, "get_T").update(signs=["2", "2"]), "twice in a row"),
    (lambda d: _command(d, "get_T").update(signs=["2", "7"]), "not a sign of this codebook"),
    (lambda d: _command(d, "get_T").update(signs=["1", "2"]), "already the code of 'get_F'"),
    (lambda d: _command(d, "get_T").update(signs=["2", "1", "3"], level=2),
     "ordered pair of different signs"),
    (lambda d: _command(d, "yes").update(level=2), "level 2 with 1 signs"),
    (lambda d: _command(d, "yes").update(source="folklore"), "allowed: ['paper', 'assigned']"),
    (lambda d: _command(d, "yes").update(colour="red"), "unknown field 'colour'"),
    (lambda d: _command(d, "yes").update(then="asleep"), "then = 'asleep', not a state"),
    (lambda d: d["state"]["offered"].update(expects=["yes", "maybe"]),
     "expects 'maybe', which is neither a command nor a group"),
    (lambda d: d["state"]["idle"].update(weights={"yes": 2.0}),
     "weights names 'yes', which the state does not expect"),
    (lambda d: d.update(initial_state="asleep"), "initial_state = 'asleep'"),
    (lambda d: d["command"].append(dict(_command(d, "yes"))), "defined twice"),
])
def test_codebook_errors_name_the_field_and_value(change: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
        codebook_from_dict(_edit(change), CODEBOOK)


def test_an_unreadable_codebook_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read codebook"):
        load_codebook(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("symbols = [", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_codebook(bad)


def test_the_settings_are_checked_against_labels_codebook_and_decision(
        codebook: Codebook) -> None:
    with pytest.raises(ConfigError, match="recogniser does not have"):
        settings(signs={**SIGN_OF, "thumbs_up": "1"}).check(LABELS, codebook)
    with pytest.raises(ConfigError, match=r"signs \['5'\] have no recogniser label"):
        settings(signs={k: v for k, v in SIGN_OF.items() if v != "5"}).check(LABELS, codebook)
    with pytest.raises(ConfigError, match="ci_counter = false"):
        settings().check(LABELS, codebook, DecisionConfig(labels=LABELS, ci_counter=False))
    with pytest.raises(ConfigError, match="end sign must be a label of its own"):
        settings(end="hand_close")
    with pytest.raises(ConfigError, match="unknown field 'colour'"):
        sentence_settings_from_dict({"codebook": "x", "signs": SIGN_OF, "colour": 1})
    with pytest.raises(ConfigError, match="sentences.speak"):
        sentence_settings_from_dict({"codebook": "x", "signs": SIGN_OF, "speak": "yes"})


def test_the_shipped_emg_section_builds_a_layer() -> None:
    table = tomllib.loads((SENTENCES / "emg-signs.toml").read_text(encoding="utf-8"))
    s = sentence_settings_from_dict(table["sentences"])
    lay = build_layer(s, LABELS, base=SENTENCES,
                      decision=DecisionConfig(labels=LABELS, rest=("neutral",)))
    assert lay.state == "idle" and set(lay.settings.signs.values()) == set("12345")


# ---- the pipeline adapter and the evaluator --------------------------------------------------


class _Inner:
    def __init__(self) -> None:
        self.decisions: list[Decision] = []

    def send(self, decision: Decision) -> None:
        self.decisions.append(decision)


def _decision(t_ms: int, gesture: str, reason: str, command: Any = None) -> Decision:
    # The counter holds the gesture accepted in every reason these tests use.
    return Decision(t_ms * MS, gesture, 0.95, command, {"sample": t_ms * MS}, reason, gesture)


def test_the_sink_spells_from_decisions_and_sends_mapped_actions(codebook: Codebook) -> None:
    inner, events = _Inner(), []
    opened = GripperCommand(0.0)
    lay = layer(codebook, actions={"place_hand": "hand_open"})
    lay.set_state("holding")
    sink = SentenceSink(inner, lay, on_event=events.append,
                        command_for=lambda g, t: opened if g == "hand_open" else None)
    t = 0
    jog = JointJog("shoulder_pan_joint", -0.1)
    steps = [("neutral", "rest", 4), ("wrist_extension", "accepted", 1),
             ("wrist_extension", "held", 20), ("ulnar_deviation", "onset hold", 3),
             ("ulnar_deviation", "accepted", 1), ("ulnar_deviation", "repeat", 20),
             ("neutral", "rest", 50)]
    for gesture, reason, n in steps:
        for _ in range(n):
            t += 25
            sink.send(_decision(t, gesture, reason, jog if reason == "accepted" else None))
    (e,) = events
    assert e.sentence == "place_hand" and e.signs == ("4", "3")
    # Sign gestures do not move the robot; the sentence's action does, as one more decision.
    sent = [d for d in inner.decisions if d.command is not None]
    assert [(d.command, d.reason, d.gesture) for d in sent] == [(opened, "sentence",
                                                                 "sentence:place_hand")]
    # A stop always goes through.
    sink.send(_decision(t + 25, "hand_close", "stop", Stop()))
    assert inner.decisions[-1].command == Stop()


def test_score_counts_right_wrong_repeat_and_missed(codebook: Codebook) -> None:
    s = 10**9
    script = [ScriptedSentence("get_T", "idle", 0, 5 * s),
              ScriptedSentence("yes", "offered", 5 * s, 10 * s),
              ScriptedSentence("no", "offered", 10 * s, 15 * s),
              ScriptedSentence("place_hand", "holding", 15 * s, 20 * s)]

    def ev(t: int, name: str | None, signs: tuple[str, ...]) -> SentenceEvent:
        return SentenceEvent(t + 2 * s, t, name, "", signs, False, 0.9, (), name is None,
                             "idle", "idle", "", "rest", "")

    events = [ev(1 * s, "get_T", ("2", "1")), ev(6 * s, None, ("3", "4", "5")),
              ev(16 * s, "place_table", ("4", "1"))]
    r = score_sentences(script, events, codebook)
    assert r["counts"] == {"right": 1, "repeat": 1, "missed": 1, "wrong": 1}
    assert r["sentence_accuracy"] == r["wrong_command_rate"] == 0.25
    # signs: T right (0 errors), yes vs 3 4 5 (1 sign, capped at 1), no missed (1),
    # place_hand vs 4 1 (1 of 2): 3 errors in 6 signs.
    assert r["sign_accuracy"] == pytest.approx(0.5)
    assert r["signs_right_rate"] == 0.25  # only get_T was read sign for sign
    # A sentence read right but split in two events is not every sign right in one sentence.
    split = [ev(1 * s, None, ("2",)), ev(2 * s, "get_T", ("2", "1"))]
    assert score_sentences(script[:1], split, codebook)["signs_right_rate"] == 0.0


def test_settings_is_a_plain_dataclass_for_the_profile_loader() -> None:
    # edge.config builds sections from dataclass fields and their types.
    names = {f.name for f in dataclasses.fields(SentenceSettings)}
    assert {"codebook", "signs", "end", "rest", "end_rest_s", "actions"} <= names


# ---- real recordings ----------------------------------------------------------------------


def replay_demo(myo_root: Path, tmp_path: Path) -> tuple[list[SentenceEvent], list[Any],
                                                         list[dict[str, Any]]]:
    """Play demo-sentences.toml's real recordings through the shipped int8 model, the
    dev-2core decision layer and the EMG sentence section, in process; return the events,
    the decisions the sink sent on, and the script's expectations."""
    from app.profile import load_profile
    from edge.inference import Classifier
    from edge.preprocess import sliding_windows
    from firmware_sim.myo.sources import load_script

    script = SENTENCES / "demo-sentences.toml"
    doc = tomllib.loads(script.read_text(encoding="utf-8"))
    local = tmp_path / "demo.toml"
    text = script.read_text(encoding="utf-8").replace(f'root = "{doc["root"]}"',
                                                      f'root = "{myo_root}"')
    local.write_text(text, encoding="utf-8")
    samples, _ = load_script(local)

    clf = Classifier.from_manifest(ROOT / "models" / "emg-raw" / "manifest.json", "int8")
    profile = load_profile(ROOT / "profiles" / "dev-2core.toml")
    labels = tuple(clf.manifest.classes)
    decision_cfg = profile.decision_config(labels)
    table = tomllib.loads((SENTENCES / "emg-signs.toml").read_text(encoding="utf-8"))
    lay = build_layer(sentence_settings_from_dict(table["sentences"]), labels, base=SENTENCES,
                      decision=decision_cfg)
    pre = clf.preprocessing
    windows = sliding_windows(samples, pre.window, pre.stride)
    probs = clf.predict_batch(windows)
    inner = _Inner()
    mapper = profile.mapper()
    sink = SentenceSink(inner, lay, command_for=lambda g, t: mapper.command(g, t))
    decision = DecisionLayer(decision_cfg)
    for k, p in enumerate(probs):
        t = (k * pre.stride + pre.window - 1) * 5 * MS  # newest sample, 200 Hz
        v = decision.update(t, p)
        command = mapper.command(v.fire, t) if v.fire else None
        sink.send(Decision(t, v.label, v.confidence, command, {"sample": t}, v.reason,
                           v.accepted))
    sink.finish(t)
    return sink.events, inner.decisions, doc["expect"]


def test_real_recordings_spell_the_demo_sentences(myo_root: Path, tmp_path: Path) -> None:
    events, decisions, expected = replay_demo(myo_root, tmp_path)
    got = [{k: e.to_json()[k] for k in ex if k != "command"}
           for e, ex in zip(events, expected, strict=False)]
    assert got == [{k: v for k, v in ex.items() if k != "command"} for ex in expected]
    assert len(events) == len(expected)
    # The sign gestures moved nothing; "place it in my hand" opened the gripper.
    sent = [(d.gesture, type(d.command).__name__) for d in decisions if d.command is not None]
    assert sent == [("sentence:place_hand", "GripperCommand")]


def test_an_accepted_gesture_that_is_no_sign_is_an_unknown_sign(codebook: Codebook) -> None:
    """Without an end sign, hand open is no sign; accepted, it is a sign the layer could not
    read, so "? 3" is not "get me the next piece" (3) but a sentence to repeat."""
    lay = layer(codebook, end=None)
    out, _ = feed(lay, [("neutral", 4), ("hand_open", 20), ("ulnar_deviation", 20),
                        ("neutral", 60)])
    (e,) = out
    assert e.signs == ("?", "3") and e.repeat


def test_the_evaluator_spells_a_script_from_recordings(codebook: Codebook,
                                                       tmp_path: Path) -> None:
    from export.data import Recording
    from export.sentences_eval import load_script, spell

    script_file = tmp_path / "script.toml"
    script_file.write_text('sign_s = 1.0\nrest_s = 2.0\nlead_s = 1.0\npasses = 2\n'
                           '[[sentence]]\ncommand = "get_T"\nstate = "idle"\n'
                           '[[sentence]]\ncommand = "yes"\nstate = "offered"\n',
                           encoding="utf-8")
    script = load_script(script_file, codebook)
    recs = [Recording("P", "s", i, i % 7, i // 7,
                      np.full((300, 8), i, dtype=np.int16), tmp_path) for i in range(14, 28)]
    samples, sentences = spell(script, codebook, settings(), recs, LABELS)
    # lead 1 s, then per pass: T (2 signs + rest = 4 s), yes (1 sign + rest = 3 s).
    assert len(samples) == 200 * (1 + 2 * (4 + 3))
    assert [(s.command, s.t_start_ns // 10**9, s.t_end_ns // 10**9) for s in sentences] == [
        ("get_T", 1, 5), ("yes", 5, 8), ("get_T", 8, 12), ("yes", 12, 15)]
    # Sign 2 (wrist flexion) of pass 0 is the first flexion recording (classe_16), of pass 1
    # the second (classe_23); rest is neutral (classe_14 / classe_21).
    assert samples[200, 0] == 16 and samples[200 * 8, 0] == 23 and samples[0, 0] == 14
    bad = tmp_path / "bad.toml"
    bad.write_text('[[sentence]]\ncommand = "yes"\nstate = "idle"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="not expected in state 'idle'"):
        load_script(bad, codebook)


def test_a_sentence_open_at_shutdown_is_reported_but_moves_nothing(codebook: Codebook) -> None:
    inner, events = _Inner(), []
    lay = layer(codebook, actions={"place_hand": "hand_open"})
    lay.set_state("holding")
    sink = SentenceSink(inner, lay, on_event=events.append,
                        command_for=lambda g, t: GripperCommand(0.0))
    t = 0
    for gesture, reason, n in [("neutral", "rest", 4), ("wrist_extension", "held", 20),
                               ("ulnar_deviation", "held", 20)]:
        for _ in range(n):
            t += 25
            sink.send(_decision(t, gesture, reason))
    assert events == []  # still open: no rest after the last sign yet
    (e,) = [sink.finish(t * MS, act=False)]
    assert e is not None and e.sentence == "place_hand" and e.ended_by == "finish"
    assert events == [e]
    assert all(d.command is None for d in inner.decisions)
