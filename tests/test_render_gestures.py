"""The gesture renderer: its layout is what the camera replay and the evaluator read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.camera.replay import load_script
from edge.errors import ConfigError
from edge.mhi import MotionHistory
from export.render_gestures import (
    LABELS,
    LEAD_FRAMES,
    TAIL_FRAMES,
    clip_labels,
    main,
    read_clip,
    read_labels,
    render_clip,
)


def test_the_command_writes_frame_folders_labels_and_a_replay_script(tmp_path: Path):
    assert main(["--seed", "3", "--clips", "4", "--out", str(tmp_path), "--size", "96x72"]) == 0
    infos = read_labels(tmp_path)
    assert [i.label for i in infos] == clip_labels(3, 4)
    script = load_script(tmp_path / "replay.toml", default_fps=15)
    assert float(script.fps) == 30
    assert [s.label for s in script.segments] == [i.label for i in infos]
    for seg, info in zip(script.segments, infos, strict=True):
        # every frame of the clip is replayed exactly once, in order
        assert seg.frames == info.frames == len(seg.images)
        assert [seg.image_for(k) for k in range(seg.frames)] == list(seg.images)
        frames = read_clip(tmp_path, info)
        assert frames[0].shape == (72, 96, 3) and frames[0].dtype == np.uint8
        assert 20 <= info.gesture_frames <= 35
        assert info.frames == LEAD_FRAMES + info.gesture_frames + TAIL_FRAMES


def test_a_clip_is_a_function_of_seed_and_number():
    a, ia = render_clip(5, 7, "up")
    b, ib = render_clip(5, 7, "up")
    c, _ = render_clip(6, 7, "up")
    assert ia == ib and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[10], c[10])


def test_gestures_move_the_arm_and_the_still_ends_hold():
    frames, info = render_clip(2, 0, "left")
    gray = [f.mean(2).astype(np.uint8) for f in frames]
    mh = MotionHistory(size=(frames[0].shape[1], frames[0].shape[0]))
    moving = []
    for g in gray:
        mh.update(g)
        moving.append(mh.moving)
    gesture = moving[info.gesture_start + 2: info.gesture_start + info.gesture_frames - 2]
    assert min(gesture) > 0  # the arm moves on every frame of the gesture
    # far less in the still lead-in than in the gesture (noise and a distractor only)
    assert max(moving[1:LEAD_FRAMES]) < np.median(gesture)


def test_labels_are_balanced_and_unknown_labels_refused():
    labels = clip_labels(1, 2 * len(LABELS))
    assert sorted(labels) == sorted(2 * list(LABELS))
    with pytest.raises(ConfigError, match="wave"):
        render_clip(1, 0, "wave")
