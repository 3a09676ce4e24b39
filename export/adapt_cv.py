"""Leave-persons-out cross-validation of the unlabelled adaptation (``edge.adaptation``).

``python -m export.adapt_cv --data ../shared/data`` splits the persons as ``edge-export``
does (seed 0), sets the test persons aside (never loaded), and cuts the 16 others into
``--folds`` person-disjoint folds. For each fold it trains the release configuration (one
member unless ``--members``) on the other folds, then, for every held-out person, takes the
first ``--seconds`` of their stream (their recordings in the order they were made: cycle by
cycle, gesture by gesture; no labels used) to re-estimate the normalisation by every method
of ``edge.adaptation.ADAPT_METHODS`` and scores all of the person's windows (fp32, torch, at
``--eval-stride``) with it. The figure of merit of a method is the mean over the held-out
people; a method is eligible only if it is never worse than ``none`` by more than
``--tolerance`` on any fold's mean. The choice (and every figure) goes to ``--json`` and,
with ``--manifest``, into that manifest's ``adaptation`` record; ``--report`` then scores the
six test persons without and with it (worn as recorded and reversed rot+3, as-worn and
auto-oriented) and writes that section into the model's report.md. ``--cache DIR`` keeps
the fold networks, so a second run (another ``--seconds``, ``--report``) trains nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edge.adaptation import ADAPT_METHODS, DEFAULT_SECONDS, MANIFEST_KEY, adapted
from edge.manifest import read_manifest_json, write_manifest
from edge.orientation import Orientation
from edge.preprocess import PreprocessConfig, fit_normalisation, network_input
from export.cli import PREPROCESSING, TRAIN_STRIDES, TRAININGS, resolve_root
from export.cv import cv_split
from export.data import (
    first_seconds,
    in_mode,
    load_dataset,
    windows_of,
)
from export.evaluate import evaluate_cross_subject, worn_dataset
from export.orientation_fit import fit_template
from export.report import ADAPTATION_HEADING, adaptation_section, candidate, replace_section
from export.train import TrainConfig, predict_torch, train_crnn


def fold_network(cfg: TrainConfig, ntr: np.ndarray, ytr: np.ndarray, classes: int,
                 pre: PreprocessConfig, cached: Path | None) -> Any:
    """The network ``cfg`` trains on one fold's inputs (``fixed_epochs``: the schedule's
    last), loaded from ``cached`` when that file exists and saved there when it does not."""
    if cached is not None and cached.is_file():
        return torch.load(cached, weights_only=False)
    net, _ = train_crnn(ntr, ytr, ntr[:0], ytr[:0], classes, cfg, log=lambda s: None,
                        fixed_epochs=cfg.epochs, pre=pre)
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        torch.save(net, cached)
    return net


def cache_name(mode: str, fold: int, folds: int, cfg: TrainConfig, tag: str = "") -> str:
    """The file ``--cache`` keeps fold ``fold`` of ``folds``'s network in."""
    return f"{mode}-fold{fold}of{folds}-seed{cfg.seed}{tag}.pt"


def choose(results: dict[str, Any], tolerance: float) -> str:
    """The best candidate by mean accuracy among those never worse than ``none`` by more
    than ``tolerance`` on a fold's mean (``none`` itself always qualifies; a tie keeps it)."""
    none = results["none"]["fold_means"]
    eligible = [m for m in results
                if all(f >= n - tolerance for f, n in
                       zip(results[m]["fold_means"], none, strict=True))]
    return max(eligible, key=lambda m: (round(results[m]["mean"], 6), m == "none"))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.adapt_cv", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True,
                    help="the shared data folder or the Myo dataset root")
    ap.add_argument("--mode", choices=sorted(PREPROCESSING), default="raw")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--members", type=int, default=1,
                    help="networks per fold's model (the release has 3; default 1)")
    ap.add_argument("--seconds", type=float, nargs="+", default=[DEFAULT_SECONDS],
                    help="seconds of each held-out person's stream to adapt on, one "
                         "candidate per method and value (default 60)")
    ap.add_argument("--eval-stride", type=int, default=10)
    ap.add_argument("--tolerance", type=float, default=0.0,
                    help="how much worse than none a fold's mean may be (default 0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write every figure and the choice here")
    ap.add_argument("--report", action="store_true",
                    help="with --manifest: also score the test persons without and with the "
                         "choice (as-worn and auto-oriented, worn as recorded and reversed "
                         "rot+3) and write that section into the model's report.md")
    ap.add_argument("--cache", type=Path,
                    help="keep each fold's trained networks here and reuse them (the same "
                         "split, mode and seed only)")
    ap.add_argument("--manifest", type=Path,
                    help="record the choice in this model's manifest (its folder or "
                         "manifest.json), as 'adaptation'")
    args = ap.parse_args(argv)
    full, _ = TRAININGS[args.mode]
    cfg = TrainConfig(**{**full.to_dict(), "members": args.members})
    ds, pool, folds, test_p = cv_split(args.data, args.mode, args.folds, args.seed)
    pre0 = PREPROCESSING[args.mode]
    per_person: dict[str, dict[str, float]] = {}
    fold_means: dict[str, list[float]] = {}
    t0 = time.monotonic()
    for i, fold in enumerate(folds):
        fit_p = [p for p in pool if p not in fold]
        xtr, ytr, _ = windows_of(ds.select(fit_p), pre0, stride=TRAIN_STRIDES[args.mode])
        pre = fit_normalisation(xtr, pre0)
        ntr = network_input(xtr, pre)
        models = []
        for k in range(cfg.members):
            mcfg = TrainConfig(**{**cfg.to_dict(), "seed": cfg.seed + k})
            cached = (None if args.cache is None
                      else args.cache / cache_name(args.mode, i, len(folds), mcfg))
            models.append(fold_network(mcfg, ntr, ytr, len(ds.classes), pre, cached))
        template = fit_template(ds, fit_p, pre0)   # the pattern methods' gesture patterns
        print(f"fold {i + 1}/{len(folds)} {fold}: trained on {len(fit_p)} people "
              f"({time.monotonic() - t0:.0f} s)", flush=True)
        for p in fold:
            recs = ds.select([p])
            x, y, _ = windows_of(recs, pre0, stride=args.eval_stride)
            row: dict[str, float] = {}
            for sec in args.seconds:
                head = first_seconds(recs, pre, sec)
                for m in ADAPT_METHODS:
                    name = candidate(m, sec)
                    if name in row:
                        continue
                    cfg_m = adapted(pre, head, m, template)
                    probs = np.mean([predict_torch(net, network_input(x, cfg_m))[0]
                                     for net in models], axis=0)
                    row[name] = float((probs.argmax(1) == y).mean())
            per_person[p] = row
            print(f"  {p:9s} " + "  ".join(f"{m} {100 * a:5.1f}" for m, a in row.items()),
                  flush=True)
        for name in per_person[fold[0]]:
            fold_means.setdefault(name, []).append(float(np.mean(
                [per_person[p][name] for p in fold])))
    results = {name: {"mean": float(np.mean([per_person[p][name] for p in pool])),
                      "min": float(np.min([per_person[p][name] for p in pool])),
                      "fold_means": fold_means[name],
                      "worse_than_none": sum(per_person[p][name] < per_person[p]["none"]
                                             for p in pool)}
               for name in fold_means}
    chosen = choose(results, args.tolerance)
    print(f"\n{len(pool)} held-out people ({args.folds}-fold, {cfg.members} member(s)); "
          f"method@seconds of each person's stream adapted on:")
    for name, r in results.items():
        print(f"  {name:20s} mean {100 * r['mean']:5.1f} %  worst {100 * r['min']:5.1f} %  "
              f"folds {[round(100 * f, 1) for f in r['fold_means']]}  "
              f"worse than none for {r['worse_than_none']} of {len(pool)}")
    print(f"chosen: {chosen} (the best mean of the candidates never worse than none by more "
          f"than {args.tolerance:g} on a fold's mean)")
    method, _, sec_text = chosen.partition("@")
    record = {"method": method, "seconds": float(sec_text) if sec_text else None,
              "mode": args.mode,
              "chosen_by": f"python -m export.adapt_cv"
                           f"{'' if args.mode == 'raw' else ' --mode ' + args.mode}"
                           f" --folds {args.folds} --members "
                           f"{cfg.members} --seconds {' '.join(f'{v:g}' for v in args.seconds)}"
                           f" (leave-persons-out inside the training people)",
              "cv": results, "cv_people": pool}
    if args.json:
        args.json.write_text(json.dumps({"choice": record, "per_person": per_person,
                                         "folds": folds}, indent=1))
    if args.manifest:
        path, data = read_manifest_json(args.manifest)
        data[MANIFEST_KEY] = record
        write_manifest(data, path.parent)
        print(f"recorded in {path}")
        if args.report:
            report = path.parent / "report.md"
            figures = test_figures(path.parent, resolve_root(args.data), args.mode, test_p)
            text = report.read_text() if report.is_file() else ""
            report.write_text(replace_section(text, ADAPTATION_HEADING, adaptation_section(
                record, figures, len(test_p), f"models/{path.parent.name}")))
            print(f"wrote the test persons' figures into {report}")
    return 0


#: The constructed orientations the report shows the adaptation with.
REPORT_WORN = ("as-worn", "reversed rot+3")


def test_figures(model: Path, root: Path, mode: str, persons: Sequence[str]
                 ) -> dict[str, dict[str, Any]]:
    """``evaluate_cross_subject`` on the test ``persons`` for every ``REPORT_WORN``
    orientation, as-worn and auto-oriented, without and with the manifest's adaptation."""
    ds = in_mode(load_dataset(root, persons=persons), mode)
    out: dict[str, dict[str, Any]] = {}
    for label in REPORT_WORN:
        worn = Orientation.from_label(label)
        wds = ds if worn.is_identity else worn_dataset(ds, worn)
        out[label] = {}
        for orient in ("as-worn", "auto"):
            for adapt in ("none", "model"):
                key = orient + ("+adapted" if adapt == "model" else "")
                print(f"  test persons worn {label}: {key}", flush=True)
                out[label][key] = evaluate_cross_subject(
                    model, wds, list(persons), variants=("fp32", "int8"), orientation=orient,
                    adaptation=adapt)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
