"""The export report: Markdown accuracy tables and confusion-matrix PNGs (matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on a build machine or in CI

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def confusion_png(cm: Sequence[Sequence[int]], classes: Sequence[str], title: str,
                  path: Path) -> Path:
    """Row-normalised confusion matrix (rows: true class) with percentages in the cells."""
    m = np.asarray(cm, dtype=np.float64)
    norm = m / np.maximum(m.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(4.6, 4.0), dpi=72)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(classes)), [c.replace("_", "\n") for c in classes], fontsize=7)
    ax.set_yticks(range(len(classes)), [c.replace("_", " ") for c in classes], fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    for i in range(len(classes)):
        for j in range(len(classes)):
            ax.text(j, i, f"{norm[i, j] * 100:.0f}", ha="center", va="center", fontsize=7,
                    color="white" if norm[i, j] > 0.5 else "black")
    fig.tight_layout()
    # Fixed metadata so the PNG bytes repeat from run to run (deterministic export).
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def _table(result: dict[str, Any], variants: Sequence[str]) -> list[str]:
    persons = sorted({p for v in variants for p in result[v]["per_person"]})
    lines = ["| person | " + " | ".join(variants) + " |",
             "|---|" + "---:|" * len(variants)]
    for p in persons:
        lines.append(f"| {p} | " + " | ".join(
            f"{result[v]['per_person'][p] * 100:.1f}" for v in variants) + " |")
    lines.append("| **mean** | " + " | ".join(
        f"**{result[v]['mean'] * 100:.1f}**" for v in variants) + " |")
    lines.append("| min | " + " | ".join(f"{result[v]['min'] * 100:.1f}" for v in variants)
                 + " |")
    if all("per_trial" in result[v] for v in variants):
        lines.append("| per trial (majority over each recording), mean | " + " | ".join(
            f"{result[v]['per_trial']['mean'] * 100:.1f}" for v in variants) + " |")
    return lines


def _orientation_section(orient: dict[str, Any], n_persons: int) -> list[str]:
    """As-worn against auto-oriented cross-subject figures, test people worn in several
    orientations (constructed by permuting their channels)."""
    lines = [
        "## Armband orientation (test persons worn in constructed orientations)", "",
        "Every test person's recordings with the channels permuted as a wearer in that "
        "orientation would record them; `as-worn` feeds them to the model as they are, "
        "`auto` finds the orientation without labels by the channel pattern of the "
        "manifest's template over all of the person's windows (`edge.orientation."
        "detect_pattern`), `stream` with the runtime's streaming detector (`PatternDetector`, "
        "defaults, fed the windows in recorded order; each window scored under the "
        "orientation it held then), `confidence` by the model's own confidence (the older "
        "criterion, `edge.orientation.detect`); each undoes what it found. `found` counts the "
        "persons whose orientation was detected (fp32). Command: `edge-eval --model "
        "models/emg-raw --dataset DIR --protocol cross-subject --orientation "
        "as-worn|auto|stream|confidence --worn LABEL` (here through "
        "`export.evaluate.evaluate_orientations`).",
        "", "| worn | fp32 as-worn | fp32 auto | fp32 stream | fp32 confidence | int8 as-worn "
        "| int8 auto | found auto, stream, confidence |", "|---|---:|---:|---:|---:|---:|---:|---|"]
    auto_means = []
    for label, res in orient.items():
        a, u, st, c = res["as-worn"], res["auto"], res["stream"], res["confidence"]
        auto_means.append(u["fp32"]["mean"])
        found = ", ".join(f"{res['found'][m]['fp32']}/{n_persons}"
                          for m in ("auto", "stream", "confidence"))
        lines.append(f"| {label} | {a['fp32']['mean'] * 100:.1f} | {u['fp32']['mean'] * 100:.1f}"
                     f" | {st['fp32']['mean'] * 100:.1f} | {c['fp32']['mean'] * 100:.1f} | "
                     f"{a['int8']['mean'] * 100:.1f} | {u['int8']['mean'] * 100:.1f} | {found} |")
    lines += ["", f"Mean over these orientations, fp32 auto: {np.mean(auto_means) * 100:.1f} %.",
              ""]
    return lines


ADAPTATION_HEADING = "## Adaptation without labels (test persons)"


def candidate(method: str, seconds: float) -> str:
    """An adaptation candidate's name in ``export.adapt_cv``'s table and the manifest's
    record: ``none``, or the method and its seconds (``channel@60``)."""
    return "none" if method == "none" else f"{method}@{seconds:g}"


def adaptation_section(record: dict[str, Any], figures: dict[str, dict[str, Any]],
                       n_persons: int, model: str = "models/emg-raw") -> list[str]:
    """The cross-validated choice of ``export.adapt_cv`` and the test persons' figures with
    and without it, as-worn and auto-oriented side by side. ``figures[worn][key]`` is an
    ``evaluate_cross_subject`` result for ``key`` in ``as-worn``, ``as-worn+adapted``,
    ``auto``, ``auto+adapted``."""
    method, seconds = record["method"], record["seconds"]
    cv = record["cv"]
    chosen = cv[candidate(method, seconds)]
    lines = [
        ADAPTATION_HEADING, "",
        f"The input normalisation re-estimated on each person's first {seconds:g} s "
        f"(recorded order, no labels; `edge.adaptation`, docs/adaptation.md). Method "
        f"`{method}`, chosen by leave-persons-out cross-validation inside the "
        f"{len(record['cv_people'])} training people (`{record['chosen_by']}`): "
        f"{chosen['mean'] * 100:.1f} % against {cv['none']['mean'] * 100:.1f} % without, "
        f"fold means {', '.join(f'{f * 100:.1f}' for f in chosen['fold_means'])} against "
        f"{', '.join(f'{f * 100:.1f}' for f in cv['none']['fold_means'])}. Below, the "
        f"{n_persons} test persons, every window scored with the adapted constants; "
        f"`auto` first finds and undoes the orientation (channel pattern). Command: "
        f"`edge-eval --model {model} --dataset DIR --protocol cross-subject "
        f"[--orientation auto] [--worn LABEL] --adaptation model`.",
        "", "| worn | fp32 as-worn | fp32 adapted | fp32 auto | fp32 auto + adapted "
        "| int8 as-worn | int8 adapted | int8 auto + adapted | worst person, adapted |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for worn, res in figures.items():
        a, ad, u, ua = (res[k] for k in ("as-worn", "as-worn+adapted", "auto", "auto+adapted"))
        lines.append(
            f"| {worn} | {a['fp32']['mean'] * 100:.1f} | {ad['fp32']['mean'] * 100:.1f} | "
            f"{u['fp32']['mean'] * 100:.1f} | {ua['fp32']['mean'] * 100:.1f} | "
            f"{a['int8']['mean'] * 100:.1f} | {ad['int8']['mean'] * 100:.1f} | "
            f"{ua['int8']['mean'] * 100:.1f} | {ad['fp32']['min'] * 100:.1f} |")
    return [*lines, ""]


def replace_section(text: str, heading: str, lines: Sequence[str],
                    before: Sequence[str] = ("## Targets", "## How the choices were made")
                    ) -> str:
    """``text`` (a report) with the section under ``heading`` replaced by ``lines``, or
    inserted before the first of the ``before`` headings it has (at the end when none)."""
    body = "\n".join(lines).rstrip("\n") + "\n\n"
    start = text.find(heading + "\n")
    if start >= 0:
        nxt = text.find("\n## ", start + len(heading))
        end = len(text) if nxt < 0 else nxt + 1
        return text[:start] + body + text[end:]
    for b in before:
        at = text.find(b + "\n")
        if at >= 0:
            return text[:at] + body + text[at:]
    return text.rstrip("\n") + "\n\n" + body


def _targets(cross: dict[str, Any], per_user: dict[str, Any] | None,
             manifest: dict[str, Any]) -> list[str]:
    """The issue's target figures against what this export reached."""
    def row(name: str, target: str, got: str, ok: bool) -> str:
        return f"| {name} | {target} | {got} | {'yes' if ok else '**no**'} |"

    ratio = manifest["sizes"]["int8_over_fp32"]
    rows = ["## Targets", "", "| figure | target | reached | met |", "|---|---|---|---|"]
    if per_user is not None:
        pu = per_user["int8"]["mean"] * 100
        rows.append(row("per-user int8 mean", ">= 97 %", f"{pu:.1f} %", pu >= 97))
    cs = cross["int8"]["mean"] * 100
    rows.append(row("cross-subject int8 mean, no calibration", ">= 75 % (LDA about 68 %)",
                    f"{cs:.1f} % (baseline LDA {cross['baseline']['mean'] * 100:.1f} %)",
                    cs >= 75))
    loss = (cross["fp32"]["mean"] - cross["int8"]["mean"]) * 100
    rows.append(row("int8 loss against fp32 (cross-subject)", "<= 1 point",
                    f"{loss:.2f} points", loss <= 1))
    if per_user is not None:
        lpu = (per_user["fp32"]["mean"] - per_user["int8"]["mean"]) * 100
        rows.append(row("int8 loss against fp32 (per-user)", "<= 1 point",
                        f"{lpu:.2f} points", lpu <= 1))
    wratio = manifest["sizes"].get("int8_over_fp32_weights", float("nan"))
    rows.append(row("int8 file / fp32 file", "<= 1/3 where the architecture allows",
                    f"{ratio:.2f} (weights alone {wratio:.2f})", ratio <= 1 / 3))
    return [*rows, ""]


#: Leave-persons-out cross-validation figure of the shipped configuration
#: (``python -m export.cv --data ../shared/data --only "anneal6+hudgins x3"``).
ENSEMBLE_HUDGINS_CV = "83.9 % (83.8, 84.5, 83.4 on the three folds)"


def _node_count(path: Path) -> int:
    import onnx

    return len(onnx.load(str(path)).graph.node)


def _members(tr: dict[str, Any]) -> str:
    n = int(tr["config"].get("members", 1))
    where = "training + validation persons" if tr.get("refit_on_validation") else \
        "training persons"
    return (f"{n} networks (seeds {tr['seed']}..{tr['seed'] + n - 1}, probabilities averaged) "
            f"trained on the {where}" if n > 1 else f"one network trained on the {where}")


#: "How the choices were made" of the smoothed-mode model (``edge-export --mode smoothed``):
#: its own leave-persons-out cross-validation, ``python -m export.cv --mode smoothed``.
SMOOTHED_CHOICES = [
    "- The smoothed-mode model is the raw model's CRNN family sized down to one network "
    "(no seed ensemble) without the in-graph Hudgins features, on 50 x 8 windows (1 s at "
    "50 Hz) min-max normalised with training-set constants (the seed of issue 11).",
    "- Chosen by leave-persons-out cross-validation inside the 16 non-test persons (the test "
    "persons are never loaded), 3 person-disjoint folds, 6 epochs annealed to zero (training "
    "stride 2), fp32 scored on the held-out fold's persons (stride 2), figure = mean over "
    "folds of the per-person mean accuracy of the last epoch: `python -m export.cv --data "
    "../shared/data --mode smoothed`. Two candidates, given the time: {cv}.",
    "- Nothing else was tuned for this mode: the remaining settings are the raw model's "
    "(`FULL_TRAINING`). The test figures above were read once, after that choice.",
    "- Reproducibility: a second run of the same command on the same machine trained "
    "different weights (first-epoch loss 0.5541 against 0.5568, early stopping at epoch 1 "
    "instead of 3) and reached 70.0 % fp32 / 69.8 % int8 cross-subject against this run's "
    "74.3 / 74.2 % (per-user not compared). The export is therefore not bit-reproducible here "
    "(the cause was not found in the time: the same seeds and thread count as the raw "
    "export), and the cross-subject figure should be read as +-4 points. The shipped model "
    "is the first run's; the second was a reproducibility check, never a candidate.",
]
#: Filled in from the cross-validation run (see SMOOTHED_CHOICES).
SMOOTHED_CV = ("one CRNN without the Hudgins skip (shipped) 81.9 % (78.2, 84.5, 82.9 on the "
               "three folds), with the Hudgins skip 82.1 % (75.6, 85.3, 85.5): a tie inside "
               "the seed-to-seed noise of about 1.5 points, so the smaller network was kept. "
               "Averaging with the LDA baseline: 82.9 and 83.0 %")


def write_report(out: Path, manifest: dict[str, Any], cross: dict[str, Any],
                 per_user: dict[str, Any] | None, latency: dict[str, Any],
                 command: str, orientation: dict[str, Any] | None = None) -> Path:
    """``report.md`` plus ``confusion_<protocol>_<variant>.png`` in ``out``."""
    classes = manifest["classes"]
    variants = ["fp32", "int8", "baseline"]
    tr = manifest["training"]
    pre = manifest["preprocessing"]
    m = manifest["models"]
    gate = m["int8"]["gate"]
    raw = pre["mode"] == "raw"
    lines = [
        "# EMG gesture models: export report" + ("" if raw else f" ({pre['mode']} mode)"), "",
        f"Produced by `{command}`" + (" (deterministic: same data and versions give the same "
                                      "files)." if raw else " (not bit-reproducible on this "
                                      "machine: see Reproducibility below)."),
        "",
        "## Data and protocol", "",
        *([] if raw else [
            f"- **No real {pre['mode']}-mode recordings exist here.** Every window, training "
            "and test, is derived from the raw 200 Hz recordings with the simulated armband's "
            "envelope (`drivers.myo.envelope`: rectified, 4 Hz first-order low-pass, every 4th "
            "sample, in hundredths of an int8 count), the same function the simulator streams "
            "with. How close that is to a real armband's on-board envelope is unmeasured: "
            "the figures below hold for the simulated stream."]),
        f"- Root: `{tr['root_name']}`, {len(tr['persons']['train'])} training, "
        f"{len(tr['persons']['validation'])} validation and {len(tr['persons']['test'])} "
        "test persons (person-wise split, seed "
        f"{tr['seed']}); no test person's data was used for training, early stopping or "
        "any choice.",
        f"- Training persons: {', '.join(tr['persons']['train'])}",
        f"- Validation persons (early stopping): {', '.join(tr['persons']['validation'])}"
        + (" — once early stopping had chosen the epoch count, the shipped CRNN, its "
           "normalisation constants and the baseline were refitted on training + validation "
           "persons for that many epochs" if tr.get("refit_on_validation") else ""),
        f"- Test persons (every figure below): {', '.join(tr['persons']['test'])}",
        f"- Windows: {pre['window']} samples every {pre['stride']} at "
        f"{pre['sample_rate_hz']:.0f} Hz ({pre['mode']} mode); "
        + (f"high-pass {pre['highpass_hz']} Hz (first order, causal, per window)"
           if pre["highpass_hz"] else "no high-pass (an envelope's level is the signal)")
        + f"; normalisation "
        f"{pre['normalisation']} with training-set constants. Training windows were taken every "
        f"{tr['train_stride']} samples; all figures use every window at stride {pre['stride']}.",
        f"- CRNN training: {tr['history']['epochs_run']} epochs on the training persons "
        f"(best validation epoch {tr['history']['best_epoch']}, validation accuracy "
        f"{tr['history']['best_val_accuracy'] * 100:.1f} %), then "
        f"{_members(tr)} for that many epochs with the learning rate annealed to zero; "
        f"{tr['seconds_train']:.0f} s on {tr['threads']} threads; whole export "
        f"{tr['seconds_total']:.0f} s.",
        "",
        "## Cross-subject, no calibration (test persons, model as shipped)", "",
        *_table(cross, variants), "",
        f"int8/fp32 agreement: {cross['int8']['agreement_with_fp32'] * 100:.2f} %. "
        f"int8 gate: loss {gate['loss_points']:.2f} points (limit {gate['max_loss_points']}), "
        f"int8 **{'fit' if m['int8']['fit'] else 'UNFIT'}**.", "",
    ]
    if per_user is not None:
        protos = sorted(set(per_user["protocols"].values()))
        lines += [
            "## Per-user, calibrated (test persons)", "",
            f"Protocol: {'; '.join(protos)}. Calibration: edge-calibrate's default method "
            "(CRNN frozen up to its embedding, output layer replaced by a shrinkage LDA on "
            "the person's embeddings; int8 re-quantised on the person's windows; baseline "
            "refitted on the person's Hudgins features).", "",
            *_table(per_user, variants), "",
            f"int8/fp32 agreement: {per_user['int8']['agreement_with_fp32'] * 100:.2f} %.", "",
        ]
    if orientation is not None:
        lines += _orientation_section(orientation, len(tr["persons"]["test"]))
    if not raw:
        lines += ["## How the choices were made", "",
                  *[c.format(cv=SMOOTHED_CV) for c in SMOOTHED_CHOICES], ""]
    else:
        lines += _targets(cross, per_user, manifest)
    lines += [] if not raw else [
        "## How the choices were made", "",
        "- Hyper-parameters (GRU width 32 instead of 64, learning rate, weight decay, "
        "dropout, noise and gain augmentation, training stride, high-pass on/off) were "
        "compared on the validation persons only; with three validation persons the "
        "run-to-run noise is several points, so only the GRU width was changed from the "
        "starting configuration.",
        "- Cross-subject training choices were then compared by leave-persons-out "
        "cross-validation inside the 16 non-test persons (the test persons are never "
        "loaded): 3 person-disjoint folds, train on two folds for 3 epochs (training stride "
        "10), score fp32 on the held-out fold's persons after every epoch; figure = mean over "
        "folds of the per-person mean accuracy, averaged over epochs 2-3. Command: "
        "`python -m export.cv --data ../shared/data [--train-seed 1] [--only NAMES]`. "
        "Results (training seed 0): starting configuration 80.2 %, circular electrode shift "
        "of +-1 per window (rotation augmentation, with the gain augmentation) 75.5 %, "
        "division of each window by its mean absolute value inside the network 77.2 %, both "
        "72.4 %, per-electrode gain augmentation in [1/1.3, 1.3] 80.7 %; repeated with "
        "training seed 1: starting configuration 77.8 %, per-electrode gain 80.8 % (higher "
        "on all three folds). The per-electrode gain augmentation was adopted; rotation "
        "augmentation and window normalisation stay off.",
        "- A second comparison, same folds and protocol, scored the last epoch of schedules "
        "that anneal the learning rate to zero (the model such a schedule ships): 6 epochs "
        "82.2 %, 10 epochs 82.2 %, 6 with label smoothing 0.1 82.6 %, weight decay 0.05 "
        "82.5 %, dropout 0.5 82.3 %, input noise 0.1 83.1 %, Hudgins' four features (MAV, "
        "ZC, SSC, WL, computed inside the graph and standardised) concatenated to the GRU "
        "state 83.0 %: single-network changes all within the seed-to-seed noise of about "
        "1.5 points. A 3-member seed ensemble reached 83.2 %, and averaging a network with "
        "the LDA baseline raised two folds of three, a sign that the baseline's counts carry "
        "something the convolutions miss; so the ensemble was tried with the Hudgins "
        f"features: {ENSEMBLE_HUDGINS_CV}. That configuration was adopted (`FULL_TRAINING` "
        "in export/cli.py: annealed schedule of 6 epochs that early stopping may shorten, "
        "the Hudgins features, 3 members); noise augmentation was not tried in combination. "
        "Only then was this export run and its test figures read, once.",
        "- Disclosure: the first exploratory runs, before the validation-only protocol was "
        "adopted, also printed test-person accuracy: four cross-subject trials (electrode-"
        "rotation augmentation, dropout + noise, weight averaging), after which rotation "
        "augmentation and weight averaging were left off, and two per-user comparisons (plain "
        "CRNN vs the log-MAV/log-WL skip; fine-tuning vs an LDA head), after which the skip "
        "and the LDA head were adopted. The calibration method was re-checked on the "
        "validation persons (int8 per-user: LDA head 97.1 %, gradient-trained dense layers "
        "97.5 %); the LDA head is the default because it is closed form and several times "
        "faster, which matters on a Pi-class CPU. The test figures above may therefore be "
        "slightly optimistic; the held-back evaluation set (`edge-eval`) is the clean check.",
        "",
    ]
    lines += [
        "## Models", "",
        "| variant | file | size (bytes) |", "|---|---|---:|",
        *[f"| {v} | `{m[v]['file']}` | {m[v]['size_bytes']} |" for v in variants],
        "",
        f"int8 / fp32 size: {manifest['sizes']['int8_over_fp32']:.2f} for the files, "
        f"{manifest['sizes'].get('int8_over_fp32_weights', float('nan')):.2f} for the stored "
        f"weights alone (the rest is the QDQ graph: {_node_count(out / m['int8']['file'])} "
        "nodes and their tensor names, which quantisation cannot shrink). onnxruntime has no "
        "quantised GRU, so the GRU computes in fp32; its weight matrices are stored as int8 "
        "(per gate row) behind a DequantizeLinear, convolutions and the embedding layer are "
        "static QDQ int8; the output layers' weights are stored as int8 (per class) the same "
        "way and compute in fp32, as do softmax, the in-graph "
        + ("Hudgins" if tr["config"].get("hudgins_skip") else "log-MAV/log-WL") + " features"
        + (" and the ensemble's averaging." if tr["config"].get("members", 1) > 1 else "."),
        "",
        "## Latency (this build machine, batch 1, onnxruntime, 1 thread, spinning off)", "",
        "| variant | p50 (us) | p90 (us) | p99 (us) |", "|---|---:|---:|---:|",
        *[f"| {v} | {latency[v]['p50_us']:.0f} | {latency[v]['p90_us']:.0f} | "
          f"{latency[v]['p99_us']:.0f} |" for v in variants if v in latency],
        "",
        "Measured while other jobs shared the 2 cores: a report, not a benchmark.", "",
        "## Confusion matrices", "",
    ]
    for proto, res in (("cross-subject", cross), ("per-user", per_user)):
        if res is None:
            continue
        for v in variants:
            name = f"confusion_{proto}_{v}.png"
            confusion_png(res[v]["confusion"], classes, f"{proto}, {v} "
                          f"(mean {res[v]['mean'] * 100:.1f} %)", out / name)
            lines.append(f"![{proto} {v}]({name})")
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
