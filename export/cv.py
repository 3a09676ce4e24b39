"""Leave-persons-out cross-validation of CRNN training choices, on non-test persons only.

``python -m export.cv --data ../shared/data`` splits the persons exactly as ``edge-export``
(seed 0), sets the test persons aside untouched, and cuts the remaining training +
validation persons into ``--folds`` person-disjoint folds. For every candidate configuration
and fold it trains on the other folds for ``--epochs`` epochs (training stride 10) and scores
the held-out fold's persons after every epoch (fp32, torch, windows at ``--eval-stride``).
The figure of merit is the mean over folds of the per-person mean accuracy, averaged over
epochs 2..E (epoch-to-epoch swings of cross-subject accuracy are several points).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from edge.preprocess import PreprocessConfig, fit_normalisation, network_input
from export.cli import FULL_TRAINING, TRAIN_STRIDE, resolve_root, split_sizes
from export.data import load_dataset, split_persons, windows_of
from export.train import TrainConfig, predict_torch, train_crnn

#: Candidates as overrides of ``FULL_TRAINING``; "current" is the configuration before this
#: comparison (no per-electrode gain), the others change one or two things from it.
_START = {"channel_gain_augment": 1.0}
CANDIDATES: dict[str, dict[str, object]] = {
    "current": {**_START},
    "rot1": {**_START, "rotate_augment": 1},
    "wnorm": {**_START, "window_norm": True},
    "rot1+wnorm": {**_START, "rotate_augment": 1, "window_norm": True},
    "chgain1.3": {"channel_gain_augment": 1.3},
}


def folds_of(persons: list[str], k: int, seed: int) -> list[list[str]]:
    order = np.random.default_rng(seed + 1).permutation(len(persons))
    return [sorted(persons[i] for i in order[f::k]) for f in range(k)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--eval-stride", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-seed", type=int, default=None,
                    help="seed of training only (default --seed); the split stays that of --seed")
    ap.add_argument("--only", help="comma-separated candidate names")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    ds = load_dataset(resolve_root(args.data))
    n_test, n_val = split_sizes(len(ds.persons))
    train_p, val_p, test_p = split_persons(ds.persons, n_test, n_val, args.seed)
    pool = sorted(train_p + val_p)
    folds = folds_of(pool, args.folds, args.seed)
    print(f"test persons set aside (never loaded into a window): {test_p}")
    print(f"folds: {folds}", flush=True)
    pre0 = PreprocessConfig.for_mode("raw")
    names = args.only.split(",") if args.only else list(CANDIDATES)
    results: dict[str, object] = {}
    for name in names:
        cfg = TrainConfig(**{**FULL_TRAINING.to_dict(), **CANDIDATES[name],
                             "seed": args.seed if args.train_seed is None else args.train_seed})
        curves = []
        t0 = time.monotonic()
        for fold in folds:
            fit_p = [p for p in pool if p not in fold]
            xtr, ytr, _ = windows_of(ds.select(fit_p), pre0, stride=TRAIN_STRIDE)
            pre = fit_normalisation(xtr, pre0)
            ntr = network_input(xtr, pre)
            held = []
            for p in fold:
                x, y, _ = windows_of(ds.select([p]), pre0, stride=args.eval_stride)
                held.append((network_input(x, pre), y))
            curve: list[list[float]] = []

            def score(epoch: int, model, held=held, curve=curve) -> None:
                accs = [float((predict_torch(model, x)[0].argmax(1) == y).mean())
                        for x, y in held]
                model.train()
                curve.append(accs)

            train_crnn(ntr, ytr, ntr[:0], ytr[:0], len(ds.classes), cfg, log=lambda s: None,
                       fixed_epochs=args.epochs, on_epoch=score)
            curves.append(curve)
            print(f"  {name:12s} fold {fold}: per-epoch mean "
                  f"{[round(100 * np.mean(a), 1) for a in curve]}", flush=True)
        per_epoch = [float(np.mean([np.mean(c[e]) for c in curves])) for e in range(args.epochs)]
        merit = float(np.mean(per_epoch[1:]))
        results[name] = {"config": CANDIDATES[name], "per_epoch": per_epoch, "merit": merit,
                         "folds": folds, "curves": curves}
        print(f"{name:12s} per-epoch {[round(100 * a, 1) for a in per_epoch]}  "
              f"merit (epochs 2..{args.epochs}) {100 * merit:5.1f} %  "
              f"{time.monotonic() - t0:.0f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
