"""The hand datasets: landmark and trajectory CSVs, labelled photos, and their honest splits.

``hand-landmarks/keypoint.csv`` (class, 42 values), ``point_history.csv`` (class, 32 values)
and a photo folder laid out as ``images/`` + ``labels.csv`` (``filename, width, height,
fingers, xmin, ymin, xmax, ymax``, one row per hand). Every path is a parameter.

Splits are 60/20/20 stratified by class, as the mobile-robot paper. Photos are consecutive
frames of a few sessions (the file name's prefix before ``_pic``, and its frame number):
neighbouring frames are near copies, so a photo split keeps blocks of
``PHOTO_BLOCK_FRAMES`` consecutive frames of one session together; the test part never holds
a near copy of a training photo. Who is in which session is not known.
"""

from __future__ import annotations

import csv
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import DatasetError

KEYPOINT_CLASSES = ("open_palm", "closed_fist", "pointing")
TRAJECTORY_CLASSES = ("stop", "clockwise", "counter_clockwise", "move")
FINGER_CLASSES = ("0", "1", "2", "3", "4", "5")
#: Consecutive frames of one session kept on the same side of a split (about a second of
#: video at the photos' rate): near-duplicate neighbours must not straddle train and test.
PHOTO_BLOCK_FRAMES = 20
SPLIT_FRACTIONS = (0.6, 0.2, 0.2)


def load_feature_csv(path: str | Path, n_values: int, n_classes: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(n, n_values)`` float32 and labels ``(n,)`` of a class-first CSV."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p} not found; pass the hand-landmarks CSV (e.g. "
                           "../shared/data/hand-landmarks/keypoint.csv)")
    try:
        arr = np.loadtxt(p, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{p}: not a numeric CSV ({exc})") from exc
    if arr.shape[1] != n_values + 1:
        raise DatasetError(f"{p}: rows have {arr.shape[1]} columns, expected {n_values + 1} "
                           f"(class, then {n_values} values)")
    y = arr[:, 0].astype(np.int64)
    if y.min() < 0 or y.max() >= n_classes or not np.all(arr[:, 0] == y):
        raise DatasetError(f"{p}: class column holds {sorted(set(arr[:, 0].tolist()))}, "
                           f"expected integers 0..{n_classes - 1}")
    return arr[:, 1:].astype(np.float32), y


@dataclass(frozen=True)
class Photo:
    filename: str
    fingers: int
    box: tuple[int, int, int, int]  # xmin, ymin, xmax, ymax in pixels of the stored image


def load_photos(root: str | Path, one_hand_only: bool = True) -> list[Photo]:
    """The photos of ``root/labels.csv`` (one hand each unless ``one_hand_only`` is False),
    sorted by file name; every listed image must exist."""
    root = Path(root)
    labels = root / "labels.csv"
    if not labels.is_file() or not (root / "images").is_dir():
        raise DatasetError(f"{root} is not laid out as images/ + labels.csv (as "
                           "../shared/data/hand-photos)")
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    with open(labels, newline="") as f:
        for r in csv.DictReader(f):
            rows[r["filename"]].append(r)
    out = []
    for name in sorted(rows):
        hands = rows[name]
        if one_hand_only and len(hands) != 1:
            continue
        if not (root / "images" / name).is_file():
            raise DatasetError(f"{labels} lists {name} but {root / 'images' / name} is missing")
        r = hands[0]
        out.append(Photo(name, int(r["fingers"]), (int(r["xmin"]), int(r["ymin"]),
                                                   int(r["xmax"]), int(r["ymax"]))))
    if not out:
        raise DatasetError(f"{labels} has no {'one-hand ' if one_hand_only else ''}photos")
    return out


_FRAME_RE = re.compile(r"^(?P<session>.*?)_?pic(?P<frame>\d+)\.\w+$")


def photo_group(filename: str) -> str:
    """The block of consecutive frames a photo belongs to (session prefix + frame block)."""
    m = _FRAME_RE.match(filename)
    if m is None:  # single photos (e.g. Hand_0000002.jpg): each one its own group
        return filename
    return f"{m['session']}#{int(m['frame']) // PHOTO_BLOCK_FRAMES}"


#: Rows of the landmark CSVs were recorded as consecutive video frames: blocks of this many
#: neighbouring rows stay on one side of a split, as the photos' frame blocks do.
ROW_BLOCK = 20


def row_groups(n: int) -> np.ndarray:
    """Group of each of ``n`` CSV rows: blocks of ``ROW_BLOCK`` consecutive rows."""
    return np.arange(n) // ROW_BLOCK


def stratified_split(y: np.ndarray, groups: np.ndarray | None = None, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices of train, validation and test (60/20/20), stratified by class.

    With ``groups`` every group lies wholly in one part (StratifiedGroupKFold into five folds:
    three train, one validation, one test), so fractions are approximate.
    """
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold

    idx = np.arange(len(y))
    if groups is None:
        folds = StratifiedKFold(5, shuffle=True, random_state=seed).split(idx, y)
    else:
        folds = StratifiedGroupKFold(5, shuffle=True, random_state=seed).split(idx, y, groups)
    parts = [np.sort(test) for _, test in folds]
    return (np.sort(np.concatenate(parts[:3])), parts[3], parts[4])
