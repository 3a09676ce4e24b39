"""Accuracy bookkeeping shared by ``edge-export``, ``edge-eval`` and the report."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> np.ndarray:
    """Counts ``[true, predicted]``."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (y_true, y_pred), 1)
    return cm


def scores(y_true: np.ndarray, y_pred: np.ndarray, persons: Sequence[str] | np.ndarray,
           n_classes: int) -> dict[str, Any]:
    """Per-person accuracy, their mean and minimum, window count and confusion matrix.

    The mean is over persons (each person counts once, whatever their window count), which
    is how the field reports subject-wise accuracy.
    """
    pers = np.asarray(persons)
    per_person = {str(p): float((y_pred[pers == p] == y_true[pers == p]).mean())
                  for p in sorted(set(pers.tolist()))}
    vals = list(per_person.values())
    return {
        "per_person": per_person,
        "mean": float(np.mean(vals)) if vals else float("nan"),
        "min": float(np.min(vals)) if vals else float("nan"),
        "windows": int(len(y_true)),
        "confusion": confusion_matrix(y_true, y_pred, n_classes).tolist(),
    }


def trial_scores(y_true: np.ndarray, y_pred: np.ndarray, persons: Sequence[str] | np.ndarray,
                 recording: np.ndarray, n_classes: int) -> dict[str, Any]:
    """Per-trial accuracy: each recording (one trial of one gesture) is classified by the
    majority of its windows' predictions (ties to the lowest class index), as the Jetson
    paper reports; mean over persons as in ``scores``."""
    pers = np.asarray(persons)
    rec = np.asarray(recording)
    correct: dict[str, list[bool]] = {}
    for r in np.unique(rec):
        sel = rec == r
        votes = np.bincount(y_pred[sel], minlength=n_classes)
        correct.setdefault(str(pers[sel][0]), []).append(
            bool(int(votes.argmax()) == int(y_true[sel][0])))
    per_person = {p: float(np.mean(v)) for p, v in sorted(correct.items())}
    vals = list(per_person.values())
    return {"per_person": per_person,
            "mean": float(np.mean(vals)) if vals else float("nan"),
            "min": float(np.min(vals)) if vals else float("nan"),
            "trials": int(sum(len(v) for v in correct.values()))}


def merge_scores(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Combine per-person score dicts (one person each) into one (their ``per_trial`` too)."""
    per_person: dict[str, float] = {}
    cm: np.ndarray | None = None
    windows = 0
    for part in parts:
        per_person.update(part["per_person"])
        c = np.asarray(part["confusion"])
        cm = c if cm is None else cm + c
        windows += part["windows"]
    vals = list(per_person.values())
    out = {"per_person": per_person, "mean": float(np.mean(vals)), "min": float(np.min(vals)),
           "windows": windows, "confusion": [] if cm is None else cm.tolist()}
    if parts and all("per_trial" in part for part in parts):
        trial = {p: v for part in parts for p, v in part["per_trial"]["per_person"].items()}
        out["per_trial"] = {"per_person": trial, "mean": float(np.mean(list(trial.values()))),
                            "min": float(np.min(list(trial.values()))),
                            "trials": sum(part["per_trial"]["trials"] for part in parts)}
    return out


def summary(score: dict[str, Any]) -> dict[str, Any]:
    """The manifest's short form: mean, min and per-person, no confusion matrix."""
    return {"mean": round(score["mean"], 4), "min": round(score["min"], 4),
            "per_person": {k: round(v, 4) for k, v in score["per_person"].items()},
            "windows": score["windows"]}
