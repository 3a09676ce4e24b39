"""MhiRecogniser: when it classifies, what it fires, and its manifest, over a real onnxruntime
session of a tiny hand-built ONNX graph (constant probabilities set by a bias)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ModelError
from edge.mhi import MhiRecogniser, MhiSettings, MotionSegmenter, load_mhi_manifest
from tests.mhi_fakes import H, W, model_folder


def moving_bar(n_still: int, n_moving: int, n_after: int) -> list[np.ndarray]:
    """Grey frames: still, a bar sliding right one pixel a frame (96 moving pixels), still."""
    frames = []
    for k in range(n_still + n_moving + n_after):
        img = np.full((H, W), 40, np.uint8)
        x = 5 + min(max(k - n_still, 0), n_moving)
        img[10:34, x:x + 4] = 200
        frames.append(img)
    return frames


def run(rec: MhiRecogniser, frames: list[np.ndarray]) -> list[tuple[int, str | None, str]]:
    out = []
    for k, f in enumerate(frames):
        r = rec.push(f, k)
        if r is not None:
            out.append((r.frame, r.label, r.reason))
    return out


def test_a_movement_fires_once_quiet_frames_after_it_ends(tmp_path: Path):
    rec = MhiRecogniser.from_manifest(model_folder(tmp_path, {"up": 0.9}), "fp32")
    q = rec.settings.quiet_frames
    # motion on frames 6..25 (20 frames), still from 26: the 5th still frame fires
    assert run(rec, moving_bar(5, 20, 20)) == [(25 + q, "up", "fired")]


def test_one_label_per_tau_frames_and_a_long_movement_classified_every_tau(tmp_path: Path):
    rec = MhiRecogniser.from_manifest(model_folder(tmp_path, {"up": 0.9}), "fp32")
    tau = rec.settings.tau
    got = run(rec, moving_bar(2, 50, 10))
    # 50 moving frames: classified after tau of them (frame 2 + 35), then at the end; the
    # second "up" comes 18 frames later, within tau: not fired again
    assert got == [(2 + tau, "up", "fired"), (52 + 5, None, "repeat-within-tau")]
    rec.reset()
    assert run(rec, moving_bar(2, 20, 10))[0][1:] == ("up", "fired")  # reset forgets


def test_low_confidence_and_the_none_class_never_fire(tmp_path: Path):
    a = tmp_path / "a"
    a.mkdir()
    rec = MhiRecogniser.from_manifest(model_folder(a, {"up": 0.5, "down": 0.4}), "fp32")
    assert [r[2] for r in run(rec, moving_bar(5, 20, 10))] == ["below-threshold"]
    b = tmp_path / "b"
    b.mkdir()
    rec = MhiRecogniser.from_manifest(model_folder(b, {"none": 0.99}), "fp32")
    assert [r[1:] for r in run(rec, moving_bar(5, 20, 10))] == [(None, "none-class")]


def test_short_twitches_and_still_scenes_are_not_classified():
    seg = MotionSegmenter(MhiSettings())
    assert not any(seg.step(m) for m in [0] * 50)  # still
    assert not any(seg.step(m) for m in [100] * 5 + [0] * 20)  # 5 < min_gesture_frames
    # hysteresis: once started, 10 moving pixels (above still_fraction) keep it going
    fired = [seg.step(m) for m in [100] + [10] * 10 + [0] * 5]
    assert fired.index(True) == 15 and sum(fired) == 1


def test_manifest_checks(tmp_path: Path):
    folder = model_folder(tmp_path, {"up": 0.9})
    with pytest.raises(ModelError, match="unfit"):
        MhiRecogniser.from_manifest(folder, "int8")
    (folder / "m.onnx").write_bytes((folder / "m.onnx").read_bytes() + b"\0")
    with pytest.raises(ModelError, match="sha256"):
        MhiRecogniser.from_manifest(folder, "fp32")
    data = json.loads((folder / "manifest.json").read_text())
    data["models"]["fp32"]["input"]["shape"] = ["batch", 1, 32, 32]
    (folder / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(ModelError, match=r"input.shape.*\['batch', 1, 48, 64\]"):
        load_mhi_manifest(folder)
    data["schema_version"] = 1
    (folder / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(ModelError, match="EMG"):
        load_mhi_manifest(folder)
