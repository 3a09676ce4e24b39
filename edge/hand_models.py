"""Hand-shape and trajectory classifiers and their manifests (schema version 2).

A hand model folder (``models/hand-shape``, ``models/hand-fingers``, ``models/hand-trajectory``)
holds ``classifier.onnx`` and a ``manifest.json`` in the version-2 shape: a ``kind`` and a
``chain`` of onnxruntime sessions, each with its file and sha256, so the runtime can verify
every file it loads and a model-kind registry can build the whole chain from the manifest::

    schema_version   2
    kind             "landmarks" (static hand shape from 21 landmarks) | "trajectory"
                     (16 index-fingertip points)
    classes          [name, ...]
    preprocessing    {features: "keypoint-42" | "point-history-32", ...constants}
    pipeline         the tracker's constants (input sizes, thresholds, ROI scales)
    chain            [{role, file, sha256, size_bytes, input {name, shape, dtype}, outputs}]
                     roles in order: palm_detection, hand_landmark, classifier; ``file`` is
                     relative to the manifest's folder (the two MediaPipe networks are shared
                     in ``../hands/``)
    accuracy         held-out figures (test split), per class
    training         data file sha256, split, cross-validation, chosen hyper-parameters

``LandmarkClassifier.from_manifest(folder)`` verifies every chain file and returns the
classifier; ``tracker_from_manifest(folder)`` the ``HandTracker`` of the same chain.

This is the same version-2 schema ``edge.manifest`` reads (a top-level ``chain`` is its
variant ``fp32``; files may lie in a sibling folder under ``models/``, nowhere else):
``parse_hand_manifest`` checks the hand-specific fields, then lets ``edge.manifest`` check the
rest. The module registers model kinds ``landmarks`` and ``trajectory`` (``edge.modelkinds``
imports it when a manifest names them): their recogniser (``HandRecogniser``) takes one RGB
camera frame, tracks the hand (``HandTracker``) and classifies it; a frame with no hand gives
the extra class ``none`` (probability 1), which a profile lists as rest, never a command.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.errors import ConfigError, ModelError
from edge.hands import (
    MODELS_DIR,
    PALM_INPUT_SIZE,
    HandTracker,
    cpu_session,
    keypoint_features,
    point_history_features,
)
from edge.inference import sha256_file
from edge.manifest import parse_manifest, read_manifest_json
from edge.modelkinds import ModelKind, register_model_kind

SCHEMA_VERSION = 2
KINDS = {"landmarks": "keypoint-42", "trajectory": "point-history-32"}
FEATURE_SIZES = {"keypoint-42": 42, "point-history-32": 32}
CHAIN_ROLES = ("palm_detection", "hand_landmark", "classifier")
TRAJECTORY_POINTS = 16
# The class a hand recogniser reports for a frame with no hand in it (a profile's rest class).
NO_HAND = "none"
INDEX_TIP = 8  # MediaPipe's landmark number of the index fingertip (the trajectory's point)
INT8_GATE_NAME = "int8_gate.json"
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class ChainEntry:
    role: str
    path: Path
    sha256: str
    input_name: str
    input_shape: tuple[int | str, ...]
    outputs: tuple[str, ...]


@dataclass(frozen=True)
class HandManifest:
    path: Path
    kind: str
    classes: tuple[str, ...]
    features: str
    chain: dict[str, ChainEntry]
    raw: dict[str, Any]

    @property
    def folder(self) -> Path:
        return self.path.parent


def _fail(path: Path, where: str, message: str) -> ModelError:
    return ModelError(f"manifest {path}: field {where!r} {message}")


def parse_hand_manifest(data: Any, path: Path) -> HandManifest:
    """Validate a decoded version-2 hand manifest (``path`` for messages and files)."""
    if not isinstance(data, Mapping):
        raise ModelError(f"manifest {path}: must be a JSON object, got {type(data).__name__}")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise _fail(path, "schema_version", f"is {data.get('schema_version')!r}; hand models "
                    f"use version {SCHEMA_VERSION} (re-export with edge-export --pipeline hands)")
    kind = data.get("kind")
    if kind not in KINDS:
        raise _fail(path, "kind", f"is {kind!r}; expected one of {sorted(KINDS)}")
    classes = data.get("classes")
    if not isinstance(classes, list) or len(classes) < 2 or len(set(classes)) != len(classes) \
            or not all(isinstance(c, str) and c for c in classes):
        raise _fail(path, "classes", f"must list at least 2 distinct names, got {classes!r}")
    pre = data.get("preprocessing")
    if not isinstance(pre, Mapping) or pre.get("features") != KINDS[kind]:
        raise _fail(path, "preprocessing.features", f"must be {KINDS[kind]!r} for kind {kind!r}, "
                    f"got {pre!r}")
    chain_obj = data.get("chain")
    if not isinstance(chain_obj, list) or [c.get("role") for c in chain_obj
                                           if isinstance(c, Mapping)] != list(CHAIN_ROLES):
        raise _fail(path, "chain", f"must list the roles {list(CHAIN_ROLES)} in order, got "
                    f"{chain_obj!r}")
    chain: dict[str, ChainEntry] = {}
    for i, c in enumerate(chain_obj):
        where = f"chain[{i}]"
        file, sha = c.get("file"), c.get("sha256")
        if not isinstance(file, str) or not file:
            raise _fail(path, f"{where}.file", f"must be a path, got {file!r}")
        if not isinstance(sha, str) or not _SHA_RE.match(sha):
            raise _fail(path, f"{where}.sha256", f"must be 64 lower-case hex digits, got {sha!r}")
        inp = c.get("input")
        if not isinstance(inp, Mapping) or not isinstance(inp.get("name"), str) \
                or not isinstance(inp.get("shape"), list):
            raise _fail(path, f"{where}.input", f"must be {{name, shape, dtype}}, got {inp!r}")
        outs = c.get("outputs")
        if not isinstance(outs, list) or not outs:
            raise _fail(path, f"{where}.outputs", f"must list output names, got {outs!r}")
        chain[c["role"]] = ChainEntry(c["role"], (path.parent / file).resolve(), sha,
                                      inp["name"], tuple(inp["shape"]), tuple(outs))
    if NO_HAND in classes:
        raise _fail(path, "classes", f"names {NO_HAND!r}, the class the runtime adds for a "
                    "frame with no hand; rename that class")
    parse_manifest(data, path)  # the schema every manifest shares: tensors, sizes, file paths
    n_feat = FEATURE_SIZES[KINDS[kind]]
    cls = chain["classifier"]
    if list(cls.input_shape) != ["batch", n_feat]:
        raise _fail(path, "chain[2].input.shape", f"is {list(cls.input_shape)}, expected "
                    f"['batch', {n_feat}] for {KINDS[kind]}")
    if "probs" not in cls.outputs:
        raise _fail(path, "chain[2].outputs", f"is {list(cls.outputs)}; the classifier must "
                    "output 'probs' (skl2onnx with zipmap=False)")
    return HandManifest(path, kind, tuple(classes), KINDS[kind], chain, dict(data))


def load_hand_manifest(path: str | Path) -> HandManifest:
    """Read and validate a hand model's ``manifest.json`` (or the one in folder ``path``)."""
    p, data = read_manifest_json(path, "hand manifest", "pass a folder such as models/hand-shape"
                                 " (edge-export --pipeline hands writes them)")
    return parse_hand_manifest(data, p)


def verified(entry: ChainEntry, manifest: HandManifest) -> Path:
    """The entry's file, after checking it exists and has the manifest's sha256."""
    if not entry.path.is_file():
        raise ModelError(f"{entry.path} ({entry.role} of {manifest.path}) not found")
    got = sha256_file(entry.path)
    if got != entry.sha256:
        raise ModelError(f"{entry.path} has sha256 {got} but {manifest.path} says "
                         f"{entry.sha256}: the file was changed or belongs to another export")
    return entry.path


def int8_landmark_model(folder: Path = MODELS_DIR) -> Path:
    """The int8 landmark network, when its gate (``int8_gate.json``, written by
    ``python -m export.hands_int8``) passed and the file is the one gated; else ModelError."""
    gate_path = folder / INT8_GATE_NAME
    if not gate_path.is_file():
        raise ModelError(f"{gate_path} not found: run `python -m export.hands_int8 --photos "
                         "DIR` to quantise and gate the landmark network")
    gate = json.loads(gate_path.read_text())
    path = folder / gate["int8_file"]
    if not gate.get("fit"):
        raise ModelError(f"{path} failed its gate ({gate_path}: mean {gate.get('mean_px')} px, "
                         f"loss {gate.get('loss_points')} points); use the fp32 network")
    if not path.is_file() or sha256_file(path) != gate["sha256"]:
        raise ModelError(f"{path} is missing or not the file {gate_path} gated; rerun "
                         "`python -m export.hands_int8`")
    return path


def tracker_from_manifest(path: str | Path, landmark_variant: str = "fp32",
                          **kwargs: Any) -> HandTracker:
    """The ``HandTracker`` of a hand model's chain (files verified); ``kwargs`` go to it.

    ``landmark_variant="int8"`` swaps in the gated int8 landmark network that lies beside
    the chain's fp32 one (about 0.6 of its CPU time; 1.5 px mean landmark shift).
    """
    m = load_hand_manifest(path)
    if landmark_variant not in ("fp32", "int8"):
        raise ValueError(f"landmark_variant must be 'fp32' or 'int8', got {landmark_variant!r}")
    landmarks = verified(m.chain["hand_landmark"], m)
    if landmark_variant == "int8":
        landmarks = int8_landmark_model(landmarks.parent)
    return HandTracker(verified(m.chain["palm_detection"], m), landmarks, **kwargs)


class LandmarkClassifier:
    """The chain's last stage: features of one hand (or one trajectory) -> class probabilities.

    ``predict`` blocks for one onnxruntime run of a small SVM (tens of microseconds).
    """

    def __init__(self, manifest: HandManifest, threads: int = 1) -> None:
        self.manifest = manifest
        self.classes = manifest.classes
        entry = manifest.chain["classifier"]
        self.session = cpu_session(verified(entry, manifest), threads)
        self.input_name = entry.input_name

    @classmethod
    def from_manifest(cls, path: str | Path, threads: int = 1) -> LandmarkClassifier:
        return cls(load_hand_manifest(path), threads)

    @property
    def kind(self) -> str:
        return self.manifest.kind

    def predict_features(self, features: np.ndarray) -> np.ndarray:
        """``(n, F)`` feature rows (the manifest's layout) -> ``(n, classes)`` probabilities."""
        x = np.ascontiguousarray(np.atleast_2d(features), dtype=np.float32)
        n_feat = FEATURE_SIZES[self.manifest.features]
        if x.shape[1] != n_feat:
            raise ValueError(f"expected {n_feat} features per row ({self.manifest.features}), "
                             f"got shape {x.shape}")
        (probs,) = self.session.run(["probs"], {self.input_name: x})
        return np.asarray(probs, dtype=np.float32)

    def predict(self, landmarks: np.ndarray) -> np.ndarray:
        """Probabilities ``(classes,)`` for one hand's ``(21, 2|3)`` landmarks (pixels)."""
        if self.kind != "landmarks":
            raise ValueError(f"{self.manifest.path} is a {self.kind} model: use "
                             "predict_trajectory(points, width, height)")
        return self.predict_features(keypoint_features(landmarks))[0]

    def predict_trajectory(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Probabilities for the last 16 index-fingertip positions (pixels) of a frame size."""
        if self.kind != "trajectory":
            raise ValueError(f"{self.manifest.path} is a {self.kind} model: use predict()")
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(pts) != TRAJECTORY_POINTS:
            raise ValueError(f"expected {TRAJECTORY_POINTS} points, got {len(pts)}")
        return self.predict_features(point_history_features(pts, width, height))[0]


# ---- model kinds "landmarks" and "trajectory": camera frame -> hand -> class ---------------


class HandRecogniser:
    """The runtime recogniser of a hand model: RGB frame -> ``HandTracker`` -> classifier.

    ``classes`` are the manifest's plus ``none``; ``predict(frame)`` returns probabilities over
    them: one-hot ``none`` when no hand is in view (or, for a trajectory model, while fewer
    than 16 fingertip positions of one unbroken track are known). It blocks for one landmark
    run, plus one palm detection when no hand is tracked (about 4-8 ms and 14-19 ms on one
    x86 core here; docs/hands.md). Tracking state makes it one-stream only: the pipeline's
    single recognition thread calls it.
    """

    window = 1
    channels = 3

    def __init__(self, manifest: HandManifest, shared: Any, variant: str = "fp32",
                 threads: int = 1) -> None:
        self.manifest = shared  # the edge.manifest.Manifest (kind, preprocessing) of the model
        self.hand_manifest = manifest
        self.variant = variant
        self.tracker = tracker_from_manifest(manifest.path, landmark_variant=variant,
                                             threads=threads)
        self.classifier = LandmarkClassifier(manifest, threads)
        self.classes: tuple[str, ...] = (*manifest.classes, NO_HAND)
        self._none = np.zeros(len(self.classes), np.float32)
        self._none[-1] = 1.0
        self._tips: list[np.ndarray] = []
        #: The newest frame and the hand found in it (None: no hand), for the live view
        #: (``app.view``), which reads the pair from its own thread; replaced, never mutated.
        self.last_hand: tuple[np.ndarray, Any] | None = None

    @property
    def kind(self) -> str:
        return self.hand_manifest.kind

    def predict(self, frame: np.ndarray) -> np.ndarray:
        hand = self.tracker.process_one(np.asarray(frame))
        self.last_hand = (frame, hand)
        if hand is None:
            self._tips.clear()  # a trajectory never spans a frame without the hand
            return self._none.copy()
        if self.kind == "landmarks":
            probs = self.classifier.predict(hand.landmarks)
        else:
            self._tips = [*self._tips[-(TRAJECTORY_POINTS - 1):], hand.landmarks[INDEX_TIP, :2]]
            if len(self._tips) < TRAJECTORY_POINTS:
                return self._none.copy()
            h, w = frame.shape[:2]
            probs = self.classifier.predict_trajectory(np.stack(self._tips), w, h)
        return np.append(probs, np.float32(0.0)).astype(np.float32)


@dataclass(frozen=True)
class HandPreprocessing:
    """A hand manifest's ``preprocessing`` table: the feature layout, the rest a record."""

    features: str
    table: dict[str, Any]


def _parse_preprocessing(table: Mapping[str, Any]) -> HandPreprocessing:
    features = table.get("features")
    if features not in FEATURE_SIZES:
        raise ConfigError(f"preprocessing.features = {features!r}; allowed: "
                          f"{sorted(FEATURE_SIZES)}")
    return HandPreprocessing(str(features), dict(table))


def _check_camera(cfg: HandPreprocessing, sensor: Any) -> None:
    # The MediaPipe networks take RGB; BGR frames run and find fewer, wrong hands.
    color = str(getattr(sensor, "color", "rgb"))
    if color != "rgb":
        raise ConfigError(f"sensor.color = {color!r} does not fit a hand model (the MediaPipe "
                          "networks take RGB frames); set sensor.color = \"rgb\"")


def _not_prepared(frame: np.ndarray, cfg: HandPreprocessing, model: str) -> np.ndarray:
    raise ModelError("hand models run through HandRecogniser (edge.inference.load_recogniser),"
                     " not as a plain chain of sessions")


def _recogniser(manifest: Any, variant: str, threads: int) -> HandRecogniser:
    if variant not in ("fp32", "int8"):
        raise ModelError(f"{manifest.path}: a hand model has variants fp32 and int8 (the gated "
                         f"int8 landmark network), not {variant!r}")
    return HandRecogniser(load_hand_manifest(manifest.path), manifest, variant, threads)


for _name in KINDS:
    register_model_kind(ModelKind(
        name=_name, parse=_parse_preprocessing,
        # The chain's first session is the palm detector: 192x192 RGB.
        input_shape=lambda cfg, model: (PALM_INPUT_SIZE, PALM_INPUT_SIZE, 3),
        prepare=_not_prepared, sensor_kinds=("camera",), check_sensor=_check_camera,
        acquisition="frame", recogniser=_recogniser))
