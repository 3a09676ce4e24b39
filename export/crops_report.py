"""Held-out figures of the image recognisers and their fusion, written into their reports.

    python -m export.crops_report --data ../shared/data [--models models]

Scores ``models/hand-fingers`` (landmarks), ``hand-crops`` (CNN, int8 and fp32),
``hand-contour`` and ``hand-fusion`` (with the int8 and the fp32 CNN) on the held-out photos of
``models/hand-fingers``' split, through ``export.crops_eval`` (the code behind
``edge-eval --pipeline photos``), adds the figures to the three manifests (``accuracy``) and
writes ``report.md`` in each folder. Run after ``edge-export --pipeline crops``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from export.crops_eval import evaluate_recognisers

NAMES = {"hand-fingers": "landmarks (SVM)", "hand-crops": "2D-CNN", "hand-contour": "contour",
         "hand-fusion": "fusion"}
#: Where each held-out session was taken, by eye from its first photo (the data's README says
#: "indoors and outdoors" but labels neither): 996 in daylight before a brick wall, the single
#: Hand_* photos on a plain white background, the others in rooms under ceiling lights or
#: window light. Sessions not named here are "not labelled".
SESSION_SETTING = {"996": "outdoors", "1528664299.56": "indoors", "2": "indoors",
                   "25": "indoors", "3": "indoors", "3_1528505750.77": "indoors",
                   "5": "indoors"}
WHITE_BACKGROUND_PREFIX = "Hand_"


def setting_of(session: str) -> str:
    if session.startswith(WHITE_BACKGROUND_PREFIX):
        return "white background"
    return SESSION_SETTING.get(session, "not labelled")


def _per_setting(rows: Sequence[tuple[str, str, dict[str, Any]]]) -> list[str]:
    """Accuracy per setting (``SESSION_SETTING``), summed over its sessions."""
    settings: dict[str, list[str]] = {}
    for k in rows[0][2]["per_session"]:
        settings.setdefault(setting_of(k), []).append(k)
    out = ["| setting (by eye, per session) | photos | " + " | ".join(
        f"{name} {var}" for name, var, _ in rows) + " |", "|---|---:|" + "---:|" * len(rows)]
    for setting, keys in settings.items():
        n = sum(rows[0][2]["per_session"][k]["photos"] for k in keys)
        cells = []
        for _, _, sc in rows:
            ok = sum(sc["per_session"][k]["accuracy"] * sc["per_session"][k]["photos"]
                     for k in keys)
            cells.append(f"{ok / n * 100:.1f} % ({round(ok)}/{n})")
        out.append(f"| {setting} | {n} | " + " | ".join(cells) + " |")
    return out


def _per_brightness(rows: Sequence[tuple[str, str, dict[str, Any]]]) -> list[str]:
    out = ["| hand-box luma | photos | " + " | ".join(f"{name} {var}" for name, var, _ in rows)
           + " |", "|---|---:|" + "---:|" * len(rows)]
    for b, v in rows[0][2]["per_brightness"].items():
        cells = [f"{sc['per_brightness'][b]['accuracy'] * 100:.1f} %"
                 if sc["per_brightness"][b]["accuracy"] is not None else "-" for _, _, sc in rows]
        out.append(f"| {b} ({v['box_luma']}) | {v['photos']} | " + " | ".join(cells) + " |")
    return out


def _scores(r: dict[str, Any]) -> dict[str, Any]:
    return next(v for v in r.values() if isinstance(v, dict) and "mean" in v)


def _confusion(s: dict[str, Any], classes: Sequence[str]) -> list[str]:
    lines = ["| true \\ predicted | " + " | ".join(classes) + " | no hand / no shape |",
             "|---|" + "---:|" * (len(classes) + 1)]
    for i, c in enumerate(classes):
        row = s["confusion"][i]
        missed = s["per_class"][c]["support"] - sum(row)
        lines.append(f"| {c} | " + " | ".join(str(v) for v in row) + f" | {missed} |")
    return lines


def _per_class(s: dict[str, Any]) -> list[str]:
    lines = ["| class | precision | recall | F1 | photos |", "|---|---:|---:|---:|---:|"]
    for c, v in s["per_class"].items():
        lines.append(f"| {c} | {v['precision']:.3f} | {v['recall']:.3f} | {v['f1']:.3f} | "
                     f"{v['support']} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, default=Path("models"))
    args = ap.parse_args(argv)
    photos = args.data / "hand-photos"

    def log(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    folders = [args.models / n for n in NAMES]
    int8 = evaluate_recognisers(folders, photos, log=log, variant="int8")
    fp32 = evaluate_recognisers([args.models / "hand-crops", args.models / "hand-fusion"],
                                photos, log=log, variant="fp32")
    rows: list[tuple[str, str, dict[str, Any]]] = []
    for f in folders:
        rows.append((NAMES[f.name], "int8 CNN" if f.name in ("hand-crops", "hand-fusion")
                     else "-", _scores(int8[str(f)])))
        if str(f) in fp32:
            rows.append((NAMES[f.name], "fp32 CNN", _scores(fp32[str(f)])))
    classes = list(_scores(int8[str(folders[0])])["per_class"])
    n = rows[0][2]["windows"]
    table = ["| recogniser | variant | accuracy | correct | hand found |",
             "|---|---|---:|---:|---:|"]
    for name, var, s in rows:
        table.append(f"| {name} | {var} | {s['mean'] * 100:.1f} % | "
                     f"{round(s['mean'] * s['windows'])}/{s['windows']} | "
                     f"{s['detection_rate'] * 100:.1f} % |")
    sessions = list(rows[0][2]["per_session"])
    sess = ["| session (file-name prefix) | photos | " + " | ".join(
        f"{name} {var}" for name, var, _ in rows) + " |",
        "|---|---:|" + "---:|" * len(rows)]
    for k in sessions:
        sess.append(f"| `{k or '(none)'}` | {rows[0][2]['per_session'][k]['photos']} | "
                    + " | ".join(f"{s['per_session'][k]['accuracy'] * 100:.0f} %"
                                 for _, _, s in rows) + " |")
    train = json.loads((args.models / "hand-crops" / "manifest.json").read_text())
    contour = json.loads((args.models / "hand-contour" / "manifest.json").read_text())
    fusion = json.loads((args.models / "hand-fusion" / "manifest.json").read_text())
    common = [
        f"Held-out photos: the {n} one-hand test photos of `models/hand-fingers`' split "
        "(60/20/20 by blocks of 20 consecutive frames of a session, seed 0); nothing here was "
        "trained, tuned or chosen on them. Every photo goes through the run-time chain: palm "
        "detection and landmarks (static mode), the hand found inside the labelled box, the "
        "crop from the landmark network's ROI (`edge.crops.crop_hand`), the recogniser. A photo "
        "with no hand found, or in which the contour matcher finds no hand-sized region, counts "
        "as wrong.", "",
        "Regenerate: `edge-export --pipeline crops --data ../shared/data` then "
        "`python -m export.crops_report --data ../shared/data`; one model: `edge-eval "
        "--pipeline photos --model models/hand-fusion --dataset ../shared/data/hand-photos "
        "--json` (int8 CNN).", "",
        "## Held-out accuracy", "", *table, "",
        "## Per lighting", "",
        "The photos carry no lighting label (the data's README says indoors and outdoors). "
        "Two views of it: the setting of each held-out session, judged by eye from its first "
        "photo (`export.crops_report.SESSION_SETTING`; one outdoor session only, so that row "
        "is 11 photos), and thirds of the held-out photos by the mean luma inside the hand's "
        "labelled box (`export.crops_eval.box_luma`), which needs no judgement.", "",
        *_per_setting(rows), "", *_per_brightness(rows), "",
        "Per session (the file names' prefix before `_pic`):", "", *sess, ""]
    cv_rows = ["| candidate | cv accuracy | std |", "|---|---:|---:|"]
    for c in train["training"]["cv"]:
        cv_rows.append(f"| lr {c['lr']}, dropout {c['dropout']}, {c['epochs']} epochs, batch "
                       f"{c['batch']}, width {c['width']}, views {c.get('views', 'box')} | "
                       f"{c['cv_accuracy'] * 100:.2f} % | "
                       f"{c['cv_std'] * 100:.2f} |")
    gate = train["models"]["int8"]["gate"]
    f_tr = fusion["training"]
    for f in folders[1:]:
        name = f.name
        key = str(f)
        s8 = _scores(int8[key])
        m = json.loads((f / "manifest.json").read_text())
        m["accuracy"] = {"test_photos": {"int8" if name != "hand-contour" else "fp32": s8}}
        if key in fp32:
            m["accuracy"]["test_photos"]["fp32"] = _scores(fp32[key])
        (f / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
        lines = [f"# {NAMES[name]}: finger count 0-5 from the image (`models/{name}`)", "",
                 *common]
        if name == "hand-crops":
            lines += [
                "## The network and its training", "",
                f"{train['network']['blocks']}; {train['network']['parameters']} parameters; "
                f"input {train['preprocessing']['size']}x{train['preprocessing']['size']} RGB. "
                "Trained on the training photos' labelled boxes (square of "
                f"{train['preprocessing']['box_scale']} x the box's long side, the median "
                "framing of the run-time ROI), augmented by multi-crop (shift, scale), rotation "
                "and mirror through the same crop function; Adam, batch 32, dropout, cosine "
                "learning-rate decay. Candidates by "
                f"{train['training']['cv_folds']}-fold cross-validation inside the "
                f"{train['training']['photos']['training']} training photos (folds by blocks "
                "of consecutive frames; scored on the run-time ROI crops, a missed hand "
                "wrong):", "", *cv_rows, "",
                f"Chosen: {train['training']['chosen']}. The shipped network is refitted on "
                "all training photos.", "",
                f"int8 (static QDQ, per-channel, calibrated on 256 training crops): gate on the "
                f"{gate['n']} training photos' run-time crops: fp32 "
                f"{gate['fp32_accuracy'] * 100:.2f} %, int8 {gate['int8_accuracy'] * 100:.2f} "
                f"%, agreement {gate['agreement'] * 100:.2f} %, loss {gate['loss_points']} "
                f"points (max {gate['max_loss_points']}): "
                f"{'fit' if train['models']['int8']['fit'] else 'UNFIT'}. Latency: "
                "[latency.md](latency.md).", ""]
        if name == "hand-contour":
            lines += [
                "## The matcher", "",
                "Segmentation by colour models learnt from each crop (centre disc against "
                "border ring, in Cr/Cb), outer contour, inscribed-circle centre (distance "
                "transform), the centre-to-vertex distance profile from the wrist without its "
                f"first downslope and last upslope, a {contour['preprocessing']['bins']}-bar "
                "histogram, Bhattacharyya distance to each class's mean training histogram; "
                f"probabilities softmax(-d / {contour['temperature']}) (temperature by "
                "out-of-fold log loss). Cross-validated accuracy inside the training photos: "
                f"{contour['training']['cv_accuracy'] * 100:.2f} %. Segmentation against the "
                "labelled boxes and time per crop: `python -m export.contour_seg --photos "
                "../shared/data/hand-photos`.", ""]
        if name == "hand-fusion":
            rule = fusion["rule"]
            lines += [
                "## Rule and weights", "",
                f"Chosen by {f_tr['cv_folds']}-fold cross-validation inside the training "
                "photos, on the members' out-of-fold probabilities (every member refitted per "
                "fold). Each rule's weights (grid step "
                f"{f_tr['weight_step']}; gated: step {f_tr.get('gated_weight_step')} and gates "
                f"{f_tr.get('gates')}) are chosen on two folds' photos and scored on the third "
                "(nested: the accuracy of choosing, not of the choice); the rule with the best "
                "nested accuracy wins, ties to the simpler (mean, log, gated), and its weights "
                "are then chosen on all training photos (best accuracy, then lowest log loss). "
                "Rules (`edge.image_models.fuse`): mean, the weighted mean of the "
                "probabilities; log, the weighted mean of their logs (a member sure a class is "
                "wrong vetoes it); gated, the landmark SVM alone when its top probability "
                "reaches the gate, else the mean.", "",
                "| rule | nested cv accuracy | weights on all training photos | gate | "
                "their cv accuracy (optimistic) |", "|---|---:|---|---:|---:|",
                *[f"| {r['rule']} | {r['nested_cv_accuracy'] * 100:.2f} % | "
                  + ", ".join(f"{k} {v:g}" for k, v in r["weights"].items())
                  + f" | {r['gate']:g} | {r['cv_accuracy_of_chosen_setting'] * 100:.2f} % |"
                  for r in f_tr.get("rules", [])], "",
                f"Chosen: rule {rule['name']}" + (f", gate {rule['gate']:g}"
                                                  if rule["name"] == "gated" else "") + ".", "",
                "| member | weight | cv accuracy alone |", "|---|---:|---:|",
                *[f"| {e['kind']} (`{e['model']}`) | {e['weight']} | "
                  f"{f_tr['member_cv_accuracy'][e['kind']] * 100:.2f} % |"
                  for e in fusion["members"]],
                f"| fusion (nested) | | {f_tr['cv_accuracy'] * 100:.2f} % |", ""]
        lines += [f"## Per class ({NAMES[name]}, held out)", "", *_per_class(s8), "",
                  "## Confusion matrix (held out; rows true, columns predicted)", "",
                  *_confusion(s8, classes), ""]
        (f / "report.md").write_text("\n".join(lines))
        log(f"wrote {f / 'report.md'}")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
