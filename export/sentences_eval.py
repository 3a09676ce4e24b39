"""Sentence accuracy on held-out people: ``edge-eval --pipeline sentences`` (the same command
line as ``python -m export.sentences_eval``; the function is ``evaluate_sentences_per_user``).

For each person: calibrate the shipped model on the calibration cycles with ``edge-calibrate``'s
method (as ``edge-eval --protocol per-user`` does), then spell every sentence of a script by
concatenating that person's *test-cycle* recordings of the gestures the profile maps to the
code's signs (sign segments back to back, then rest from a neutral recording), cut the stream
into the runtime's windows, and run them through ``edge.inference.Classifier`` (the runtime's
onnxruntime path), the profile's ``DecisionLayer`` and the ``SentenceLayer``, in process.

The recogniser's substitution probabilities come from the person's calibration data only
(never from the test cycles): by default cross-validated inside it (calibrate on all
calibration cycles but one, count the confusions on the held-out one, for each one in turn).

Reports sentence accuracy, repeat rate, wrong-command rate and missed rate, with per-sign
accuracy, per person and pooled.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from edge.config import build, read_toml
from edge.decision import DecisionConfig, DecisionLayer, DecisionSettings, Verdict
from edge.errors import ConfigError, DatasetError, GestureEdgeError
from edge.inference import Classifier
from edge.manifest import Manifest, load_manifest
from edge.mapping import MapConfig, decision_config
from edge.preprocess import sliding_windows
from edge.sentences import (
    Codebook,
    Confusion,
    ScriptedSentence,
    SentenceEvent,
    SentenceSettings,
    build_layer,
    load_codebook,
    replay_verdicts,
    score_sentences,
    sentence_settings_from_dict,
)
from export.calibrate import CalibrationConfig, calibrate
from export.data import Dataset, Recording, load_dataset
from export.evaluate import eval_persons, predict_recordings, split_for_person
from export.train import Log

NS_PER_SAMPLE = 5_000_000  # 200 Hz
CONFUSION_SOURCES = ("calibration-cv", "calibration-fit", "uniform")


@dataclass(frozen=True)
class SentenceScript:
    """What to spell: sentences in their states, how long each sign and rest lasts, passes."""

    sentences: tuple[tuple[str, str], ...]  # (command, state)
    sign_s: float
    rest_s: float
    lead_s: float
    passes: int
    # Each pass starts every sign this much later into its recording (variety, not replicas).
    offset_step_s: float


def load_script(path: Path, codebook: Codebook) -> SentenceScript:
    """Read an evaluation script (``profiles/sentences/eval-script.toml``) and check it."""
    doc = read_toml(path, "sentence script")
    allowed = {"sentence", "sign_s", "rest_s", "lead_s", "passes", "offset_step_s"}
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise ConfigError(f"sentence script {path}: unknown field {unknown[0]!r}; allowed: "
                          f"{sorted(allowed)}")
    rows = doc.get("sentence")
    if not isinstance(rows, list) or not rows:
        raise ConfigError(f"sentence script {path}: needs [[sentence]] tables")
    out = []
    for i, row in enumerate(rows):
        cmd, state = row.get("command"), row.get("state", codebook.initial_state)
        if cmd not in codebook.commands:
            raise ConfigError(f"sentence script {path}: sentence {i} command {cmd!r} is not in "
                              f"the codebook; allowed: {sorted(codebook.commands)}")
        if cmd not in codebook.prior(state):
            raise ConfigError(f"sentence script {path}: sentence {i} {cmd!r} is not expected "
                              f"in state {state!r}; that state expects "
                              f"{sorted(codebook.prior(state))}")
        out.append((cmd, state))
    script = SentenceScript(tuple(out), float(doc.get("sign_s", 1.5)),
                            float(doc.get("rest_s", 2.0)), float(doc.get("lead_s", 2.0)),
                            int(doc.get("passes", 1)), float(doc.get("offset_step_s", 0.5)))
    if script.sign_s <= 0 or script.rest_s <= 0 or script.lead_s <= 0 or script.passes < 1:
        raise ConfigError(f"sentence script {path}: sign_s, rest_s, lead_s must be > 0 and "
                          f"passes >= 1; got {script}")
    return script


def _segment(rec: Recording, n: int, offset: int) -> np.ndarray:
    """``n`` samples of ``rec`` from ``offset`` on, looping the file as the simulator does."""
    data = rec.data
    idx = (offset + np.arange(n)) % len(data)
    return data[idx]


def spell(script: SentenceScript, codebook: Codebook, settings: SentenceSettings,
          recordings: Sequence[Recording], classes: Sequence[str]
          ) -> tuple[np.ndarray, list[ScriptedSentence]]:
    """The sample stream spelling every sentence of ``script`` from ``recordings``.

    Sign j of a sentence in pass k comes from the ``(k + j)``-th recording (cyclically) of its
    gesture, starting ``k * offset_step_s`` into it; rest is the neutral recordings in turn.
    Returns samples ``(N, C)`` int16 and the sentences' intervals (sample times at 200 Hz).
    """
    gesture_of = {sign: label for label, sign in settings.signs.items()}
    rest_labels = settings.rest or ("neutral",)
    by_label: dict[str, list[Recording]] = {}
    for r in recordings:
        by_label.setdefault(classes[r.label], []).append(r)
    rests = [r for label in rest_labels for r in by_label.get(label, [])]
    for sign in codebook.symbols:
        if not by_label.get(gesture_of[sign]):
            raise DatasetError(f"no test recording of {gesture_of[sign]!r} (sign {sign})")
    if not rests:
        raise DatasetError(f"no test recording of rest {list(rest_labels)}")
    rate = 1e9 / NS_PER_SAMPLE
    n_sign, n_rest, n_lead = (round(s * rate) for s in (script.sign_s, script.rest_s,
                                                        script.lead_s))
    blocks = [_segment(rests[0], n_lead, 0)]
    pos = n_lead
    out: list[ScriptedSentence] = []
    k_rest = 1
    for k in range(script.passes):
        offset = round(k * script.offset_step_s * rate)
        for cmd, state in script.sentences:
            start = pos
            for j, sign in enumerate(codebook.commands[cmd].signs):
                recs = by_label[gesture_of[sign]]
                blocks.append(_segment(recs[(k + j) % len(recs)], n_sign, offset))
                pos += n_sign
            blocks.append(_segment(rests[k_rest % len(rests)], n_rest, offset))
            k_rest += 1
            pos += n_rest
            out.append(ScriptedSentence(cmd, state, start * NS_PER_SAMPLE, pos * NS_PER_SAMPLE))
    return np.concatenate(blocks), out


def stream_probabilities(clf: Classifier, samples: np.ndarray, batch: int = 4096
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Every runtime window of ``samples`` (manifest window and stride), its newest sample's
    time and its class probabilities."""
    pre = clf.preprocessing
    x = sliding_windows(samples, pre.window, pre.stride)
    t = (np.arange(len(x), dtype=np.int64) * pre.stride + pre.window - 1) * NS_PER_SAMPLE
    probs = np.concatenate([clf.predict_batch(x[i:i + batch]) for i in range(0, len(x), batch)])
    return t, probs


def calibration_confusion(manifest_path: Path, cal: Sequence[Recording], classes: Sequence[str],
                          tmp: Path, variant: str, threads: int) -> Confusion:
    """Confusions counted by cross-validation inside the calibration recordings only."""
    manifest = load_manifest(manifest_path)
    cycles = sorted({(r.session, r.cycle) for r in cal})
    if len(cycles) < 2:
        raise DatasetError("calibration-cv needs at least two calibration cycles")
    counts = np.zeros((len(classes), len(classes)))
    for held in cycles:
        fit = [r for r in cal if (r.session, r.cycle) != held]
        test = [r for r in cal if (r.session, r.cycle) == held]
        folder = calibrate(manifest, fit, tuple(classes), tmp / f"cv-{held[0]}-{held[1]}",
                           CalibrationConfig(threads=threads), log=lambda s: None)
        clf = Classifier.from_manifest(folder.out, variant, threads=threads, force=True)
        pred, y, *_ = predict_recordings(clf, test)
        np.add.at(counts, (y, pred), 1.0)
    return Confusion(tuple(classes), counts, "cross-validation inside the calibration cycles")


def evaluate_sentences_per_user(model: str | Path, ds: Dataset, persons: Sequence[str],
                                settings: SentenceSettings, settings_base: Path,
                                profile_path: Path, script_path: Path, *,
                                calibration_cycles: Sequence[int] = (0, 1),
                                calibration_session: str | None = None,
                                variant: str = "int8", confusion_source: str = "calibration-cv",
                                threads: int = 2, log: Log = print) -> dict[str, Any]:
    """Calibrate per person, spell the script from their test recordings, score sentences.

    Blocks for the whole evaluation (about a minute per person on two cores: three
    calibrations and onnxruntime over every window).
    """
    if confusion_source not in CONFUSION_SOURCES:
        raise ConfigError(f"confusion source {confusion_source!r}; allowed: "
                          f"{list(CONFUSION_SOURCES)}")
    manifest = load_manifest(model)
    classes = tuple(ds.classes)
    decision_cfg = profile_decision_config(profile_path, classes)
    codebook = load_codebook(settings.resolve(settings.codebook, settings_base))
    script = load_script(script_path, codebook)
    per_person: dict[str, Any] = {}
    streams = []
    with tempfile.TemporaryDirectory(prefix="sentences-eval-") as tmpdir:
        for person in persons:
            stream = prepare_person(manifest, ds, person, settings, codebook, script,
                                    Path(tmpdir), calibration_cycles=calibration_cycles,
                                    calibration_session=calibration_session, variant=variant,
                                    confusion_source=confusion_source, threads=threads)
            streams.append(stream)
            score = stream.score(settings, settings_base, decision_cfg, codebook)
            per_person[person] = score
            log(f"  {person}: sentences {score['sentence_accuracy'] * 100:.1f} % right, "
                f"{score['repeat_rate'] * 100:.1f} % repeat, "
                f"{score['wrong_command_rate'] * 100:.1f} % wrong, "
                f"{score['missed_rate'] * 100:.1f} % missed; signs "
                f"{score['sign_accuracy'] * 100:.1f} %, every sign right in "
                f"{score['signs_right_rate'] * 100:.1f} % ({score['sentences']} sentences, "
                f"{score['corrected_right']} right after correction)")
    pooled = pooled_score(streams, settings, settings_base, decision_cfg, codebook)
    for p in per_person.values():
        p.pop("rows")
    return {"pooled": pooled, "per_person": per_person, "variant": variant,
            "confusion_source": confusion_source, "script": str(script_path),
            "profile": str(profile_path), "model": str(model)}


@dataclass
class PersonStream:
    """One person's spelled test stream through their calibrated model: what the sentence
    layer's settings are compared on without calibrating again."""

    person: str
    protocol: str
    confusion: Confusion | None
    t_ns: np.ndarray
    probabilities: np.ndarray
    sentences: list[ScriptedSentence]
    # The decision layer's verdicts of every window and the settings they came from: they do
    # not depend on the sentence settings, and they are most of a replay's time.
    _verdicts: tuple[DecisionConfig, list[Verdict]] | None = field(default=None, repr=False)

    def verdicts(self, decision_cfg: DecisionConfig) -> list[Verdict]:
        if self._verdicts is None or self._verdicts[0] != decision_cfg:
            decision = DecisionLayer(decision_cfg)
            self._verdicts = (decision_cfg, [decision.update(t, p) for t, p in zip(
                self.t_ns.tolist(), self.probabilities, strict=True)])
        return self._verdicts[1]

    def events(self, settings: SentenceSettings, base: Path, decision_cfg: DecisionConfig
               ) -> list[SentenceEvent]:
        layer = build_layer(settings, decision_cfg.labels, base=base, decision=decision_cfg,
                            confusion=self.confusion)
        return replay_verdicts(self.verdicts(decision_cfg), layer, self.sentences)

    def score(self, settings: SentenceSettings, base: Path, decision_cfg: DecisionConfig,
              codebook: Codebook) -> dict[str, Any]:
        score = score_sentences(self.sentences, self.events(settings, base, decision_cfg),
                                codebook)
        score["protocol"] = self.protocol
        return score


def prepare_person(manifest: Manifest, ds: Dataset, person: str, settings: SentenceSettings,
                   codebook: Codebook, script: SentenceScript, tmp: Path, *,
                   calibration_cycles: Sequence[int], calibration_session: str | None,
                   variant: str, confusion_source: str, threads: int) -> PersonStream:
    """Calibrate on the person's calibration data, count the confusions as
    ``confusion_source`` says, spell the script from the test recordings and run the model
    over every window. Blocks about a minute on two cores (three calibrations)."""
    classes = tuple(ds.classes)
    cal, test, protocol = split_for_person(ds, person, calibration_session, calibration_cycles)
    folder = calibrate(manifest, cal, classes, tmp / person, CalibrationConfig(threads=threads),
                       log=lambda s: None)
    clf = Classifier.from_manifest(folder.out, variant, threads=threads, force=True)
    if confusion_source == "calibration-cv":
        confusion: Confusion | None = calibration_confusion(
            manifest.path, cal, classes, tmp / f"{person}-cv", variant, threads)
    elif confusion_source == "calibration-fit":
        pred, y, *_ = predict_recordings(clf, cal)
        confusion = Confusion.from_predictions(y, pred, classes, "calibration fit")
    else:
        confusion = None
    samples, sentences = spell(script, codebook, settings, test, classes)
    t, probs = stream_probabilities(clf, samples)
    return PersonStream(person, protocol, confusion, t, probs, sentences)


def pooled_score(streams: Sequence[PersonStream], settings: SentenceSettings, base: Path,
                 decision_cfg: DecisionConfig, codebook: Codebook) -> dict[str, Any]:
    """Every person's sentences scored together, on one time line so that the intervals of
    different persons never overlap."""
    return score_streams(streams, settings, base, decision_cfg, codebook)[0]


def score_streams(streams: Sequence[PersonStream], settings: SentenceSettings, base: Path,
                  decision_cfg: DecisionConfig, codebook: Codebook
                  ) -> tuple[dict[str, Any], dict[str, dict[str, int]]]:
    """``pooled_score`` and each person's outcome counts, from one replay per person."""
    script: list[ScriptedSentence] = []
    events: list[SentenceEvent] = []
    per_person: dict[str, dict[str, int]] = {}
    shift = 0
    for st in streams:
        own = st.events(settings, base, decision_cfg)
        per_person[st.person] = score_sentences(st.sentences, own, codebook)["counts"]
        script += [ScriptedSentence(s.command, s.state, s.t_start_ns + shift, s.t_end_ns + shift)
                   for s in st.sentences]
        events += [replace(e, t_ns=e.t_ns + shift, t_start_ns=e.t_start_ns + shift)
                   for e in own]
        shift += int(st.t_ns[-1]) + 10**12
    pooled = score_sentences(script, events, codebook)
    pooled.pop("rows")
    return pooled, per_person


def sweep_sentences(model: str | Path, ds: Dataset, persons: Sequence[str],
                    settings: SentenceSettings, settings_base: Path, profile_path: Path,
                    script_path: Path, grid: Mapping[str, Sequence[Any]], *,
                    calibration_cycles: Sequence[int] = (0, 1),
                    calibration_session: str | None = None, variant: str = "int8",
                    confusion_source: str = "calibration-cv", threads: int = 2,
                    folds: int = 0, log: Log = print) -> dict[str, Any]:
    """Compare sentence settings (every combination of ``grid``: field -> values) on
    ``persons``, pooled; for choosing settings on people who are not test people.

    Each person is calibrated once (``prepare_person``) and run through the decision layer
    once; each setting then costs one replay of the sentence layer (well under a second per
    person). The choice (``choose_setting``): no more wrong commands than ``settings`` give,
    then the most sentences right, then the fewest repeats. With ``folds`` >= 2 the rule is
    also cross-validated over persons (``cross_validate_choice``). Blocks for the whole sweep.
    """
    unknown = sorted(set(grid) - set(SentenceSettings.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"grid names {unknown}, not [sentences] fields")
    if folds == 1 or folds < 0 or folds > len(persons):
        raise ConfigError(f"--folds {folds}; allowed: 0 (no cross-validation) or 2 .. the "
                          f"number of persons ({len(persons)})")
    manifest = load_manifest(model)
    decision_cfg = profile_decision_config(profile_path, tuple(ds.classes))
    codebook = load_codebook(settings.resolve(settings.codebook, settings_base))
    script = load_script(script_path, codebook)
    with tempfile.TemporaryDirectory(prefix="sentences-sweep-") as tmpdir:
        streams = [prepare_person(manifest, ds, person, settings, codebook, script,
                                  Path(tmpdir), calibration_cycles=calibration_cycles,
                                  calibration_session=calibration_session, variant=variant,
                                  confusion_source=confusion_source, threads=threads)
                   for person in persons]
    names = sorted(grid)
    current = _sweep_row({}, *score_streams(streams, settings, settings_base, decision_cfg,
                                            codebook))
    rows = []
    for values in itertools.product(*(grid[n] for n in names)):
        changed = dict(zip(names, values, strict=True))
        trial = replace(settings, **changed)  # validated by SentenceSettings itself
        row = _sweep_row(changed, *score_streams(streams, trial, settings_base, decision_cfg,
                                                 codebook))
        rows.append(row)
        log(f"  {changed}: {row['sentence_accuracy'] * 100:.1f} % right, "
            f"{row['wrong_command_rate'] * 100:.2f} % wrong, {row['repeat_rate'] * 100:.1f} % "
            f"repeat, {row['missed_rate'] * 100:.1f} % missed")
    out = {"persons": list(persons), "rows": rows, "current": current,
           "choice": choose_setting(rows, current), "grid": dict(grid)}
    if folds:
        out["cross_validation"] = cross_validate_choice(rows, current, folds)
    return out


def _sweep_row(changed: Mapping[str, Any], pooled: Mapping[str, Any],
               per_person: Mapping[str, Mapping[str, int]]) -> dict[str, Any]:
    return {"settings": dict(changed), **{k: pooled[k] for k in (
        "sentences", "sentence_accuracy", "repeat_rate", "wrong_command_rate", "missed_rate",
        "sign_accuracy", "signs_right_rate")}, "per_person": {p: dict(c) for p, c in
                                                             per_person.items()}}


def _rates(counts: Mapping[str, int]) -> dict[str, Any]:
    n = sum(counts.values())
    return {"sentences": n, **{name: counts[k] / n if n else float("nan") for name, k in (
        ("sentence_accuracy", "right"), ("repeat_rate", "repeat"),
        ("wrong_command_rate", "wrong"), ("missed_rate", "missed"))}}


def _rates_of(row: Mapping[str, Any], persons: Sequence[str]) -> dict[str, Any]:
    """A sweep row's rates over ``persons`` only, from its per-person counts."""
    total = {k: sum(row["per_person"][p][k] for p in persons)
             for k in ("right", "wrong", "repeat", "missed")}
    return {"settings": row["settings"], **_rates(total)}


def cross_validate_choice(rows: Sequence[Mapping[str, Any]], current: Mapping[str, Any],
                          folds: int) -> dict[str, Any]:
    """How the sweep's choice does on persons it was not made on.

    The persons (sorted) are dealt into ``folds`` parts; for each part ``choose_setting``
    chooses on the other persons, and the chosen setting and the current one are scored on
    the part. ``chosen`` and ``current`` pool those held-out scores: if ``chosen`` is not
    better than ``current``, the sweep's choice is fitting its persons, not the task.
    """
    persons = sorted(current["per_person"])
    parts = [persons[i::folds] for i in range(folds)]
    held: dict[str, dict[str, int]] = {"chosen": {}, "current": {}}
    out_folds = []
    for part in parts:
        fit = [p for p in persons if p not in part]
        choice = choose_setting([_rates_of(r, fit) for r in rows], _rates_of(current, fit))
        row = next((r for r in rows if r["settings"] == choice["settings"]), current)
        for name, r in (("chosen", row), ("current", current)):
            for k in ("right", "wrong", "repeat", "missed"):
                held[name][k] = held[name].get(k, 0) + sum(r["per_person"][p][k] for p in part)
        out_folds.append({"held_out": part, "choice": dict(choice["settings"]),
                          "held_out_chosen": _rates_of(row, part),
                          "held_out_current": _rates_of(current, part)})
    return {"folds": out_folds, "chosen": _rates(held["chosen"]),
            "current": _rates(held["current"])}


def choose_setting(rows: Sequence[Mapping[str, Any]], current: Mapping[str, Any]
                   ) -> Mapping[str, Any]:
    """The sweep's choice: a wrong command moves a robot, so never more of them than the
    current settings give; among those the most sentences right, then the fewest repeats
    (``current`` when no row does better)."""
    safe = [r for r in rows if r["wrong_command_rate"] <= current["wrong_command_rate"]]

    def key(r: Mapping[str, Any]) -> tuple[float, float]:
        return (r["sentence_accuracy"], -r["repeat_rate"])

    best = max(safe, key=key, default=current)
    return best if key(best) > key(current) else current


def shipped_confusion(model: str | Path, ds: Dataset, persons: Sequence[str], variant: str,
                      threads: int = 2) -> Confusion:
    """The confusion counts of the model as shipped on every window of ``persons`` (the
    numbers behind the export report's cross-subject confusion matrix)."""
    clf = Classifier.from_manifest(model, variant, threads=threads, force=True)
    pred, y, *_ = predict_recordings(clf, ds.select(persons))
    return Confusion.from_predictions(
        y, pred, ds.classes, f"{Path(model).name} {variant} as shipped, every window of "
                             f"{', '.join(persons)} ({ds.root.name})")


def _without_per_person(sweep: Mapping[str, Any]) -> dict[str, Any]:
    """The sweep for its JSON file: the rows' per-person counts (16 persons x hundreds of
    settings) are what the cross-validation section summarises, so they are left out."""
    def strip(row: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in row.items() if k != "per_person"}
    return {**sweep, "rows": [strip(r) for r in sweep["rows"]], "current": strip(sweep["current"]),
            "choice": strip(sweep["choice"])}


def _rate_line(r: Mapping[str, Any]) -> str:
    return (f"{r['sentence_accuracy'] * 100:.1f} % right, {r['wrong_command_rate'] * 100:.2f} % "
            f"wrong, {r['repeat_rate'] * 100:.1f} % repeat")


def confusion_text(conf: Confusion) -> str:
    """JSON with one matrix row per line, so a diff of the file shows which row changed."""
    doc = conf.to_json()
    rows = ",\n".join("    " + json.dumps(r) for r in doc["counts"])
    return (f'{{\n  "labels": {json.dumps(doc["labels"])},\n  "source": '
            f'{json.dumps(doc["source"])},\n  "counts": [\n{rows}\n  ]\n}}\n')


def main(argv: Sequence[str] | None = None,
         prog: str = "python -m export.sentences_eval") -> int:
    """The sentence evaluator's command line (also ``edge-eval --pipeline sentences``)."""
    ap = argparse.ArgumentParser(prog=prog,
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="model folder or its manifest.json")
    ap.add_argument("--dataset", required=True, type=Path,
                    help="root laid out as <person>/<session>/classe_<i>.dat")
    ap.add_argument("--write-confusion", type=Path, metavar="OUT",
                    help="only write the confusion counts of the model as shipped on the "
                         "persons (JSON for sentences.confusion) and exit")
    ap.add_argument("--sentences", type=Path,
                    help="TOML file with the [sentences] section (profiles/sentences/"
                         "emg-signs.toml; default: --profile when it has one)")
    ap.add_argument("--profile", type=Path,
                    help="device profile whose [decision] settings to use")
    ap.add_argument("--script", type=Path, help="sentence script TOML")
    ap.add_argument("--persons", help="comma-separated persons (default: the model's test "
                                      "persons on its own root, else all)")
    ap.add_argument("--include-training-persons", action="store_true",
                    help="also score people the model was trained on: for choosing the "
                         "sentence settings without looking at test people, never a figure")
    ap.add_argument("--calibration-cycles", default="0,1")
    ap.add_argument("--calibration-session")
    ap.add_argument("--variant", default="int8", choices=["int8", "fp32", "baseline"])
    ap.add_argument("--confusion", default="calibration-cv", choices=list(CONFUSION_SOURCES))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write the result as JSON here")
    ap.add_argument("--grid", type=Path,
                    help="TOML [grid] table of [sentences] field = [values]: compare every "
                         "combination on --persons (never the test persons) instead")
    ap.add_argument("--folds", type=int, default=4,
                    help="with --grid: cross-validate the choice over this many parts of "
                         "--persons (0: do not)")
    args = ap.parse_args(argv)
    try:
        if args.write_confusion is None:  # checked before the (slow) dataset is read
            if (args.sentences is None and args.profile is not None
                    and "sentences" in read_toml(args.profile, "profile")):
                args.sentences = args.profile
            missing = [f"--{n}" for n in ("sentences", "profile", "script")
                       if getattr(args, n) is None]
            if missing:
                raise ConfigError(f"{', '.join(missing)} required (unless --write-confusion)")
        manifest = load_manifest(args.model)
        ds = load_dataset(args.dataset, channels=manifest.preprocessing.channels)
        persons = eval_persons(manifest, ds, args.persons.split(",") if args.persons else None,
                               args.include_training_persons, print)
        if args.write_confusion is not None:
            conf = shipped_confusion(args.model, ds, persons, args.variant, args.threads)
            args.write_confusion.write_text(confusion_text(conf))
            print(f"wrote {args.write_confusion}: {conf.source}")
            return 0
        table = read_toml(args.sentences, "sentences settings")
        if "sentences" not in table:
            raise ConfigError(f"{args.sentences} has no [sentences] table")
        settings = sentence_settings_from_dict(table["sentences"])
        cycles = [int(c) for c in args.calibration_cycles.split(",") if c.strip()]
        print(f"sentences: {len(persons)} person(s) of {ds.root}, {args.variant}, "
              f"confusion from {args.confusion}")
        if args.grid is not None:
            grid = read_toml(args.grid, "grid").get("grid", {})
            sweep = sweep_sentences(
                args.model, ds, persons, settings, args.sentences.parent, args.profile,
                args.script, grid, calibration_cycles=cycles,
                calibration_session=args.calibration_session, variant=args.variant,
                confusion_source=args.confusion, threads=args.threads, folds=args.folds)
            print(f"choice: {_rates_of(sweep['choice'], sweep['persons'])}")
            if "cross_validation" in sweep:
                cv = sweep["cross_validation"]
                print(f"cross-validated over {args.folds} parts of the persons: chosen "
                      f"{_rate_line(cv['chosen'])}; current {_rate_line(cv['current'])}")
            if args.json:
                args.json.write_text(json.dumps(_without_per_person(sweep), indent=2,
                                                sort_keys=True) + "\n")
            return 0
        result = evaluate_sentences_per_user(
            args.model, ds, persons, settings, args.sentences.parent, args.profile,
            args.script, calibration_cycles=cycles, calibration_session=args.calibration_session,
            variant=args.variant, confusion_source=args.confusion, threads=args.threads)
    except (GestureEdgeError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    p = result["pooled"]
    print(f"pooled: {p['sentences']} sentences: {p['sentence_accuracy'] * 100:.1f} % right, "
          f"{p['repeat_rate'] * 100:.1f} % repeat, {p['wrong_command_rate'] * 100:.2f} % wrong "
          f"command, {p['missed_rate'] * 100:.1f} % missed; per-sign accuracy "
          f"{p['sign_accuracy'] * 100:.1f} %, every sign right in "
          f"{p['signs_right_rate'] * 100:.1f} % of sentences; spurious events {p['spurious']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def profile_decision_config(profile_path: Path, classes: tuple[str, ...]) -> DecisionConfig:
    """The decision layer's settings a device profile gives for a model with ``classes``:
    its ``[decision]`` and ``[map]`` tables, read as ``edge-run`` reads them."""
    table = read_toml(profile_path, "profile")
    try:
        settings = build("decision", DecisionSettings, table.get("decision", {}))
        map_ = build("map", MapConfig, table.get("map", {}))
        return decision_config(settings, map_, classes)
    except ConfigError as exc:
        raise ConfigError(f"profile {profile_path}: {exc}") from None
