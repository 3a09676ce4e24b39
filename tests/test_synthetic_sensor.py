"""The proof that a new sensor and a new model kind need no change to the core: a synthetic
sensor kind (frames from a generator, into a latest-frame slot) and a trivial model kind
(uint8 frames through a chain of two ONNX Runtime sessions), both registered here, run
through the unchanged pipeline and decision layer to commands in a recording sink."""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.profile import check_model_fits_sensor, profile_from_dict
from edge.acquisition import LatestFrames
from edge.commands import GripperCommand
from edge.decision import DecisionLayer
from edge.errors import ConfigError, DeviceTimeoutError
from edge.frames import Frame, LatestFrame
from edge.inference import Classifier
from edge.modelkinds import ModelKind, register_model_kind, unregister_model_kind
from edge.pipeline import Pipeline, RecordingSink
from edge.sensor import Sensor, SensorState, register_sensor, sensor_factory, unregister_sensor

onnx = pytest.importorskip("onnx")
WAIT_S = 20.0  # upper bound for the threads to get there; never a speed assertion
CLASSES = ["neutral", "hand_close"]


# ---- the synthetic sensor kind -------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticConfig:
    kind: str = "synthetic"
    period_ms: float = 5.0
    max_age_ms: float = 500.0
    silence_reset_ms: int = 1000


class GeneratorSensor(Sensor):
    """Puts each image of a generator into ``slot`` every ``period_ms``, from its own thread."""

    kind = "synthetic"

    def __init__(self, config: SyntheticConfig, *, slot: LatestFrame,
                 frames: Callable[[], Iterator[np.ndarray]]) -> None:
        super().__init__()
        self.config = config
        self.slot = slot
        self.frames = frames
        self.produced = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, timeout_s: float = 20.0) -> None:
        self._set_state(SensorState.CONNECTING)
        self._thread = threading.Thread(target=self._run, name="synthetic-sensor", daemon=True)
        self._thread.start()
        if not self.wait_for_state(SensorState.STREAMING, timeout_s):
            self.stop()
            raise DeviceTimeoutError(f"synthetic sensor gave no frame within {timeout_s:g} s")

    def _run(self) -> None:
        for index, image in enumerate(self.frames()):
            if self._stop.wait(self.config.period_ms / 1000.0):
                break
            now = time.monotonic_ns()
            self.slot.put(Frame(image, index, now, now))
            self.produced += 1
            self._set_state(SensorState.STREAMING)
        self._set_state(SensorState.DISCONNECTED)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._set_state(SensorState.DISCONNECTED)

    def stats(self) -> dict[str, Any]:
        return {"state": self.state, "frames": self.produced,
                "overwritten": self.slot.overwritten}


# ---- the trivial model kind ----------------------------------------------------------------


@dataclass(frozen=True)
class ToyPreprocessing:
    size: int


def _toy_parse(table: Mapping[str, Any]) -> ToyPreprocessing:
    size = table.get("size")
    if not isinstance(size, int) or size < 1:
        raise ConfigError(f"preprocessing.size = {size!r}; allowed: an integer >= 1")
    return ToyPreprocessing(size)


def _toy_check_sensor(cfg: ToyPreprocessing, sensor: Any) -> None:
    return None  # any synthetic stream gives frames of the right size


TOY = ModelKind(
    name="toy", parse=_toy_parse, input_shape=lambda cfg, model: (cfg.size,),
    prepare=lambda frame, cfg, model: np.asarray(frame, np.uint8).reshape(-1, cfg.size),
    sensor_kinds=("synthetic",), check_sensor=_toy_check_sensor, acquisition="frame",
)


def _save(graph: Any, path: Path) -> dict[str, Any]:
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    path.write_bytes(data)
    return {"file": path.name, "sha256": hashlib.sha256(data).hexdigest(),
            "size_bytes": len(data)}


def write_toy_model(folder: Path) -> Path:
    """A two-session chain: uint8 frame -> float scores (x 0.1) -> softmax probabilities."""
    h, tp = onnx.helper, onnx.TensorProto
    folder.mkdir(parents=True)
    scale = h.make_tensor("scale", tp.FLOAT, [], [0.1])
    first = h.make_graph(
        [h.make_node("Cast", ["frame"], ["f"], to=tp.FLOAT),
         h.make_node("Mul", ["f", "scale"], ["scores"])],
        "toy_scores", [h.make_tensor_value_info("frame", tp.UINT8, ["batch", 2])],
        [h.make_tensor_value_info("scores", tp.FLOAT, ["batch", 2])], initializer=[scale])
    second = h.make_graph(
        [h.make_node("Softmax", ["scores"], ["probs"], axis=1)],
        "toy_probs", [h.make_tensor_value_info("scores", tp.FLOAT, ["batch", 2])],
        [h.make_tensor_value_info("probs", tp.FLOAT, ["batch", 2])])
    chain = [
        {**_save(first, folder / "scores.onnx"),
         "input": {"name": "frame", "shape": ["batch", 2], "dtype": "uint8"},
         "output": "scores"},
        {**_save(second, folder / "probs.onnx"),
         "input": {"name": "scores", "shape": ["batch", 2], "dtype": "float32"},
         "output": "probs"},
    ]
    manifest = {"schema_version": 2, "kind": "toy", "classes": CLASSES,
                "preprocessing": {"size": 2},
                "models": {"fp32": {"kind": "toy-net", "chain": chain, "accuracy": {}}}}
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest))
    return path


@pytest.fixture
def registered() -> Iterator[None]:
    register_sensor("synthetic", GeneratorSensor, SyntheticConfig)
    register_model_kind(TOY)
    try:
        yield
    finally:
        unregister_sensor("synthetic")
        unregister_model_kind("toy")


# 0.2 s of rest, then the hand closes and stays closed: scores (5, 0) then (0, 5).
REST, CLOSE = np.array([50, 0], np.uint8), np.array([0, 50], np.uint8)


def script() -> Iterator[np.ndarray]:
    for _ in range(40):
        yield REST
    while True:
        yield CLOSE


def test_a_synthetic_sensor_and_a_toy_model_kind_reach_commands(
        tmp_path: Path, registered: None) -> None:
    manifest_path = write_toy_model(tmp_path / "toy")
    profile = profile_from_dict({
        "model": {"manifest": str(manifest_path), "variant": "fp32"},
        "sensor": {"kind": "synthetic", "period_ms": 5.0},
        "decision": {"labels": CLASSES, "rest": ["neutral"], "vote_window": 3,
                     "min_hold_s": 0.0},
        "map": {"preset": "none",
                "gestures": {"hand_close": {"kind": "gripper", "position": 1.0}}},
    }, tmp_path / "p.toml")
    clf = Classifier.from_manifest(profile.manifest_path, variant="fp32")
    check_model_fits_sensor(profile, clf.manifest)  # synthetic frames may feed a toy model
    assert len(clf.sessions) == 2 and clf.prepare(REST).dtype == np.uint8

    slot = LatestFrame()
    sensor = sensor_factory(profile.sensor.kind)(profile.sensor, slot=slot, frames=script)
    cfg = profile.sensor
    sink = RecordingSink()
    pipeline = Pipeline(
        LatestFrames(slot, max_age_ms=cfg.max_age_ms,
                     reset_after_ns=cfg.silence_reset_ms * 1_000_000),
        clf, DecisionLayer(profile.decision_config(clf.classes)), profile.mapper(), sink,
    )
    pipeline.start()
    try:
        sensor.start(timeout_s=WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while not sink.commands and time.monotonic() < deadline and pipeline.failure is None:
            time.sleep(0.01)
    finally:
        sensor.stop()
        pipeline.stop(drain=True)
    assert pipeline.failure is None
    assert sink.commands[:1] == [GripperCommand(1.0)], sink.decisions[-5:]
    gestures = [d.gesture for d in sink.decisions]
    assert "neutral" in gestures[:gestures.index("hand_close")]
    assert sensor.state is SensorState.DISCONNECTED


def test_a_model_kind_refuses_a_sensor_kind_it_cannot_take(
        tmp_path: Path, registered: None) -> None:
    manifest_path = write_toy_model(tmp_path / "toy")
    profile = profile_from_dict({"model": {"manifest": str(manifest_path)},
                                 "decision": {"labels": CLASSES}, "map": {"preset": "none"}},
                                tmp_path / "p.toml")  # the default sensor: a Myo armband
    clf = Classifier.from_manifest(manifest_path, variant="fp32")
    with pytest.raises(ConfigError, match="sensor.kind = 'myo' cannot feed a 'toy' model"):
        check_model_fits_sensor(profile, clf.manifest)


def test_stale_frames_are_refused_with_their_age(registered: None) -> None:
    slot = LatestFrame()
    source = LatestFrames(slot, max_age_ms=50.0, reset_after_ns=1_000_000_000)
    old = time.monotonic_ns() - 2_000_000_000
    slot.put(Frame(REST, 0, old, old))
    assert source.next(timeout_s=1.0) is None
    assert source.skipped == 1 and "ms old" in (source.last_stale or "")
    fresh = time.monotonic_ns()
    slot.put(Frame(CLOSE, 3, fresh, fresh))  # frames 1 and 2 never arrived
    got = source.next(timeout_s=1.0)
    assert got is not None and got.first_index == 3 and got.gap
