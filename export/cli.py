"""``edge-export``: train the CRNN and the baseline, export fp32/int8/baseline ONNX, gate int8,
evaluate on held-out people and write the manifest and report.

``make export`` runs ``edge-export --data ../shared/data``, which finds the Myo dataset
under it and regenerates the release models in ``models/emg-raw/``; ``--mode smoothed`` exports the
50 Hz smoothed-mode model into ``models/emg-smoothed/`` instead, from windows derived from the
same raw recordings by the simulated armband's envelope. ``--quick`` trains
briefly on large strides, for tests. The run is deterministic: fixed seeds, fixed thread
count, epoch-based early stopping; the manifest holds no timing, so two runs on the same
data and library versions write the same model files and manifest (the report adds timings).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.errors import ConfigError, GestureEdgeError
from edge.inference import Classifier
from edge.preprocess import PreprocessConfig, feature_input, fit_normalisation, network_input
from export.data import Dataset, in_mode, load_dataset, split_persons, windows_of
from export.evaluate import evaluate_cross_subject, evaluate_orientations, evaluate_per_user
from export.metrics import summary
from export.model import CRNNEnsemble
from export.orientation_fit import fit_template
from export.package import INT8_MAX_LOSS_POINTS, write_models
from export.report import write_report
from export.train import TrainConfig, train_baseline, train_crnn

#: The armband modes a model is exported for (``--mode``) and where each one's models go.
DEFAULT_OUTS = {"raw": Path("models/emg-raw"), "smoothed": Path("models/emg-smoothed")}
#: What ``--pipeline`` exports; every one but emg hands the rest of the arguments to its module.
PIPELINES = ("emg", "hands", "crops", "mhi", "dyn3d")
MYO_SUBDIR = Path("myo-armband-dataset/PreTrainingDataset")
#: Training takes every 10th sample's window: neighbouring windows at stride 5 overlap by 90 %
#: and add time, not information. Evaluation always uses the manifest's stride.
TRAIN_STRIDE = 10
#: The same for the 50 Hz smoothed stream: every 2nd window (40 ms apart, 25 windows a second
#: of recording, about the raw mode's 20).
TRAIN_STRIDES = {"raw": TRAIN_STRIDE, "smoothed": 2}
#: Chosen on the validation people, then by leave-persons-out cross-validation inside the
#: non-test people (``python -m export.cv``); never on the test people.
FULL_TRAINING = TrainConfig()
#: Short, but the same kind of model (a two-member ensemble with the Hudgins skip), so the
#: tests' quick round trip goes through every path the release export takes.
QUICK_TRAINING = TrainConfig(epochs=2, patience=1, members=2)
#: The smoothed-mode model: one CRNN of the same family (no seed ensemble) with the
#: log-MAV/log-WL skip and no Hudgins skip. Leave-persons-out cross-validation inside the 16
#: non-test persons (``python -m export.cv --data ../shared/data --mode smoothed``): 81.9 %
#: without the Hudgins skip, 82.1 % with it, a difference far inside the seed-to-seed noise
#: (about 1.5 points; per fold 78.2/84.5/82.9 against 75.6/85.3/85.5), so the smaller network
#: (a rectified envelope has no zero crossings for the skip to count anyway).
SMOOTHED_TRAINING = TrainConfig(members=1, hudgins_skip=False)
#: The training configuration of each mode, full and ``--quick``.
TRAININGS = {"raw": (FULL_TRAINING, QUICK_TRAINING),
             "smoothed": (SMOOTHED_TRAINING, TrainConfig(**{
                 **SMOOTHED_TRAINING.to_dict(), "epochs": 2, "patience": 1}))}
#: Preprocessing of each mode: the smoothed mode's 1 s windows are min-max normalised (the
#: seed of issue 11: 50 samples x 8 channels over 1 s, min-max) with training-set constants.
PREPROCESSING = {"raw": PreprocessConfig.for_mode("raw"),
                 "smoothed": PreprocessConfig.for_mode("smoothed", normalisation="minmax")}


def resolve_root(data: Path) -> Path:
    """``--data`` may be the shared data folder (holding the Myo dataset) or a root itself."""
    return data / MYO_SUBDIR if (data / MYO_SUBDIR).is_dir() else data


def split_sizes(n: int) -> tuple[int, int]:
    """(test, validation) person counts: 6 + 3 of 22 on the shared set, 1 + 1 when small."""
    if n >= 16:
        return 6, 3
    if n < 3:
        raise ConfigError(f"need at least 3 persons (train, validation, test), got {n}")
    return max(1, n // 4), 1


def latency_us(clf: Classifier, window: np.ndarray, n: int = 1000, warmup: int = 200
               ) -> dict[str, float]:
    """Batch-1 latency percentiles of ``predict`` (preprocessing included), in microseconds."""
    for _ in range(warmup):
        clf.predict(window)
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        clf.predict(window)
        t[i] = (time.perf_counter_ns() - t0) / 1000.0
    return {"p50_us": float(np.percentile(t, 50)), "p90_us": float(np.percentile(t, 90)),
            "p99_us": float(np.percentile(t, 99)), "queries": n}


def run_export(data: Path, out: Path, quick: bool = False, persons: Sequence[str] | None = None,
               seed: int = 0, per_user: bool = True, refit: bool | None = None,
               log: Any = print, mode: str = "raw") -> dict[str, Any]:
    """The whole export for the armband's ``mode`` (raw or smoothed); returns the final
    manifest dict. Prints progress. Smoothed-mode data is derived from the raw recordings
    (``export.data.in_mode``)."""
    t_start = time.monotonic()
    if mode not in PREPROCESSING:
        raise ConfigError(f"mode {mode!r} is not one of {sorted(PREPROCESSING)}")
    root = resolve_root(data)
    ds: Dataset = in_mode(load_dataset(root, persons=persons), mode)
    n_test, n_val = split_sizes(len(ds.persons))
    train_p, val_p, test_p = split_persons(ds.persons, n_test, n_val, seed)
    log(f"data: {root} ({len(ds.persons)} persons, {len(ds.recordings)} recordings, classes "
        f"{list(ds.classes)})")
    log(f"split (seed {seed}): train {train_p}\n  validation {val_p}\n  test {test_p}")
    refit = (not quick) if refit is None else refit
    tcfg = TRAININGS[mode][1 if quick else 0]
    tcfg = TrainConfig(**{**tcfg.to_dict(), "seed": seed})
    train_stride = TRAIN_STRIDES[mode] * (2 if quick else 1)
    pre0 = PREPROCESSING[mode]
    if mode != "raw":
        log(f"{mode} mode: training and test windows derived from the raw recordings with "
            f"the simulated armband's envelope (drivers.myo.envelope); no real {mode} "
            f"recordings exist")
    xtr, ytr, _ = windows_of(ds.select(train_p), pre0, stride=train_stride)
    xva, yva, _ = windows_of(ds.select(val_p), pre0, stride=train_stride)
    pre = fit_normalisation(xtr, pre0)
    ntr, nva = network_input(xtr, pre), network_input(xva, pre)
    log(f"training CRNN on {len(ntr)} windows ({len(nva)} validation), up to {tcfg.epochs} "
        f"epochs, {tcfg.threads} threads")
    t0 = time.monotonic()
    model0, history = train_crnn(ntr, ytr, nva, yva, len(ds.classes), tcfg, log=log,
                                 pre=pre)
    best = int(history["best_epoch"])
    fit_p = list(train_p)
    if refit:
        # Early stopping chose the epoch count on the validation people; now train again,
        # same seed, on training + validation people for that many epochs: more people is
        # what cross-subject accuracy needs most. The test people stay out.
        fit_p = sorted(train_p + val_p)
        xtr = np.concatenate([xtr, xva])
        ytr = np.concatenate([ytr, yva])
        pre = fit_normalisation(xtr, pre0)
        ntr = network_input(xtr, pre)
    members = []
    for k in range(tcfg.members):
        if k == 0 and not refit:
            members.append(model0)
            continue
        log(f"{'refit' if refit else 'training'} member {k + 1}/{tcfg.members} (seed "
            f"{seed + k}) on {'training + validation' if refit else 'training'} people "
            f"({len(ntr)} windows) for {best} epoch(s), learning rate annealed to zero")
        # The schedule is the chosen length's own, cosine to zero over ``best`` epochs, so
        # the shipped weights are those of an annealed rate, not a snapshot of a still-noisy
        # trajectory (leave-persons-out cross-validation: 82.2 % against 80.7 %).
        kcfg = TrainConfig(**{**tcfg.to_dict(), "epochs": best, "seed": seed + k})
        m, _ = train_crnn(ntr, ytr, ntr[:0], ytr[:0], len(ds.classes), kcfg, log=log,
                          fixed_epochs=best, pre=pre)
        members.append(m)
    model = members[0] if len(members) == 1 else CRNNEnsemble(members).eval()
    t_train = time.monotonic() - t0
    baseline = train_baseline(feature_input(xtr, pre), ytr)
    rng = np.random.default_rng(seed)
    calib = ntr[np.sort(rng.choice(len(ntr), size=min(2048, len(ntr)), replace=False))]
    def counts(ps: Sequence[str]) -> dict[str, Any]:
        return {p: v for p, v in ds.summary().items() if p in ps}
    extra = {
        "training": {
            "root": str(root.resolve()), "root_name": str(root.relative_to(data))
            if root != data else root.name,
            "persons": {"train": train_p, "validation": val_p, "test": test_p},
            "fitted_on": fit_p,
            "refit_on_validation": refit,
            "sessions": ds.sessions(), "counts": {
                "train": counts(train_p), "validation": counts(val_p), "test": counts(test_p),
                "fitted_windows": int(len(ntr)), "validation_windows": int(len(nva))},
            "train_stride": train_stride, "seed": seed, "quick": quick,
            "signal": "raw recordings" if mode == "raw" else
            f"{mode} stream derived from the raw recordings by drivers.myo.envelope "
            f"(the simulated armband's envelope; no real {mode} recordings)",
            "threads": tcfg.threads, "config": tcfg.to_dict(),
            "history": {k: v for k, v in history.items() if k not in ("seconds", "epochs")},
            "int8_calibration_windows": int(len(calib)),
        },
    }
    # The armband-orientation template (model.orientation = "auto"): the fitted people's
    # mean channel pattern per gesture, no model output (edge.orientation.ChannelTemplate).
    extra["orientation"] = fit_template(ds, fit_p, pre).to_dict()
    log("exporting fp32, int8 (static QDQ, per-channel, reduce_range), baseline")
    folder = write_models(out, model, baseline, pre, ds.classes, calib,
                          created_by="edge-export", extra=extra)
    flags = ("" if mode == "raw" else f" --mode {mode}") + (" --quick" if quick else "")
    folder.manifest["created_from"] = "edge-export" + flags
    folder.finish()
    log(f"evaluating cross-subject on test persons {test_p}")
    cross = evaluate_cross_subject(out, ds, test_p)
    for v in ("fp32", "int8", "baseline"):
        folder.manifest["models"][v]["accuracy"]["cross_subject"] = summary(cross[v])
        log(f"  {v:8s} mean {cross[v]['mean'] * 100:5.1f} %  min {cross[v]['min'] * 100:5.1f} %")
    agreement = cross["int8"]["agreement_with_fp32"]
    fit = folder.apply_int8_gate(cross["fp32"]["mean"], cross["int8"]["mean"], agreement,
                                 "cross-subject, test persons")
    if not fit:
        log(f"WARNING: int8 loses {folder.manifest['models']['int8']['gate']['loss_points']:.2f}"
            f" points against fp32 (> {INT8_MAX_LOSS_POINTS}); marked UNFIT in the manifest: "
            f"the runtime refuses it unless forced")
    pu = None
    if per_user:
        log("evaluating per-user (calibrate on cycles 0-1, test on 2-3) on test persons")
        pu = evaluate_per_user(out, ds, test_p, calibration_cycles=(0, 1), log=log)
        for v in ("fp32", "int8", "baseline"):
            folder.manifest["models"][v]["accuracy"]["per_user"] = summary(pu[v])
            log(f"  {v:8s} mean {pu[v]['mean'] * 100:5.1f} %  min {pu[v]['min'] * 100:5.1f} %")
    folder.manifest["evaluation"] = {
        "cross_subject": "model as shipped on the test persons, every window at the "
                         "manifest's stride",
        "per_user": None if pu is None else sorted(set(pu["protocols"].values()))[0]
        + " (edge-calibrate's method, per test person)",
        "persons": test_p, "int8_agreement_cross_subject": round(agreement, 4),
        "int8_agreement_per_user": None if pu is None
        else round(pu["int8"]["agreement_with_fp32"], 4),
    }
    folder.finish()
    orient = None
    # The orientation sweep is the raw model's (issue 11 section 1); not run for other modes.
    if per_user and mode == "raw":
        log("evaluating cross-subject with the test persons worn in other orientations")
        orient = evaluate_orientations(out, ds, test_p)
        for label, res in orient.items():
            log(f"  worn {label:16s} fp32 as-worn {res['as-worn']['fp32']['mean'] * 100:5.1f} %"
                f"  auto {res['auto']['fp32']['mean'] * 100:5.1f} %  found "
                f"{res['found']['auto']['fp32']}/{len(test_p)}")
    lat: dict[str, Any] = {}
    window = xtr[0]
    for v in ("fp32", "int8", "baseline"):
        lat[v] = latency_us(Classifier.from_manifest(out, v, threads=1, force=True), window,
                            n=300 if quick else 1000, warmup=50 if quick else 200)
    seconds = time.monotonic() - t_start
    folder.manifest["training"]["seconds_train"] = t_train
    folder.manifest["training"]["seconds_total"] = seconds
    command = "edge-export --data " + str(data) + flags
    write_report(out, folder.manifest, cross, pu, lat, command, orient)
    # Timings go to the report only: the manifest stays byte-identical between runs.
    del folder.manifest["training"]["seconds_train"], folder.manifest["training"]["seconds_total"]
    log(f"int8 batch-1 latency p50 {lat['int8']['p50_us']:.0f} us, fp32 "
        f"{lat['fp32']['p50_us']:.0f} us, baseline {lat['baseline']['p50_us']:.0f} us")
    log(f"wrote {out}/ (manifest.json, report.md) in {seconds:.0f} s")
    return folder.manifest


def main(argv: Sequence[str] | None = None) -> int:
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--pipeline", choices=PIPELINES, default="emg")
    known, rest = pre.parse_known_args(argv)
    if known.pipeline == "hands":
        from export.hands_train import main as hands_main

        return hands_main(rest)
    if known.pipeline == "crops":
        from export.crops_train import main as crops_main

        return crops_main(rest)
    if known.pipeline == "mhi":
        from export.mhi_train import main as mhi_main

        return mhi_main(rest, prog="edge-export --pipeline mhi")
    if known.pipeline == "dyn3d":
        from export.dyn3d_train import main as dyn3d_main

        return dyn3d_main(rest, prog="edge-export --pipeline dyn3d")
    ap = argparse.ArgumentParser(prog="edge-export", description=__doc__.split("\n")[0])
    ap.add_argument("--pipeline", choices=PIPELINES, default="emg",
                    help="emg (default): the Myo models; hands: the hand-shape and trajectory "
                         "classifiers (export.hands_train); crops: the hand-crop CNN, contour "
                         "matcher and fusion (export.crops_train); mhi: the motion-history "
                         "gesture CNN from rendered clips (export.mhi_train; see "
                         "`edge-export --pipeline mhi --help`); dyn3d: the 3D-CNN + LSTM for "
                         "dynamic hand gestures from composed clips (export.dyn3d_train)")
    ap.add_argument("--data", required=True, type=Path,
                    help="shared data folder (holding myo-armband-dataset/) or a root laid out "
                         "as <person>/<session>/classe_<i>.dat")
    ap.add_argument("--mode", choices=list(PREPROCESSING), default="raw",
                    help="the armband mode the model is for: raw (200 Hz EMG, default) or "
                         "smoothed (the 50 Hz envelope, derived from the raw recordings with "
                         "the simulated armband's filter, drivers.myo.envelope)")
    ap.add_argument("--out", type=Path, default=None,
                    help=f"output folder (default {DEFAULT_OUTS['raw']}, or "
                         f"{DEFAULT_OUTS['smoothed']} with --mode smoothed)")
    ap.add_argument("--quick", action="store_true", help="short training, for tests")
    ap.add_argument("--persons", help="comma-separated persons to use (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-per-user", action="store_true",
                    help="skip the slow evaluations: per-user, and the test persons worn "
                         "in other orientations (faster)")
    ap.add_argument("--no-refit", action="store_true",
                    help="ship the early-stopped model trained on the training people only, "
                         "instead of refitting on training + validation people")
    args = ap.parse_args(argv)
    try:
        run_export(args.data, args.out or DEFAULT_OUTS[args.mode], quick=args.quick,
                   persons=args.persons.split(",") if args.persons else None, seed=args.seed,
                   per_user=not args.no_per_user, refit=False if args.no_refit else None,
                   mode=args.mode)
    except GestureEdgeError as exc:
        print(f"edge-export: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
