"""``edge-export --pipeline dyn3d``: the 3D-CNN + LSTM for dynamic hand gestures (issue 18).

    python -m export.dyn3d_train --train DIR_S1 --test DIR_S2 --out models/dyn3d

Both folders are written by ``python -m export.render_dynamic`` (``--part train`` and ``--part
test``: disjoint source photos and trajectory rows). Cross-validation inside the training
clips, 3 folds grouped by the hand photo's frame block, chooses the LSTM width; the model is
then trained on all training clips, exported to ONNX (fp32; int8 static QDQ for the convs and
the dense layer, the LSTM kept fp32), checked against torch, gated on the held-out clips and
timed per clip on one thread. Writes ``manifest.json``, ``evaluation.json``, ``report.md`` and
the confusion matrices.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from torch import nn

from edge.dyn3d import (
    DYN3D_INPUT,
    DYN3D_OUTPUT,
    MANIFEST_KIND,
    MANIFEST_SCHEMA,
    MODEL_KIND,
    STILL_LABEL,
    Dyn3dSettings,
    load_dyn3d_manifest,
    network_input,
)
from edge.errors import DatasetError, ModelError
from export.dyn3d_model import Dyn3dNet, flops, parameter_count
from export.hands_data import photo_group
from export.jobs import exit_status
from export.onnx_export import WindowReader, dynamo_export, initializer_bytes, strip_debug_info
from export.package import INT8_MAX_LOSS_POINTS, file_record, library_versions
from export.render_dynamic import DYN_CLASSES, LABELS_FILE, read_set

FILES = {"fp32": "dyn3d_fp32.onnx", "int8": "dyn3d_int8.onnx"}
CHECKPOINT = "dyn3d.pt"
EVALUATION = "evaluation.json"
#: LSTM widths and pool grids (export.dyn3d_model.GRIDS) cross-validation chooses from.
HIDDENS = (64,)
GRIDS = ((4, 4), (6, 8))
#: The one-cycle schedule's peak learning rate: 1e-2 trained whole clips well (the first
#: export) but diverged for a few epochs once held windows were added; 3e-3 did not.
LR = 3e-3
#: ``held_windows``: the fraction of training clips shifted as the ring sees a gesture begin or
#: end, the largest shift, and the gesture frames a window needs to keep its gesture's label
#: (half the ring: fewer, and the window is labelled still).
HELD_FRACTION = 0.5
MAX_HOLD_SHIFT = 15
MIN_GESTURE_FRAMES = 10
CONV_WIDTH = 8
CV_FOLDS = 3
#: torch and onnxruntime compute in different orders: probabilities agree to about 1e-5;
#: a difference above this is an export error, not rounding.
ONNX_TOLERANCE = 1e-3
QUANT_SETTINGS: dict[str, object] = {
    "format": "QDQ", "per_channel": True, "reduce_range": True, "activation_type": "QUInt8",
    "weight_type": "QInt8", "calibrate_method": "MinMax",
    "int8_ops": ["Conv", "MaxPool", "Gemm", "MatMul"], "fp32_ops": ["LSTM", "Softmax"]}
#: A mirrored clip shows the same gesture with the circle turned the other way.
MIRRORED = {"clockwise": "counter_clockwise", "counter_clockwise": "clockwise"}


def load_clips(root: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(clips uint8, labels, group of each clip's hand photo, info) of a rendered set."""
    x, y, info = read_set(root)
    with open(root / LABELS_FILE, newline="") as f:
        groups = np.array([photo_group(r["hand_photo"]) for r in csv.DictReader(f)])
    return x, y, groups, info


def mirror_index() -> np.ndarray:
    return np.array([DYN_CLASSES.index(MIRRORED.get(c, c)) for c in DYN_CLASSES])


def held_windows(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                 fraction: float = HELD_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """What the runtime's ring holds as a gesture starts or ends: ``fraction`` of the clips
    shifted by 1..``MAX_HOLD_SHIFT`` frames, the gap filled by holding the first frame (the
    gesture not yet begun) or the last (ended). A window keeping fewer than
    ``MIN_GESTURE_FRAMES`` gesture frames is labelled still: no gesture is there to fire yet,
    so the recogniser waits rather than naming the start of every gesture "move"."""
    x, y = x.copy(), y.copy()
    frames = x.shape[1]
    still = DYN_CLASSES.index(STILL_LABEL)
    for k in np.flatnonzero(rng.random(len(x)) < fraction):
        shift = int(rng.integers(1, MAX_HOLD_SHIFT + 1)) * (1 if rng.random() < 0.5 else -1)
        clip = x[k]
        if shift > 0:  # the gesture starts `shift` frames into the window
            x[k] = np.concatenate([np.repeat(clip[:1], shift, 0), clip[:frames - shift]])
        else:  # it ended |shift| frames ago
            x[k] = np.concatenate([clip[-shift:], np.repeat(clip[-1:], -shift, 0)])
        if frames - abs(shift) < MIN_GESTURE_FRAMES:
            y[k] = still
    return x, y


def train_net(x: np.ndarray, y: np.ndarray, hidden: int, seed: int, epochs: int,
              grid: tuple[int, int] = (4, 4), width: int = CONV_WIDTH, batch: int = 32,
              lr: float = LR, held: float = HELD_FRACTION, log: Any = print) -> Dyn3dNet:
    """Train on clips ``x`` (uint8) with labels ``y``, ``held`` of each batch as
    ``held_windows``; deterministic for a seed on one machine. Blocks for about 0.3 s per
    batch of 32 on one core."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Dyn3dNet(len(DYN_CLASSES), width=width, hidden=hidden, grid=grid)
    steps = epochs * ((len(x) + batch - 1) // batch)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    mirror = torch.from_numpy(mirror_index())
    loss_fn = nn.CrossEntropyLoss()
    model.train()
    t0 = time.monotonic()
    for epoch in range(epochs):
        order = rng.permutation(len(x))
        total = 0.0
        for i in range(0, len(x), batch):
            idx = order[i:i + batch]
            xw, yw = held_windows(x[idx], y[idx], rng, held) if held else (x[idx], y[idx])
            xb = torch.from_numpy(network_input(xw))
            yb = torch.from_numpy(yw)
            # Half the batch mirrored left-right with the mirrored labels.
            flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
            xb = torch.where(flip[:, None, None, None, None], xb.flip(3), xb)
            yb = torch.where(flip, mirror[yb], yb)
            # A brightness gain per clip: cameras and rooms differ.
            xb = xb * torch.from_numpy(rng.uniform(0.8, 1.2, (len(idx), 1, 1, 1, 1))
                                       .astype(np.float32))
            opt.zero_grad()
            loss = loss_fn(model.logits(xb), yb)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        log(f"    epoch {epoch + 1}/{epochs}: loss {total / len(x):.3f} "
            f"({time.monotonic() - t0:.0f} s)")
    return model.eval()


def predict(model: Dyn3dNet, x: np.ndarray, batch: int = 64) -> np.ndarray:
    with torch.no_grad():
        return np.concatenate([model(torch.from_numpy(network_input(x[i:i + batch]))).numpy()
                               for i in range(0, len(x), batch)])


def folds_of(y: np.ndarray, groups: np.ndarray, seed: int, folds: int = CV_FOLDS
             ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Folds stratified by class, grouped by hand photo block: a fold's clips never show a
    hand its training clips showed."""
    from sklearn.model_selection import StratifiedGroupKFold

    cv = StratifiedGroupKFold(folds, shuffle=True, random_state=seed)
    return list(cv.split(np.zeros(len(y)), y, groups))


def candidate_key(grid: tuple[int, int], hidden: int) -> str:
    return f"{grid[0]}x{grid[1]}/{hidden}"


def parse_candidate(key: str) -> tuple[tuple[int, int], int]:
    g, h = key.split("/")
    rows, cols = g.split("x")
    return (int(rows), int(cols)), int(h)


def cross_validate(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int, epochs: int,
                   candidates: Sequence[tuple[tuple[int, int], int]], lr: float = LR,
                   held: float = HELD_FRACTION, log: Any = print) -> dict[str, Any]:
    """Clip accuracy per fold of each (pool grid, LSTM width), inside the training clips."""
    out: dict[str, Any] = {}
    folds = folds_of(y, groups, seed)
    for grid, hidden in candidates:
        key = candidate_key(grid, hidden)
        accs = []
        for k, (tr, va) in enumerate(folds):
            log(f"  cv grid/LSTM {key} fold {k + 1}/{len(folds)} ({len(tr)} clips)")
            model = train_net(x[tr], y[tr], hidden, seed, epochs, grid=grid, lr=lr, held=held,
                              log=log)
            accs.append(float((predict(model, x[va]).argmax(1) == y[va]).mean()))
            log(f"  cv grid/LSTM {key} fold {k + 1}: {accs[-1] * 100:.1f} %")
        out[key] = {"fold_accuracy": [round(a, 4) for a in accs],
                    "mean": round(float(np.mean(accs)), 4)}
    return out


def choose(cv: dict[str, Any]) -> str:
    """The best mean; on a tie the cheaper model (smaller LSTM, then coarser grid: fewer
    FLOPs)."""
    def cost(key: str) -> tuple[int, int]:
        grid, hidden = parse_candidate(key)
        return hidden, grid[0] * grid[1]

    return max(cv, key=lambda k: (cv[k]["mean"], tuple(-c for c in cost(k))))


def export_onnx(model: Dyn3dNet, path: Path) -> Path:
    w, h = model.size
    return dynamo_export(model, torch.zeros(2, model.frames, h, w, 3), path, DYN3D_INPUT,
                         (DYN3D_OUTPUT,))


def quantize(fp32: Path, int8: Path, calibration: np.ndarray) -> Path:
    """Static QDQ int8 of the convs, pools and dense layer, calibrated on training clips; the
    LSTM (no static int8 kernel in onnxruntime) and the softmax stay fp32."""
    import onnx

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=False)
        keep = [n.name for n in onnx.load(str(pre)).graph.node
                if n.op_type in ("Softmax", "LSTM")]
        quantize_static(str(pre), str(int8), WindowReader(network_input(calibration),
                                                          DYN3D_INPUT, batch=16),
                        quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep,
                        op_types_to_quantize=list(QUANT_SETTINGS["int8_ops"]))  # type: ignore[call-overload]
    return strip_debug_info(int8)


def session(path: Path, threads: int = 1) -> Any:
    import onnxruntime as ort

    from edge.inference import session_options

    return ort.InferenceSession(str(path), sess_options=session_options(threads),
                                providers=["CPUExecutionProvider"])


def run_onnx(sess: Any, x: np.ndarray, batch: int = 32) -> np.ndarray:
    return np.concatenate([sess.run([DYN3D_OUTPUT], {DYN3D_INPUT: network_input(
        x[i:i + batch])})[0] for i in range(0, len(x), batch)])


def bench(path: Path, clip: np.ndarray, runs: int, threads: int = 1) -> dict[str, Any]:
    """Batch-1 latency of one clip (network input included) over ``runs`` runs after 20
    untimed warm-up runs, by ``time.perf_counter``: p50/p99/max ms."""
    sess = session(path, threads)
    for _ in range(20):
        run_onnx(sess, clip[None])
    t = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        run_onnx(sess, clip[None])
        t[i] = (time.perf_counter() - t0) * 1e3
    return {"runs": runs, "threads": threads, "p50_ms": round(float(np.percentile(t, 50)), 3),
            "p99_ms": round(float(np.percentile(t, 99)), 3), "max_ms": round(float(t.max()), 3),
            "affinity": sorted(os.sched_getaffinity(0)),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def confusion(y: np.ndarray, pred: np.ndarray, n: int) -> list[list[int]]:
    m = np.zeros((n, n), np.int64)
    np.add.at(m, (y, pred), 1)
    return m.tolist()


def evaluate(folder: Path, x: np.ndarray, y: np.ndarray, model: Dyn3dNet | None = None,
             log: Any = print) -> dict[str, Any]:
    """Held-out clip accuracy and confusion of each ONNX variant in ``folder``, int8's
    agreement with fp32, and (given the torch ``model``) fp32's largest difference from it
    on the first 16 clips."""
    out: dict[str, Any] = {"classes": list(DYN_CLASSES), "clips": int(len(y))}
    preds = {}
    for v, name in FILES.items():
        probs = run_onnx(session(folder / name, threads=2), x)
        preds[v] = probs.argmax(1)
        acc = float((preds[v] == y).mean())
        out[v] = {"accuracy": round(acc, 4),
                  "per_class": {c: round(float((preds[v][y == i] == i).mean()), 4)
                                for i, c in enumerate(DYN_CLASSES) if (y == i).any()},
                  "confusion": confusion(y, preds[v], len(DYN_CLASSES))}
        if v == "fp32" and model is not None:
            diff = float(np.abs(probs[:16] - predict(model, x[:16])).max())
            out["fp32"]["max_abs_diff_vs_torch"] = diff
        log(f"  {v}: {acc * 100:.1f} % of {len(y)} held-out clips")
    out["int8"]["agreement_with_fp32"] = round(float((preds["int8"] == preds["fp32"]).mean()),
                                               4)
    return out


def build(train: Path, test: Path, out: Path, seed: int = 0, epochs: int = 20,
          hiddens: Sequence[int] = HIDDENS, cv_epochs: int | None = None, bench_runs: int = 200,
          threads: int = 2, command: str | None = None, log: Any = print,
          grids: Sequence[tuple[int, int]] = GRIDS, lr: float = LR,
          held: float = HELD_FRACTION) -> dict[str, Any]:
    """The whole export; returns the manifest written to ``out/manifest.json``.

    Blocks for minutes: 3 x len(grids) x len(hiddens) + 1 trainings, two exports, evaluation,
    timing."""
    from export.dyn3d_report import write_report

    torch.set_num_threads(threads)
    t_start = time.monotonic()
    x, y, groups, info = load_clips(train)
    xt, yt, _, info_t = load_clips(test)
    if info.get("part") == info_t.get("part"):
        raise DatasetError(f"--train {train} and --test {test} are both the "
                               f"{info.get('part')!r} part; render the test set with --part "
                               "test (disjoint photos)")
    log(f"training clips {train}: {len(y)}; held-out clips {test}: {len(yt)}")
    cv_epochs = epochs if cv_epochs is None else cv_epochs
    candidates = [((int(g[0]), int(g[1])), int(h)) for g in grids for h in hiddens]
    if cv_epochs > 0:
        log(f"cross-validation inside the training clips ({CV_FOLDS} folds by hand photo):")
        cv = cross_validate(x, y, groups, seed, cv_epochs, candidates, lr, held, log)
        grid, hidden = parse_candidate(choose(cv))
    else:
        cv, (grid, hidden) = {}, candidates[0]
    log(f"chosen pool grid {grid[0]}x{grid[1]}, LSTM width {hidden}; training on all "
        f"{len(y)} clips")
    model = train_net(x, y, hidden, seed, epochs, grid=grid, lr=lr, held=held, log=log)
    out.mkdir(parents=True, exist_ok=True)
    fp32 = export_onnx(model, out / FILES["fp32"])
    calib = x[np.random.default_rng(seed).permutation(len(x))[:128]]
    int8 = quantize(fp32, out / FILES["int8"], calib)
    torch.save({"state_dict": model.state_dict(), "architecture": model.architecture()},
               out / CHECKPOINT)
    settings = Dyn3dSettings(frames=model.frames, size=model.size)
    entry = {"input": {"name": DYN3D_INPUT, "shape": list(settings.input_shape()),
                       "dtype": "float32"}, "output": DYN3D_OUTPUT, "kind": MODEL_KIND}
    fl = flops(model)
    manifest: dict[str, Any] = {
        "schema_version": MANIFEST_SCHEMA, "kind": MANIFEST_KIND,
        "created_by": "export.dyn3d_train",
        "created_from": command or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "classes": list(DYN_CLASSES), "preprocessing": settings.to_dict(),
        "models": {"fp32": {**file_record(fp32), **entry, "fit": True},
                   "int8": {**file_record(int8), **entry, "fit": False,
                            "quantisation": QUANT_SETTINGS}},
        "checkpoint": {**file_record(out / CHECKPOINT), "architecture":
                       f"Dyn3dNet conv width {model.width}, grid {grid[0]}x{grid[1]}, LSTM "
                       f"{hidden} "
                       "(export/dyn3d_model.py)"},
        "model": {"parameters": parameter_count(model), "flops_per_clip": fl,
                  **model.architecture()},
        "sizes": {"int8_over_fp32": round(int8.stat().st_size / fp32.stat().st_size, 3),
                  "int8_over_fp32_weights": round(initializer_bytes(int8)
                                                  / initializer_bytes(fp32), 3)},
        "training": {"clips_dir": str(train), "clips": int(len(y)), "seed": seed,
                     "render": info, "epochs": epochs, "cv_epochs": cv_epochs,
                     "hidden": hidden, "grid": list(grid), "lr": lr, "cross_validation": cv,
                     "held_windows": {"fraction": held, "max_shift": MAX_HOLD_SHIFT,
                                      "min_gesture_frames": MIN_GESTURE_FRAMES},
                     "cv_folds": CV_FOLDS,
                     "int8_calibration_clips": int(len(calib))},
        "versions": library_versions(),
    }
    log(f"held-out clips {test}:")
    result = evaluate(out, xt, yt, model, log)
    diff = result["fp32"]["max_abs_diff_vs_torch"]
    if diff > ONNX_TOLERANCE:
        raise ModelError(f"{fp32}: onnxruntime's probabilities differ from torch's by "
                               f"{diff:.2e} (> {ONNX_TOLERANCE}); the export is wrong")
    loss = (result["fp32"]["accuracy"] - result["int8"]["accuracy"]) * 100
    manifest["models"]["int8"]["fit"] = bool(loss <= INT8_MAX_LOSS_POINTS)
    manifest["models"]["int8"]["gate"] = {
        "max_loss_points": INT8_MAX_LOSS_POINTS, "loss_points": round(loss, 3),
        "fp32_accuracy": result["fp32"]["accuracy"], "int8_accuracy": result["int8"]["accuracy"],
        "agreement": result["int8"]["agreement_with_fp32"], "measured_on": str(test)}
    for v in FILES:
        manifest["models"][v]["accuracy"] = {"held-out-clips": {
            "accuracy": result[v]["accuracy"], "clips": int(len(yt)), "dataset": str(test)}}
    manifest["evaluation"] = {"dataset": str(test), "render": info_t, "protocol":
                              "held-out clips (another seed, disjoint source photos and "
                              "trajectory rows), clip accuracy of the 20-frame clip"}
    _write(out, manifest)
    log(f"timing one clip, 1 thread, {bench_runs} runs per variant")
    timing = {v: bench(out / FILES[v], xt[0], bench_runs) for v in FILES}
    for v, t in timing.items():
        log(f"  {v}: p50 {t['p50_ms']:.2f} ms, p99 {t['p99_ms']:.2f} ms")
    result["timing"] = timing
    result["seconds_total"] = round(time.monotonic() - t_start, 1)
    (out / EVALUATION).write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    write_report(out, manifest, result)
    log(f"wrote {out}/ in {result['seconds_total']:.0f} s")
    return manifest


def _write(out: Path, manifest: dict[str, Any]) -> None:
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    load_dyn3d_manifest(out)  # what the runtime will read: fails here, not on a device


def main(argv: Sequence[str] | None = None, prog: str = "python -m export.dyn3d_train") -> int:
    """The export's command line (also ``edge-export --pipeline dyn3d``); the exit status."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--train", type=Path, required=True,
                    help="clips to train on (render_dynamic --part train)")
    ap.add_argument("--test", type=Path, required=True,
                    help="held-out clips (render_dynamic --part test, another seed)")
    ap.add_argument("--out", type=Path, default=Path("models/dyn3d"))
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--epochs", type=int, default=20, help="epochs of the final training")
    ap.add_argument("--cv-epochs", type=int, default=12,
                    help="epochs of each cross-validation training (fewer than the final "
                         "model's: 3 folds x candidates must fit in minutes on 2 cores); 0: no "
                         "cross-validation, the first candidate")
    ap.add_argument("--hiddens", default=",".join(map(str, HIDDENS)),
                    help="LSTM widths cross-validation chooses from")
    ap.add_argument("--grids", default=",".join(f"{r}x{c}" for r, c in GRIDS),
                    help="pool grids (rows x columns of the per-frame 384-d feature) "
                         "cross-validation chooses from")
    ap.add_argument("--lr", type=float, default=LR, help="peak learning rate")
    ap.add_argument("--held", type=float, default=HELD_FRACTION,
                    help="fraction of training clips shifted as the ring sees a gesture begin "
                         "or end (held_windows); 0: whole clips only")
    ap.add_argument("--bench-runs", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2, help="torch training threads")
    args = ap.parse_args(argv)
    command = " ".join([prog, *(sys.argv[1:] if argv is None else argv)])
    grids = [parse_candidate(f"{g}/0")[0] for g in args.grids.split(",")]
    return exit_status(prog, lambda: build(
        args.train, args.test, args.out, args.seed, args.epochs,
        [int(h) for h in args.hiddens.split(",")], args.cv_epochs, args.bench_runs,
        args.threads, command, grids=grids, lr=args.lr, held=args.held))


if __name__ == "__main__":
    raise SystemExit(main())
