"""``python -m app.task_trials``: which photos it plays, what counts as a success, the figures."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.task_trials import Trial, pick_photos, summary
from edge.errors import DatasetError


def write_labels(root: Path, rows: list[tuple[str, int]]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    lines = ["filename,width,height,fingers,xmin,ymin,xmax,ymax"]
    lines += [f"{name},640,480,{fingers},1,2,3,4" for name, fingers in rows]
    (root / "labels.csv").write_text("\n".join(lines) + "\n")
    return root


def test_photos_are_spread_over_each_class_and_two_hand_photos_are_left_out(
        tmp_path: Path) -> None:
    rows = [(f"a{k:02d}.jpg", k % 3 and 1) for k in range(30)]  # 0 or 1 fingers
    rows += [(f"p{k:02d}.jpg", 5) for k in range(6)] + [("two.jpg", 0), ("two.jpg", 5)]
    picked = pick_photos(write_labels(tmp_path / "hp", rows), 3)
    assert [f for _, f in picked] == [0] * 3 + [1] * 3 + [5] * 3
    fists = [n for n, f in picked if f == 0]
    assert fists == ["a00.jpg", "a09.jpg", "a18.jpg"]  # spread, not the first three
    assert "two.jpg" not in [n for n, _ in picked]
    with pytest.raises(DatasetError, match="6 one-hand photos of 5 fingers, fewer than"
                                           " --per-class 7"):
        pick_photos(tmp_path / "hp", 7)


def test_a_trial_succeeds_only_with_its_object_or_with_nothing_when_none_is_asked() -> None:
    trials = [
        Trial("f", 0, "bowl", [], "bowl", "done", delivery_s=5.0, cycle_s=6.0),
        Trial("f2", 0, "bowl", [], "banana", "done", delivery_s=4.0, cycle_s=5.0),
        Trial("p", 1, "banana", [], None, "nothing"),
        Trial("o", 5, None, [], None, "nothing"),
        Trial("o2", 5, None, [], "bowl", "done", delivery_s=6.0, cycle_s=7.0),
        Trial("a", 1, "banana", [], None, "aborted"),
    ]
    assert [t.success for t in trials] == [True, False, False, True, False, False]
    figures = summary(trials)
    assert (figures["trials"], figures["success"], figures["wrong_object"]) == (6, 2, 2)
    assert (figures["delivery_trials"], figures["delivered_right"]) == (4, 1)
    assert figures["by_class"]["closed_fist"] == {"trials": 2, "success": 1}
    assert figures["delivery_s"] == {"n": 3, "median": 5.0, "min": 4.0, "max": 6.0}
