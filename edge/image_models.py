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

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import onnxruntime as ort

from edge.contour import ContourMatcher
from edge.crops import CROP_SIZE, crop_hand, crop_tensor
from edge.errors import ModelError
from edge.hand_models import LandmarkClassifier, tracker_from_manifest
from edge.hands import HandResult, HandTracker
from edge.inference import session_options, sha256_file
from edge.manifest import read_manifest_json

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


class FusedRecogniser:
    """A weighted average of its members' probabilities (``kind`` fusion).

    A member that sees no hand (returns None) is left out and the others' weights are
    renormalised; None only when every member returns None. Blocks for the sum of its members.
    """

    kind = "fusion"

    def __init__(self, members: list[tuple[HandShapeRecogniser, float]],
                 classes: tuple[str, ...]) -> None:
        if not members:
            raise ValueError("a fusion needs at least one member")
        for r, w in members:
            if tuple(r.classes) != classes:
                raise ModelError(f"fusion member {r.kind} classifies {list(r.classes)}, the "
                                 f"fusion {list(classes)}")
            if w < 0:
                raise ValueError(f"fusion weight of {r.kind} is {w}; weights must be >= 0")
        self.members = members
        self.classes = classes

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
        members = []
        for e in entries:
            sub = (path.parent / str(e.get("model"))).resolve()
            r = load_recogniser(sub, variant=variant, threads=threads)
            if r.kind != e.get("kind"):
                raise ModelError(f"manifest {path}: member {e.get('model')} is kind {r.kind}, "
                                 f"the fusion says {e.get('kind')!r}")
            members.append((r, float(e["weight"])))
        return cls(members, tuple(m["classes"]))

    @property
    def weights(self) -> list[tuple[str, float]]:
        """(kind, weight) of each member, in the manifest's order."""
        return [(r.kind, w) for r, w in self.members]

    def predict_view(self, view: HandView) -> np.ndarray | None:
        acc = np.zeros(len(self.classes))
        total = 0.0
        for r, w in self.members:
            if w == 0:
                continue
            p = r.predict_view(view)
            if p is not None:
                acc += w * np.asarray(p, dtype=np.float64)
                total += w
        return None if total == 0 else acc / total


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
