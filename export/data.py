"""Load EMG recordings laid out as ``<root>/<person>/<session>/classe_<i>.dat``.

This is the layout of the Myo armband dataset (Côté-Allard et al. 2019) and of the folders
``edge-record --gesture`` writes; ``drivers.myo.recordings`` reads and checks each file
(little-endian int16 holding int8 values, ``channels`` interleaved). The gesture of file
``classe_<i>.dat`` is ``i % n_classes`` and its cycle (repetition of the whole gesture set) is
``i // n_classes``.

Class names come, in order of precedence, from the ``classes`` argument, a ``classes.json``
in the session, person or root folder (a JSON list of names, or an object whose ``classes``
entry is that list), or the shared dataset's seven gestures.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from drivers.myo.envelope import smoothed_stream
from drivers.myo.recordings import read_recording, recording_index
from edge.errors import DatasetError
from edge.preprocess import PreprocessConfig, sliding_windows

#: The seven gestures of the shared Myo dataset, in file order (file i is gesture i % 7).
MYO_DATASET_CLASSES: tuple[str, ...] = (
    "neutral", "radial_deviation", "wrist_flexion", "ulnar_deviation",
    "wrist_extension", "hand_close", "hand_open",
)
CLASSES_FILE = "classes.json"


@dataclass(frozen=True)
class Recording:
    """One recorded gesture: ``data`` is ``(n, channels)`` int16 (raw EMG), or uint16 once
    ``in_mode`` has turned it into the smoothed-mode stream."""

    person: str
    session: str
    index: int
    label: int
    cycle: int
    data: np.ndarray = field(repr=False)
    path: Path


@dataclass
class Dataset:
    """Recordings of one root, with the class names shared by all of them."""

    root: Path
    classes: tuple[str, ...]
    recordings: list[Recording]

    @property
    def persons(self) -> list[str]:
        return sorted({r.person for r in self.recordings})

    def sessions(self, person: str | None = None) -> list[str]:
        return sorted({r.session for r in self.recordings if person in (None, r.person)})

    def cycles(self, person: str, session: str) -> list[int]:
        return sorted({r.cycle for r in self.recordings
                       if r.person == person and r.session == session})

    def select(self, persons: Iterable[str] | None = None, sessions: Iterable[str] | None = None,
               cycles: Iterable[int] | None = None) -> list[Recording]:
        ps = None if persons is None else set(persons)
        ss = None if sessions is None else set(sessions)
        cs = None if cycles is None else set(cycles)
        return [r for r in self.recordings
                if (ps is None or r.person in ps) and (ss is None or r.session in ss)
                and (cs is None or r.cycle in cs)]

    def summary(self) -> dict[str, object]:
        """Persons, sessions and sample/file counts, for the manifest's training record."""
        out: dict[str, object] = {}
        for p in self.persons:
            recs = [r for r in self.recordings if r.person == p]
            out[p] = {"sessions": sorted({r.session for r in recs}), "files": len(recs),
                      "samples": int(sum(len(r.data) for r in recs))}
        return out


def _read_classes_file(path: Path) -> tuple[str, ...]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read class names ({exc}); expected a JSON list "
                           f"of names or {{\"classes\": [...]}}") from exc
    if isinstance(data, dict):
        data = data.get("classes")
    if (not isinstance(data, list) or len(data) < 2
            or not all(isinstance(n, str) and n for n in data) or len(set(data)) != len(data)):
        raise DatasetError(f"{path}: 'classes' must be a list of at least 2 distinct non-empty "
                           f"names, got {data!r}")
    return tuple(data)


def find_classes(root: Path) -> tuple[str, ...] | None:
    """Class names from ``classes.json`` files under ``root`` (root, person or session level).

    All files found must agree: one model has one gesture set.
    """
    candidates = [root / CLASSES_FILE, *root.glob(f"*/{CLASSES_FILE}"),
                  *root.glob(f"*/*/{CLASSES_FILE}")]
    found = {p: _read_classes_file(p) for p in candidates if p.is_file()}
    if not found:
        return None
    distinct = set(found.values())
    if len(distinct) > 1:
        detail = "; ".join(f"{p}: {list(v)}" for p, v in found.items())
        raise DatasetError(f"{root}: classes.json files disagree ({detail}); one gesture set "
                           f"per root")
    return next(iter(distinct))


def load_dataset(root: str | Path, classes: Sequence[str] | None = None,
                 persons: Iterable[str] | None = None, sessions: Iterable[str] | None = None,
                 channels: int = 8) -> Dataset:
    """Load every ``<person>/<session>/classe_<i>.dat`` under ``root``.

    ``persons``/``sessions`` restrict what is read (names not present are an error).
    Raises ``DatasetError`` naming the path when the root is missing or holds no recordings.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset root {root} does not exist or is not a folder; pass the "
                           f"folder that holds <person>/<session>/classe_<i>.dat")
    names = tuple(classes) if classes is not None else (find_classes(root) or MYO_DATASET_CLASSES)
    if len(names) < 2:
        raise DatasetError(f"need at least 2 classes, got {list(names)}")
    n_classes = len(names)
    want_p = None if persons is None else set(persons)
    want_s = None if sessions is None else set(sessions)
    person_dirs = sorted(p for p in root.iterdir() if p.is_dir())
    if want_p is not None and want_p - {p.name for p in person_dirs}:
        raise DatasetError(f"{root}: no folder for person(s) "
                           f"{sorted(want_p - {p.name for p in person_dirs})}; found "
                           f"{[p.name for p in person_dirs]}")
    recordings: list[Recording] = []
    for person_dir in person_dirs:
        if want_p is not None and person_dir.name not in want_p:
            continue
        for session_dir in sorted(s for s in person_dir.iterdir() if s.is_dir()):
            if want_s is not None and session_dir.name not in want_s:
                continue
            for f in sorted(session_dir.iterdir()):
                i = recording_index(f)
                if i is None or not f.is_file():
                    continue
                recordings.append(Recording(
                    person=person_dir.name, session=session_dir.name, index=i,
                    label=i % n_classes, cycle=i // n_classes,
                    data=read_recording(f, channels), path=f))
    if not recordings:
        raise DatasetError(f"no recordings under {root}: expected <person>/<session>/"
                           f"classe_<i>.dat (e.g. {root}/Female0/training0/classe_0.dat)")
    found_p = {r.person for r in recordings}
    if want_p is not None and want_p - found_p:
        raise DatasetError(f"{root}: person(s) {sorted(want_p - found_p)} have no recordings; "
                           f"found {sorted(found_p)}")
    found_s = {r.session for r in recordings}
    if want_s is not None and want_s - found_s:
        raise DatasetError(f"{root}: session(s) {sorted(want_s - found_s)} have no recordings; "
                           f"found {sorted(found_s)}")
    recordings.sort(key=lambda r: (r.person, r.session, r.index))
    return Dataset(root=root, classes=names, recordings=recordings)


#: What the armband streams in each mode the models are trained for, from a raw recording.
#: ``smoothed``: the 50 Hz envelope of ``drivers.myo.envelope``, the function the simulated
#: armband streams with (no real smoothed-mode recordings exist for this project).
MODE_SIGNALS = {"raw": None, "smoothed": smoothed_stream}


def in_mode(ds: Dataset, mode: str) -> Dataset:
    """``ds`` as the armband would have streamed it in ``mode``: the recordings themselves for
    ``raw``, their smoothed-mode stream (uint16, 50 Hz) for ``smoothed``. A ``DatasetError``
    names an unknown mode. Blocks for about 3 us per raw sample (2 s for the shared set)."""
    if mode not in MODE_SIGNALS:
        raise DatasetError(f"mode {mode!r}: recordings can be turned into {sorted(MODE_SIGNALS)}"
                           f" only")
    derive = MODE_SIGNALS[mode]
    if derive is None:
        return ds
    return Dataset(root=ds.root, classes=ds.classes,
                   recordings=[replace(r, data=derive(r.data)) for r in ds.recordings])


def windows_of(recordings: Sequence[Recording], cfg: PreprocessConfig,
               stride: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw windows ``(k, W, C)`` int16, labels ``(k,)`` and recording ids ``(k,)``.

    ``stride`` overrides ``cfg.stride`` (training may subsample overlapping windows; every
    figure reported is computed at the manifest's stride).
    """
    step = cfg.stride if stride is None else stride
    xs, ys, ids = [], [], []
    for n, rec in enumerate(recordings):
        w = sliding_windows(rec.data, cfg.window, step)
        xs.append(w)
        ys.append(np.full(len(w), rec.label, dtype=np.int64))
        ids.append(np.full(len(w), n, dtype=np.int64))
    if not xs:
        return (np.empty((0, cfg.window, cfg.channels), np.int16), np.empty(0, np.int64),
                np.empty(0, np.int64))
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ids)


def split_persons(persons: Sequence[str], n_test: int, n_val: int,
                  seed: int) -> tuple[list[str], list[str], list[str]]:
    """Person-wise split ``(train, val, test)``: no person in two parts; fixed by ``seed``."""
    ps = sorted(persons)
    if n_test + n_val >= len(ps):
        raise DatasetError(f"{len(ps)} person(s) cannot be split into {n_test} test, {n_val} "
                           f"validation and at least one training person")
    order = np.random.default_rng(seed).permutation(len(ps))
    shuffled = [ps[i] for i in order]
    test = sorted(shuffled[:n_test])
    val = sorted(shuffled[n_test:n_test + n_val])
    train = sorted(shuffled[n_test + n_val:])
    return train, val, test


def stream_order(recordings: Sequence[Recording]) -> list[Recording]:
    """A person's recordings in the order they were made: session, cycle, gesture."""
    return sorted(recordings, key=lambda r: (r.session, r.cycle, r.index))


def first_seconds(recordings: Sequence[Recording], cfg: PreprocessConfig, seconds: float
                  ) -> np.ndarray:
    """Non-overlapping raw windows ``(k, W, C)`` of the first ``seconds`` of a person's
    stream (their ``recordings`` in the order they were made): what the runtime's
    ``edge.adaptation.NormalisationAdapter`` keeps, which hops 50 samples instead of 52."""
    need = max(1, int(round(seconds * cfg.sample_rate_hz / cfg.window)))
    x, _, _ = windows_of(stream_order(recordings), cfg, stride=cfg.window)
    return x[:need]
