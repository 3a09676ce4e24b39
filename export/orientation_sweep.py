"""``python -m export.orientation_sweep``: how each person wore the armband, and whether the
unsupervised detector finds constructed orientations.

For every person of a root, the model's accuracy on their recordings turned back by each of
the 16 orientations (``edge.orientation``): a person who wore the armband as the training
people did scores best as-worn; one who wore it rotated or reversed scores best under the
orientation that undoes it (an oracle: it uses the labels). People the model was trained on
are marked: their as-worn figure is biased towards as-worn.

``--detect`` also wears each chosen person's recordings in every orientation (constructed,
since the shared people all wore it one way) and runs the label-free detector on them:
how often it finds the orientation, and the accuracy after undoing what it found.
Windows are taken every ``--stride`` samples (20 by default, to keep the sweep to minutes).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.inference import Classifier
from edge.manifest import load_manifest
from edge.orientation import Orientation, OrientationDetector, all_orientations, detect
from export.cli import resolve_root
from export.data import load_dataset, windows_of
from export.evaluate import training_persons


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
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    manifest = load_manifest(args.model)
    clf = Classifier.from_manifest(args.model, args.variant, threads=2, force=True)
    ds = load_dataset(resolve_root(args.data), classes=manifest.classes)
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
        print("\n| person | found | of | as-worn acc (mean over worn) | auto acc | oracle |")
        print("|---|---:|---:|---:|---:|---:|")
        for p in targets:
            x, y, _ = windows_of(ds.select([p]), manifest.preprocessing, stride=args.stride)
            found, accs_worn, accs_auto = 0, [], []
            rows = []
            for worn in all_orientations(clf.channels):
                xw = worn.wear(x)
                got, _ = detect(clf.predict_batch, xw, clf.channels)
                found += got == worn
                accs_worn.append(float((clf.predict_batch(xw).argmax(1) == y).mean()))
                accs_auto.append(float((clf.predict_batch(got.apply(xw)).argmax(1) == y)
                                       .mean()))
                rows.append({"worn": worn.label(), "detected": got.label(),
                             "accuracy_auto": accs_auto[-1]})
            oracle = float((clf.predict_batch(x).argmax(1) == y).mean())
            out["detect"][p] = {"found": found, "of": len(rows), "cases": rows,
                                "as_worn_mean": float(np.mean(accs_worn)),
                                "auto_mean": float(np.mean(accs_auto)), "oracle": oracle}
            print(f"| {p} | {found} | {len(rows)} | {np.mean(accs_worn) * 100:.1f} % | "
                  f"{np.mean(accs_auto) * 100:.1f} % | {oracle * 100:.1f} % |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
