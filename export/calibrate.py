"""``edge-calibrate``: adapt a shipped model to one person's recordings.

Myoelectric control is calibrated per user in practice: a few cycles of every gesture are
enough to adapt a network trained on other people. The CRNN starts from the shipped
checkpoint, and by default (method ``lda``) keeps every layer up to the embedding frozen
and replaces the output layer by a shrinkage LDA fitted on the person's embeddings: LDA's
posterior is a softmax of a linear function, so it *is* a dense layer + softmax, and
fitting it is closed form (about a second on a Pi-class CPU, no gradient steps). Method
``head`` trains the dense layers by gradient descent instead and ``all`` fine-tunes every
layer (slower; on the validation people neither beat ``lda``). The baseline is simply
refitted, and fp32 + int8 + manifest are exported like ``edge-export`` does.

The recordings folder is what ``edge-record --gesture`` writes (``<person>/<session>/
classe_<i>.dat`` with an optional ``classes.json``), or a single person's folder, or a
single session folder. A gesture set different from the shipped one (e.g. ten gestures) is
fine: the output layer is then re-initialised and trained on the new classes.

Every file the ``--model`` manifest names (the three ONNX files and ``crnn.pt``) is checked
against its sha256 before any work. ``--out`` must not exist (``--force`` replaces an older
model folder); the models are written into a hidden temporary folder beside it and renamed
into place only when complete, so an interrupted run leaves the old folder as it was. An
int8 model that fails its accuracy gate is not installed: the command says so and exits 3,
unless ``--keep-unfit`` (then it warns, writes it marked unfit, and exits 0).

Exit status: 0 done, 2 bad input (model, recordings, options), 3 int8 unfit, 130 interrupted.
"""

from __future__ import annotations

import argparse
import copy
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType

import numpy as np
import torch
from torch import nn

from edge.errors import ConfigError, DatasetError, GestureEdgeError, ModelError
from edge.manifest import Manifest, checkpoint_path, load_manifest, verify_files
from edge.preprocess import feature_input, network_input
from export.data import Recording, find_classes, load_dataset, windows_of
from export.model import CRNN, CRNNEnsemble, members_of
from export.package import (
    ModelFolder,
    check_out_folder,
    load_checkpoint,
    staged_folder,
    write_models,
)
from export.train import Log, predict_torch, set_determinism, train_baseline

METHODS = ("lda", "head", "all")
EXIT_USER, EXIT_UNFIT, EXIT_SIGNAL = 2, 3, 130


class UnfitInt8Error(ModelError):
    """The calibrated int8 model failed its accuracy gate and was not kept."""


@dataclass(frozen=True)
class CalibrationConfig:
    """How to adapt. Defaults were chosen on validation people of the shared set."""

    method: str = "lda"
    epochs: int = 30
    lr: float = 3e-3
    batch_size: int = 128
    weight_decay: float = 1e-3
    seed: int = 0
    threads: int = 2
    #: Windows fed to the int8 calibration (taken evenly from the person's windows).
    int8_windows: int = 1024

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"calibration method {self.method!r} is not one of "
                              f"{list(METHODS)}")


def adapt_crnn(model: CRNN | CRNNEnsemble, x: np.ndarray, y: np.ndarray, n_classes: int,
               cfg: CalibrationConfig) -> CRNN | CRNNEnsemble:
    """A copy of ``model`` fine-tuned on network input ``x`` and labels ``y`` (an ensemble:
    every member adapted on its own, the same way)."""
    if isinstance(model, CRNNEnsemble):
        return CRNNEnsemble([_adapt_one(m, x, y, n_classes, cfg)
                             for m in members_of(model)]).eval()
    return _adapt_one(model, x, y, n_classes, cfg)


def _adapt_one(model: CRNN, x: np.ndarray, y: np.ndarray, n_classes: int,
               cfg: CalibrationConfig) -> CRNN:
    set_determinism(cfg.seed, cfg.threads)
    m = copy.deepcopy(model)
    if cfg.method == "lda":
        return _lda_head(m, x, y, n_classes)
    if n_classes != m.n_classes:
        # A different gesture set: a fresh output layer (seeded), trained from scratch.
        m.head = nn.Linear(m.head.in_features, n_classes)
        m.n_classes = n_classes
    rng = np.random.default_rng(cfg.seed)
    loss_fn = nn.CrossEntropyLoss()
    yt = torch.from_numpy(y)
    if cfg.method == "head":
        # Frozen trunk: compute its output once; train only the dense layers on it.
        m.eval()
        with torch.inference_mode():
            trunk = _trunk_output(m, torch.from_numpy(x))
        trunk = trunk.clone()
        params = [*m.embed.parameters(), *m.head.parameters()]
    else:
        params = list(m.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    xt = torch.from_numpy(x)
    for _ in range(cfg.epochs):
        order = torch.from_numpy(rng.permutation(len(y)))
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i:i + cfg.batch_size]
            opt.zero_grad()
            if cfg.method == "head":
                m.embed.train()
                m.drop.train()
                logits = m.head(m.drop(m.embed(trunk[idx])))
            else:
                m.train()
                logits = m.logits(xt[idx])
            loss = loss_fn(logits, yt[idx])
            loss.backward()
            opt.step()
    m.eval()
    return m


def _lda_head(m: CRNN, x: np.ndarray, y: np.ndarray, n_classes: int) -> CRNN:
    """Replace the output layer by an LDA fitted on the frozen embeddings of ``x``."""
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

    _, emb = predict_torch(m, x)
    lda = LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto")
    lda.fit(emb.astype(np.float64), y)
    if list(lda.classes_) != list(range(n_classes)):
        raise DatasetError(f"calibration data covers classes {list(lda.classes_)}, "
                           f"need all of 0..{n_classes - 1}")
    coef, intercept = lda.coef_, lda.intercept_
    if n_classes == 2:
        # sklearn folds a 2-class LDA into one score s: p(1) = sigmoid(s) = softmax([0, s]).
        coef = np.vstack([np.zeros_like(coef), coef])
        intercept = np.concatenate([[0.0], intercept])
    head = nn.Linear(m.head.in_features, n_classes)
    with torch.no_grad():
        head.weight.copy_(torch.from_numpy(coef.astype(np.float32)))
        head.bias.copy_(torch.from_numpy(intercept.astype(np.float32)))
    m.head = head
    m.n_classes = n_classes
    m.eval()
    return m


def _trunk_output(m: CRNN, x: torch.Tensor) -> torch.Tensor:
    """What the dense layers receive (GRU state, plus the feature skip if the model has one)."""
    saved = m.embed
    m.embed = nn.Identity()  # type: ignore[assignment]
    try:
        return m.embedding(x)
    finally:
        m.embed = saved


def calibrate(manifest: Manifest, recordings: Sequence[Recording], classes: tuple[str, ...],
              out: Path, cfg: CalibrationConfig, log: Log = print,
              source: str = "", *, replace: bool = False,
              keep_unfit: bool = True) -> ModelFolder:
    """Adapt the model of ``manifest`` to ``recordings`` and write a model folder to ``out``.

    The int8 gate is measured on the calibration windows themselves (there is no held-out
    data here; ``edge-eval --protocol per-user`` measures on later sessions). Raises
    ``ModelError`` before any work if a file of ``manifest`` (checkpoint included) is
    missing or differs from its sha256, or ``out`` exists and ``replace`` is false (see
    ``export.package.staged_folder``); ``UnfitInt8Error`` instead of installing ``out`` when
    int8 is unfit and ``keep_unfit`` is false. Blocks for the whole fit and export (seconds
    to minutes, depending on method and data).
    """
    t0 = time.monotonic()
    check_out_folder(out, replace)  # now, not after minutes of fitting
    verify_files(manifest, checkpoint=True)
    pre = manifest.preprocessing
    xr, y, _ = windows_of(recordings, pre)
    if len(xr) == 0:
        raise DatasetError(f"{source or 'recordings'}: no window of {pre.window} samples; "
                           f"record longer gestures")
    missing = sorted(set(range(len(classes))) - set(y.tolist()))
    if missing:
        raise DatasetError(f"{source or 'recordings'}: no recording of class(es) "
                           f"{[classes[i] for i in missing]}; every gesture needs at least one")
    x = network_input(xr, pre)
    base_model = load_checkpoint(checkpoint_path(manifest))
    model = adapt_crnn(base_model, x, y, len(classes), cfg)
    baseline = train_baseline(feature_input(xr, pre), y)
    t_fit = time.monotonic() - t0
    step = max(1, len(x) // cfg.int8_windows)
    persons = sorted({r.person for r in recordings})
    sessions = sorted({f"{r.person}/{r.session}" for r in recordings})
    extra = {
        "training": {"kind": "per-user calibration", "base_model": str(manifest.path),
                     "base_sha256": manifest.raw["models"]["fp32"]["sha256"],
                     "persons": {"train": persons, "validation": [], "test": []},
                     "sessions": sessions, "windows": int(len(x)),
                     "files": len(recordings), "calibration": asdict(cfg),
                     "seconds_fit": round(t_fit, 2)},
        "evaluation": {"note": "accuracies measured on the calibration recordings themselves; "
                               "run edge-eval --protocol per-user for held-out figures"},
    }
    # lda and head change only the dense layers: patch the shipped fp32 graph.
    dense_from = manifest.model_path("fp32") if cfg.method in ("lda", "head") else None
    with staged_folder(out, replace) as staging:
        folder = write_models(staging, model, baseline, pre, classes, x[::step],
                              created_by="edge-calibrate", extra=extra, dense_from=dense_from)
        probs = {v: folder.classifier(v).run_prepared(x if v != "baseline"
                                                      else feature_input(xr, pre))
                 for v in ("fp32", "int8", "baseline")}
        # The exported graph must compute what the adapted torch model computes (it was
        # patched, not re-traced, for lda and head): check on real windows.
        ref, _ = predict_torch(model, x[:256])
        if not np.allclose(probs["fp32"][:256], ref, atol=1e-3):
            raise ModelError(f"{out}: exported fp32 disagrees with the adapted model (max diff "
                             f"{np.abs(probs['fp32'][:256] - ref).max():.2e}); please report")
        preds = {v: p.argmax(1) for v, p in probs.items()}
        accs = {v: float((p == y).mean()) for v, p in preds.items()}
        for v, a in accs.items():
            folder.manifest["models"][v]["accuracy"] = {"calibration_data": round(a, 4)}
        agreement = float((preds["fp32"] == preds["int8"]).mean())
        fit = folder.apply_int8_gate(accs["fp32"], accs["int8"], agreement,
                                     "calibration windows")
        summary = (f"calibrated on {len(x)} windows of {', '.join(persons)} in "
                   f"{time.monotonic() - t0:.1f} s (fit {t_fit:.1f} s); accuracy on them: fp32 "
                   f"{accs['fp32'] * 100:.1f} %, int8 {accs['int8'] * 100:.1f} % "
                   f"({'fit' if fit else 'UNFIT'}), baseline {accs['baseline'] * 100:.1f} %")
        if not fit and not keep_unfit:
            gate = folder.manifest["models"]["int8"]["gate"]
            raise UnfitInt8Error(
                f"the calibrated int8 model is UNFIT: it loses {gate['loss_points']:.1f} accuracy"
                f" points against fp32 on the calibration windows (limit"
                f" {gate['max_loss_points']} points), so nothing was written to {out} ({summary})."
                f" Record the gestures again (steady, every gesture distinct), or pass"
                f" --keep-unfit to write it anyway (the runtime then needs variant fp32)")
        folder.manifest["training"]["seconds_total"] = round(time.monotonic() - t0, 2)
        folder.finish()
    folder.out = out
    log(summary)
    return folder


def _recordings_root(path: Path) -> tuple[Path, list[str] | None, list[str] | None]:
    """Accept a root of persons, one person's folder or one session folder."""
    if not path.is_dir():
        raise DatasetError(f"recordings folder {path} does not exist")
    if any(path.glob("classe_*.dat")):          # a session folder
        return path.parent.parent, [path.parent.name], [path.name]
    if any(path.glob("*/classe_*.dat")):        # a person folder
        return path.parent, [path.name], None
    return path, None, None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="model folder or its manifest.json")
    ap.add_argument("--recordings", required=True, type=Path,
                    help="edge-record folder: <person>/<session>/classe_<i>.dat, a person's "
                         "folder or a session folder")
    ap.add_argument("--out", required=True, type=Path, help="folder for the adapted models")
    ap.add_argument("--classes", help="comma-separated class names (default: classes.json in "
                                      "the recordings, else the model's)")
    ap.add_argument("--method", choices=list(METHODS), default=CalibrationConfig.method)
    ap.add_argument("--epochs", type=int, default=CalibrationConfig.epochs)
    ap.add_argument("--force", action="store_true",
                    help="replace an existing model folder at --out (only once the new one "
                         "is complete)")
    ap.add_argument("--keep-unfit", action="store_true",
                    help="write the models even if int8 fails its accuracy gate (marked "
                         "unfit; the runtime then needs variant fp32)")
    args = ap.parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _interrupt)  # clean up the staging folder too
    try:
        manifest = load_manifest(args.model)
        root, persons, sessions = _recordings_root(args.recordings)
        if args.classes:
            classes = tuple(c.strip() for c in args.classes.split(",") if c.strip())
        else:
            classes = find_classes(root) or manifest.classes
        ds = load_dataset(root, classes=classes, persons=persons, sessions=sessions,
                          channels=manifest.preprocessing.channels)
        if len(ds.persons) != 1:
            raise DatasetError(f"{args.recordings}: holds {len(ds.persons)} persons "
                               f"{ds.persons}; calibrate one person at a time")
        folder = calibrate(manifest, ds.recordings, ds.classes, args.out,
                           CalibrationConfig(method=args.method, epochs=args.epochs),
                           source=str(args.recordings), replace=args.force,
                           keep_unfit=args.keep_unfit)
        if not folder.manifest["models"]["int8"]["fit"]:
            print(f"edge-calibrate: WARNING: the int8 model in {args.out} is UNFIT (gate "
                  f"{folder.manifest['models']['int8']['gate']}); kept because of --keep-unfit;"
                  f" run it with variant fp32", file=sys.stderr)
        print(f"wrote {args.out}/manifest.json")
    except UnfitInt8Error as exc:
        print(f"edge-calibrate: {exc}", file=sys.stderr)
        return EXIT_UNFIT
    except GestureEdgeError as exc:
        print(f"edge-calibrate: {exc}", file=sys.stderr)
        return EXIT_USER
    except KeyboardInterrupt:
        print(f"edge-calibrate: interrupted; {args.out} is as it was before", file=sys.stderr)
        return EXIT_SIGNAL
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    raise SystemExit(main())
