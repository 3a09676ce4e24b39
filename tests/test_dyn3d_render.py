"""The dynamic-gesture clip generator: seeded, shaped as the paper's clips, honest split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.errors import ConfigError
from export.render_dynamic import (
    CLIP_SIZE,
    DYN_CLASSES,
    FRAMES,
    TRAJECTORY_OF,
    load_sources,
    main,
    read_set,
    render_clip,
    render_set,
)


@pytest.fixture(scope="module")
def parts(shared_data: Path):
    photos = shared_data / "hand-photos"
    ph = shared_data / "hand-landmarks" / "point_history.csv"
    return {p: load_sources(photos, ph, p) for p in ("train", "test")}


def test_the_parts_draw_from_disjoint_photos_and_trajectory_rows(parts):
    tr, te = parts["train"], parts["test"]
    assert len(tr.photo_rows) > 2 * len(te.photo_rows) > 0
    names = {p: {tr.photos[i].filename for i in parts[p].photo_rows} for p in parts}
    assert not names["train"] & names["test"]
    assert not set(tr.trajectory_rows.tolist()) & set(te.trajectory_rows.tolist())
    # every trajectory class is on both sides
    for src in (tr, te):
        assert set(src.trajectory_classes[src.trajectory_rows].tolist()) == {0, 1, 2, 3}


def test_clips_are_seeded_shaped_and_labelled(parts):
    src = parts["train"]
    x, y, recs = render_set(src, seed=5, clips=12)
    assert x.shape == (12, FRAMES, CLIP_SIZE[1], CLIP_SIZE[0], 3) and x.dtype == np.uint8
    assert y.dtype == np.int64 and [DYN_CLASSES[i] for i in y] == [r.label for r in recs]
    assert sorted(y.tolist()) == sorted(2 * list(range(len(DYN_CLASSES))))
    again, _ = render_clip(src, 5, 3, recs[3].label)
    assert np.array_equal(again, x[3])
    other, _ = render_clip(src, 6, 3, recs[3].label)
    assert not np.array_equal(other, x[3])
    # the hand moves: a gesture clip's frames differ from one another
    wave = x[[i for i, r in enumerate(recs) if r.label == "wave"][0]]
    assert np.abs(wave[0].astype(int) - wave[FRAMES // 2]).mean() > 1.0
    # trajectory classes use a row of their own class, from this part
    for r in recs:
        row_class = TRAJECTORY_OF.get(r.label, TRAJECTORY_OF["still"])
        assert src.trajectory_classes[r.trajectory_row] == row_class
        assert r.trajectory_row in set(src.trajectory_rows.tolist())
        assert r.hand_photo != r.background_photo


def test_held_out_clips_use_only_held_out_photos(parts):
    te = parts["test"]
    allowed = {te.photos[i].filename for i in te.photo_rows}
    _, _, recs = render_set(te, seed=2, clips=6)
    assert all(r.hand_photo in allowed and r.background_photo in allowed for r in recs)


def test_the_command_writes_a_set_read_set_reads(shared_data: Path, tmp_path: Path):
    out = tmp_path / "set"
    argv = ["--photos", str(shared_data / "hand-photos"), "--point-history",
            str(shared_data / "hand-landmarks" / "point_history.csv"), "--part", "test",
            "--seed", "2", "--clips", "6", "--out", str(out)]
    assert main(argv) == 0
    x, y, info = read_set(out)
    assert x.shape[0] == 6 and len(y) == 6 and info["part"] == "test"
    assert "not video" in info["what"]


def test_unknown_gesture_and_part_are_refused(parts, shared_data: Path):
    with pytest.raises(ConfigError, match="salute"):
        render_clip(parts["train"], 1, 0, "salute")
    with pytest.raises(ConfigError, match="validation"):
        load_sources(shared_data / "hand-photos",
                     shared_data / "hand-landmarks" / "point_history.csv", "validation")
