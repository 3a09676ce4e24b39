"""Kind "mhi" in the runtime: the model-kind registry builds the pipeline's MHI recogniser from
a manifest, the profile check refuses a camera it was not trained for, the decision layer
passes its firings on, and a profile's home pose is a ``pose`` action."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.profile import check_model_fits_sensor, load_profile, profile_from_dict
from edge.acquisition import LatestFrames
from edge.commands import JointTarget
from edge.decision import DecisionLayer
from edge.errors import ConfigError
from edge.frames import Frame, LatestFrame
from edge.inference import load_recogniser
from edge.mapping import parse_action
from edge.mhi import MhiFrameRecogniser, MhiRecogniser, MotionHistory, mhi_levels
from edge.mhi_map import MHI10_LABELS
from edge.pipeline import Pipeline, RecordingSink
from tests.mhi_fakes import H, W, model_folder
from tests.test_mhi_recogniser import moving_bar

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "dev-camera-arm.toml"


def camera_frames(n_still: int, n_moving: int, n_after: int) -> list[np.ndarray]:
    """The moving bar of the recogniser tests as 640x480 RGB camera frames."""
    return [cv2.cvtColor(cv2.resize(f, (640, 480), interpolation=cv2.INTER_NEAREST),
                         cv2.COLOR_GRAY2RGB) for f in moving_bar(n_still, n_moving, n_after)]


def test_the_registry_builds_the_frame_recogniser_of_an_mhi_manifest(tmp_path: Path) -> None:
    rec = load_recogniser(model_folder(tmp_path, {"up": 0.9, "down": 0.1}), variant="fp32")
    assert isinstance(rec, MhiFrameRecogniser)
    assert rec.classes == MHI10_LABELS and rec.manifest.kind == "mhi"
    assert rec.manifest.model_kind.acquisition == "frame"
    probs = [rec.predict(f) for f in camera_frames(5, 20, 10)]
    fired = [k for k, p in enumerate(probs) if MHI10_LABELS[int(np.argmax(p))] != "none"]
    # One firing, on the frame the recogniser classified the movement's end (the 5th still
    # frame), carrying the CNN's own probabilities; certainty of "none" everywhere else.
    assert fired == [25 + rec.recogniser.settings.quiet_frames]
    assert probs[fired[0]][MHI10_LABELS.index("up")] == pytest.approx(0.9, abs=1e-3)
    none = np.eye(len(MHI10_LABELS))[MHI10_LABELS.index("none")]
    assert all(np.array_equal(p, none) for k, p in enumerate(probs) if k not in fired)


def test_a_rejected_classification_reaches_the_decision_layer_as_none(tmp_path: Path) -> None:
    rec = load_recogniser(model_folder(tmp_path, {"up": 0.5, "down": 0.4}), variant="fp32")
    probs = [rec.predict(f) for f in camera_frames(5, 20, 10)]
    assert all(MHI10_LABELS[int(np.argmax(p))] == "none" for p in probs)
    assert [d.reason for d in rec.recogniser.decisions] == ["below-threshold"]


def test_the_profile_passes_each_firing_to_one_command(tmp_path: Path) -> None:
    """dev-camera-arm's decision table: a firing frame fires at once; two firings of one label
    (the recogniser allows them tau frames apart) give two commands."""
    profile = load_profile(PROFILE)
    layer = DecisionLayer(profile.decision_config(MHI10_LABELS))
    none = np.eye(len(MHI10_LABELS))[MHI10_LABELS.index("none")]
    up = np.full(len(MHI10_LABELS), 0.02)
    up[MHI10_LABELS.index("up")] = 0.8
    stream = [none] * 5 + [up] + [none] * 40 + [up] + [none] * 3
    fires = [layer.update(k * 33_333_333, p).fire for k, p in enumerate(stream)]
    assert [(k, g) for k, g in enumerate(fires) if g] == [(5, "up"), (46, "up")]
    mapper = profile.mapper()
    assert mapper.command("start", 0) == JointTarget(tuple(
        math.radians(d) for d in (15.0, -105.0, 115.0, -65.0, -90.0, 0.0)))


def test_a_decision_table_that_would_drop_firings_is_refused(tmp_path: Path) -> None:
    rec = load_recogniser(model_folder(tmp_path, {"up": 0.9}), variant="fp32")
    profile = load_profile(PROFILE)
    good = profile.decision_config(MHI10_LABELS)
    rec.check_decision(good)
    for change, words in (({"threshold": 0.8}, "decision.threshold = 0.8"),
                          ({"stop_threshold": 0.9}, "decision.stop_threshold = 0.9"),
                          ({"vote_window": 3}, "decision.vote_window = 3"),
                          ({"ci_counter": True}, "decision.ci_counter = True"),
                          ({"min_hold_s": 0.2}, "decision.min_hold_s = 0.2"),
                          ({"refractory_s": 0.175}, "decision.refractory_s = 0.175")):
        with pytest.raises(ConfigError, match=words):
            rec.check_decision(dataclasses.replace(good, **change))


def test_the_profile_check_refuses_a_camera_the_model_was_not_trained_for(
        tmp_path: Path) -> None:
    rec = load_recogniser(model_folder(tmp_path, {"up": 0.9}), variant="fp32")
    base = {"model": {"manifest": "m/manifest.json"}, "decision": {"rest": ["none"]},
            "map": {"preset": "mhi10"}}
    ok = profile_from_dict({**base, "sensor": {"kind": "camera", "fps": 30}})
    check_model_fits_sensor(ok, rec.manifest)
    for sensor, words in (({"kind": "camera", "fps": 15}, "sensor.fps = 15.0"),
                          ({"kind": "camera", "color": "bgr"}, "sensor.color = 'bgr'"),
                          ({"kind": "camera", "width": 640, "height": 360},
                           "sensor.width x height = 640 x 360"),
                          ({"kind": "myo"}, "sensor.kind = 'myo'")):
        with pytest.raises(ConfigError, match=words):
            check_model_fits_sensor(profile_from_dict({**base, "sensor": sensor}), rec.manifest)


def test_a_pose_action_is_a_joint_target_in_degrees() -> None:
    got = parse_action("map.gestures.start",
                       {"kind": "pose", "joints_deg": [15, -105, 115.5, -65, -90, 0]})
    assert got == JointTarget(tuple(math.radians(d) for d in (15, -105, 115.5, -65, -90, 0)))
    bad = [({"kind": "pose"}, "joints_deg = None"),
           ({"kind": "pose", "joints_deg": [0, 0, 0]}, "a list of 6 angles"),
           ({"kind": "pose", "joints_deg": [0, 0, 0, 0, 0, 400]}, "wrist_3_joint = 400"),
           ({"kind": "pose", "joints_deg": [0, 0, True, 0, 0, 0]}, "elbow_joint = True"),
           ({"kind": "pose", "joints_deg": [0] * 6, "speed": 1}, "unknown field 'speed'")]
    for table, words in bad:
        with pytest.raises(ConfigError, match=words):
            parse_action("map.gestures.start", table)


def test_edge_run_refuses_such_a_profile_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app.run import EXIT_USER, main

    text = PROFILE.read_text().replace('manifest = "../models/', f'manifest = "{REPO}/models/')
    profile = tmp_path / "voting.toml"
    profile.write_text(text.replace("vote_window = 1", "vote_window = 5"))
    assert main(["--profile", str(profile), "--no-robots"]) == EXIT_USER
    assert "decision.vote_window = 5 does not fit an MHI model" in capsys.readouterr().err


def test_frames_lost_in_between_decay_the_history_for_their_time() -> None:
    tau = 35
    h = MotionHistory(tau, 10, (W, H))
    still = np.full((H, W), 40, np.uint8)
    moved = still.copy()
    moved[10:20, 10:20] = 200
    h.update(still)
    h.update(moved)
    assert h.image[15, 15] == 255
    # Three frames lost, then a still one: four periods of decay, exactly as four still frames.
    assert h.update(moved, elapsed=4)[15, 15] == mhi_levels(tau)[tau - 4]
    assert h.update(moved, elapsed=tau)[15, 15] == 0
    with pytest.raises(ValueError, match="elapsed = 0"):
        h.update(moved, elapsed=0)


def test_the_recogniser_counts_lost_frames_by_their_numbers(tmp_path: Path) -> None:
    """Still frames lost after a movement: with the camera's numbers the recogniser fires on
    the same frame with the same MHI as with every frame; without them, later and brighter."""
    folder = model_folder(tmp_path, {"up": 0.9, "down": 0.1})
    frames = moving_bar(5, 20, 20)  # motion on frames 6..25; with every frame it fires at 30
    full = MhiRecogniser.from_manifest(folder, "fp32")
    fired = [(k, r.frame) for k, f in enumerate(frames)
             if (r := full.push(f, k, index=k)) is not None]
    assert fired == [(30, 30)]
    kept = [k for k in range(len(frames)) if k not in (27, 28)]
    lossy = MhiRecogniser.from_manifest(folder, "fp32")
    fired = [(k, r.frame) for k in kept if (r := lossy.push(frames[k], k, index=k)) is not None]
    assert fired == [(30, 30)]
    full.reset(), lossy.reset()
    for k in range(31):
        full.push(frames[k], k, index=k)
    for k in (k for k in kept if k <= 30):
        lossy.push(frames[k], k, index=k)
    assert np.array_equal(lossy.history.image, full.history.image)
    blind = MhiRecogniser.from_manifest(folder, "fp32")
    fired = [(k, r.frame) for k in kept if (r := blind.push(frames[k], k)) is not None]
    assert fired == [(32, 30)]  # the 5th still frame it was given is camera frame 32


def test_the_pipeline_hands_the_frame_numbers_to_a_recogniser_that_counts_them() -> None:
    class Counting:
        def __init__(self) -> None:
            self.indices: list[int] = []

        def predict(self, frame: np.ndarray) -> np.ndarray:
            raise AssertionError("predict_indexed is there: the pipeline must call it")

        def predict_indexed(self, frame: np.ndarray, index: int) -> np.ndarray:
            self.indices.append(index)
            return np.eye(len(MHI10_LABELS))[MHI10_LABELS.index("none")]

    slot = LatestFrame()
    recogniser = Counting()
    profile = load_profile(PROFILE)
    sink = RecordingSink()
    pipeline = Pipeline(LatestFrames(slot, max_age_ms=10_000, reset_after_ns=10**9), recogniser,
                        DecisionLayer(profile.decision_config(MHI10_LABELS)), profile.mapper(),
                        sink)
    pipeline.start()
    try:
        for index in (0, 1, 4, 5):
            now = time.monotonic_ns()
            slot.put(Frame(np.zeros((4, 4, 3), np.uint8), index, now, now))
            deadline = time.monotonic() + 10.0  # a bound for a loaded machine, not a speed
            while index not in recogniser.indices:
                assert time.monotonic() < deadline, f"frame {index} never reached recognition"
                time.sleep(0.001)
    finally:
        pipeline.stop()
    assert recogniser.indices == [0, 1, 4, 5]


def test_a_gap_as_long_as_tau_starts_afresh(tmp_path: Path) -> None:
    """Mid-movement the camera loses more than tau frames: the next frame is a first frame (no
    motion, an empty history), not the end of a movement to classify."""
    rec = MhiRecogniser.from_manifest(model_folder(tmp_path, {"up": 0.9, "down": 0.1}), "fp32")
    frames = moving_bar(5, 20, 20)
    got = [rec.push(frames[k], k, index=k) for k in range(15)]  # moving since frame 6
    assert got == [None] * 15 and rec.history.image.max() == 255
    tau = rec.settings.tau
    assert rec.push(frames[15], 15 + tau, index=15 + tau) is None
    assert rec.history.image.max() == 0 and rec.segmenter.active == 0
