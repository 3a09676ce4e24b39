"""The dyn3d runtime: a ring of the last 20 frames, a classification every ``stride`` frames,
one label per gesture. The model is a fake that says what its clip's newest frame says."""

from __future__ import annotations

import numpy as np
import pytest

from edge.dyn3d import (
    STILL_LABEL,
    Dyn3dFrameRecogniser,
    Dyn3dRecogniser,
    Dyn3dSettings,
    FrameRing,
    GestureLatch,
)
from edge.errors import ConfigError
from edge.modelkinds import model_kind

CLASSES = ("wave", "beckon", STILL_LABEL)


def frame(code: int) -> np.ndarray:
    """A 64x48 RGB frame whose red channel carries ``code`` (the fake model reads it)."""
    f = np.zeros((48, 64, 3), np.uint8)
    f[..., 0] = code
    return f


class FakeModel:
    """Probabilities from the newest frame's code: 1 wave, 2 beckon, 3 a hesitant wave,
    else still. Counts its runs and keeps the clips it saw."""

    def __init__(self) -> None:
        self.clips: list[np.ndarray] = []

    def __call__(self, x: np.ndarray) -> np.ndarray:
        assert x.shape == (1, 20, 48, 64, 3) and x.dtype == np.float32
        self.clips.append(x[0])
        code = int(round(float(x[0, -1, 0, 0, 0]) * 255))
        table = {1: [0.9, 0.05, 0.05], 2: [0.05, 0.9, 0.05], 3: [0.5, 0.1, 0.4]}
        return np.asarray([table.get(code, [0.05, 0.05, 0.9])], np.float32)


def recogniser(stride: int = 4, threshold: float = 0.7) -> tuple[Dyn3dRecogniser, FakeModel]:
    fake = FakeModel()
    return Dyn3dRecogniser(Dyn3dSettings(stride=stride, threshold=threshold), CLASSES,
                           fake), fake


def test_the_ring_keeps_the_newest_frames_oldest_first():
    ring = FrameRing(3, (64, 48))
    for code in (1, 2, 3, 4):
        ring.push(frame(code))
    assert ring.full and ring.clip()[:, 0, 0, 0].tolist() == [2, 3, 4]
    ring.reset()
    assert not ring.full and ring.count == 0
    with pytest.raises(ValueError, match="expected uint8"):
        ring.push(np.zeros((48, 64), np.uint8))


def test_classifies_every_stride_frames_once_the_ring_is_full():
    rec, fake = recogniser(stride=4)
    out = [rec.push(frame(0)) for _ in range(31)]
    ran = [k for k, r in enumerate(out) if r is not None]
    assert ran == [19, 23, 27]  # full at frame 19, then every 4th
    assert len(fake.clips) == 3 and all(r.reason == "still-class" for r in out if r)


def test_one_label_per_gesture_and_a_new_gesture_fires_at_once():
    rec, _ = recogniser(stride=2)
    codes = [0] * 20 + [1] * 12 + [2] * 6 + [0] * 4 + [1] * 4
    fired = [r.label for r in (rec.push(frame(c)) for c in codes) if r and r.label]
    # the wave fires once however long it lasts; beckon fires as soon as it is the best
    # class; a wave after "still" is a new gesture
    assert fired == ["wave", "beckon", "wave"]
    reasons = [d.reason for d in rec.decisions]
    assert reasons.count("same-gesture-continues") >= 4


def test_a_hesitant_gesture_does_not_fire_and_does_not_release_a_latched_one():
    latch = GestureLatch(0.7)
    assert latch.step("wave", 0.5) == (None, "below-threshold")
    assert latch.step("wave", 0.9) == ("wave", "fired")
    assert latch.step("wave", 0.4) == (None, "same-gesture-continues")
    assert latch.step(STILL_LABEL, 0.9) == (None, "still-class")
    assert latch.step("wave", 0.8) == ("wave", "fired")


def test_lost_frames_fill_the_ring_and_a_long_gap_starts_afresh():
    rec, fake = recogniser(stride=4)
    for k in range(10):
        rec.push(frame(0), index=k)
    rec.push(frame(1), index=19)  # 9 lost: filled with frame 9's copy, ring full now
    assert rec.ring.full and rec.last_probabilities is not None
    assert fake.clips[-1][:, 0, 0, 0].tolist()[-2:] == [0.0, pytest.approx(1 / 255)]
    assert rec.push(frame(1), index=100) is None  # a gap longer than the ring
    assert rec.ring.count == 1


def test_the_frame_recogniser_reports_a_firing_once_and_still_otherwise():
    rec, _ = recogniser(stride=1)
    pipe = Dyn3dFrameRecogniser(rec, manifest=None)
    probs = [pipe.predict(frame(c)) for c in [0] * 20 + [1] * 5]
    best = [CLASSES[int(np.argmax(p))] for p in probs]
    assert best.count("wave") == 1 and best.count(STILL_LABEL) == 24
    pipe.reset()
    assert rec.ring.count == 0


def test_a_decision_table_that_would_drop_one_frame_firings_is_refused():
    from edge.decision import DecisionConfig

    rec, _ = recogniser(threshold=0.7)
    pipe = Dyn3dFrameRecogniser(rec, manifest=None)
    ok = {"labels": CLASSES, "threshold": 0.6, "stop_threshold": 0.6, "vote_window": 1,
          "ci_counter": False,
          "refractory_s": 0.0}
    pipe.check_decision(DecisionConfig(**ok))
    with pytest.raises(ConfigError, match="decision.vote_window = 5 does not fit a dyn3d"):
        pipe.check_decision(DecisionConfig(**{**ok, "vote_window": 5}))
    with pytest.raises(ConfigError, match="one label per gesture"):
        pipe.check_decision(DecisionConfig(**{**ok, "refractory_s": 1.0}))
    with pytest.raises(ConfigError, match="threshold 0.7"):
        pipe.check_decision(DecisionConfig(**{**ok, "threshold": 0.8}))


def test_the_model_kind_is_registered_for_the_camera():
    kind = model_kind("dyn3d")
    settings = kind.parse({"frames": 20, "size": [64, 48], "stride": 4, "threshold": 0.6})
    assert kind.input_shape(settings, "dyn3d-cnn-lstm") == (20, 48, 64, 3)
    assert kind.sensor_kinds == ("camera",) and kind.acquisition == "frame"

    class Camera:
        color, width, height = "bgr", 640, 480

    with pytest.raises(ConfigError, match="sensor.color"):
        kind.check_sensor(settings, Camera())
    Camera.color, Camera.width = "rgb", 800
    with pytest.raises(ConfigError, match="800 x 480"):
        kind.check_sensor(settings, Camera())
    with pytest.raises(ConfigError, match="stride"):
        kind.parse({"stride": 0})


def test_the_committed_model_recognises_fresh_held_out_clips(shared_data):
    """models/dyn3d as shipped: its files match the manifest, and it classifies clips
    rendered now from the held-out photos and trajectory rows (a seed no export used)."""
    from pathlib import Path

    from edge.manifest import verify_files
    from export.render_dynamic import load_sources, render_set

    folder = Path(__file__).resolve().parents[1] / "models" / "dyn3d"
    rec = Dyn3dRecogniser.from_manifest(folder, "fp32")
    assert rec.manifest is not None
    verify_files(rec.manifest, checkpoint=True)
    src = load_sources(shared_data / "hand-photos",
                       shared_data / "hand-landmarks" / "point_history.csv", "test")
    clips, y, _ = render_set(src, seed=7, clips=12)
    pred = [rec.classify(c).argmax() for c in clips]
    # 88 % on 600 held-out clips: 12 fresh ones give at least 7 right but for bad luck of
    # about one in 700 (binomial, p = 0.88); a model that ignored motion would give 2
    assert sum(int(p == t) for p, t in zip(pred, y, strict=True)) >= 7


def test_streams_score_exactly_one_right_label_per_gesture_clip():
    from export.dyn3d_eval import stream_outcomes

    rec, _ = recogniser(stride=4)
    clips = np.stack([np.stack([frame(c)] * 20) for c in (1, 1, 0, 3)])
    # a wave that fires wave, a "beckon" that fires wave, a still clip, a hesitant wave
    y = np.array([0, 1, 2, 0])
    out = stream_outcomes(rec, clips, y, log=lambda s: None)
    assert out["scored"] == 0.5 and out["per_class"] == {"wave": 0.5, "beckon": 0.0,
                                                         "still": 1.0}
    assert out["wrong_label_clips"] == 1 and out["silent_gestures"] == 1
    assert out["multiple_labels"] == 0


def test_held_windows_shift_clips_as_the_ring_sees_a_gesture_begin_or_end():
    from export.dyn3d_train import MIN_GESTURE_FRAMES, held_windows
    from export.render_dynamic import DYN_CLASSES

    x = np.stack([np.stack([frame(k) for k in range(20)])] * 40)
    y = np.zeros(40, np.int64)  # wave
    xw, yw = held_windows(x, y, np.random.default_rng(3), fraction=1.0)
    for clip, label in zip(xw, yw, strict=True):
        codes = clip[:, 0, 0, 0].astype(int)
        moving = len(set(codes.tolist())) - 1  # frames that differ from a held one
        assert codes.tolist() == sorted(codes.tolist())  # order kept, a frame held at one end
        assert (codes[0] == 0) or (codes[-1] == 19)
        assert DYN_CLASSES[label] == ("wave" if moving + 1 >= MIN_GESTURE_FRAMES else "still")
    assert not np.array_equal(xw, x) and (yw != y).any() and (yw == y).any()
