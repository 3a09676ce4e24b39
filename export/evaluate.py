"""``edge-eval``: accuracy of a model folder on any root of recordings.

Protocols
---------
``cross-subject``
    The model as shipped, tested on every session of every person under the root.
    ``--orientation as-worn`` (default) uses the channels as recorded. Otherwise the
    armband's orientation of each person is first found without labels and undone before
    the model; the detected orientation per person is reported. ``auto`` scores all of the
    person's windows (every fourth: what a detector knows after a session of use) by the
    channel pattern of the manifest's template (``edge.orientation.detect_pattern``);
    ``stream`` feeds them in recorded order to the runtime's ``PatternDetector`` (first
    decision after 20 s of activity, revised until 60 s; every window is scored with the
    orientation the detector held when it arrived, as the runtime would);
    ``confidence`` is the older criterion, the model's own confidence
    (``edge.orientation.detect``, by the variant being scored). ``--worn LABEL`` first
    wears every recording in a constructed orientation (``rot+2``, ``reversed rot+3``...):
    the shared people all wore the armband alike.
``per-user``
    For each person, adapt the model with ``edge-calibrate``'s method on calibration data,
    then test on the rest: with several sessions, calibrate on ``--calibration-session``
    (default: the one session whose name starts with ``train``) and test on the others;
    with a single session (the shared set has only ``training0``, four cycles), calibrate
    on ``--calibration-cycles`` (default 0,1) and test on the remaining cycles.

Every protocol runs fp32, int8 and the baseline through ``edge.inference.Classifier``, the
runtime's own code path. When the root is the model's training root, the people the model
was trained or validated on are left out (their figures would not be honest), unless
``--include-training-persons`` is given.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from edge.adaptation import ADAPT_METHODS, DEFAULT_SECONDS, adapted, resolve_method
from edge.decision import DecisionConfig, DecisionLayer
from edge.errors import ConfigError, DatasetError, GestureEdgeError
from edge.inference import Classifier
from edge.manifest import Manifest, load_manifest
from edge.orientation import (
    ChannelTemplate,
    Orientation,
    PatternDetector,
    detect,
    detect_pattern,
    template_of,
)
from edge.preprocess import sliding_windows
from export.calibrate import METHODS, CalibrationConfig, calibrate
from export.data import Dataset, Recording, first_seconds, in_mode, load_dataset, windows_of
from export.metrics import merge_scores, scores, trial_scores
from export.train import Log

VARIANTS = ("fp32", "int8", "baseline")
ORIENTATIONS = ("as-worn", "auto", "stream", "confidence")
#: ``--orientation auto`` votes on every ``AUTO_EVERY``-th window of the person (neighbouring
#: windows overlap by 90 %; a quarter of them carries the same information at a quarter of
#: the 16-fold cost).
AUTO_EVERY = 4
#: What ``edge-eval --pipeline`` evaluates: EMG windows (``emg``, also ``windows``), the hand
#: models (``landmarks``, ``photos``: export.hands_eval), motion-history models (``mhi``:
#: export.mhi_eval) or sign sentences (``sentences``: export.sentences_eval).
PIPELINES = ("emg", "windows", "landmarks", "photos", "mhi", "sentences")


def predict_recordings(clf: Classifier, recordings: Sequence[Recording], batch: int = 4096,
                       orientation: Orientation | Sequence[Orientation] | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted and true labels, person and recording id of every window (at the
    manifest's stride), after undoing ``orientation`` when given (one for all windows, or
    one per window: what a streaming detector held when each arrived)."""
    x, y, ids = windows_of(recordings, clf.preprocessing)
    if isinstance(orientation, Orientation):
        x = orientation.apply(x)
    elif orientation is not None:
        x = apply_each(x, orientation)
    preds = [clf.predict_batch(x[i:i + batch]).argmax(1) for i in range(0, len(x), batch)]
    pred = np.concatenate(preds) if preds else np.empty(0, np.int64)
    persons = np.array([recordings[i].person for i in ids])
    return pred, y, persons, ids


def apply_each(x: np.ndarray, orientations: Sequence[Orientation]) -> np.ndarray:
    """Window ``i`` of ``x`` turned back by ``orientations[i]``."""
    if len(orientations) != len(x):
        raise ValueError(f"{len(orientations)} orientations for {len(x)} windows")
    out = np.empty_like(x)
    for o in set(orientations):
        sel = np.fromiter((q == o for q in orientations), bool, len(x))
        out[sel] = o.apply(x[sel])
    return out


def stream_orientations(template: ChannelTemplate, x: np.ndarray
                        ) -> tuple[list[Orientation], dict[str, Any]]:
    """Feed ``x`` in order to a ``PatternDetector`` with its defaults: the orientation it
    applied to each window (the one held when the window arrived, as the runtime applies
    it), and its diagnostics at the end."""
    det = PatternDetector(template)
    held = []
    for w in x:
        det.observe(w)
        held.append(det.orientation)
    info = det.diagnostics()
    info["scores"] = det.scores()
    return held, info


def detect_orientation(clf: Classifier, recordings: Sequence[Recording], mode: str = "auto"
                       ) -> tuple[Orientation | list[Orientation], dict[str, Any]]:
    """The orientation found on ``recordings`` with no labels, and how it was found.

    ``auto``: ``detect_pattern`` on every ``AUTO_EVERY``-th window. ``stream``: the windows
    go to a ``PatternDetector`` one by one at the manifest's stride, as the runtime's would;
    the result is then one orientation per window (``info["orientation"]`` is the last).
    ``confidence``: ``edge.orientation.detect`` (the model's confidence) on every
    ``AUTO_EVERY``-th window. A ``ConfigError`` when the pattern criterion is asked of a
    model whose manifest has no template."""
    x, _, _ = windows_of(recordings, clf.preprocessing)
    if mode == "confidence":
        found, table = detect(clf.predict_batch, x[::AUTO_EVERY], clf.channels)
        return found, {"orientation": found.to_dict(), "decided": bool(table),
                       "scores": table, "windows": len(x[::AUTO_EVERY]), "method": mode}
    template = template_of(clf.manifest.raw, str(clf.manifest.path))
    if template is None:
        raise ConfigError(f"{clf.manifest.path}: no orientation template in the manifest; "
                          f"add one with `python -m export.orientation_sweep --model "
                          f"{clf.manifest.folder} --data DATA --fit-template`, or use "
                          f"--orientation confidence")
    if mode == "auto":
        found, table = detect_pattern(template, x[::AUTO_EVERY])
        return found, {"orientation": found.to_dict(), "decided": bool(table),
                       "scores": table, "windows": len(x[::AUTO_EVERY]),
                       "method": "channel-pattern"}
    held, info = stream_orientations(template, x)
    info["stream_windows"] = len(x)
    return held, info


def training_persons(manifest: Manifest) -> set[str]:
    persons = manifest.raw.get("training", {}).get("persons", {})
    return set(persons.get("train", [])) | set(persons.get("validation", []))


def is_training_root(manifest: Manifest, root: Path) -> bool:
    """Whether ``root`` is the folder the model was trained from.

    Compared by resolved path, or by the dataset-relative name (e.g.
    ``myo-armband-dataset/PreTrainingDataset``) so a fresh clone with the shared data in
    another place still recognises it. Another root whose people reuse the names (the held-
    back evaluation set calls its people Female0... too) is not mistaken for it.
    """
    training = manifest.raw.get("training", {})
    here = root.resolve()
    if training.get("root") and Path(training["root"]).resolve() == here:
        return True
    name = training.get("root_name")
    return bool(name) and here.as_posix().endswith("/" + str(name).strip("/"))


def eval_persons(manifest: Manifest, ds: Dataset, persons: Sequence[str] | None,
                 include_training: bool, log: Log) -> list[str]:
    """Persons to test: all of the root, minus the model's training people on its own root."""
    chosen = list(persons) if persons else ds.persons
    unknown = sorted(set(chosen) - set(ds.persons))
    if unknown:
        raise DatasetError(f"{ds.root}: person(s) {unknown} not found; have {ds.persons}")
    same_root = is_training_root(manifest, ds.root)
    if same_root and not include_training:
        seen = training_persons(manifest)
        left_out = sorted(set(chosen) & seen)
        chosen = [p for p in chosen if p not in seen]
        if left_out:
            log(f"note: {ds.root} is the model's training root; leaving out its "
                f"{len(left_out)} training/validation person(s) {left_out}")
    if not chosen:
        raise DatasetError(f"{ds.root}: no person left to evaluate (all were used in training); "
                           f"pass --include-training-persons to score them anyway")
    return chosen


def check_classes(manifest: Manifest, ds: Dataset) -> None:
    if tuple(ds.classes) != tuple(manifest.classes):
        raise ConfigError(f"the dataset's classes {list(ds.classes)} differ from the model's "
                          f"{list(manifest.classes)}; cross-subject needs the same gesture set "
                          f"(use --protocol per-user to calibrate a new one)")


def evaluate_cross_subject(model: str | Path, ds: Dataset, persons: Sequence[str],
                           variants: Sequence[str] = VARIANTS, threads: int = 2,
                           orientation: str = "as-worn", adaptation: str = "none",
                           adapt_seconds: float = DEFAULT_SECONDS) -> dict[str, dict[str, Any]]:
    """Scores of every variant on ``persons`` of ``ds``, all their sessions.

    ``orientation`` is one of ``ORIENTATIONS`` (see the module's protocols); unless
    ``as-worn``, every variant's result has ``orientation``: per person, what was found.
    ``adaptation`` (``edge.adaptation.ADAPT_METHODS``; ``model``: the manifest's choice)
    re-estimates each person's normalisation on the first ``adapt_seconds`` of their stream
    (recorded order, channels turned back as found, no labels) and scores every window of
    theirs with it; each variant's result then has ``adaptation``."""
    if orientation not in ORIENTATIONS:
        raise ConfigError(f"orientation: {orientation!r} is not one of {list(ORIENTATIONS)}")
    manifest = load_manifest(model)
    adaptation = resolve_adaptation(manifest, adaptation)
    template = template_of(manifest.raw) if adaptation != "none" else None
    check_classes(manifest, ds)
    out: dict[str, dict[str, Any]] = {}
    preds: dict[str, np.ndarray] = {}
    # The pattern criterion uses no model output: found once, used for every variant.
    shared: dict[str, tuple[Any, dict[str, Any]]] = {}
    for v in variants:
        clf = Classifier.from_manifest(model, v, threads=threads, force=True)
        found: dict[str, Any] = {}
        parts = []
        for person in persons:
            recs = ds.select([person])
            turn: Any = None
            if orientation == "confidence":
                turn, found[person] = detect_orientation(clf, recs, orientation)
            elif orientation != "as-worn":
                if person not in shared:
                    shared[person] = detect_orientation(clf, recs, orientation)
                turn, found[person] = shared[person]
            base = clf.preprocessing
            if adaptation != "none":
                head = first_seconds(recs, base, adapt_seconds)
                last = turn if turn is None or isinstance(turn, Orientation) else turn[-1]
                clf.preprocessing = adapted(base, head if last is None else last.apply(head),
                                            adaptation, template)
            try:
                parts.append(predict_recordings(clf, recs, orientation=turn))
            finally:
                clf.preprocessing = base
        pred, y, pers = (np.concatenate([p[i] for p in parts]) for i in range(3))
        # Recording ids restart at 0 for each person; make them unique across persons.
        ids = np.concatenate([p[3] + len(ds.recordings) * n for n, p in enumerate(parts)])
        preds[v] = pred
        out[v] = scores(y, pred, pers, len(ds.classes))
        out[v]["per_trial"] = trial_scores(y, pred, pers, ids, len(ds.classes))
        out[v]["fit"] = clf.entry.fit
        if orientation != "as-worn":
            out[v]["orientation"] = found
        if adaptation != "none":
            out[v]["adaptation"] = {"method": adaptation, "seconds": adapt_seconds}
    if "fp32" in preds and "int8" in preds:
        out["int8"]["agreement_with_fp32"] = float((preds["fp32"] == preds["int8"]).mean())
    return out


def resolve_adaptation(manifest: Manifest, adaptation: str) -> str:
    """``adaptation`` checked; ``model`` becomes the method the manifest records."""
    return resolve_method(manifest.raw, adaptation, f"{manifest.path}: --adaptation")


#: Seconds of the person's rest recording replayed before each gesture for ``onset_timing``:
#: long enough to fill the decision layer's vote and counter with rest.
REST_LEAD_S = 2.0


def onset_timing(clf: Classifier, ds: Dataset, persons: Sequence[str],
                 decision: DecisionConfig | None = None,
                 orientations: Mapping[str, Orientation] | None = None) -> dict[str, Any]:
    """Time from a gesture's onset to its first correct command, on replayed recordings.

    For every gesture recording (not the rest class, class 0) of every person: the last
    ``REST_LEAD_S`` of the same cycle's rest recording, then the gesture recording, as one
    stream; onset is the gesture recording's first sample (the dataset's recordings start
    with the gesture). Windows at the manifest's stride go through ``clf`` and an
    ``edge.decision.DecisionLayer`` (``decision``, default: its defaults with class 0 as
    rest), each stamped with its newest sample's time. A trial that never fires its own
    gesture is counted in ``missed``; one that first fires another counts in ``wrong_first``.
    """
    pre = clf.preprocessing
    cfg = decision or DecisionConfig(labels=tuple(ds.classes), rest=(ds.classes[0],))
    layer = DecisionLayer(cfg)
    lead = round(REST_LEAD_S * pre.sample_rate_hz)
    latencies_ms: list[float] = []
    missed = wrong_first = trials = 0
    for person in persons:
        recs = ds.select([person])
        rest = {(r.session, r.cycle): r for r in recs if r.label == 0}
        for rec in recs:
            if rec.label == 0 or (rec.session, rec.cycle) not in rest:
                continue
            trials += 1
            stream = np.concatenate([rest[(rec.session, rec.cycle)].data[-lead:], rec.data])
            onset = len(stream) - len(rec.data)
            windows = sliding_windows(stream, pre.window, pre.stride)
            if orientations is not None and person in orientations:
                windows = orientations[person].apply(windows)
            probs = clf.predict_batch(windows)
            layer.reset()
            first: str | None = None
            for i, p in enumerate(probs):
                end = i * pre.stride + pre.window            # one past the newest sample
                verdict = layer.update(round(end / pre.sample_rate_hz * 1e9), p)
                if verdict.fire is None or end <= onset:
                    continue
                first = first or verdict.fire
                if verdict.fire == ds.classes[rec.label]:
                    latencies_ms.append((end - onset) / pre.sample_rate_hz * 1000.0)
                    break
            else:
                missed += 1
            wrong_first += first is not None and first != ds.classes[rec.label]
    lat = np.asarray(latencies_ms)
    return {"trials": trials, "missed": missed, "wrong_first": int(wrong_first),
            "median_ms": float(np.median(lat)) if len(lat) else float("nan"),
            "p90_ms": float(np.percentile(lat, 90)) if len(lat) else float("nan"),
            "rest_lead_s": REST_LEAD_S}


#: The orientations ``evaluate_orientations`` wears the test people in by default: as
#: recorded, one electrode round, reversed and three round (three, to keep the export's
#: evaluation within minutes: each costs six cross-subject evaluations).
WORN_DEFAULT = ((0, False), (1, False), (3, True))


def worn_dataset(ds: Dataset, orientation: Orientation) -> Dataset:
    """``ds`` with every recording's channels as a wearer in ``orientation`` records them."""
    recs = [replace(r, data=orientation.wear(r.data)) for r in ds.recordings]
    return Dataset(root=ds.root, classes=ds.classes, recordings=recs)


def evaluate_orientations(model: str | Path, ds: Dataset, persons: Sequence[str],
                          worn: Sequence[tuple[int, bool]] = WORN_DEFAULT,
                          variants: Sequence[str] = ("fp32", "int8"), threads: int = 2
                          ) -> dict[str, Any]:
    """Cross-subject scores with the test people's recordings worn in each of ``worn``
    (constructed: channels permuted), for every ``--orientation`` mode.

    Returns ``{label: {mode: result, ..., "found": {mode: {variant: n}}}}`` where ``found``
    counts the persons whose detected orientation is the one they were worn in."""
    out: dict[str, Any] = {}
    channels = load_manifest(model).preprocessing.channels
    for k, rev in worn:
        o = Orientation(k, rev, channels)
        wds = worn_dataset(ds, o)
        res = {mode: evaluate_cross_subject(model, wds, persons, variants, threads, mode)
               for mode in ORIENTATIONS}
        res["found"] = {mode: {v: sum(d["orientation"]["label"] == o.label()
                                      for d in res[mode][v]["orientation"].values())
                               for v in variants} for mode in ORIENTATIONS[1:]}
        out[o.label()] = res
    return out


def split_for_person(ds: Dataset, person: str, calibration_session: str | None,
                     calibration_cycles: Sequence[int]) -> tuple[list[Recording], list[Recording],
                                                                 str]:
    """Calibration and test recordings of ``person`` and a description of the protocol."""
    sessions = ds.sessions(person)
    if len(sessions) > 1:
        cal = calibration_session
        if cal is None:
            train_like = [s for s in sessions if s.lower().startswith("train")]
            if len(train_like) != 1:
                raise ConfigError(f"{person} has sessions {sessions}: pass "
                                  f"--calibration-session to name the calibration one")
            cal = train_like[0]
        if cal not in sessions:
            raise ConfigError(f"{person}: no session {cal!r}; has {sessions}")
        return (ds.select([person], [cal]),
                ds.select([person], [s for s in sessions if s != cal]),
                f"calibrate on session {cal}, test on {[s for s in sessions if s != cal]}")
    if calibration_session is not None and calibration_session not in sessions:
        raise ConfigError(f"{person}: no session {calibration_session!r}; has {sessions}")
    cycles = ds.cycles(person, sessions[0])
    cal_c = [c for c in cycles if c in set(calibration_cycles)]
    test_c = [c for c in cycles if c not in set(calibration_cycles)]
    if not cal_c or not test_c:
        raise ConfigError(f"{person}/{sessions[0]} has cycles {cycles}: calibration cycles "
                          f"{list(calibration_cycles)} leave nothing to calibrate or to test")
    return (ds.select([person], sessions, cal_c), ds.select([person], sessions, test_c),
            f"single session {sessions[0]}: calibrate on cycles {cal_c}, test on cycles {test_c}")


def evaluate_per_user(model: str | Path, ds: Dataset, persons: Sequence[str],
                      calibration_session: str | None = None,
                      calibration_cycles: Sequence[int] = (0, 1),
                      variants: Sequence[str] = VARIANTS, log: Log = print,
                      threads: int = 2, method: str = CalibrationConfig.method
                      ) -> dict[str, Any]:
    """Per-user scores: calibrate each person with edge-calibrate's method, then test."""
    manifest = load_manifest(model)
    parts: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    agreements: list[float] = []
    protocols: dict[str, str] = {}
    unfit: list[str] = []
    with tempfile.TemporaryDirectory(prefix="edge-eval-") as tmp:
        for person in persons:
            cal, test, protocol = split_for_person(ds, person, calibration_session,
                                                   calibration_cycles)
            protocols[person] = protocol
            folder = calibrate(manifest, cal, ds.classes, Path(tmp) / person,
                               CalibrationConfig(method=method, threads=threads),
                               log=lambda s: None)
            preds: dict[str, np.ndarray] = {}
            for v in variants:
                clf = Classifier.from_manifest(folder.out, v, threads=threads, force=True)
                pred, y, pers, ids = predict_recordings(clf, test)
                preds[v] = pred
                parts[v].append(scores(y, pred, pers, len(ds.classes)))
                parts[v][-1]["per_trial"] = trial_scores(y, pred, pers, ids, len(ds.classes))
            if not folder.manifest["models"]["int8"]["fit"]:
                unfit.append(person)
            if "fp32" in preds and "int8" in preds:
                agreements.append(float((preds["fp32"] == preds["int8"]).mean()))
            log(f"  {person}: " + ", ".join(
                f"{v} {parts[v][-1]['mean'] * 100:.1f} %" for v in variants) + f"  ({protocol})")
    out: dict[str, Any] = {v: merge_scores(p) for v, p in parts.items()}
    if agreements:
        out["int8"]["agreement_with_fp32"] = float(np.mean(agreements))
        out["int8"]["unfit_after_calibration"] = unfit
    out["protocols"] = protocols
    return out


def format_tables(result: dict[str, Any], classes: Sequence[str]) -> str:
    """Readable per-person table and confusion matrices."""
    variants = [v for v in VARIANTS if v in result]
    persons = sorted({p for v in variants for p in result[v]["per_person"]})
    lines = ["person        " + "".join(f"{v:>10}" for v in variants)]
    for p in persons:
        lines.append(f"{p:<14}" + "".join(
            f"{result[v]['per_person'].get(p, float('nan')) * 100:9.1f}%" for v in variants))
    lines.append(f"{'mean':<14}" + "".join(f"{result[v]['mean'] * 100:9.1f}%" for v in variants))
    lines.append(f"{'min':<14}" + "".join(f"{result[v]['min'] * 100:9.1f}%" for v in variants))
    if all("per_trial" in result[v] for v in variants):
        lines.append(f"{'per trial':<14}" + "".join(
            f"{result[v]['per_trial']['mean'] * 100:9.1f}%" for v in variants)
            + "  (majority over each recording)")
    if all("onset_to_command" in result[v] for v in variants):
        lines.append("onset to first correct command: " + ", ".join(
            f"{v} median {result[v]['onset_to_command']['median_ms']:.0f} ms, p90 "
            f"{result[v]['onset_to_command']['p90_ms']:.0f} ms, missed "
            f"{result[v]['onset_to_command']['missed']}/"
            f"{result[v]['onset_to_command']['trials']}" for v in variants))
    if all("orientation" in result[v] for v in variants):
        lines += ["", "detected orientation (no labels)",
                  "person        " + "".join(f"{v:>18}" for v in variants)]
        for p in persons:
            found = [result[v]["orientation"][p] for v in variants]
            lines.append(f"{p:<14}" + "".join(
                f"{f['orientation']['label'] + ('' if f['decided'] else ' (undecided)'):>18}"
                for f in found))
    if "int8" in result and "agreement_with_fp32" in result["int8"]:
        lines.append(f"int8/fp32 agreement {result['int8']['agreement_with_fp32'] * 100:.2f} %")
    short = [c[:6] for c in classes]
    for v in variants:
        cm = np.asarray(result[v]["confusion"])
        lines += ["", f"confusion matrix, {v} (rows: true, columns: predicted)",
                  "        " + "".join(f"{s:>8}" for s in short)]
        for i, row in enumerate(cm):
            lines.append(f"{short[i]:<8}" + "".join(f"{n:8d}" for n in row))
    return "\n".join(lines)


def _parse_cycles(text: str) -> list[int]:
    try:
        return [int(c) for c in text.split(",") if c.strip()]
    except ValueError as exc:
        raise ConfigError(f"--calibration-cycles: expected e.g. 0,1 got {text!r}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--pipeline", choices=PIPELINES, default="emg")
    known, rest = pre.parse_known_args(argv)
    if known.pipeline == "mhi":  # the motion-history gesture models: export.mhi_eval
        from export.mhi_eval import main as mhi_main

        return mhi_main(rest)
    if known.pipeline == "sentences":  # every other argument goes to the sentence evaluator
        from export.sentences_eval import main as sentences_main

        return sentences_main(rest, prog="edge-eval --pipeline sentences")
    if known.pipeline in ("landmarks", "photos"):  # the hand models: export.hands_eval
        from export.hands_eval import main as hands_main

        return hands_main(argv)
    ap = argparse.ArgumentParser(prog="edge-eval", description=__doc__.split("\n")[0])
    ap.add_argument("--pipeline", choices=PIPELINES, default="emg",
                    help="emg (default; also 'windows'): per-window accuracy of an EMG model;"
                         " landmarks or photos: a hand model (export.hands_eval); mhi: a"
                         " motion-history model (export.mhi_eval); sentences: sign sentences"
                         " (see `edge-eval --pipeline sentences --help`)")
    ap.add_argument("--model", required=True, help="model folder or its manifest.json")
    ap.add_argument("--dataset", required=True, type=Path,
                    help="root laid out as <person>/<session>/classe_<i>.dat of raw EMG (a "
                         "smoothed-mode model is scored on their smoothed stream, derived with "
                         "the simulated armband's envelope)")
    ap.add_argument("--protocol", required=True, choices=["per-user", "cross-subject"])
    ap.add_argument("--calibration-session", help="per-user: session to calibrate on")
    ap.add_argument("--orientation", choices=list(ORIENTATIONS), default="as-worn",
                    help="cross-subject: as-worn uses the channels as recorded; auto finds "
                         "each person's armband orientation from their unlabelled windows "
                         "(the channel pattern of the manifest's template) and undoes it; "
                         "stream does so with the runtime's streaming detector, window by "
                         "window; confidence uses the model's confidence instead (default "
                         "%(default)s)")
    ap.add_argument("--worn", default="as-worn",
                    help="cross-subject: first wear every recording in this constructed "
                         "orientation (as-worn, rot+K, reversed, reversed rot+K; default "
                         "%(default)s): the recordings' channels are permuted as a wearer "
                         "in that orientation would record them")
    ap.add_argument("--adaptation", choices=["model", *ADAPT_METHODS], default="none",
                    help="cross-subject: re-estimate each person's input normalisation on "
                         "the first --adapt-seconds of their stream, no labels (gain, channel,"
                         " channel-half; model: the choice the manifest records; default "
                         "%(default)s)")
    ap.add_argument("--adapt-seconds", type=float, default=DEFAULT_SECONDS,
                    help="cross-subject: seconds of each person's stream to adapt on "
                         "(default %(default)g)")
    ap.add_argument("--calibration-cycles", default="0,1",
                    help="per-user on single-session persons: cycles to calibrate on "
                         "(default 0,1; the rest are tested)")
    ap.add_argument("--calibration-method", choices=list(METHODS),
                    default=CalibrationConfig.method,
                    help="per-user: how edge-calibrate adapts the CRNN (default %(default)s)")
    ap.add_argument("--timing", action="store_true",
                    help="cross-subject: also the time from a gesture's onset to its first "
                         "correct command (replayed rest + gesture, default decision layer)")
    ap.add_argument("--persons", help="comma-separated persons (default: all)")
    ap.add_argument("--include-training-persons", action="store_true",
                    help="also score people the model was trained on (not an honest figure)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    log: Log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    try:
        manifest = load_manifest(args.model)
        resolve_adaptation(manifest, args.adaptation)   # before the data: a clean error
        classes = manifest.classes if args.protocol == "cross-subject" else None
        # A model of the smoothed mode is scored on the raw recordings' smoothed-mode stream,
        # derived as the armband simulator derives it (export.data.in_mode).
        ds = in_mode(load_dataset(args.dataset, classes=classes,
                                  channels=manifest.preprocessing.channels),
                     manifest.preprocessing.mode)
        worn = Orientation.from_label(args.worn, manifest.preprocessing.channels)
        if not worn.is_identity:
            ds = worn_dataset(ds, worn)
        persons = eval_persons(manifest, ds, args.persons.split(",") if args.persons else None,
                               args.include_training_persons, log)
        log(f"{args.protocol}: {len(persons)} person(s) of {ds.root}")
        if args.protocol == "cross-subject":
            result: dict[str, Any] = evaluate_cross_subject(
                args.model, ds, persons, threads=args.threads, orientation=args.orientation,
                adaptation=args.adaptation, adapt_seconds=args.adapt_seconds)
            adapt = ("" if args.adaptation == "none" else
                     f", adaptation {result['fp32']['adaptation']['method']} on the first "
                     f"{args.adapt_seconds:g} s")
            result["protocols"] = {p: f"model as shipped, all sessions, worn {args.worn}, "
                                      f"orientation {args.orientation}{adapt}" for p in persons}
            result["worn"] = worn.to_dict()
            if args.timing:
                for v in VARIANTS:
                    clf = Classifier.from_manifest(args.model, v, threads=args.threads,
                                                   force=True)
                    # With a detector, each person's (last) detected orientation is undone.
                    found = result[v].get("orientation")
                    turn = None if found is None else {
                        p: Orientation(f["orientation"]["rotation"],
                                       f["orientation"]["reversed"], clf.channels)
                        for p, f in found.items()}
                    result[v]["onset_to_command"] = onset_timing(clf, ds, persons,
                                                                 orientations=turn)
        else:
            result = evaluate_per_user(args.model, ds, persons, args.calibration_session,
                                       _parse_cycles(args.calibration_cycles), log=log,
                                       threads=args.threads, method=args.calibration_method)
    except GestureEdgeError as exc:
        print(f"edge-eval: {exc}", file=sys.stderr)
        return 2
    result["protocol"] = args.protocol
    result["dataset"] = str(args.dataset)
    result["model"] = str(args.model)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        print(format_tables(result, ds.classes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
