"""``models/mhi/report.md``: the MHI CNN's held-out-render figures and confusion matrices."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from export.report import confusion_png

#: The issue's per-frame budget for MHI update + CNN (the camera gives 33 ms per frame).
MHI_FRAME_GOAL_MS = 5.0


def write_report(out: Path, manifest: dict[str, Any], result: dict[str, Any],
                 timing: dict[str, Any] | None = None) -> Path:
    """Write ``report.md`` and ``confusion_<variant>.png`` into ``out``."""
    tr = manifest["training"]
    classes = result["classes"]
    gate = manifest["models"]["int8"]["gate"]
    lines = [
        "# MHI gesture CNN: export report",
        "",
        "**All figures here are on rendered clips** (`edge-render-gestures`: an articulated "
        "figure, not video of people; no such video was available). Training and "
        "cross-validation used the renders of one seed; the test renders come from another "
        "seed and were not used for any choice.",
        "",
        f"- trained on `{tr['renders']}`: {tr['clips']} clips, {tr['samples']} MHI samples; "
        f"seed {tr['seed']}",
        f"- tested on `{result.get('dataset', manifest['evaluation']['dataset'])}`: "
        f"{result['fp32']['clips']} clips",
        f"- command: `{manifest['created_from']}`; re-score with "
        "`python -m export.mhi_eval --model models/mhi --dataset DIR --json`",
        "",
        "## Choice by cross-validation (inside the training renders, 3 folds by clip)",
        "",
        "| width | fold sample accuracy | mean |",
        "|---:|---|---:|",
    ]
    for width, cv in tr["cross_validation"].items():
        lines.append(f"| {width} | {', '.join(f'{a * 100:.1f} %' for a in cv['fold_accuracy'])}"
                     f" | {cv['mean'] * 100:.1f} % |")
    lines += ["", f"Chosen: width {tr['width']}.", ""]
    if "threshold_cross_validation" in tr:
        lines += ["Then the confidence threshold (below it a movement gives no command), on the "
                  "chosen width's out-of-fold predictions, clip by clip:", "",
                  "| threshold | out-of-fold clips scored |", "|---:|---:|"]
        lines += [f"| {t} | {v * 100:.1f} % |" for t, v in tr["threshold_cross_validation"].items()]
        lines += ["", f"Chosen: threshold {tr['threshold']:g}.", ""]
    lines += [
              "## Held-out renders: clips scored",
              "",
              "A gesture clip scores when it gives exactly one command and it is its gesture; a "
              "\"none\" clip when it gives none (the runtime's `MhiRecogniser`, clip by clip). A "
              "clip with a wrong command gave a command that is not its gesture's (for a "
              "\"none\" clip, any command): a move the arm should not have made.",
              "",
              "| variant | scored | left arm | right arm | clips with >1 command | clips with a "
              "wrong command |",
              "|---|---:|---:|---:|---:|---:|"]
    for v in ("fp32", "int8"):
        r = result[v]
        left, right = (r["per_person"].get(a, float("nan")) * 100 for a in ("left", "right"))
        lines.append(f"| {v} | {r['scored'] * 100:.1f} % | {left:.1f} % | {right:.1f} % | "
                     f"{r['multiple_commands']} | {r['wrong_command_clips']} |")
    fit = "fit" if manifest["models"]["int8"]["fit"] else "unfit"
    lines += ["", f"int8 gate: loses {gate['loss_points']:.2f} points against fp32 (limit "
              f"{gate['max_loss_points']}): **{fit}**;"
              f" per-clip agreement with fp32 {gate['agreement'] * 100:.1f} %. "
              f"int8 file / fp32 file: {manifest['sizes']['int8_over_fp32']}.", ""]
    for v in ("fp32", "int8"):
        png = confusion_png(result[v]["confusion"], classes,
                            f"{v}, held-out renders (predicted: the clip's first command)",
                            out / f"confusion_{v}.png")
        lines += [f"![confusion {v}]({png.name})", ""]
    if timing:
        first = next(iter(timing["results"].values()))
        load, cores = first["load_average_1min"], first["affinity"]
        lines += ["## Time per 640x480 frame", "", f"`{timing['command']}`, run on CPU cores "
                  f"{cores} (grey + resize to 64x48 + MHI update, and a CNN run on every frame: "
                  "the worst case; the runtime runs the CNN only at a gesture's end). Measured "
                  f"on this 2-core x86 machine at a load average of {load} over the minute "
                  "before: wall times include any wait for a core (other processes); the "
                  "thread's CPU time does not.", "",
                  "| variant | MHI update p50 / p99 | CNN p50 / p99 | MHI + CNN p50 / p99 | "
                  "MHI + CNN thread CPU p50 / p99 |", "|---|---:|---:|---:|---:|"]
        for v, t in timing["results"].items():
            cpu = t["mhi_plus_cnn_thread_cpu_ms"]
            lines.append(f"| {v} | {t['mhi_update_ms']['p50']} / {t['mhi_update_ms']['p99']} ms "
                         f"| {t['cnn_ms']['p50']} / {t['cnn_ms']['p99']} ms | "
                         f"{t['mhi_plus_cnn_ms']['p50']} / {t['mhi_plus_cnn_ms']['p99']} ms | "
                         f"{cpu['p50']} / {cpu['p99']} ms |")
        goal = MHI_FRAME_GOAL_MS
        worst_cpu = max(t["mhi_plus_cnn_thread_cpu_ms"]["p99"] for t in timing["results"].values())
        worst_wall = max(t["mhi_plus_cnn_ms"]["p99"] for t in timing["results"].values())
        lines += ["", f"The issue's goal, MHI update + CNN p99 <= {goal:g} ms per frame: "
                  f"{'met' if worst_cpu <= goal else 'NOT met'} in the thread's CPU time "
                  f"(worst variant p99 {worst_cpu} ms); in wall time "
                  f"{'met' if worst_wall <= goal else 'NOT met'} here (p99 {worst_wall} ms). "
                  "On a device, run the same command there.", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
