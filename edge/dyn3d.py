"""Dynamic hand gestures from a ring of the last 20 camera frames (3D-CNN + LSTM, issue 18).

The paper keeps a buffer queue of the newest 20 frames of the acquisition and classifies it;
here the ring is classified every ``stride`` frames, and a gesture gives one label: a label
fires when the model's best class is a gesture at ``threshold`` or above, and does not fire
again while the same gesture continues (until a classification with another best class, or
one below the threshold, ends it). numpy + OpenCV + onnxruntime only.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError, ModelError
from edge.manifest import Manifest, load_manifest, verify_file
from edge.mhi import (
    FiringFrameRecogniser,
    Recognition,
    check_rgb_camera,
    gated_variant,
    register_frame_kind,
)

MANIFEST_KIND = "dyn3d"
MANIFEST_SCHEMA = 2
MODEL_KIND = "dyn3d-cnn-lstm"
DYN3D_INPUT = "clip"
DYN3D_OUTPUT = "probs"
#: The class that means "no gesture": a hand held still (point_history's "stop").
STILL_LABEL = "still"


@dataclass(frozen=True)
class Dyn3dSettings:
    """What a 3D-CNN + LSTM model was trained on and how the runtime decides (its manifest's
    ``preprocessing``)."""

    # The paper's buffer queue: 20 frames of 48x64 RGB.
    frames: int = 20
    size: tuple[int, int] = (64, 48)
    # Classify every 4th frame: 7.5 classifications a second at 30 fps, so a gesture of
    # 20 frames is seen whole within 4 frames of its end, at a quarter of the model's cost.
    stride: int = 4
    # Below this probability a gesture does not fire (a wrong command moves a robot).
    threshold: float = 0.7

    def __post_init__(self) -> None:
        w, h = self.size
        checks = {"frames": isinstance(self.frames, int) and 2 <= self.frames <= 120,
                  "size": isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0,
                  "stride": isinstance(self.stride, int) and 1 <= self.stride <= self.frames,
                  "threshold": 0.0 <= self.threshold <= 1.0}
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"dyn3d.{name} = {getattr(self, name)!r} is out of range "
                                  "(frames 2..120, positive size, stride 1..frames, "
                                  "threshold 0..1)")

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "size": list(self.size), "stride": self.stride,
                "threshold": self.threshold,
                "input": "RGB frames, INTER_AREA to size, / 255 as float32 "
                         "[batch, frames, height, width, 3], oldest first"}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "preprocessing") -> Dyn3dSettings:
        known = set(cls.__dataclass_fields__)
        kw: dict[str, Any] = {k: (tuple(v) if k == "size" else v) for k, v in d.items()
                              if k in known}
        try:
            return cls(**kw)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc

    def input_shape(self) -> tuple[int | str, ...]:
        w, h = self.size
        return ("batch", self.frames, h, w, 3)


def frame_for_clip(image_rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A camera frame (RGB uint8) at the clip size (INTER_AREA averages camera noise)."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 frame (H, W, 3), got {image_rgb.dtype} "
                         f"{image_rgb.shape}")
    if (image_rgb.shape[1], image_rgb.shape[0]) == tuple(size):
        return image_rgb
    return cv2.resize(image_rgb, size, interpolation=cv2.INTER_AREA)


def network_input(clips: np.ndarray) -> np.ndarray:
    """Clips ``(T, H, W, 3)`` or ``(k, T, H, W, 3)`` uint8 RGB -> float32 in [0, 1], batched."""
    x = np.asarray(clips)
    if x.ndim == 4:
        x = x[None]
    if x.ndim != 5 or x.shape[-1] != 3:
        raise ValueError(f"expected clips (k, frames, H, W, 3), got shape {x.shape}")
    return x.astype(np.float32) * np.float32(1 / 255)


def load_dyn3d_manifest(path: str | Path) -> Manifest:
    """Read and validate the manifest of a dyn3d model folder (``edge.manifest``'s parser,
    through this module's model kind); ``ModelError`` when it is another kind's."""
    manifest = load_manifest(path)
    if manifest.kind != MANIFEST_KIND:
        raise ModelError(f"manifest {manifest.path}: kind is {manifest.kind!r}, not "
                         f"{MANIFEST_KIND!r}; pass a folder written by edge-export --pipeline "
                         "dyn3d (models/dyn3d)")
    if STILL_LABEL not in manifest.classes:
        raise ModelError(f"manifest {manifest.path}: field 'classes' {list(manifest.classes)} "
                         f"lacks {STILL_LABEL!r}, the no-gesture class the runtime needs")
    return manifest


class FrameRing:
    """The newest ``frames`` frames of the acquisition (the paper's buffer queue): ``push``
    copies one frame in, overwriting the oldest; ``clip`` returns them oldest first. Never
    blocks; one frame copy per push (9 kB at 64x48)."""

    def __init__(self, frames: int, size: tuple[int, int]) -> None:
        w, h = size
        self._buf = np.zeros((frames, h, w, 3), np.uint8)
        self._next = 0
        self.count = 0  # frames pushed since the last reset, capped at ``frames``

    @property
    def full(self) -> bool:
        return self.count == len(self._buf)

    def push(self, frame: np.ndarray) -> None:
        if frame.shape != self._buf.shape[1:] or frame.dtype != np.uint8:
            raise ValueError(f"ring frame is {frame.dtype} {frame.shape}; expected uint8 "
                             f"{self._buf.shape[1:]} (RGB at the clip size)")
        self._buf[self._next] = frame
        self._next = (self._next + 1) % len(self._buf)
        self.count = min(self.count + 1, len(self._buf))

    def clip(self) -> np.ndarray:
        """``(frames, H, W, 3)`` uint8, oldest first (a copy)."""
        return np.roll(self._buf, -self._next, axis=0)

    def reset(self) -> None:
        self._next = self.count = 0


class GestureLatch:
    """One label per gesture: a gesture label fires when it is the best class at the
    threshold or above and was not already firing; it stays latched (no re-fire) while the
    classifications keep it the best class, whatever their confidence, and is released by a
    classification whose best class is another one (``still`` included). Pure: no clock."""

    def __init__(self, threshold: float) -> None:
        self.threshold = threshold
        self.latched: str | None = None

    def step(self, best: str, confidence: float) -> tuple[str | None, str]:
        """(label fired or None, reason) for one classification's best class."""
        if best == self.latched:
            return None, "same-gesture-continues"
        self.latched = None
        if best == STILL_LABEL:
            return None, "still-class"
        if confidence < self.threshold:
            return None, "below-threshold"
        self.latched = best
        return best, "fired"

    def reset(self) -> None:
        self.latched = None


class Dyn3dRecogniser:
    """Frame -> ring of the last ``frames`` frames -> every ``stride`` frames the 3D-CNN +
    LSTM -> one label per gesture (``GestureLatch``).

    ``run(clip_input)`` maps a ``(1, frames, H, W, 3)`` float32 batch to class probabilities
    ``(1, n_classes)``: an onnxruntime session (``from_manifest``) or, in tests, a fake.
    ``push`` blocks for a resize and a copy, and on every ``stride``-th frame of a full ring
    for one model run (a few ms on one x86 core, see models/dyn3d/report.md). For the
    pipeline's single recognition thread.
    """

    def __init__(self, settings: Dyn3dSettings, classes: Sequence[str],
                 run: Callable[[np.ndarray], np.ndarray], variant: str = "fp32") -> None:
        if STILL_LABEL not in classes:
            raise ConfigError(f"classes {list(classes)} lack {STILL_LABEL!r}")
        self.settings, self.classes, self.variant = settings, tuple(classes), variant
        self._run = run
        self.ring = FrameRing(settings.frames, settings.size)
        self.latch = GestureLatch(settings.threshold)
        self._since = 0  # frames since the last classification
        self._last_index: int | None = None
        self.frames = 0  # frames pushed (and lost) since the last reset
        self.manifest: Manifest | None = None  # set by from_manifest
        self.last_probabilities: np.ndarray | None = None
        self.decisions: deque[Recognition] = deque(maxlen=256)

    @classmethod
    def from_manifest(cls, path: str | Path, variant: str = "int8", threads: int = 1,
                      force: bool = False) -> Dyn3dRecogniser:
        """Load ``variant`` of the dyn3d model at ``path`` (sha256 checked). ``ModelError``
        for a missing or changed file, or an int8 model the gate marked unfit unless
        ``force``. Blocks while onnxruntime loads and optimises (tens of ms)."""
        import onnxruntime as ort

        from edge.inference import session_options

        manifest = load_dyn3d_manifest(path)
        entry = gated_variant(manifest.path, manifest.models, variant, force,
                              lambda e: e.extra.get("gate"))
        file = verify_file(entry, manifest)
        sess = ort.InferenceSession(str(file), sess_options=session_options(threads),
                                    providers=["CPUExecutionProvider"])
        name = sess.get_inputs()[0].name

        def run(x: np.ndarray) -> np.ndarray:
            return sess.run([entry.output], {name: x})[0]

        rec = cls(manifest.preprocessing, manifest.classes, run, variant)
        rec.manifest = manifest
        return rec

    def reset(self) -> None:
        """Start afresh: an empty ring, no gesture latched."""
        self.ring.reset()
        self.latch.reset()
        self._since = self.frames = 0
        self._last_index = None

    def classify(self, clip: np.ndarray) -> np.ndarray:
        """Probabilities ``(n_classes,)`` of one ``(frames, H, W, 3)`` uint8 clip."""
        return np.asarray(self._run(network_input(clip))[0], np.float32)

    def push(self, image_rgb: np.ndarray, t_ns: int = 0,
             index: int | None = None) -> Recognition | None:
        """One RGB camera frame; a ``Recognition`` on the frames the model runs, else None.

        ``index`` is the camera's frame number: frames lost before this one are filled with
        the last frame seen (the clip keeps its time scale); a gap of a whole ring or more
        starts afresh."""
        frame = frame_for_clip(image_rgb, self.settings.size)
        lost = 0
        if index is not None:
            if self._last_index is not None and index > self._last_index + 1:
                lost = index - self._last_index - 1
            self._last_index = index
        if lost >= self.settings.frames:
            self.ring.reset()
            self.latch.reset()
            self._since = lost = 0
        if lost and self.ring.count:
            last = self.ring.clip()[-1]
            for _ in range(lost):
                self.ring.push(last)
        self.ring.push(frame)
        self._since += 1 + lost
        self.frames += 1 + lost
        if not self.ring.full or self._since < self.settings.stride:
            return None
        self._since = 0
        probs = self.last_probabilities = self.classify(self.ring.clip())
        i = int(np.argmax(probs))
        label, reason = self.latch.step(self.classes[i], float(probs[i]))
        rec = Recognition(label, self.classes[i], float(probs[i]), self.frames - 1, t_ns,
                          reason)
        self.decisions.append(rec)
        return rec


class Dyn3dFrameRecogniser(FiringFrameRecogniser):
    """``Dyn3dRecogniser`` as the pipeline's recogniser (``edge.mhi.FiringFrameRecogniser``):
    ``predict(frame)`` returns the model's probabilities on the frame a label fires and
    certainty of ``still`` on every other frame, so the decision layer sees one firing per
    gesture. Blocks as ``Dyn3dRecogniser.push``."""

    model_name = "a dyn3d model"
    repeat_rule = "the recogniser fires one label per gesture"

    def __init__(self, recogniser: Dyn3dRecogniser, manifest: Any) -> None:
        super().__init__(recogniser, manifest, STILL_LABEL)


def _input_shape(settings: Dyn3dSettings, model: str) -> tuple[int, ...]:
    w, h = settings.size
    return (settings.frames, h, w, 3)


def _check_camera(settings: Dyn3dSettings, sensor: Any) -> None:
    check_rgb_camera(sensor, settings.size, "a dyn3d model")


def _recogniser(manifest: Any, variant: str, threads: int) -> Dyn3dFrameRecogniser:
    rec = Dyn3dRecogniser.from_manifest(manifest.path, variant, threads=threads)
    return Dyn3dFrameRecogniser(rec, manifest)


register_frame_kind(MANIFEST_KIND, Dyn3dSettings.from_dict, _input_shape, _check_camera,
                    _recogniser)
