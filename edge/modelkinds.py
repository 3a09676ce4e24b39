"""The model-kind registry: a manifest's top-level ``kind`` selects its preprocessing.

A model kind says how a manifest's ``preprocessing`` table is read, what input the first ONNX
Runtime session of a model expects, how one acquired input (an EMG window, a camera frame)
becomes that input, and which sensors can feed it. ``edge.manifest`` and ``edge.inference``
only ask the registry; a new kind (``image``, ``landmarks``, ``mhi`` for the camera) is a
module that calls ``register_model_kind`` and needs no change to them or to the pipeline.

The core registers ``emg`` (``edge.preprocess``: raw Myo EMG windows, high-pass, normalisation,
Hudgins features for the baseline). Version-1 manifests have ``kind = "emg-gesture"``, read
as ``emg``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.errors import ConfigError
from edge.preprocess import PreprocessConfig, as_batch, feature_input, network_input


@dataclass(frozen=True)
class ModelKind:
    """How one kind of model is fed.

    - ``parse(table)``: the manifest's ``preprocessing`` object as a config (``ConfigError``
      naming the field when it is wrong).
    - ``input_shape(config, model)``: the first session's input shape without the batch
      dimension, for the model entry kind ``model`` (e.g. ``crnn``), checked at load.
    - ``prepare(inputs, config, model)``: a batch of model input from one acquired input or
      a batch of them (``(W, C)`` or ``(k, W, C)`` for EMG); never blocks.
    - ``sensor_kinds``: the ``[sensor] kind`` values that produce this input.
    - ``check_sensor(config, sensor)``: ``ConfigError`` naming both when the profile's sensor
      section (mode, rate, ...) does not give what the model was trained on.
    - ``acquisition``: ``"window"`` (sliding windows over a sample ring) or ``"frame"`` (the
      newest value of a latest-frame slot).
    - ``recogniser(manifest, variant, threads)``: for kinds whose chain is not a plain
      sequence of sessions (the hand models: palm detection, a region warp, landmarks, a
      classifier), the object ``edge.inference.load_recogniser`` returns instead of a
      ``Classifier``; it has ``predict``, ``classes``, ``manifest``, ``window`` and
      ``channels`` like one. None: a ``Classifier`` runs the chain.
    """

    name: str
    parse: Callable[[Mapping[str, Any]], Any]
    input_shape: Callable[[Any, str], tuple[int, ...]]
    prepare: Callable[[np.ndarray, Any, str], np.ndarray]
    sensor_kinds: tuple[str, ...]
    check_sensor: Callable[[Any, Any], None]
    acquisition: str = "window"
    recogniser: Callable[[Any, str, int], Any] | None = None


_KINDS: dict[str, ModelKind] = {}
# Version-1 names of today's kinds.
ALIASES = {"emg-gesture": "emg"}
# Kinds whose module registers them when first asked for (the edge runtime imports only what
# a manifest needs: an EMG-only device never loads the hand pipeline).
LAZY_KINDS = {"landmarks": "edge.hand_models", "trajectory": "edge.hand_models",
              "mhi": "edge.mhi", "dyn3d": "edge.dyn3d", "image": "edge.image_models",
              "fusion": "edge.image_models"}


def register_model_kind(kind: ModelKind) -> None:
    """Make manifests with ``kind = kind.name`` use ``kind``; a second, different one is an
    error (two modules claiming one name is a wiring mistake)."""
    known = _KINDS.get(kind.name)
    if known is not None and known is not kind:
        raise ConfigError(f"model kind {kind.name!r} is already registered")
    _KINDS[kind.name] = kind


def unregister_model_kind(name: str) -> None:
    """Forget ``name`` (tests register throw-away kinds); unknown names are ignored."""
    if name != "emg":
        _KINDS.pop(name, None)


def model_kind(name: str) -> ModelKind:
    """The kind registered as ``name`` (or its version-1 alias); ``ConfigError`` if none."""
    name = ALIASES.get(name, name)
    if name not in _KINDS and name in LAZY_KINDS:
        importlib.import_module(LAZY_KINDS[name])
    try:
        return _KINDS[name]
    except KeyError:
        raise ConfigError(f"unknown model kind {name!r}; known kinds:"
                          f" {', '.join(model_kinds())}") from None


def model_kinds() -> tuple[str, ...]:
    return tuple(sorted(set(_KINDS) | set(LAZY_KINDS)))


# ---- emg: raw Myo EMG windows --------------------------------------------------------------


def _emg_input_shape(cfg: PreprocessConfig, model: str) -> tuple[int, ...]:
    # The CRNN takes the normalised window; the Hudgins-LDA baseline four features a channel.
    return (cfg.window, cfg.channels) if model == "crnn" else (4 * cfg.channels,)


def _emg_prepare(windows: np.ndarray, cfg: PreprocessConfig, model: str) -> np.ndarray:
    batch = as_batch(windows, cfg)
    if model == "crnn":
        return network_input(batch, cfg)
    return feature_input(batch, cfg)


def _emg_check_sensor(cfg: PreprocessConfig, sensor: Any) -> None:
    # Trained on one mode at one rate: any other input (the smoothed 50 Hz magnitudes given to
    # a raw-EMG model, say) would run and produce meaningless gestures.
    mode = getattr(sensor, "mode", None)
    rate = getattr(sensor, "rate_hz", None)
    if mode != cfg.mode or rate is None or float(rate) != float(cfg.sample_rate_hz):
        raise ConfigError(
            f"sensor.mode = {mode!r} ({rate} Hz) does not fit the model, trained on"
            f" {cfg.mode!r} EMG at {cfg.sample_rate_hz:g} Hz; set sensor.mode = {cfg.mode!r}"
            f" or choose a model exported for {mode!r}")


EMG = ModelKind(
    name="emg",
    parse=PreprocessConfig.from_dict,
    input_shape=_emg_input_shape,
    prepare=_emg_prepare,
    sensor_kinds=("myo",),
    check_sensor=_emg_check_sensor,
    acquisition="window",
)
register_model_kind(EMG)
