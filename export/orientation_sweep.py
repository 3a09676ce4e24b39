"""``python -m export.orientation_sweep``: how each person wore the armband, and whether the
unsupervised detector finds constructed orientations.

For every person of a root, the model's accuracy on their recordings turned back by each of
the 16 orientations (``edge.orientation``): a person who wore the armband as the training
people did scores best as-worn; one who wore it rotated or reversed scores best under the
orientation that undoes it (an oracle: it uses the labels). People the model was trained on
are marked: their as-worn figure is biased towards as-worn.

``--detect`` also wears each chosen person's recordings in every orientation (constructed,
since the shared people all wore it one way) and runs the label-free detectors on them
(``--method pattern``, the channel pattern of the manifest's template, by default;
``confidence``, the model's confidence): the orientation found under each of the 16 worn,
and the accuracy after undoing it. ``--half`` adds sub-electrode rotations (each channel
the mean of two neighbours' as worn k and k+1 electrodes round).
Windows are taken every ``--stride`` samples (20 by default, to keep the sweep to minutes).

``--cv`` is the leave-one-person-out cross-validation on the manifest's training and
validation people (never its test people) that chose the pattern criterion's softness and
the streaming detector's window counts (``export.orientation_fit.cross_validate``).
``--fit-template`` writes the template, fitted on the manifest's ``fitted_on`` people, into
the model's manifest (``orientation``), as ``edge-export`` does.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.inference import Classifier
from edge.manifest import load_manifest, read_manifest_json, write_manifest
from edge.orientation import (
    MANIFEST_KEY,
    Orientation,
    OrientationDetector,
    all_orientations,
    detect,
    detect_pattern,
    template_of,
)
from export.cli import resolve_root
from export.data import in_mode, load_dataset, windows_of
from export.evaluate import training_persons
from export.orientation_fit import cross_validate, fit_template

#: ``--cv``'s candidates: softness of the minimum over gestures, and the active windows
#: after which the choice is read (0: the whole session).
CV_SOFTNESS = (0.0, 0.5, 1.0, 2.0)
CV_BUDGETS = (400, 800, 1600, 2400, 0)


def sweep(clf: Classifier, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Accuracy under each orientation's ``apply`` (label -> accuracy)."""
    return {o.label(): float((clf.predict_batch(o.apply(x)).argmax(1) == y).mean())
            for o in all_orientations(clf.channels)}


def stream_detect(clf: Classifier, x: np.ndarray, windows_needed: int, every: int
                  ) -> Orientation:
    """What a runtime detector with these settings finds on the stream ``x`` (in order)."""
    det = OrientationDetector(clf.predict_batch, clf.channels, windows_needed, every)
    for window in x:
        if det.observe(window) is not None:
            break
    return det.orientation


#: The detector settings compared by ``--choose`` (windows kept, one active window in every).
CHOICES = ((40, 5), (40, 10), (40, 20), (80, 10))


def choose_settings(clf: Classifier, ds: Any, persons: Sequence[str], stride: int
                    ) -> dict[str, float]:
    """Share of (person, orientation) streams in which each setting finds the orientation.

    Three orientations per person (as-worn, one electrode round, reversed and three round):
    the scores are the same windows permuted whatever the orientation, so a setting fails
    or succeeds on a person in much the same way for all 16; only as-worn's tie margin
    breaks the symmetry."""
    found = {f"{n}x{e}": 0 for n, e in CHOICES}
    total = 0
    worn_set = [Orientation(0, False, clf.channels), Orientation(1, False, clf.channels),
                Orientation(3, True, clf.channels)]
    for p in persons:
        x, _, _ = windows_of(ds.select([p]), clf.preprocessing, stride=stride)
        for worn in worn_set:
            xw = worn.wear(x)
            total += 1
            for n, e in CHOICES:
                found[f"{n}x{e}"] += stream_detect(clf, xw, n, e) == worn
        print(f"  {p}: " + ", ".join(f"{k} {v}/{total}" for k, v in found.items()), flush=True)
    return {k: v / total for k, v in found.items()}


def half_worn(x: np.ndarray, k: int, channels: int) -> np.ndarray:
    """``x`` as worn ``k + 0.5`` electrodes round: each channel the mean of what it records
    worn ``k`` and ``k + 1`` round (a linear stand-in for an electrode between two)."""
    a = Orientation(k % channels, False, channels).wear(x).astype(np.float32)
    b = Orientation((k + 1) % channels, False, channels).wear(x).astype(np.float32)
    return np.round((a + b) / 2).astype(x.dtype)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.orientation_sweep",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="models/emg-raw")
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--variant", default="fp32")
    ap.add_argument("--stride", type=int, default=20)
    ap.add_argument("--persons", help="comma-separated (default: all)")
    ap.add_argument("--detect", help="comma-separated persons to wear in every orientation "
                                     "and detect (default: none; 'test' = the model's test "
                                     "persons)")
    ap.add_argument("--choose", action="store_true",
                    help="compare the streaming detector's settings on the model's training "
                         "people (never its test people), streamed at the manifest's stride")
    ap.add_argument("--method", choices=["pattern", "confidence"], default="pattern",
                    help="--detect: the detector (default %(default)s)")
    ap.add_argument("--half", action="store_true",
                    help="--detect: also sub-electrode rotations k + 0.5")
    ap.add_argument("--cv", action="store_true",
                    help="leave-one-person-out choice of the pattern criterion's settings on "
                         "the model's training + validation people")
    ap.add_argument("--fit-template", action="store_true",
                    help="write the channel-pattern template into the model's manifest")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    manifest = load_manifest(args.model)
    ds = in_mode(load_dataset(resolve_root(args.data), classes=manifest.classes),
                 manifest.preprocessing.mode)
    if args.fit_template:
        fitted = list(manifest.raw["training"]["fitted_on"])
        t = fit_template(ds, fitted, manifest.preprocessing)
        _, raw = read_manifest_json(args.model)
        raw[MANIFEST_KEY] = t.to_dict()
        write_manifest(raw, manifest.folder)
        print(f"wrote the orientation template ({len(t.patterns)} gestures, activity > "
              f"{t.activity:.2f}, fitted on {len(fitted)} people) into {manifest.folder}")
        return 0
    if args.cv:
        pool = sorted(training_persons(manifest))
        res = cross_validate(ds, pool, manifest.preprocessing, CV_SOFTNESS, CV_BUDGETS)
        print(f"leave-one-person-out on {len(pool)} people (windows every {res['stride']} "
              f"samples, in recorded order): found after N active windows (0: all)")
        for soft, row in res["found"].items():
            print(f"  softness {soft}: " + ", ".join(f"{b}: {n}/{len(pool)}"
                                                    for b, n in row.items())
                  + f"   missed (all): {res['missed'][soft]['0']}")
        if args.json:
            args.json.write_text(json.dumps(res, indent=2, sort_keys=True))
        return 0
    clf = Classifier.from_manifest(args.model, args.variant, threads=2, force=True)
    persons = args.persons.split(",") if args.persons else ds.persons
    seen = training_persons(manifest)
    out: dict[str, Any] = {"sweep": {}, "detect": {}}
    if args.choose:
        train = sorted(manifest.raw["training"]["persons"]["train"])
        rates = choose_settings(clf, ds, train, manifest.preprocessing.stride)
        print("windows x every: found " + ", ".join(f"{k} {v * 100:.1f} %"
                                                    for k, v in rates.items()))
        if args.json:
            args.json.write_text(json.dumps({"choose": rates}, indent=2, sort_keys=True))
        return 0
    print("| person | trained on | as-worn | best orientation | best |")
    print("|---|---|---:|---|---:|")
    for p in persons:
        x, y, _ = windows_of(ds.select([p]), manifest.preprocessing, stride=args.stride)
        acc = sweep(clf, x, y)
        best = max(acc, key=lambda k: acc[k])
        out["sweep"][p] = acc
        print(f"| {p} | {'yes' if p in seen else 'no'} | {acc['as-worn'] * 100:.1f} % | "
              f"{best} | {acc[best] * 100:.1f} % |", flush=True)
    same = sum(max(a, key=lambda k: a[k]) == "as-worn" for a in out["sweep"].values())
    print(f"\n{same} of {len(out['sweep'])} people score best as worn")
    if args.detect:
        targets = (manifest.raw["evaluation"]["persons"] if args.detect == "test"
                   else args.detect.split(","))
        template = template_of(manifest.raw, str(args.model))
        if args.method == "pattern" and template is None:
            raise SystemExit(f"{args.model}: the manifest has no orientation template; run "
                             f"with --fit-template first")
        orients = all_orientations(clf.channels)
        print(f"\n{args.method} detector: the orientation found with each of the 16 worn "
              f"(. = found)")
        print("| person | " + " | ".join(o.label() for o in orients) + " | found | "
              "as-worn acc (mean over worn) | auto acc | as recorded |")
        print("|---|" + "---|" * len(orients) + "---:|---:|---:|---:|")
        for p in targets:
            x, y, _ = windows_of(ds.select([p]), manifest.preprocessing, stride=args.stride)
            found, accs_worn, accs_auto = 0, [], []
            rows: list[dict[str, Any]] = []
            worn_cases: list[tuple[str, Orientation | None, np.ndarray]] = [
                (o.label(), o, o.wear(x)) for o in orients]
            if args.half:
                worn_cases += [(f"rot+{k}.5", None, half_worn(x, k, clf.channels))
                               for k in range(clf.channels)]
            for label, worn, xw in worn_cases:
                if args.method == "pattern":
                    assert template is not None
                    got, _ = detect_pattern(template, xw)
                else:
                    got, _ = detect(clf.predict_batch, xw, clf.channels)
                acc_auto = float((clf.predict_batch(got.apply(xw)).argmax(1) == y).mean())
                rows.append({"worn": label, "detected": got.label(),
                             "accuracy_auto": acc_auto})
                if worn is None:
                    continue
                found += got == worn
                accs_worn.append(float((clf.predict_batch(xw).argmax(1) == y).mean()))
                accs_auto.append(acc_auto)
            oracle = float((clf.predict_batch(x).argmax(1) == y).mean())
            out["detect"][p] = {"found": found, "of": len(orients), "cases": rows,
                                "as_worn_mean": float(np.mean(accs_worn)),
                                "auto_mean": float(np.mean(accs_auto)), "oracle": oracle}
            cells = ["." if r["detected"] == r["worn"] else str(r["detected"])
                     for r in rows[:len(orients)]]
            print(f"| {p} | " + " | ".join(cells) + f" | {found}/{len(orients)} | "
                  f"{np.mean(accs_worn) * 100:.1f} % | {np.mean(accs_auto) * 100:.1f} % | "
                  f"{oracle * 100:.1f} % |", flush=True)
        if args.half:
            print("\nsub-electrode rotations (worn k + 0.5): detected, accuracy after undoing")
            for p in targets:
                half = out["detect"][p]["cases"][len(orients):]
                print(f"  {p}: " + ", ".join(f"{r['worn']} -> {r['detected']} "
                                              f"{r['accuracy_auto'] * 100:.0f} %"
                                              for r in half))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
