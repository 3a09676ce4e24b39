"""The recording loader: layout, gesture = i % n_classes, any session names, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.errors import DatasetError
from edge.preprocess import PreprocessConfig
from export.data import MYO_DATASET_CLASSES, load_dataset, split_persons, windows_of


def write_dat(path: Path, samples: int, seed: int) -> np.ndarray:
    data = np.random.default_rng(seed).integers(-128, 128, (samples, 8)).astype("<i2")
    path.parent.mkdir(parents=True, exist_ok=True)
    data.tofile(path)
    return data


def make_root(root: Path, layout: dict[str, list[str]], n_files: int, samples: int = 120
              ) -> Path:
    seed = 0
    for person, sessions in layout.items():
        for session in sessions:
            for i in range(n_files):
                write_dat(root / person / session / f"classe_{i}.dat", samples, seed)
                seed += 1
    return root


def test_shared_dataset_layout_and_labels(myo_root: Path) -> None:
    ds = load_dataset(myo_root, persons=["Female0"])
    assert ds.classes == MYO_DATASET_CLASSES
    assert ds.persons == ["Female0"] and ds.sessions() == ["training0"]
    assert len(ds.recordings) == 28
    for rec in ds.recordings:
        assert rec.label == rec.index % 7 and rec.cycle == rec.index // 7
        assert rec.data.dtype == np.int16 and rec.data.shape[1] == 8
    rec = next(r for r in ds.recordings if r.index == 10)
    expected = np.fromfile(myo_root / "Female0" / "training0" / "classe_10.dat", "<i2")
    np.testing.assert_array_equal(rec.data, expected.reshape(-1, 8))
    assert rec.label == 3 and rec.cycle == 1


def test_whole_shared_set_has_22_people(myo_root: Path) -> None:
    ds = load_dataset(myo_root)
    assert len(ds.persons) == 22
    assert len(ds.recordings) == 22 * 28


def test_any_session_names_and_sorted_order(tmp_path: Path) -> None:
    root = make_root(tmp_path / "eval", {"Alice": ["Test0", "Test1", "training0"],
                                          "Bob": ["Test0"]}, n_files=14)
    ds = load_dataset(root)
    assert ds.persons == ["Alice", "Bob"]
    assert ds.sessions("Alice") == ["Test0", "Test1", "training0"]
    assert ds.cycles("Alice", "Test1") == [0, 1]
    assert [r.index for r in ds.select(["Bob"])] == list(range(14))
    only = load_dataset(root, sessions=["Test1"])
    assert {r.session for r in only.recordings} == {"Test1"}


@pytest.mark.parametrize("where", ["root", "person", "session"])
def test_classes_json_sets_the_gesture_set(tmp_path: Path, where: str) -> None:
    names = ["rest", "close", "open", "fist", "right", "left", "thumb_up", "thumb_down",
             "supination", "pronation"]
    root = make_root(tmp_path / "rec", {"me": ["s1"]}, n_files=20)
    folder = {"root": root, "person": root / "me", "session": root / "me" / "s1"}[where]
    (folder / "classes.json").write_text(json.dumps({"classes": names}))
    ds = load_dataset(root)
    assert ds.classes == tuple(names)
    assert [r.label for r in ds.recordings] == [i % 10 for i in range(20)]
    assert {r.cycle for r in ds.recordings} == {0, 1}


def test_explicit_classes_override(tmp_path: Path) -> None:
    root = make_root(tmp_path / "rec", {"me": ["s1"]}, n_files=6)
    ds = load_dataset(root, classes=["a", "b", "c"])
    assert [r.label for r in ds.recordings] == [0, 1, 2, 0, 1, 2]


def test_missing_root_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")


def test_empty_root_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "p" / "s").mkdir(parents=True)
    with pytest.raises(DatasetError, match="no recordings under"):
        load_dataset(tmp_path)


def test_truncated_file_names_the_path(tmp_path: Path) -> None:
    bad = tmp_path / "p" / "s" / "classe_0.dat"
    bad.parent.mkdir(parents=True)
    np.arange(13, dtype="<i2").tofile(bad)
    with pytest.raises(DatasetError, match="classe_0.dat"):
        load_dataset(tmp_path)


def test_unknown_person_and_bad_classes_json(tmp_path: Path) -> None:
    root = make_root(tmp_path / "rec", {"me": ["s1"]}, n_files=7)
    with pytest.raises(DatasetError, match="nobody"):
        load_dataset(root, persons=["nobody"])
    (root / "classes.json").write_text("[\"only-one\"]")
    with pytest.raises(DatasetError, match="at least 2"):
        load_dataset(root)
    (root / "classes.json").write_text(json.dumps(["a", "b"]))
    (root / "me" / "classes.json").write_text(json.dumps(["a", "c"]))
    with pytest.raises(DatasetError, match="disagree"):
        load_dataset(root)


def test_person_split_is_disjoint_and_reproducible() -> None:
    persons = [f"P{i}" for i in range(22)]
    a = split_persons(persons, 6, 3, seed=0)
    assert a == split_persons(list(reversed(persons)), 6, 3, seed=0)
    train, val, test = a
    assert len(test) == 6 and len(val) == 3 and len(train) == 13
    assert not (set(train) & set(val) or set(train) & set(test) or set(val) & set(test))
    assert split_persons(persons, 6, 3, seed=1) != a
    with pytest.raises(DatasetError):
        split_persons(persons[:3], 2, 1, seed=0)


def test_windows_follow_window_and_stride(tmp_path: Path) -> None:
    root = make_root(tmp_path / "rec", {"me": ["s1"]}, n_files=7, samples=100)
    ds = load_dataset(root)
    cfg = PreprocessConfig.for_mode("raw")
    x, y, ids = windows_of(ds.recordings, cfg)
    per_file = (100 - 52) // 5 + 1
    assert x.shape == (7 * per_file, 52, 8) and x.dtype == np.int16
    np.testing.assert_array_equal(x[1], ds.recordings[0].data[5:57])
    assert y.tolist() == [i for i in range(7) for _ in range(per_file)]
    assert ids.max() == 6
