"""``models/dyn3d/report.md``: the 3D-CNN + LSTM's size, cost, choice, held-out figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from export.report import confusion_png


def _table(header: str, rows: list[str]) -> list[str]:
    cols = header.count("|") - 1
    return [header, "|" + "---|" * cols, *rows]


def write_report(out: Path, manifest: dict[str, Any], result: dict[str, Any]) -> Path:
    """Write ``report.md`` and ``confusion_<variant>.png`` into ``out``."""
    tr, m = manifest["training"], manifest["model"]
    gate = manifest["models"]["int8"]["gate"]
    render, held = tr["render"], manifest["evaluation"]["render"]
    fl = m["flops_per_clip"]
    lines = [
        "# Dynamic hand gestures, 3D-CNN + LSTM: export report",
        "",
        "**What the clips are.** Synthetic clips, not video of people: no real video of these "
        "gestures exists here. Each 20-frame 48x64 RGB clip is a real hand crop (a labelled "
        "box of `hand-photos`, under a feathered elliptical mask) moved over a real photo "
        "background (a region of another photo away from its hand) along a real index-"
        "fingertip trajectory of `hand-landmarks/point_history.csv` (clockwise, counter-"
        "clockwise, move; \"still\" is a real \"stop\" row), or along a parametric wave "
        "(side to side, the hand swinging) or beckon (a backward curl: the hand tilting back "
        "and shrinking) with a real \"stop\" row's tremor; each clip has the paper's random, "
        "centre or corner crop with scale jitter. The hand shape is random in every class. "
        "Figures on such clips say the network separates these motions; they are not a "
        "measure on real camera video.",
        "",
        f"- training clips: `{tr['clips_dir']}`, {tr['clips']} clips, render seed "
        f"{render['seed']}, part `{render['part']}` (training + validation photos and "
        "trajectory rows)",
        f"- held-out clips: `{manifest['evaluation']['dataset']}`, {result['clips']} clips, "
        f"render seed {held['seed']}, part `{held['part']}` (the test photos and rows only: "
        "no source photo or trajectory row of training appears in them)",
        f"- command: `{manifest['created_from']}`",
        f"- classes: {', '.join(manifest['classes'])}",
        "",
        "## Network",
        "",
        "Conv3D(3->{w}, 3x3x3, stride 1x2x2) + BN + ReLU -> MaxPool3D(1x2x2) -> Conv3D({w}->{c}, "
        "3x3x3) + BN + ReLU -> MaxPool3D to a {r}x{q} grid -> per frame {c}x{r}x{q} = 384 values, "
        "L2-normalised -> LSTM({h}) -> dense -> softmax (the paper's structure; the time axis "
        "is never pooled).".format(w=m["width"], h=m["hidden"], r=m["grid"][0], q=m["grid"][1],
                                   c=384 // (m["grid"][0] * m["grid"][1])),
        "",
        f"- parameters: {m['parameters']:,} (the paper's: 5.5 M)",
        f"- FLOPs per clip (2 x multiply-adds): {fl['total'] / 1e6:.1f} M (Conv3D "
        f"{fl['conv3d'] / 1e6:.1f} M, LSTM {fl['lstm'] / 1e6:.2f} M, dense "
        f"{fl['dense'] / 1e3:.1f} k)",
        f"- files: fp32 {manifest['models']['fp32']['size_bytes'] / 1e3:.0f} kB, int8 "
        f"{manifest['models']['int8']['size_bytes'] / 1e3:.0f} kB",
        "",
        f"## Choice by cross-validation (inside the training clips, {tr['cv_folds']} folds "
        "grouped by the hand photo's frame block)",
        "",
    ]
    if tr["cross_validation"]:
        lines += _table("| pool grid / LSTM width | fold clip accuracy | mean |", [
            f"| {k} | {', '.join(f'{a * 100:.1f} %' for a in cv['fold_accuracy'])} | "
            f"{cv['mean'] * 100:.1f} % |" for k, cv in tr["cross_validation"].items()])
        if len(tr["cross_validation"]) == 1:
            lines += ["", "One candidate was given: the cross-validation measures it and "
                      "chooses nothing."]
        lines += ["", f"Chosen: grid {tr['grid'][0]}x{tr['grid'][1]}, LSTM width {tr['hidden']} "
                  f"({tr['cv_epochs']} epochs per fold; the final model {tr['epochs']} epochs on "
                  f"all training clips, peak learning rate {tr['lr']:g}).", ""]
    else:
        lines += [f"No cross-validation in this export (`--cv-epochs 0`): one candidate (grid "
                  f"{tr['grid'][0]}x{tr['grid'][1]}, LSTM {tr['hidden']}) was given, so nothing "
                  f"was chosen here; {tr['epochs']} epochs on all training clips, peak learning "
                  f"rate {tr['lr']:g}.", ""]
    held = tr.get("held_windows", {"fraction": 0})
    lines += ["Training: AdamW, one-cycle schedule, batches of 32; half of each batch mirrored "
              "left-right with clockwise and counter-clockwise swapped, a brightness gain of "
              "0.8-1.2 per clip" + (
                  f"; {held['fraction'] * 100:.0f} % of the clips shifted by up to "
                  f"{held['max_shift']} frames with the first or last frame held (what the "
                  "runtime's ring holds as a gesture starts or ends), labelled still when "
                  f"fewer than {held['min_gesture_frames']} gesture frames remain"
                  if held["fraction"] else "; whole clips only") + ".", ""]
    lines += ["## Held-out clips", "", "Clip accuracy: the argmax of the 20-frame clip.", ""]
    lines += _table("| variant | accuracy | " + " | ".join(manifest["classes"]) + " |", [
        f"| {v} | {result[v]['accuracy'] * 100:.1f} % | " + " | ".join(
            f"{result[v]['per_class'].get(c, float('nan')) * 100:.0f} %"
            for c in manifest["classes"]) + " |" for v in ("fp32", "int8")])
    fit = "fit" if manifest["models"]["int8"]["fit"] else "unfit"
    lines += ["", f"ONNX fp32 against torch on 16 clips: largest probability difference "
              f"{result['fp32']['max_abs_diff_vs_torch']:.1e} (the LSTM exports as one ONNX "
              "LSTM node and runs in onnxruntime).", "",
              f"int8 (static QDQ of the convs, pools and dense layer; LSTM and softmax fp32) "
              f"gate: loses {gate['loss_points']:.2f} points against fp32 (limit "
              f"{gate['max_loss_points']}): **{fit}**; per-clip agreement with fp32 "
              f"{gate['agreement'] * 100:.1f} %.", ""]
    for v in ("fp32", "int8"):
        png = confusion_png(result[v]["confusion"], manifest["classes"],
                            f"{v}, held-out clips", out / f"confusion_{v}.png")
        lines += [f"![confusion {v}]({png.name})", ""]
    timing = result.get("timing")
    if timing:
        first = next(iter(timing.values()))
        lines += ["## Time per clip", "",
                  f"onnxruntime, batch 1, {first['threads']} thread, {first['runs']} runs after "
                  "20 untimed, `time.perf_counter` around `session.run` (the float conversion "
                  f"included), CPU cores {first['affinity']} of this x86 machine, load average "
                  f"{first['load_average_1min']} over the minute before (a shared machine: wall "
                  "times include waiting for a core).", ""]
        lines += _table("| variant | p50 | p99 | max |", [
            f"| {v} | {t['p50_ms']} ms | {t['p99_ms']} ms | {t['max_ms']} ms |"
            for v, t in timing.items()])
        faster = min(timing, key=lambda v: timing[v]["p50_ms"])
        lines += ["", f"Faster here: {faster}. On a device, measure both: the choice is "
                  "per device.", ""]
    pre = manifest["preprocessing"]
    lines += ["## Runtime", "",
              f"`edge.dyn3d` (model kind `dyn3d`): a ring of the last {pre['frames']} camera "
              f"frames (resized to {pre['size'][0]}x{pre['size'][1]}), classified every "
              f"{pre['stride']} frames once full; a gesture label fires when it is the best class"
              f" at {pre['threshold']:g} or above and does not fire again while it stays the "
              "best class. The stride and threshold are the module's defaults, not chosen by "
              "cross-validation.", ""]
    streams = result.get("streams")
    if not streams:
        lines += ["The recogniser has not been scored on streams (only on whole held-out "
                  "clips, above).", ""]
    else:
        lines += [f"`{result.get('streams_command', 'python -m export.dyn3d_eval --streams')}`:"
                  " each held-out clip as a stream through the recogniser: its first frame held "
                  f"for {next(iter(streams.values()))['hold_frames']} frames, the clip, its last "
                  "frame held as long. A gesture clip scores when it fires exactly its label "
                  "once, a still clip when it fires nothing. Not measured: several gestures in "
                  "a row, or a hand entering and leaving the view.", ""]
        lines += _table("| variant | scored | " + " | ".join(manifest["classes"])
                        + " | wrong label | >1 label | gesture silent |", [
            f"| {v} | {r['scored'] * 100:.1f} % | " + " | ".join(
                f"{r['per_class'].get(c, float('nan')) * 100:.0f} %" for c in manifest["classes"])
            + f" | {r['wrong_label_clips']} | {r['multiple_labels']} | {r['silent_gestures']} |"
            for v, r in streams.items()])
        lines.append("")
    alt = result.get("int8_alternatives")
    if alt:
        t0 = alt[0]["timing"]
        lines += ["## int8 alternatives", "",
                  f"`{result.get('int8_alternatives_command', 'python -m export.dyn3d_eval')}`:"
                  " the LSTM through onnxruntime's `quantize_dynamic` (DynamicQuantizeLSTM, its "
                  "only int8 LSTM) alone and on top of the shipped int8; held-out clips, batch 1,"
                  f" {t0['threads']} thread, {t0['runs']} runs, load average "
                  f"{t0['load_average_1min']}. Not shipped: measured to choose.", ""]
        lines += _table("| variant | accuracy | agreement with fp32 | file | p50 | p99 |", [
            f"| {r['variant']} | {r['accuracy'] * 100:.1f} % | "
            f"{r['agreement_with_fp32'] * 100:.1f} % | {r['size_bytes'] / 1e3:.0f} kB | "
            f"{r['timing']['p50_ms']} ms | {r['timing']['p99_ms']} ms |" for r in alt])
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
