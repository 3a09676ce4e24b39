"""Leave-persons-out cross-validation of orientation augmentation against the orientation
detector, on held-out people worn in constructed orientations.

``python -m export.orient_aug_cv --data ../shared/data --cache DIR`` splits the persons as
``edge-export`` does (seed 0; the test persons are never loaded) and cuts the 16 others into
4 person-disjoint folds. Per fold it trains the release configuration (one network) twice on
the other folds: plain, and with ``orientation_augment`` (every training window worn in one of
the 16 orientations at random). Each held-out person is then worn in an orientation drawn at
random (seeded; the shared people all wore the band alike, so other orientations have to be
constructed) and scored four ways, fp32, every window at stride 10:

- ``plain``: the plain network on the channels as they arrive;
- ``plain+detector``: the channel-pattern detector (template fitted on the fold's training
  people) over all of the person's windows finds the orientation, then the plain network;
- ``augmented``: the augmented network, no detector;
- ``augmented+detector``: the detector, then the augmented network.

The same people as recorded (as-worn) are scored too, so a method that buys orientation
robustness with accuracy shows it. ``--cache`` reuses ``export.adapt_cv``'s plain networks.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.orientation import all_orientations, detect_pattern
from edge.preprocess import fit_normalisation, network_input
from export.adapt_cv import cache_name, fold_network
from export.cli import PREPROCESSING, TRAIN_STRIDES, TRAININGS
from export.cv import cv_split
from export.data import windows_of
from export.orientation_fit import fit_template
from export.train import TrainConfig, predict_torch

WAYS = ("plain", "plain+detector", "augmented", "augmented+detector")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.orient_aug_cv", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True,
                    help="the shared data folder or the Myo dataset root")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--eval-stride", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, help="keep and reuse each fold's networks here")
    ap.add_argument("--json", type=Path, help="write every figure here")
    args = ap.parse_args(argv)
    full, _ = TRAININGS["raw"]
    plain_cfg = TrainConfig(**{**full.to_dict(), "members": 1})
    aug_cfg = TrainConfig(**{**plain_cfg.to_dict(), "orientation_augment": True})
    ds, pool, folds, _ = cv_split(args.data, "raw", args.folds, args.seed)
    pre0 = PREPROCESSING["raw"]
    orientations = all_orientations(pre0.channels)
    draw = np.random.default_rng(args.seed + 11)
    worn = {p: orientations[int(draw.integers(1, len(orientations)))] for p in pool}
    rows: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    for i, fold in enumerate(folds):
        fit_p = [p for p in pool if p not in fold]
        xtr, ytr, _ = windows_of(ds.select(fit_p), pre0, stride=TRAIN_STRIDES["raw"])
        pre = fit_normalisation(xtr, pre0)
        ntr = network_input(xtr, pre)
        nets = {}
        for way, cfg, tag in (("plain", plain_cfg, ""), ("augmented", aug_cfg, "-orientaug")):
            cached = (None if args.cache is None
                      else args.cache / cache_name("raw", i, len(folds), cfg, tag))
            nets[way] = fold_network(cfg, ntr, ytr, len(ds.classes), pre, cached)
        template = fit_template(ds, fit_p, pre0)
        print(f"fold {i + 1}/{len(folds)} {fold}: trained ({time.monotonic() - t0:.0f} s)",
              flush=True)
        for p in fold:
            x, y, _ = windows_of(ds.select([p]), pre0, stride=args.eval_stride)
            row: dict[str, Any] = {"worn": worn[p].label()}
            for label, xs in (("as-worn", x), ("worn", worn[p].wear(x))):
                found, _ = detect_pattern(template, xs)
                row[f"found_{label}"] = found.label()
                for way in WAYS:
                    net = nets[way.split("+")[0]]
                    xin = found.apply(xs) if way.endswith("+detector") else xs
                    probs = predict_torch(net, network_input(xin, pre))[0]
                    row[f"{way}@{label}"] = float((probs.argmax(1) == y).mean())
            rows[p] = row
            print(f"  {p:9s} worn {row['worn']:15s} found {row['found_worn']:15s} "
                  + "  ".join(f"{w} {100 * row[f'{w}@worn']:5.1f}/{100 * row[f'{w}@as-worn']:5.1f}"
                              for w in WAYS), flush=True)
    summary = {f"{w}@{label}": float(np.mean([r[f"{w}@{label}"] for r in rows.values()]))
               for w in WAYS for label in ("worn", "as-worn")}
    found = sum(r["found_worn"] == r["worn"] for r in rows.values())
    print(f"\n{len(pool)} held-out people, each worn in a random orientation "
          f"(and as recorded); fp32 per-window accuracy, mean over people:")
    for w in WAYS:
        print(f"  {w:20s} worn {100 * summary[f'{w}@worn']:5.1f} %   as recorded "
              f"{100 * summary[f'{w}@as-worn']:5.1f} %")
    print(f"detector found the constructed orientation for {found} of {len(pool)}")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "found": found, "people": rows,
                                         "folds": folds}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
