"""Leave-persons-out cross-validation of CRNN training choices, on non-test persons only.

``python -m export.cv --data ../shared/data`` splits the persons exactly as ``edge-export``
(seed 0), sets the test persons aside untouched, and cuts the remaining training +
validation persons into ``--folds`` person-disjoint folds. For every candidate configuration
and fold it trains on the other folds for ``--epochs`` epochs (training stride 10; ``--mode
smoothed``: the smoothed-mode model's candidates, stride 2) and scores
the held-out fold's persons after every epoch (fp32, torch, windows at ``--eval-stride``).
The figure of merit is the mean over folds of the per-person mean accuracy, averaged over
epochs 2..E (epoch-to-epoch swings of cross-subject accuracy are several points); for a
candidate that sets ``epochs`` (a learning rate annealed to zero over that many epochs) it is
the last epoch's, the model that schedule ships.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import numpy as np

from edge.preprocess import feature_input, fit_normalisation, network_input
from export.cli import (
    FULL_TRAINING,
    PREPROCESSING,
    SMOOTHED_TRAINING,
    TRAIN_STRIDES,
    resolve_root,
    split_sizes,
)
from export.data import Dataset, in_mode, load_dataset, split_persons, windows_of
from export.train import TrainConfig, predict_torch, train_baseline, train_crnn

#: What the candidates override: the configuration of the time of these comparisons (a
#: 30-epoch schedule, one network, no Hudgins skip), so every row stays reproducible after
#: ``FULL_TRAINING`` adopted the winners.
BASE = {**FULL_TRAINING.to_dict(), "epochs": 30, "hudgins_skip": False, "members": 1}
#: Candidates as overrides of ``BASE``. First comparison: "current" was the
#: configuration before it (no per-electrode gain), the others change one or two things.
_START = {"channel_gain_augment": 1.0}
CANDIDATES: dict[str, dict[str, object]] = {
    "current": {**_START},
    "rot1": {**_START, "rotate_augment": 1},
    "wnorm": {**_START, "window_norm": True},
    "rot1+wnorm": {**_START, "rotate_augment": 1, "window_norm": True},
    "chgain1.3": {"channel_gain_augment": 1.3},
}
#: Second comparison: schedules that anneal the learning rate to zero over a fixed number of
#: epochs (``epochs`` set: the run lasts that many epochs and its figure of merit is the last
#: epoch, the model such a schedule ships) instead of early stopping on a still-high rate.
_ANNEALED: dict[str, dict[str, object]] = {
    "anneal6": {"epochs": 6},
    "anneal10": {"epochs": 10},
    "anneal6+ls0.1": {"epochs": 6, "label_smoothing": 0.1},
    "anneal6+wd0.05": {"epochs": 6, "weight_decay": 0.05},
    "anneal6+drop0.5": {"epochs": 6, "dropout": 0.5},
    "anneal6+noise0.1": {"epochs": 6, "noise_augment": 0.1},
    # ``members``: that many networks with training seeds seed, seed+1, ...; their
    # probabilities are averaged (a seed ensemble).
    "anneal6x3": {"epochs": 6, "members": 3},
    "anneal6+hudgins": {"epochs": 6, "hudgins_skip": True},
    "anneal6+hudgins x3": {"epochs": 6, "hudgins_skip": True, "members": 3},
}
CANDIDATES.update(_ANNEALED)
#: ``--mode smoothed``: the 50 Hz smoothed-mode model, candidates as overrides of
#: ``SMOOTHED_TRAINING`` (one CRNN, log-MAV/log-WL skip, no Hudgins skip), every one annealed
#: over 6 epochs (its last epoch is the figure of merit).
SMOOTHED_CANDIDATES: dict[str, dict[str, object]] = {
    "small": {"epochs": 6},
    "small+hudgins": {"epochs": 6, "hudgins_skip": True},
}
#: Per mode: the base configuration, its candidates and the held-out windows' stride.
MODES: dict[str, tuple[dict[str, object], dict[str, dict[str, object]], int]] = {
    "raw": (BASE, CANDIDATES, 10),
    "smoothed": (SMOOTHED_TRAINING.to_dict(), SMOOTHED_CANDIDATES, 2),
}


def folds_of(persons: list[str], k: int, seed: int) -> list[list[str]]:
    order = np.random.default_rng(seed + 1).permutation(len(persons))
    return [sorted(persons[i] for i in order[f::k]) for f in range(k)]


def cv_split(data: Path, mode: str, k: int, seed: int
             ) -> tuple[Dataset, list[str], list[list[str]], list[str]]:
    """The non-test persons' recordings (in ``mode``), those persons, their ``k``
    person-disjoint folds and the test persons (set aside, never loaded into a window),
    split as ``edge-export`` splits them with ``seed``; prints the split."""
    ds = load_dataset(resolve_root(data))
    n_test, n_val = split_sizes(len(ds.persons))
    train_p, val_p, test_p = split_persons(ds.persons, n_test, n_val, seed)
    pool = sorted(train_p + val_p)
    ds = in_mode(Dataset(ds.root, ds.classes, ds.select(pool)), mode)
    folds = folds_of(pool, k, seed)
    print(f"test persons set aside (never loaded into a window): {test_p}")
    print(f"folds: {folds}", flush=True)
    return ds, pool, folds, test_p


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--eval-stride", type=int, default=None,
                    help="stride of the held-out windows (default 10 raw, 2 smoothed samples)")
    ap.add_argument("--mode", choices=list(MODES), default="raw",
                    help="raw (default) or smoothed: the smoothed-mode model's candidates, on "
                         "windows derived from the raw recordings (export.data.in_mode)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-seed", type=int, default=None,
                    help="seed of training only (default --seed); the split stays that of --seed")
    ap.add_argument("--only", help="comma-separated candidate names")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    base, candidates, eval_stride = MODES[args.mode]
    if args.eval_stride is not None:
        eval_stride = args.eval_stride
    ds, pool, folds, _ = cv_split(args.data, args.mode, args.folds, args.seed)
    pre0 = PREPROCESSING[args.mode]
    train_stride = TRAIN_STRIDES[args.mode]
    names = args.only.split(",") if args.only else list(candidates)
    results: dict[str, object] = {}
    for name in names:
        over = candidates[name]
        seed0 = args.seed if args.train_seed is None else args.train_seed
        cfg = TrainConfig(**{**base, **over, "seed": seed0})  # type: ignore[arg-type]
        annealed = "epochs" in over
        members = cfg.members
        epochs = cfg.epochs if annealed else args.epochs
        curves, finals, with_lda = [], [], []
        t0 = time.monotonic()
        for fold in folds:
            fit_p = [p for p in pool if p not in fold]
            xtr, ytr, _ = windows_of(ds.select(fit_p), pre0, stride=train_stride)
            pre = fit_normalisation(xtr, pre0)
            ntr = network_input(xtr, pre)
            lda = train_baseline(feature_input(xtr, pre), ytr)
            held = []
            for p in fold:
                x, y, _ = windows_of(ds.select([p]), pre0, stride=eval_stride)
                held.append((network_input(x, pre), y,
                             lda.predict_proba(feature_input(x, pre).astype(np.float64))))
            curve: list[list[float]] = []
            probs: list[list[np.ndarray]] = [[] for _ in held]

            def score(epoch: int, model, held=held, curve=curve, probs=probs,
                      member: int = 0, last: int = epochs) -> None:
                out = [predict_torch(model, x)[0] for x, _, _ in held]
                model.train()
                if member == 0:
                    curve.append([float((o.argmax(1) == y).mean())
                                  for o, (_, y, _) in zip(out, held, strict=True)])
                if epoch == last:
                    for i, o in enumerate(out):
                        probs[i].append(o)

            for k in range(members):
                mcfg = TrainConfig(**{**cfg.to_dict(), "seed": seed0 + k})
                train_crnn(ntr, ytr, ntr[:0], ytr[:0], len(ds.classes), mcfg,
                           log=lambda s: None, fixed_epochs=epochs,
                           pre=pre, on_epoch=functools.partial(score, member=k))
            mean_p = [np.mean(ps, axis=0) for ps in probs]
            finals.append([float((m.argmax(1) == y).mean())
                           for m, (_, y, _) in zip(mean_p, held, strict=True)])
            with_lda.append([float(((m + q).argmax(1) == y).mean())
                             for m, (_, y, q) in zip(mean_p, held, strict=True)])
            curves.append(curve)
            print(f"  {name:12s} fold {fold}: per-epoch mean "
                  f"{[round(100 * float(np.mean(a)), 1) for a in curve]}"
                  + (f", {members}-member ensemble {100 * np.mean(finals[-1]):.1f}"
                     if members > 1 else "")
                  + f", with LDA {100 * np.mean(with_lda[-1]):.1f}", flush=True)
        per_epoch = [float(np.mean([np.mean(c[e]) for c in curves])) for e in range(epochs)]
        final = float(np.mean([np.mean(f) for f in finals]))
        merit = final if annealed else float(np.mean(per_epoch[1:]))
        lda_merit = float(np.mean([np.mean(f) for f in with_lda]))
        results[name] = {"config": candidates[name], "per_epoch": per_epoch, "merit": merit,
                         "with_lda": lda_merit, "folds": folds, "curves": curves,
                         "final_per_person": finals}
        print(f"{name:12s} per-epoch {[round(100 * a, 1) for a in per_epoch]}  "
              f"merit ({'last epoch' if annealed else f'epochs 2..{epochs}'}"
              f"{f', {members} members' if members > 1 else ''}) {100 * merit:5.1f} %  "
              f"averaged with LDA {100 * lda_merit:5.1f} %  "
              f"{time.monotonic() - t0:.0f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
