"""Kind "mhi" in the runtime: the model-kind registry builds the pipeline's MHI recogniser from
a manifest, the profile check refuses a camera it was not trained for, the decision layer
passes its firings on, and a profile's home pose is a ``pose`` action."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.profile import check_model_fits_sensor, load_profile, profile_from_dict
from edge.commands import JointTarget
from edge.decision import DecisionLayer
from edge.errors import ConfigError
from edge.inference import load_recogniser
from edge.mapping import parse_action
from edge.mhi import MhiFrameRecogniser
from edge.mhi_map import MHI10_LABELS
from tests.mhi_fakes import model_folder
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
