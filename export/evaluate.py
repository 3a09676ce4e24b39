"""``edge-eval``: accuracy of a model folder on any root of recordings.

Protocols
---------
``cross-subject``
    The model as shipped, tested on every session of every person under the root.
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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.errors import ConfigError, DatasetError, GestureEdgeError
from edge.inference import Classifier
from edge.manifest import Manifest, load_manifest
from export.calibrate import METHODS, CalibrationConfig, calibrate
from export.data import Dataset, Recording, load_dataset, windows_of
from export.metrics import merge_scores, scores
from export.train import Log

VARIANTS = ("fp32", "int8", "baseline")
PIPELINES = ("windows", "sentences")


def predict_recordings(clf: Classifier, recordings: Sequence[Recording],
                       batch: int = 4096) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted and true labels and person of every window (at the manifest's stride)."""
    x, y, ids = windows_of(recordings, clf.preprocessing)
    preds = [clf.predict_batch(x[i:i + batch]).argmax(1) for i in range(0, len(x), batch)]
    pred = np.concatenate(preds) if preds else np.empty(0, np.int64)
    persons = np.array([recordings[i].person for i in ids])
    return pred, y, persons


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
                           variants: Sequence[str] = VARIANTS,
                           threads: int = 2) -> dict[str, dict[str, Any]]:
    """Scores of every variant on ``persons`` of ``ds``, all their sessions."""
    manifest = load_manifest(model)
    check_classes(manifest, ds)
    recs = ds.select(persons)
    out: dict[str, dict[str, Any]] = {}
    preds: dict[str, np.ndarray] = {}
    for v in variants:
        clf = Classifier.from_manifest(model, v, threads=threads, force=True)
        pred, y, pers = predict_recordings(clf, recs)
        preds[v] = pred
        out[v] = scores(y, pred, pers, len(ds.classes))
        out[v]["fit"] = clf.entry.fit
    if "fp32" in preds and "int8" in preds:
        out["int8"]["agreement_with_fp32"] = float((preds["fp32"] == preds["int8"]).mean())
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
                pred, y, pers = predict_recordings(clf, test)
                preds[v] = pred
                parts[v].append(scores(y, pred, pers, len(ds.classes)))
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
    # ``--pipeline sentences`` hands every other argument to the sentence evaluator.
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--pipeline", choices=PIPELINES, default="windows")
    known, rest = pre.parse_known_args(argv)
    if known.pipeline == "sentences":
        from export.sentences_eval import main as sentences_main

        return sentences_main(rest, prog="edge-eval --pipeline sentences")
    ap = argparse.ArgumentParser(prog="edge-eval", description=__doc__.split("\n")[0])
    ap.add_argument("--pipeline", choices=PIPELINES, default="windows",
                    help="windows: per-window accuracy (this command's protocols); sentences:"
                         " sign sentences through the sentence layer (export.sentences_eval;"
                         " see `edge-eval --pipeline sentences --help`)")
    ap.add_argument("--model", required=True, help="model folder or its manifest.json")
    ap.add_argument("--dataset", required=True, type=Path,
                    help="root laid out as <person>/<session>/classe_<i>.dat")
    ap.add_argument("--protocol", required=True, choices=["per-user", "cross-subject"])
    ap.add_argument("--calibration-session", help="per-user: session to calibrate on")
    ap.add_argument("--calibration-cycles", default="0,1",
                    help="per-user on single-session persons: cycles to calibrate on "
                         "(default 0,1; the rest are tested)")
    ap.add_argument("--calibration-method", choices=list(METHODS),
                    default=CalibrationConfig.method,
                    help="per-user: how edge-calibrate adapts the CRNN (default %(default)s)")
    ap.add_argument("--persons", help="comma-separated persons (default: all)")
    ap.add_argument("--include-training-persons", action="store_true",
                    help="also score people the model was trained on (not an honest figure)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    log: Log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    try:
        manifest = load_manifest(args.model)
        classes = manifest.classes if args.protocol == "cross-subject" else None
        ds = load_dataset(args.dataset, classes=classes,
                          channels=manifest.preprocessing.channels)
        persons = eval_persons(manifest, ds, args.persons.split(",") if args.persons else None,
                               args.include_training_persons, log)
        log(f"{args.protocol}: {len(persons)} person(s) of {ds.root}")
        if args.protocol == "cross-subject":
            result: dict[str, Any] = evaluate_cross_subject(args.model, ds, persons,
                                                            threads=args.threads)
            result["protocols"] = {p: "model as shipped, all sessions" for p in persons}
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
