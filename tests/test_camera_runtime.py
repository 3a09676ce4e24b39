"""The camera path in the runtime, in one process: one manifest schema for hand and EMG models,
the ``landmarks`` and ``trajectory`` model kinds (frame -> HandTracker -> classifier, no hand =
``none``), the camera's ``[sensor]`` section, edge-run's model check for a frame model, and real
replayed photos through the unchanged pipeline and decision layer to base commands."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomllib

from app.profile import check_model_fits_sensor, load_profile, profile_from_dict
from app.run import _frame_sensor, load_model, main
from drivers.camera import CameraSensor, CameraSensorConfig
from edge.commands import BaseVelocity, Stop
from edge.decision import Decision, DecisionLayer
from edge.errors import ConfigError, ModelError
from edge.hand_models import NO_HAND, HandRecogniser
from edge.inference import Classifier, load_recogniser
from edge.manifest import load_manifest, model_file_ok
from edge.modelkinds import model_kind, model_kinds
from edge.pipeline import Pipeline, RecordingSink

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
DEV_CAMERA = REPO / "profiles" / "dev-camera.toml"
DEMO = REPO / "profiles" / "camera-demo-script.toml"
DATA = Path(os.environ.get("GESTURE_EDGE_DATA", REPO.parent / "shared" / "data"))
PHOTOS = DATA / "hand-photos"
WAIT_S = 60.0  # an upper bound for the threads to get there on a loaded machine, not a speed


@pytest.fixture(scope="module")
def photos() -> Path:
    if not (PHOTOS / "labels.csv").is_file():
        pytest.fail(f"hand photos not found at {PHOTOS}; set GESTURE_EDGE_DATA to the shared data")
    return PHOTOS


def demo_photo(label: str) -> str:
    table = tomllib.loads(DEMO.read_text())
    return next(seg["file"] for seg in table["segment"] if seg["label"] == label)


def rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def background(photos: Path, file: str) -> np.ndarray:
    """The photo's real background right of its hand box, stretched to 640x480 (no hand)."""
    with (photos / "labels.csv").open() as f:
        box = next(r for r in csv.DictReader(f) if r["filename"] == Path(file).name)
    return cv2.resize(rgb(photos / file)[:, int(box["xmax"]) + 20:], (640, 480))


# ---- one manifest schema -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["hand-shape", "hand-fingers", "hand-trajectory"])
def test_hand_manifests_load_through_the_shared_reader(name: str) -> None:
    m = load_manifest(MODELS / name)
    entry = m.entry("fp32")
    assert m.kind in ("landmarks", "trajectory") and m.model_kind.acquisition == "frame"
    assert [s.role for s in entry.stages] == ["palm_detection", "hand_landmark", "classifier"]
    assert entry.stages[0].file == "../hands/palm_detection_full.onnx"
    assert entry.output == "probs" and entry.input.shape == ("batch", 192, 192, 3)


def test_emg_manifest_still_loads() -> None:
    m = load_manifest(MODELS / "emg-raw")
    assert m.kind == "emg" and set(m.models) >= {"fp32", "int8"}
    assert all(len(e.stages) == 1 and e.stages[0].role == "" for e in m.models.values())


@pytest.mark.parametrize(("file", "ok"), [
    ("classifier.onnx", True), ("../hands/x.onnx", True), ("../../x.onnx", False),
    ("../hands/sub/x.onnx", False), ("/abs/x.onnx", False), ("sub/x.onnx", False),
    ("../x.onnx", False), ("..", False), ("../hands/..", False), ("./x.onnx", True),
])
def test_model_files_stay_under_models(file: str, ok: bool) -> None:
    assert model_file_ok(file) is ok


def test_hand_kinds_are_known_before_their_module_loads() -> None:
    assert {"emg", "landmarks", "trajectory"} <= set(model_kinds())
    assert model_kind("landmarks").sensor_kinds == ("camera",)


# ---- the hand recogniser -------------------------------------------------------------------


@pytest.fixture(scope="module")
def fingers() -> HandRecogniser:
    r = load_recogniser(MODELS / "hand-fingers", "fp32")
    assert isinstance(r, HandRecogniser)
    return r


def test_recogniser_counts_held_out_photos_and_reports_no_hand(
        fingers: HandRecogniser, photos: Path) -> None:
    assert fingers.classes == ("0", "1", "2", "3", "4", "5", NO_HAND)
    for label in ("0", "1", "3", "5"):
        fingers.tracker.reset()
        p = fingers.predict(rgb(photos / demo_photo(label)))
        assert p.shape == (7,) and p[-1] == 0.0
        assert fingers.classes[int(np.argmax(p))] == label
    p = fingers.predict(background(photos, demo_photo("5")))
    assert p.tolist() == [0, 0, 0, 0, 0, 0, 1]  # no hand: rest, with certainty


def test_emg_manifests_still_give_a_classifier() -> None:
    assert isinstance(load_recogniser(MODELS / "emg-raw", "fp32"), Classifier)


def test_trajectory_recogniser_waits_for_sixteen_points_of_one_track(photos: Path) -> None:
    r = load_recogniser(MODELS / "hand-trajectory", "fp32")
    hand = rgb(photos / demo_photo("1"))
    for _ in range(15):
        assert r.classes[int(np.argmax(r.predict(hand)))] == NO_HAND
    p = r.predict(hand)  # the 16th point of one unbroken track: a real trajectory class
    assert r.classes[int(np.argmax(p))] != NO_HAND and abs(float(p.sum()) - 1.0) < 1e-4
    assert r.predict(background(photos, demo_photo("1")))[-1] == 1.0
    assert r.predict(hand)[-1] == 1.0  # the track broke: sixteen points again


def test_a_hand_model_with_a_none_class_is_refused(tmp_path: Path) -> None:
    from edge.hand_models import parse_hand_manifest

    data = json.loads((MODELS / "hand-fingers" / "manifest.json").read_text())
    data["classes"] = [*data["classes"][:-1], NO_HAND]
    with pytest.raises(ModelError, match="'classes' names 'none'"):
        parse_hand_manifest(data, MODELS / "hand-fingers" / "manifest.json")


# ---- profiles, the sensor section and edge-run's checks --------------------------------------


@pytest.mark.parametrize("name", ["dev-camera", "rpi4-camera", "jetson-nano-camera"])
def test_camera_profiles_load_and_fit_their_model(name: str) -> None:
    profile = load_profile(REPO / "profiles" / f"{name}.toml")
    assert isinstance(profile.sensor, CameraSensorConfig) and profile.sensor.kind == "camera"
    model = load_model(profile)  # runs the chain once on a black frame of the camera's size
    assert model.labels[-1] == NO_HAND and model.window == 1
    decision = profile.decision_config(model.labels)
    assert decision.rest == (NO_HAND,)
    mapper = profile.mapper()
    assert mapper.actions[NO_HAND] is None  # no hand in view is never a command
    assert set(mapper.stop_gestures) == {"0", "5"}
    assert isinstance(mapper.actions["1"], BaseVelocity) and mapper.actions["1"].v > 0


def test_camera_section_errors_name_the_sensor_field(tmp_path: Path) -> None:
    base = {"model": {"manifest": str(MODELS / "hand-fingers")}}
    for table, match in [
        ({"kind": "camera", "backend": "v4l2"}, r": sensor.backend = 'v4l2'"),
        ({"kind": "camera", "fps": 0}, r"sensor.fps = 0.0 is not allowed"),
        ({"kind": "camera", "silence_reset_ms": 0}, r"sensor.silence_reset_ms = 0"),
        ({"kind": "camera", "stride": 5}, r"unknown field 'sensor.stride'"),
        ({"kind": "camera", "faults": {"drop": 2.0}}, r"sensor.faults.drop = 2.0"),
    ]:
        with pytest.raises(ConfigError, match=match):
            profile_from_dict({**base, "sensor": table}, tmp_path / "p.toml")


def test_a_hand_model_refuses_other_sensors_and_bgr_frames(tmp_path: Path) -> None:
    manifest = load_manifest(MODELS / "hand-fingers")
    myo = profile_from_dict({"model": {"manifest": str(manifest.path)}}, tmp_path / "p.toml")
    with pytest.raises(ConfigError, match="sensor.kind = 'myo' cannot feed a 'landmarks'"):
        check_model_fits_sensor(myo, manifest)
    bgr = profile_from_dict({"model": {"manifest": str(manifest.path)},
                             "sensor": {"kind": "camera", "color": "bgr"}}, tmp_path / "p.toml")
    with pytest.raises(ConfigError, match="sensor.color = 'bgr' does not fit a hand model"):
        check_model_fits_sensor(bgr, manifest)


def test_edge_run_refuses_armband_options_for_a_camera(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--profile", str(DEV_CAMERA), "--source", "sim", "--no-robots"]) == 2
    assert "--source, --sim-hci and --sim-myo-arg are for sensor kind 'myo'" in \
        capsys.readouterr().err


# ---- real photos through the unchanged pipeline --------------------------------------------


def test_replayed_photos_reach_base_commands_and_no_hand_none(
        tmp_path: Path, photos: Path, fingers: HandRecogniser) -> None:
    images = tmp_path / "hand-photos" / "images"
    images.mkdir(parents=True)
    cv2.imwrite(str(images / "no_hand.png"), cv2.cvtColor(
        background(photos, demo_photo("5")), cv2.COLOR_RGB2BGR))
    shutil.copy(photos / demo_photo("1"), images / "one.jpg")  # a copy in tmp, never the repo
    script = tmp_path / "script.toml"
    script.write_text('fps = 15\n[[segment]]\nfile = "images/no_hand.png"\nseconds = 1.5\n'
                      'label = "none"\n[[segment]]\nfile = "images/one.jpg"\nseconds = 1.5\n'
                      'label = "1"\n')
    profile = load_profile(DEV_CAMERA)
    profile = dataclasses.replace(profile, sensor=profile.sensor.with_replay(script))
    sensor, acquisition = _frame_sensor(profile, tmp_path)
    assert isinstance(sensor, CameraSensor)
    fingers.tracker.reset()
    sink = RecordingSink()
    decisions: list[Decision] = []
    pipeline = Pipeline(acquisition, fingers,
                        DecisionLayer(profile.decision_config(fingers.classes)),
                        profile.mapper(), sink, queue_depth=2, join_timeout_s=2.0,
                        on_decision=decisions.append)
    pipeline.start()
    try:
        sensor.start(timeout_s=WAIT_S)
        assert sensor.wait_ended(WAIT_S), "the replay never ended"
    finally:
        sensor.stop()
        alive = pipeline.stop(drain=True)
    assert alive == [] and pipeline.failure is None
    gestures = [d.gesture for d in decisions]
    assert NO_HAND in gestures and "1" in gestures
    first_one = gestures.index("1")
    # Before the hand came into view nothing was commanded; afterwards, forward only.
    assert all(d.command is None for d in decisions[:first_one])
    assert sink.commands and all(isinstance(c, BaseVelocity) and c.v > 0 and c.w == 0
                                 for c in sink.commands)
    assert not any(isinstance(c, Stop) for c in sink.commands)
