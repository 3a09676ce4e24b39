"""The one ``classe_<i>.dat`` reader refuses truncated and non-raw files in every reader (issue 10).

Each of the three places that read recordings (training/evaluation's ``export.data``, the
simulated armband's replay and the profiler's real windows) goes through
``drivers.myo.recordings.read_recording``; each is driven here with the same bad files.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.benchwork import real_windows
from drivers.myo.recordings import find_recordings, read_recording, recording_index
from edge.errors import DatasetError
from export.data import load_dataset
from firmware_sim.myo.sources import load_source

SUBDIR = "recordings"


def _export(path: Path) -> object:
    return load_dataset(path.parents[2])


def _replay(path: Path) -> object:
    return load_source(path)


def _profiler(path: Path) -> object:
    profile = SimpleNamespace(sensor=SimpleNamespace(data_subdir=SUBDIR), replay_path=None)
    return real_windows(profile, path.parents[3], window=10, count=4)  # type: ignore[arg-type]


READERS: dict[str, Callable[[Path], object]] = {
    "read_recording": read_recording, "export.data": _export, "replay": _replay,
    "profiler": _profiler,
}


def _recording(tmp_path: Path, content: bytes) -> Path:
    path = tmp_path / SUBDIR / "Person0" / "training0" / "classe_0.dat"
    path.parent.mkdir(parents=True)
    path.write_bytes(content)
    return path


def _raw(samples: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(-128, 128, (samples, 8)).astype("<i2")


@pytest.mark.parametrize("reader", READERS)
def test_an_odd_byte_count_is_a_truncated_recording(tmp_path: Path, reader: str) -> None:
    path = _recording(tmp_path, _raw().tobytes() + b"\x01")
    with pytest.raises(DatasetError, match="odd number: it is truncated") as err:
        READERS[reader](path)
    assert str(path) in str(err.value) and "record it again" in str(err.value)


@pytest.mark.parametrize("reader", READERS)
def test_values_outside_int8_are_not_a_raw_recording(tmp_path: Path, reader: str) -> None:
    data = _raw()
    data[17, 3] = 129
    path = _recording(tmp_path, data.tobytes())
    with pytest.raises(DatasetError, match=r"values -128\.\.129, outside .* -128\.\.127") as err:
        READERS[reader](path)
    assert str(path) in str(err.value) and "edge-record --mode raw" in str(err.value)


@pytest.mark.parametrize("reader", READERS)
def test_random_int16_content_is_refused(tmp_path: Path, reader: str) -> None:
    noise = np.random.default_rng(1).integers(-32768, 32768, (40, 8)).astype("<i2")
    path = _recording(tmp_path, noise.tobytes())
    with pytest.raises(DatasetError, match="not a raw or filtered Myo recording"):
        READERS[reader](path)


@pytest.mark.parametrize("reader", READERS)
def test_a_partial_sample_is_refused(tmp_path: Path, reader: str) -> None:
    path = _recording(tmp_path, _raw().tobytes()[:-2])  # even bytes, 319 values
    with pytest.raises(DatasetError, match="319 int16 values, not a non-empty multiple of 8"):
        READERS[reader](path)


def test_a_raw_recording_reads_as_written_including_the_int8_extremes(tmp_path: Path) -> None:
    data = _raw()
    data[0] = -128
    data[1] = 127
    path = _recording(tmp_path, data.tobytes())
    out = read_recording(path)
    assert out.dtype == np.int16 and np.array_equal(out, data)


def test_missing_and_empty_recordings_name_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "classe_3.dat"
    with pytest.raises(DatasetError, match=f"{missing} does not exist"):
        read_recording(missing)
    empty = _recording(tmp_path, b"")
    with pytest.raises(DatasetError, match=f"{empty} holds 0 int16 values"):
        read_recording(empty)


def test_the_layout_names_and_finds_recordings(tmp_path: Path) -> None:
    assert recording_index(Path("classe_27.dat")) == 27
    assert recording_index(Path("classe_x.dat")) is None
    assert recording_index(Path("new_0.dat")) is None
    first = _recording(tmp_path, _raw().tobytes())
    (first.parent / "notes.dat").write_bytes(b"")
    (first.parent / "classe_10.dat").write_bytes(_raw().tobytes())
    assert find_recordings(tmp_path / SUBDIR) == [first.parent / "classe_0.dat",
                                                   first.parent / "classe_10.dat"]
