"""Hand-shape recognisers from the image (2D-CNN, contour matcher), their fusion with the
landmark classifier, and the registry that builds any of them from a manifest's ``kind``.

Every recogniser takes a ``HandView`` (one frame and one ``HandResult`` of the landmark
pipeline) and returns class probabilities, or None when it cannot see a hand in it (the
contour matcher when no hand-sized skin region is found)::

    kind        folder (shipped)         what runs per hand
    landmarks   models/hand-fingers      the SVM on the 21 landmarks (edge.hand_models)
    image       models/hand-crops        crop_hand(frame, hand.roi) -> int8 or fp32 CNN
    contour     models/hand-contour      crop_hand -> edge.contour.ContourMatcher
    fusion      models/hand-fusion       its members' probabilities, averaged with weights

Manifests are version 2 (``schema_version`` 2, ``kind``, ``classes``); the image kinds also
name ``tracker``: the hand model folder whose verified palm / landmark chain
(``edge.hand_models.tracker_from_manifest``) gives the ROI they were evaluated with::

    image    preprocessing {crop: "edge.crops.crop_hand", size, box_scale, input}
             models {fp32: {file, sha256, size_bytes, input {name, shape}, outputs},
                     int8: {... , fit, gate}}
    contour  preprocessing {crop, size, segmentation, bins}, templates (classes x bins),
             temperature
    fusion   members [{kind, model (folder, relative), weight}], weights summing to 1

``load_recogniser(folder)`` is the registry entry point a runtime wires (a profile names a
folder; its ``kind`` picks the builder, ``RECOGNISER_KINDS``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import onnxruntime as ort

from edge.contour import ContourMatcher
from edge.crops import CROP_SIZE, crop_hand, crop_tensor
from edge.errors import ConfigError, ModelError
from edge.hand_models import NO_HAND, LandmarkClassifier, tracker_from_manifest
from edge.hand_models import _check_camera as check_camera
from edge.hands import PALM_INPUT_SIZE, HandResult, HandTracker
from edge.inference import session_options, sha256_file
from edge.manifest import read_manifest_json
from edge.modelkinds import ModelKind, register_model_kind

SCHEMA_VERSION = 2
VARIANTS = ("fp32", "int8")
#: Fusion weights must sum to 1 within this (they are rounded when written).
WEIGHT_SUM_TOLERANCE = 1e-3


@dataclass
class HandView:
    """One hand in one frame; the crop is cut once and shared by every recogniser."""

    frame_rgb: np.ndarray
    hand: HandResult
    size: int = CROP_SIZE

    @cached_property
    def crop(self) -> np.ndarray:
        return crop_hand(self.frame_rgb, self.hand.roi, self.size)


class HandShapeRecogniser(Protocol):
    classes: tuple[str, ...]
    kind: str

    def predict_view(self, view: HandView) -> np.ndarray | None: ...


def read_manifest(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The decoded ``manifest.json`` (of a folder or the file) after its version and kind are
    checked against ``RECOGNISER_KINDS``."""
    p, data = read_manifest_json(path, "manifest", "pass a model folder such as models/hand-crops"
                                 " (edge-export --pipeline crops writes them)")
    if not isinstance(data, Mapping) or data.get("schema_version") != SCHEMA_VERSION:
        raise ModelError(f"manifest {p}: field 'schema_version' is "
                         f"{data.get('schema_version') if isinstance(data, Mapping) else data!r}"
                         f"; recognisers use version {SCHEMA_VERSION}")
    if data.get("kind") not in RECOGNISER_KINDS:
        raise ModelError(f"manifest {p}: field 'kind' is {data.get('kind')!r}; expected one of "
                         f"{sorted(RECOGNISER_KINDS)}")
    classes = data.get("classes")
    if not isinstance(classes, list) or len(classes) < 2 or len(set(classes)) != len(classes):
        raise ModelError(f"manifest {p}: field 'classes' must list at least 2 distinct names, "
                         f"got {classes!r}")
    return p, dict(data)


def _verified_file(folder: Path, entry: Mapping[str, Any], where: str, manifest: Path) -> Path:
    f = folder / str(entry.get("file", ""))
    if not f.is_file():
        raise ModelError(f"{f} ({where} of {manifest}) not found")
    got = sha256_file(f)
    if got != entry.get("sha256"):
        raise ModelError(f"{f} has sha256 {got} but {manifest} says {entry.get('sha256')}: the "
                         "file was changed or belongs to another export")
    return f


class LandmarkRecogniser:
    """The landmark SVM (``kind`` landmarks) behind the recogniser interface."""

    kind = "landmarks"

    def __init__(self, folder: Path, threads: int = 1) -> None:
        self.classifier = LandmarkClassifier.from_manifest(folder, threads)
        self.classes = self.classifier.classes
        self.folder = folder

    def predict_view(self, view: HandView) -> np.ndarray:
        """Blocks for one SVM run (tens of microseconds)."""
        return self.classifier.predict(view.hand.landmarks)


class CnnRecogniser:
    """The 2D-CNN on ``crop_hand(frame, roi)`` (``kind`` image): ``predict_view`` blocks for one
    onnxruntime run per hand, about 0.2 ms int8 on one x86 core (p99 0.5 ms CPU time,
    ``models/hand-crops/latency.md``)."""

    kind = "image"

    def __init__(self, folder: Path, variant: str = "int8", threads: int = 1,
                 force: bool = False) -> None:
        path, m = read_manifest(folder)
        if m["kind"] != "image":
            raise ModelError(f"{path} is a {m['kind']} model, not an image (CNN) model")
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        entry = m.get("models", {}).get(variant)
        if not isinstance(entry, Mapping):
            raise ModelError(f"manifest {path}: field 'models.{variant}' is missing")
        if variant == "int8" and not entry.get("fit") and not force:
            raise ModelError(f"{path}: the int8 CNN failed its gate ({entry.get('gate')}); use "
                             "variant='fp32', or force=True to run it anyway")
        size = int(m.get("preprocessing", {}).get("size", 0))
        if entry.get("input", {}).get("shape") != ["batch", 3, size, size]:
            raise ModelError(f"manifest {path}: models.{variant}.input.shape is "
                             f"{entry.get('input', {}).get('shape')}, expected ['batch', 3, "
                             f"{size}, {size}] (preprocessing.size)")
        file = _verified_file(path.parent, entry, f"models.{variant}", path)
        self.session = ort.InferenceSession(str(file), session_options(threads),
                                            providers=["CPUExecutionProvider"])
        self.input_name = entry["input"]["name"]
        self.classes = tuple(m["classes"])
        self.size = size
        self.variant = variant
        self.manifest = m
        self.folder = path.parent

    def predict_crops(self, crops: np.ndarray) -> np.ndarray:
        """``(n, S, S, 3)`` uint8 RGB crops -> ``(n, classes)`` probabilities."""
        (probs,) = self.session.run(["probs"], {self.input_name: crop_tensor(crops)})
        return np.asarray(probs, dtype=np.float32)

    def predict_view(self, view: HandView) -> np.ndarray:
        if view.size != self.size:
            raise ValueError(f"view crops are {view.size} px; {self.folder} takes {self.size}")
        return self.predict_crops(view.crop)[0]


class ContourRecogniser:
    """The contour matcher (``kind`` contour); about a millisecond per hand on one core."""

    kind = "contour"

    def __init__(self, folder: Path) -> None:
        path, m = read_manifest(folder)
        if m["kind"] != "contour":
            raise ModelError(f"{path} is a {m['kind']} model, not a contour model")
        pre = m.get("preprocessing", {})
        try:
            self.matcher = ContourMatcher(m["classes"], np.asarray(m["templates"]),
                                          float(m["temperature"]), int(pre["bins"]),
                                          m.get("template_classes"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"manifest {path}: templates / temperature / preprocessing.bins "
                             f"are not a valid contour matcher ({exc})") from exc
        self.classes = tuple(m["classes"])
        self.size = int(pre.get("size", CROP_SIZE))
        self.manifest = m
        self.folder = path.parent

    def predict_view(self, view: HandView) -> np.ndarray | None:
        return self.matcher.predict(view.crop)


#: How a fusion combines its members' probabilities (the manifest's ``rule.name``), each over
#: the members that gave an output, their weights renormalised:
#:   mean   sum_m w_m p_m / sum_m w_m (a linear opinion pool);
#:   log    softmax(sum_m w_m log p_m / sum_m w_m) (a log-linear pool: a member sure that a
#:          class is wrong vetoes it);
#:   gated  the first member's probabilities when its top one is >= ``gate``, else ``mean``
#:          (the strong member decides alone unless it is unsure).
FUSION_RULES = ("mean", "log", "gated")
#: A probability is floored here before its log (rule log): a member's exact 0 (an SVM's
#: Platt output can underflow) would otherwise veto a class outright, whatever the others say.
LOG_FLOOR = 1e-6


def fuse(probs: np.ndarray, weights: np.ndarray, rule: str = "mean", gate: float = 1.0
         ) -> np.ndarray:
    """The fused probabilities ``(n, C)`` of members' ``(M, n, C)`` probabilities (a row of
    NaN: that member gave no output for that hand); a row of NaN where no member with a weight
    gave one. The one combination code of training (``export.crops_train``) and run time."""
    if rule not in FUSION_RULES:
        raise ValueError(f"fusion rule {rule!r}; expected one of {list(FUSION_RULES)}")
    probs = np.asarray(probs, dtype=np.float64)
    have = ~np.isnan(probs[..., 0])
    w = np.asarray(weights, dtype=np.float64)[:, None] * have  # (M, n)
    total = w.sum(0)
    p = np.nan_to_num(probs)
    denom = np.where(total > 0, total, 1.0)[:, None]
    if rule == "log":
        z = np.einsum("mn,mnc->nc", w, np.log(np.clip(p, LOG_FLOOR, 1.0))) / denom
        z = np.exp(z - z.max(1, keepdims=True))
        out = z / z.sum(1, keepdims=True)
    else:
        out = np.einsum("mn,mnc->nc", w, p) / denom
    if rule == "gated":
        sure = have[0] & (p[0].max(1) >= gate)
        out[sure] = p[0][sure]
        total = np.where(sure, 1.0, total)
    out[total == 0] = np.nan
    return out


class FusedRecogniser:
    """Its members' probabilities combined by ``rule`` (``FUSION_RULES``, ``kind`` fusion).

    A member that sees no hand (returns None) is left out and the others' weights are
    renormalised; None only when no member with a weight gives an output. Blocks for the sum
    of its members (a member of weight 0 is not run, except the first under rule gated).
    """

    kind = "fusion"

    def __init__(self, members: list[tuple[HandShapeRecogniser, float]],
                 classes: tuple[str, ...], rule: str = "mean", gate: float = 1.0) -> None:
        if not members:
            raise ValueError("a fusion needs at least one member")
        for r, w in members:
            if tuple(r.classes) != classes:
                raise ModelError(f"fusion member {r.kind} classifies {list(r.classes)}, the "
                                 f"fusion {list(classes)}")
            if w < 0:
                raise ValueError(f"fusion weight of {r.kind} is {w}; weights must be >= 0")
        if rule not in FUSION_RULES:
            raise ValueError(f"fusion rule {rule!r}; expected one of {list(FUSION_RULES)}")
        if not 0.0 < gate <= 1.0:
            raise ValueError(f"fusion gate {gate}; expected a probability in (0, 1]")
        self.members = members
        self.classes = classes
        self.rule = rule
        self.gate = gate
        self._weights = np.array([w for _, w in members], dtype=np.float64)

    @classmethod
    def from_manifest(cls, folder: Path, variant: str = "int8", threads: int = 1
                      ) -> FusedRecogniser:
        path, m = read_manifest(folder)
        entries = m.get("members")
        if not isinstance(entries, list) or not entries:
            raise ModelError(f"manifest {path}: field 'members' must list the fused models")
        total = sum(float(e.get("weight", -1)) for e in entries)
        if abs(total - 1.0) > WEIGHT_SUM_TOLERANCE:
            raise ModelError(f"manifest {path}: member weights sum to {total}, expected 1")
        # Version-2 manifests written before the rules were compared name the mean in prose.
        rule = m.get("rule", {})
        rule = rule if isinstance(rule, Mapping) else {"name": "mean"}
        name, gate = rule.get("name", "mean"), rule.get("gate", 1.0)
        if name not in FUSION_RULES or not isinstance(gate, (int, float)) \
                or not 0.0 < float(gate) <= 1.0:
            raise ModelError(f"manifest {path}: field 'rule' is {rule!r}; expected name one of "
                             f"{list(FUSION_RULES)} and, for gated, a gate in (0, 1]")
        members = []
        for e in entries:
            sub = (path.parent / str(e.get("model"))).resolve()
            r = load_recogniser(sub, variant=variant, threads=threads)
            if r.kind != e.get("kind"):
                raise ModelError(f"manifest {path}: member {e.get('model')} is kind {r.kind}, "
                                 f"the fusion says {e.get('kind')!r}")
            members.append((r, float(e["weight"])))
        return cls(members, tuple(m["classes"]), str(name), float(gate))

    @property
    def weights(self) -> list[tuple[str, float]]:
        """(kind, weight) of each member, in the manifest's order."""
        return [(r.kind, w) for r, w in self.members]

    def predict_members(self, view: HandView) -> tuple[np.ndarray | None,
                                                       list[np.ndarray | None]]:
        """The fused probabilities and each member's own (None: the member gave none, or its
        weight is 0 and it was not run), in the manifest's order."""
        outputs: list[np.ndarray | None] = []
        stack = np.full((len(self.members), 1, len(self.classes)), np.nan)
        for k, (r, w) in enumerate(self.members):
            run = w > 0 or (k == 0 and self.rule == "gated")
            p = r.predict_view(view) if run else None
            outputs.append(p)
            if p is not None:
                stack[k, 0] = p
        fused = fuse(stack, self._weights, self.rule, self.gate)[0]
        return (None if np.isnan(fused[0]) else fused), outputs

    def predict_view(self, view: HandView) -> np.ndarray | None:
        return self.predict_members(view)[0]


def _landmarks(folder: Path, variant: str, threads: int) -> HandShapeRecogniser:
    return LandmarkRecogniser(folder, threads)


def _image(folder: Path, variant: str, threads: int) -> HandShapeRecogniser:
    return CnnRecogniser(folder, variant, threads)


def _contour(folder: Path, variant: str, threads: int) -> HandShapeRecogniser:
    return ContourRecogniser(folder)


def _fusion(folder: Path, variant: str, threads: int) -> HandShapeRecogniser:
    return FusedRecogniser.from_manifest(folder, variant, threads)


#: kind -> builder(folder, variant, threads): the model-kind registry of hand-shape recognisers.
RECOGNISER_KINDS: dict[str, Callable[[Path, str, int], HandShapeRecogniser]] = {
    "landmarks": _landmarks, "image": _image, "contour": _contour, "fusion": _fusion,
}


def load_recogniser(folder: str | Path, variant: str = "int8", threads: int = 1
                    ) -> HandShapeRecogniser:
    """The recogniser of a model folder, chosen by its manifest's ``kind``; files verified.
    ``variant`` picks the CNN's int8 or fp32 graph (ignored by the other kinds). Blocks while
    onnxruntime loads the graphs (tens of ms)."""
    p = Path(folder)
    _, m = read_manifest(p)
    return RECOGNISER_KINDS[m["kind"]](p if p.is_dir() else p.parent, variant, threads)


def tracker_for(folder: str | Path, landmark_variant: str = "fp32", **kwargs: Any
                ) -> HandTracker:
    """The hand tracker a recogniser folder names (``tracker``; a landmarks model is its own)."""
    path, m = read_manifest(folder)
    if m["kind"] == "landmarks":
        return tracker_from_manifest(path.parent, landmark_variant, **kwargs)
    if not isinstance(m.get("tracker"), str):
        raise ModelError(f"manifest {path}: field 'tracker' must name the hand model folder "
                         "whose palm / landmark networks give the ROI (e.g. '../hand-fingers')")
    return tracker_from_manifest((path.parent / m["tracker"]).resolve(), landmark_variant,
                                 **kwargs)


# ---- model kinds "image" and "fusion" for the runtime: camera frame -> hand -> recogniser ---
#
# ``edge-run`` loads every model through ``edge.inference.load_recogniser``, which reads the
# manifest with ``edge.manifest`` (``preprocessing`` and ``models`` checked) and then asks the
# kind for its recogniser. An image manifest's ``models`` are its CNN graphs (entry kind
# ``cnn``); a fusion manifest's are, per CNN variant, the chain of every graph the fusion runs
# (palm detection, landmarks, the landmark SVM, the CNN; entry kind ``fusion``), so that the
# runtime verifies each file against the sha256 the fusion was chosen and scored with.

#: The chain roles of a fusion manifest's model entries, in the order they run.
FUSION_CHAIN_ROLES = ("palm_detection", "hand_landmark", "classifier", "cnn")


@dataclass(frozen=True)
class ImagePreprocessing:
    """An image or fusion manifest's ``preprocessing``: the crop side; the rest a record."""

    size: int
    table: dict[str, Any]


def _parse_image_preprocessing(table: Mapping[str, Any]) -> ImagePreprocessing:
    crop, size = table.get("crop"), table.get("size")
    if crop != "edge.crops.crop_hand":
        raise ConfigError(f"preprocessing.crop = {crop!r}; the image recognisers are trained "
                          "and run on 'edge.crops.crop_hand' crops only")
    if not isinstance(size, int) or isinstance(size, bool) or size <= 0:
        raise ConfigError(f"preprocessing.size = {size!r}; expected the crop side in pixels, "
                          f"e.g. {CROP_SIZE}")
    return ImagePreprocessing(size, dict(table))


def _image_input_shape(cfg: ImagePreprocessing, model: str) -> tuple[int, ...]:
    if model == "cnn":
        return (3, cfg.size, cfg.size)
    if model == "fusion":  # the chain starts with the palm detector
        return (PALM_INPUT_SIZE, PALM_INPUT_SIZE, 3)
    raise ConfigError(f"model entry kind {model!r}; image manifests hold 'cnn' graphs and "
                      "fusion manifests 'fusion' chains")


def _not_prepared(frame: np.ndarray, cfg: ImagePreprocessing, model: str) -> np.ndarray:
    raise ModelError("image and fusion models run through FrameRecogniser "
                     "(edge.inference.load_recogniser), not as a plain chain of sessions")


class FrameRecogniser:
    """The runtime recogniser of an image or fusion model: RGB frame -> the ``tracker``'s
    hand (``HandTracker``, tracking mode) -> ``HandView`` -> the model's recogniser.

    ``classes`` are the manifest's plus ``none``; ``predict(frame)`` returns probabilities over
    them, one-hot ``none`` when no hand is in view or no member sees one. The profile's
    ``variant`` picks the CNN graph (int8 or fp32); the landmark network is the fp32 one the
    held-out figures were measured with. Blocks for one landmark run (plus a palm detection
    when no hand is tracked) and the members: about 11 ms CPU per tracked frame on one x86
    core here (p99 12.5 ms; up to 38 ms with a palm detection;
    ``models/hand-crops/latency.md``). One stream only (tracking state): the pipeline's single
    recognition thread calls it. ``run_summary()`` says, per member, on how many hands it gave
    an output and how often its own answer was the fused one.
    """

    window = 1
    channels = 3

    def __init__(self, manifest: Any, variant: str = "int8", threads: int = 1) -> None:
        from edge.manifest import verify_file

        entry = manifest.entry(variant)
        if variant == "int8" and not entry.fit:
            raise ModelError(f"{manifest.path}: the int8 model is marked unfit "
                             f"({entry.extra.get('gate')}); use variant = \"fp32\"")
        if manifest.kind == "fusion":
            roles = tuple(st.role for st in entry.stages)
            if roles != FUSION_CHAIN_ROLES:
                raise ModelError(f"manifest {manifest.path}: models.{variant}.chain roles are "
                                 f"{list(roles)}, expected {list(FUSION_CHAIN_ROLES)}")
        for stage in entry.stages:  # the fusion's chain: every graph as it was scored
            verify_file(stage, manifest)
        self.manifest = manifest  # the edge.manifest.Manifest (kind, preprocessing)
        self.variant = variant
        self.recogniser = load_recogniser(manifest.folder, variant, threads)
        self.tracker = tracker_for(manifest.folder, "fp32", threads=threads)
        self.classes: tuple[str, ...] = (*self.recogniser.classes, NO_HAND)
        self._none = np.zeros(len(self.classes), np.float32)
        self._none[-1] = 1.0
        members = (self.recogniser.members if isinstance(self.recogniser, FusedRecogniser)
                   else [(self.recogniser, 1.0)])
        self._names = [f"{r.kind} {getattr(r, 'folder', Path('?')).name}" for r, _ in members]
        self._weights = [w for _, w in members]
        self._frames = self._hands = 0
        self._outputs = [0] * len(members)
        self._agree = [0] * len(members)
        self._lock = threading.Lock()
        #: The hand of the latest frame (None: none in view); ``.tracked`` tells whether the
        #: palm detector ran for it. Written by the recognition thread only.
        self.last_hand: HandResult | None = None

    @property
    def kind(self) -> str:
        return self.manifest.kind

    def predict(self, frame: np.ndarray) -> np.ndarray:
        rgb = np.asarray(frame)
        hand = self.last_hand = self.tracker.process_one(rgb)
        view = None if hand is None else HandView(rgb, hand, self.manifest.preprocessing.size)
        if view is None:
            fused, outputs = None, []
        elif isinstance(self.recogniser, FusedRecogniser):
            fused, outputs = self.recogniser.predict_members(view)
        else:
            fused = self.recogniser.predict_view(view)
            outputs = [fused]
        with self._lock:
            self._frames += 1
            self._hands += view is not None
            top = None if fused is None else int(np.argmax(fused))
            for k, p in enumerate(outputs):
                if p is not None:
                    self._outputs[k] += 1
                    self._agree[k] += int(np.argmax(p)) == top
        if fused is None:
            return self._none.copy()
        return np.append(np.asarray(fused, np.float32), np.float32(0.0))

    def run_summary(self) -> str:
        """Frames, hands, and per member: weight, outputs, agreement with the fused class."""
        with self._lock:
            parts = [f"{self.kind} {self.manifest.folder.name}/{self.variant}: "
                     f"{self._frames} frames, {self._hands} with a hand"]
            for name, w, n, a in zip(self._names, self._weights, self._outputs, self._agree,
                                     strict=True):
                parts.append(f"{name} (weight {w:g}): {n} outputs, {a} agree with the fusion")
        return "; ".join(parts)


def _frame_recogniser(manifest: Any, variant: str, threads: int) -> FrameRecogniser:
    if variant not in VARIANTS:
        raise ModelError(f"{manifest.path}: an image or fusion model has variants "
                         f"{list(VARIANTS)} (the CNN graph), not {variant!r}")
    return FrameRecogniser(manifest, variant, threads)


for _name in ("image", "fusion"):
    register_model_kind(ModelKind(
        name=_name, parse=_parse_image_preprocessing, input_shape=_image_input_shape,
        prepare=_not_prepared, sensor_kinds=("camera",),
        # The same RGB check as the landmark models: the tracker's networks take RGB.
        check_sensor=check_camera, acquisition="frame", recogniser=_frame_recogniser))
