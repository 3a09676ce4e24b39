"""Dynamic hand gestures from a ring of the last 20 camera frames (3D-CNN + LSTM, issue 18).

The paper keeps a buffer queue of the newest 20 frames of the acquisition and classifies it;
here the ring is classified every ``stride`` frames, and a gesture gives one label: a label
fires when the model's best class is a gesture at ``threshold`` or above, and does not fire
again while the same gesture continues (until a classification with another best class, or
one below the threshold, ends it). numpy + OpenCV + onnxruntime only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError, ModelError
from edge.manifest import read_manifest_json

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
        try:
            return cls(**{k: (tuple(v) if k == "size" else v) for k, v in d.items()
                          if k in known})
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


@dataclass(frozen=True)
class Dyn3dManifest:
    path: Path
    classes: tuple[str, ...]
    settings: Dyn3dSettings
    models: dict[str, dict[str, Any]]
    raw: dict[str, Any]


def parse_dyn3d_manifest(data: Any, path: Path) -> Dyn3dManifest:
    """Validate a dyn3d model manifest; ``ModelError`` names the field, the value, the fix."""
    where = f"manifest {path}"
    if not isinstance(data, Mapping):
        raise ModelError(f"{where}: must be a JSON object")
    if data.get("schema_version") != MANIFEST_SCHEMA or data.get("kind") != MANIFEST_KIND:
        raise ModelError(f"{where}: schema_version/kind are {data.get('schema_version')!r}/"
                         f"{data.get('kind')!r}; a dyn3d model has {MANIFEST_SCHEMA}/"
                         f"{MANIFEST_KIND!r} (export one with edge-export --pipeline dyn3d)")
    classes = data.get("classes")
    if (not isinstance(classes, list) or STILL_LABEL not in classes
            or len(set(classes)) != len(classes) or not all(isinstance(c, str) for c in classes)):
        raise ModelError(f"{where}: field 'classes' must list distinct names including "
                         f"{STILL_LABEL!r}, got {classes!r}")
    try:
        settings = Dyn3dSettings.from_dict(data.get("preprocessing") or {},
                                           f"{where}: preprocessing")
    except ConfigError as exc:
        raise ModelError(str(exc)) from exc
    models = data.get("models")
    if not isinstance(models, Mapping) or not models:
        raise ModelError(f"{where}: field 'models' must name at least one variant")
    want = list(settings.input_shape())
    for variant, entry in models.items():
        if not isinstance(entry, Mapping) or entry.get("kind") != MODEL_KIND:
            raise ModelError(f"{where}: field 'models.{variant}.kind' must be {MODEL_KIND!r}")
        shape = (entry.get("input") or {}).get("shape")
        if shape != want:
            raise ModelError(f"{where}: field 'models.{variant}.input.shape' is {shape!r}; "
                             f"preprocessing gives {want}")
        if not isinstance(entry.get("fit", True), bool):
            raise ModelError(f"{where}: field 'models.{variant}.fit' must be true or false")
    return Dyn3dManifest(path, tuple(classes), settings, {k: dict(v) for k, v in
                                                          models.items()}, dict(data))


def load_dyn3d_manifest(path: str | Path) -> Dyn3dManifest:
    """Read and validate the ``manifest.json`` of a dyn3d model folder (or the file itself)."""
    p, data = read_manifest_json(path, "dyn3d manifest", "pass a folder written by "
                                 "edge-export --pipeline dyn3d (models/dyn3d)")
    return parse_dyn3d_manifest(data, p)
