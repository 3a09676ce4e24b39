"""Train, export and gate the MHI gesture CNN: ``python -m export.mhi_train``.

    edge-export --pipeline mhi --train DIR_SEED1 --test DIR_SEED2 --out models/mhi
    (the same as python -m export.mhi_train --train ... )

``--train`` and ``--test`` are folders written by ``edge-render-gestures`` with different
seeds, so no test figure was seen or tuned on: the CNN's width, and then the confidence
threshold below which a movement gives no command, are chosen by 3-fold cross-validation over
the training clips (the threshold on the out-of-fold clips scored); the final CNN is trained
on all of them, exported fp32 and int8 (static QDQ, calibrated on training MHIs), and both
are scored on the test clips through the runtime's ``MhiRecogniser`` (``export.mhi_eval``).
int8 is marked unfit when it loses more than ``INT8_MAX_LOSS_POINTS`` against fp32 there. The
figures are on held-out *renders*, not on video of people.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from torch import nn

from edge.errors import GestureEdgeError
from edge.mhi import (
    MANIFEST_KIND,
    MANIFEST_SCHEMA,
    MHI_INPUT,
    MHI_OUTPUT,
    MODEL_KIND,
    MhiSettings,
    network_input,
    parse_mhi_manifest,
    triggered_mhis,
)
from export.mhi_model import MhiCNN
from export.onnx_export import WindowReader, dynamo_export, initializer_bytes, strip_debug_info
from export.package import INT8_MAX_LOSS_POINTS, file_record, library_versions
from export.render_gestures import LABELS, NONE_LABEL, read_clip, read_labels

FILES = {"fp32": "mhi_cnn_fp32.onnx", "int8": "mhi_cnn_int8.onnx"}
CHECKPOINT = "mhi_cnn.pt"
EVALUATION = "evaluation.json"
#: The widths cross-validation chooses from (channels of the first conv block).
WIDTHS = (8, 16)
#: The confidence thresholds cross-validation chooses from (``MhiSettings.threshold``: below
#: it a movement is invalid and gives no command).
THRESHOLDS = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
QUANT_SETTINGS: dict[str, object] = {
    "format": "QDQ", "per_channel": True, "reduce_range": True, "activation_type": "QUInt8",
    "weight_type": "QInt8", "calibrate_method": "MinMax",
    "int8_ops": ["Conv", "MaxPool", "Gemm", "MatMul"], "fp32_ops": ["Softmax"]}


def clip_samples(root: Path, settings: MhiSettings, log: Any = print
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(MHIs, labels, clip numbers) of every clip of a rendered dataset.

    A clip gives the MHIs the runtime would classify (``triggered_mhis``), labelled with the
    clip's label; a clip where nothing triggers gives its MHI a few frames after the gesture
    ended (a gesture) or its last MHI ("none"), so every clip counts once at least.
    """
    xs, ys, ids = [], [], []
    infos = read_labels(root)
    for n, info in enumerate(infos):
        frames = read_clip(root, info)
        picked, last = triggered_mhis(frames, settings, color="bgr")
        if not picked:
            if info.label == NONE_LABEL:
                picked = [(len(frames) - 1, last)]
            else:
                end = info.gesture_start + info.gesture_frames + settings.quiet_frames
                picked = [(end, triggered_mhis(frames[:end], settings, color="bgr")[1])]
        for _, mhi in picked:
            xs.append(mhi)
            ys.append(LABELS.index(info.label))
            ids.append(n)
    log(f"{root}: {len(infos)} clips, {len(xs)} MHI samples")
    return np.stack(xs), np.asarray(ys, np.int64), np.asarray(ids)


#: A mirrored view (the image flipped left-right) shows the same gesture by the other arm, the
#: person's left and right swapped and a circle turning the other way; the rest keep their name.
MIRRORED = {"left": "right", "right": "left", "open": "close", "close": "open"}


def mirror_index() -> np.ndarray:
    """Label index -> the label index of the mirrored view."""
    return np.array([LABELS.index(MIRRORED.get(c, c)) for c in LABELS])


def train_cnn(x: np.ndarray, y: np.ndarray, settings: MhiSettings, width: int, seed: int,
              epochs: int = 40, batch: int = 64) -> MhiCNN:
    """Train the CNN on MHIs ``x`` (uint8) with labels ``y``; deterministic for a seed."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = MhiCNN(len(LABELS), settings.size, width)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=epochs *
                                                ((len(x) + batch - 1) // batch))
    xt, yt = torch.from_numpy(network_input(x)), torch.from_numpy(y)
    mirror = torch.from_numpy(mirror_index())
    loss_fn = nn.CrossEntropyLoss()
    model.train()
    for _ in range(epochs):
        order = rng.permutation(len(x))
        for i in range(0, len(x), batch):
            idx = torch.from_numpy(order[i:i + batch])
            xb, yb = xt[idx], yt[idx]
            # Shifts of up to 3 MHI pixels: the person stands anywhere in the view.
            dx, dy = (int(v) for v in rng.integers(-3, 4, 2))
            xb = torch.roll(xb, (dy, dx), (2, 3))
            # Half the batch mirrored, with the mirrored labels: twice the views per clip.
            flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
            xb = torch.where(flip[:, None, None, None], xb.flip(3), xb)
            yb = torch.where(flip, mirror[yb], yb)
            opt.zero_grad()
            loss = loss_fn(model.logits(xb), yb)
            loss.backward()
            opt.step()
            sched.step()
    return model.eval()


def predict(model: MhiCNN, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(network_input(x))).numpy()


def cross_validate(x: np.ndarray, y: np.ndarray, ids: np.ndarray, settings: MhiSettings,
                   seed: int, folds: int = 3, log: Any = print, widths: Sequence[int] = WIDTHS,
                   epochs: int = 40) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Sample accuracy of each width over ``folds`` folds by clip, inside the training set, and
    each width's out-of-fold class probabilities (every sample predicted by the CNN that did
    not see its clip)."""
    clips = np.unique(ids)
    fold_of = dict(zip(clips, np.random.default_rng(seed).permutation(len(clips)) % folds,
                       strict=True))
    f = np.array([fold_of[i] for i in ids])
    out: dict[str, Any] = {}
    held_out: dict[str, np.ndarray] = {}
    for width in widths:
        accs = []
        probs = np.zeros((len(x), len(LABELS)), np.float32)
        for k in range(folds):
            model = train_cnn(x[f != k], y[f != k], settings, width, seed, epochs)
            probs[f == k] = predict(model, x[f == k])
            accs.append(float((probs[f == k].argmax(1) == y[f == k]).mean()))
            log(f"  cv width {width} fold {k + 1}/{folds}: {accs[-1] * 100:.1f} %")
        out[str(width)] = {"fold_accuracy": [round(a, 4) for a in accs],
                           "mean": round(float(np.mean(accs)), 4)}
        held_out[str(width)] = probs
        log(f"  cv width {width}: {out[str(width)]}")
    return out, held_out


def clips_scored(probs: np.ndarray, y: np.ndarray, ids: np.ndarray, threshold: float) -> float:
    """The fraction of clips scored if the recogniser fired every sample whose best class is a
    gesture at ``threshold`` or above: a gesture clip scores when exactly its label fires (once
    or more: its samples are tau frames apart, so repeats are the runtime's one per tau), a
    "none" clip when nothing does."""
    none = LABELS.index(NONE_LABEL)
    best, conf = probs.argmax(1), probs.max(1)
    fires = (best != none) & (conf >= threshold)
    scored = 0
    clips = np.unique(ids)
    for c in clips:
        mine = ids == c
        fired = set(best[mine & fires].tolist())
        label = int(y[mine][0])
        scored += fired == set() if label == none else fired == {label}
    return scored / len(clips)


def choose_threshold(probs: np.ndarray, y: np.ndarray, ids: np.ndarray,
                     thresholds: Sequence[float] = THRESHOLDS) -> tuple[float, dict[str, float]]:
    """The threshold with the most out-of-fold clips scored (the higher one on a tie: a wrong
    command moves the arm) and the table it was chosen from."""
    table = {f"{t:g}": round(clips_scored(probs, y, ids, t), 4) for t in thresholds}
    best = max(thresholds, key=lambda t: (table[f"{t:g}"], t))
    return float(best), table


def export_onnx(model: MhiCNN, path: Path) -> Path:
    """The CNN as one ONNX file with a dynamic batch (the CRNN's exporter and settings)."""
    w, h = model.size
    return dynamo_export(model, torch.zeros(2, 1, h, w), path, MHI_INPUT, (MHI_OUTPUT,))


def quantize(fp32: Path, int8: Path, calibration: np.ndarray) -> Path:
    """Static QDQ int8, per-channel, calibrated on training MHIs; the softmax stays fp32."""
    import onnx

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=False)
        keep = [n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Softmax"]
        quantize_static(str(pre), str(int8), WindowReader(network_input(calibration), MHI_INPUT),
                        quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep,
                        op_types_to_quantize=list(QUANT_SETTINGS["int8_ops"]))  # type: ignore[call-overload]
    return strip_debug_info(int8)


def build(train: Path, test: Path, out: Path, seed: int = 0, log: Any = print,
          widths: Sequence[int] = WIDTHS, epochs: int = 40, command: str | None = None,
          thresholds: Sequence[float] = THRESHOLDS) -> dict[str, Any]:
    """The whole export; returns the manifest written to ``out/manifest.json``. ``command`` is
    the command line recorded as ``created_from`` (default: this process's).

    Blocks for minutes: 3 x len(widths) + 1 trainings, two exports, two evaluations."""
    from export.mhi_eval import evaluate_mhi
    from export.mhi_report import write_report

    torch.set_num_threads(2)
    settings = MhiSettings()
    x, y, ids = clip_samples(train, settings, log)
    log("cross-validation inside the training renders (3 folds by clip):")
    cv, held_out = cross_validate(x, y, ids, settings, seed, log=log, widths=widths,
                                  epochs=epochs)
    width = int(max(cv, key=lambda k: (cv[k]["mean"], -int(k))))
    threshold, threshold_cv = choose_threshold(held_out[str(width)], y, ids, thresholds)
    settings = replace(settings, threshold=threshold)
    log(f"chosen width {width}, threshold {threshold:g} (out-of-fold clips scored "
        f"{threshold_cv}); training on all {len(x)} samples")
    model = train_cnn(x, y, settings, width, seed, epochs)
    out.mkdir(parents=True, exist_ok=True)
    fp32 = export_onnx(model, out / FILES["fp32"])
    calib = x[np.random.default_rng(seed).permutation(len(x))[:256]]
    int8 = quantize(fp32, out / FILES["int8"], calib)
    torch.save({"state_dict": model.state_dict(),
                "architecture": {"n_classes": model.n_classes, "size": list(model.size),
                                 "width": model.width, "dropout": model.dropout}},
               out / CHECKPOINT)
    shape = ["batch", 1, settings.size[1], settings.size[0]]
    entry = {"input": {"name": MHI_INPUT, "shape": shape, "dtype": "float32"},
             "output": MHI_OUTPUT, "kind": MODEL_KIND, "accuracy": {}}
    manifest: dict[str, Any] = {
        "schema_version": MANIFEST_SCHEMA, "kind": MANIFEST_KIND,
        "created_by": "export.mhi_train",
        "created_from": command or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "classes": list(LABELS), "preprocessing": settings.to_dict(),
        "models": {"fp32": {**file_record(fp32), **entry},
                   "int8": {**file_record(int8), **entry, "fit": True,
                            "quantisation": QUANT_SETTINGS}},
        "checkpoint": {**file_record(out / CHECKPOINT), "architecture":
                       f"MhiCNN width {width} (export/mhi_model.py)"},
        "sizes": {"int8_over_fp32": round(int8.stat().st_size / fp32.stat().st_size, 3),
                  "int8_over_fp32_weights": round(initializer_bytes(int8)
                                                  / initializer_bytes(fp32), 3)},
        "training": {"renders": str(train), "clips": int(len(np.unique(ids))),
                     "samples": int(len(x)), "seed": seed, "width": width, "epochs": epochs,
                     "cross_validation": cv, "threshold": threshold,
                     "threshold_cross_validation": threshold_cv,
                     "int8_calibration_mhis": int(len(calib))},
        "versions": library_versions(),
    }
    _write(out, manifest)
    log(f"held-out renders {test}:")
    result = evaluate_mhi(out, test, log=log)
    for v in FILES:
        manifest["models"][v]["accuracy"] = {"held-out-renders": {
            "clips_scored": result[v]["scored"], "clips": result[v]["clips"],
            "dataset": str(test)}}
    loss = (result["fp32"]["scored"] - result["int8"]["scored"]) * 100
    manifest["models"]["int8"]["fit"] = bool(loss <= INT8_MAX_LOSS_POINTS)
    manifest["models"]["int8"]["gate"] = {
        "max_loss_points": INT8_MAX_LOSS_POINTS, "loss_points": round(loss, 3),
        "fp32_accuracy": round(result["fp32"]["scored"], 4),
        "int8_accuracy": round(result["int8"]["scored"], 4),
        "agreement": result["int8"]["agreement_with_fp32"], "measured_on": str(test)}
    manifest["evaluation"] = {"dataset": str(test), "protocol": "held-out renders (another "
                              "seed), clip scored when it gives exactly its one command"}
    _write(out, manifest)
    # The per-clip outcomes, for the report's later timing section and for people.
    (out / EVALUATION).write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    write_report(out, manifest, result)
    return manifest


def _write(out: Path, manifest: dict[str, Any]) -> None:
    parse_mhi_manifest(json.loads(json.dumps(manifest)), out / "manifest.json")
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def main(argv: Sequence[str] | None = None, prog: str = "python -m export.mhi_train") -> int:
    """The export's command line (also ``edge-export --pipeline mhi``); the exit status."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--train", type=Path, required=True, help="renders to train on (one seed)")
    ap.add_argument("--test", type=Path, required=True, help="held-out renders (another seed)")
    ap.add_argument("--out", type=Path, default=Path("models/mhi"))
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--widths", default=",".join(map(str, WIDTHS)),
                    help="CNN widths cross-validation chooses from")
    args = ap.parse_args(argv)
    command = " ".join([prog, *(sys.argv[1:] if argv is None else argv)])
    try:
        build(args.train, args.test, args.out, args.seed, widths=[
            int(w) for w in args.widths.split(",")], epochs=args.epochs, command=command)
    except GestureEdgeError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
