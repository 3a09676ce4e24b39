"""The one EMG preprocessing module: windows, high-pass, normalisation, Hudgins features.

Training (``export``), evaluation (``edge-eval``) and the edge runtime (``edge.inference``)
all call the functions here with the constants stored in a model's manifest, so the three
can never disagree. Only numpy is imported: the edge runtime loads this module.

Conventions
-----------
* A signal is ``(n, C)`` samples; a batch of windows is ``(k, W, C)``; a single window
  ``(W, C)`` is treated as a batch of one.
* The optional high-pass is a first-order Butterworth (bilinear transform), causal, applied
  **per window**: its state starts as if the signal had been constant at the window's first
  sample (steady state), which is the same as filtering ``x - x[0]`` from rest. Filtering
  each window on its own, rather than the whole stream, is what makes the output of a
  window identical wherever it is computed (a 52-sample window in training and the same
  52 samples at run time), at the price of a short start transient inside every window,
  which training sees too.
* Normalisation is ``(x - offset) / scale`` per channel; for ``standard`` the constants are
  the training set's mean and standard deviation, for ``minmax`` its minimum and range.
* All arithmetic is float32, elementwise along the batch axis, so a window gives
  bit-identical results alone or inside any batch.
* Hudgins' features are computed from the network's input mapped back to signal units
  (``feature_signal``: ``x * scale + offset``, one float32 multiply and one add). The
  CRNN's in-graph features start from the same network input with the same two operations,
  so the zero-crossing and slope-sign-change comparisons see bit-identical values in
  numpy, torch and onnxruntime on any CPU: the counts agree exactly, by construction.
  (Comparing against the high-passed signal itself did not: the round trip through the
  normalisation moves values by a rounding error, and the filter's steady-state start
  puts exact zeros into every window, which then landed on either side of the sign test
  depending on the CPU's instruction set.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.errors import ConfigError

#: Defaults for the Myo's raw mode (200 Hz): 260 ms windows every 25 ms, as the dataset's paper.
RAW_DEFAULTS: dict[str, Any] = {"sample_rate_hz": 200.0, "window": 52, "stride": 5,
                                "highpass_hz": 2.0}
#: Defaults for the Myo's smoothed 50 Hz mode: 1 s windows, as the CRNN paper; no high-pass
#: because those values are already rectified envelopes (a high-pass would remove the level).
SMOOTHED_DEFAULTS: dict[str, Any] = {"sample_rate_hz": 50.0, "window": 50, "stride": 1,
                                     "highpass_hz": None}
MODE_DEFAULTS: dict[str, dict[str, Any]] = {"raw": RAW_DEFAULTS, "smoothed": SMOOTHED_DEFAULTS}

NORM_KINDS = ("standard", "minmax", "none")
#: Names of Hudgins' four time-domain features, in the order ``hudgins_features`` emits them.
HUDGINS = ("mav", "zc", "ssc", "wl")
#: Half-width, in ADC units, of the dead band around zero in the sign tests of ZC and SSC: a
#: value or step inside it has no sign. The filter's steady-state start makes a window's
#: first samples exactly 0, and the normalisation round trip turns those into +-1e-5 or so,
#: whose sign means nothing; 1/64 is far above that rounding and far below one ADC step
#: (and exact in binary, so float32 and float64 hold the same value).
SIGN_DEADBAND = 1.0 / 64.0


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything needed to turn raw samples into model input; stored in the manifest.

    ``offset``/``scale`` are per-channel normalisation constants (empty until fitted).
    ``feature_threshold`` is the amplitude a difference must exceed to count as a zero
    crossing or slope-sign change (rejects quantisation noise of the int8 Myo samples).
    """

    mode: str = "raw"
    sample_rate_hz: float = 200.0
    window: int = 52
    stride: int = 5
    channels: int = 8
    highpass_hz: float | None = 2.0
    normalisation: str = "standard"
    offset: tuple[float, ...] = field(default_factory=tuple)
    scale: tuple[float, ...] = field(default_factory=tuple)
    feature_threshold: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODE_DEFAULTS:
            raise ConfigError(f"preprocessing.mode: {self.mode!r} is not one of "
                              f"{sorted(MODE_DEFAULTS)}")
        if self.window < 4 or self.stride < 1:
            raise ConfigError(f"preprocessing window/stride: need window >= 4 and stride >= 1, "
                              f"got {self.window}/{self.stride}")
        if self.channels < 1:
            raise ConfigError(f"preprocessing.channels: must be >= 1, got {self.channels}")
        if self.sample_rate_hz <= 0:
            raise ConfigError(f"preprocessing.sample_rate_hz: must be > 0, "
                              f"got {self.sample_rate_hz}")
        if self.highpass_hz is not None and not 0 < self.highpass_hz < self.sample_rate_hz / 2:
            raise ConfigError(f"preprocessing.highpass_hz: must be null or in (0, "
                              f"{self.sample_rate_hz / 2}), got {self.highpass_hz}")
        if self.normalisation not in NORM_KINDS:
            raise ConfigError(f"preprocessing.normalisation: {self.normalisation!r} is not one "
                              f"of {list(NORM_KINDS)}")
        for name in ("offset", "scale"):
            values = getattr(self, name)
            if values and len(values) != self.channels:
                raise ConfigError(f"preprocessing.{name}: needs {self.channels} values "
                                  f"(one per channel), got {len(values)}")
        if self.scale and any(not math.isfinite(s) or s <= 0 for s in self.scale):
            raise ConfigError(f"preprocessing.scale: every value must be finite and > 0, "
                              f"got {list(self.scale)}")

    @classmethod
    def for_mode(cls, mode: str, **overrides: Any) -> PreprocessConfig:
        """The defaults of ``mode`` (``raw`` or ``smoothed``) with ``overrides`` applied."""
        if mode not in MODE_DEFAULTS:
            raise ConfigError(f"mode {mode!r} is not one of {sorted(MODE_DEFAULTS)}")
        values = {**MODE_DEFAULTS[mode], **overrides}
        return cls(mode=mode, **values)

    @property
    def fitted(self) -> bool:
        """Whether the normalisation constants are present (always true for ``none``)."""
        return self.normalisation == "none" or bool(self.offset and self.scale)

    def with_constants(self, offset: Sequence[float], scale: Sequence[float]) -> PreprocessConfig:
        return PreprocessConfig(**{**self.to_dict(), "offset": tuple(map(float, offset)),
                                   "scale": tuple(map(float, scale))})

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode, "sample_rate_hz": self.sample_rate_hz, "window": self.window,
            "stride": self.stride, "channels": self.channels, "highpass_hz": self.highpass_hz,
            "normalisation": self.normalisation, "offset": list(self.offset),
            "scale": list(self.scale), "feature_threshold": self.feature_threshold,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PreprocessConfig:
        """Build from a manifest's ``preprocessing`` object; unknown or missing keys are errors."""
        known = set(cls().to_dict())
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"preprocessing: unknown field(s) {sorted(unknown)}; "
                              f"allowed {sorted(known)}")
        missing = {"mode", "sample_rate_hz", "window", "stride", "channels",
                   "highpass_hz", "normalisation"} - set(data)
        if missing:
            raise ConfigError(f"preprocessing: missing field(s) {sorted(missing)}")
        try:
            return cls(
                mode=str(data["mode"]), sample_rate_hz=float(data["sample_rate_hz"]),
                window=int(data["window"]), stride=int(data["stride"]),
                channels=int(data["channels"]),
                highpass_hz=None if data["highpass_hz"] is None else float(data["highpass_hz"]),
                normalisation=str(data["normalisation"]),
                offset=tuple(float(v) for v in data.get("offset", ())),
                scale=tuple(float(v) for v in data.get("scale", ())),
                feature_threshold=float(data.get("feature_threshold", 1.0)),
            )
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"preprocessing: bad value ({exc})") from exc


def as_batch(windows: np.ndarray, cfg: PreprocessConfig | None = None) -> np.ndarray:
    """View ``(W, C)`` as ``(1, W, C)``; check the shape against ``cfg`` when given."""
    arr = np.asarray(windows)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"expected windows of shape (W, C) or (k, W, C), got {arr.shape}")
    if cfg is not None and arr.shape[1:] != (cfg.window, cfg.channels):
        raise ValueError(f"expected windows of {cfg.window} samples x {cfg.channels} channels, "
                         f"got {arr.shape[1:]}")
    return arr


def sliding_windows(signal: np.ndarray, window: int, stride: int) -> np.ndarray:
    """All windows of ``window`` samples starting every ``stride`` samples: ``(k, W, C)``.

    The first window starts at sample 0; a tail shorter than a window is dropped. Returns a
    copy (contiguous), so callers may modify it. A signal shorter than a window gives k = 0.
    """
    sig = np.asarray(signal)
    if sig.ndim != 2:
        raise ValueError(f"expected a signal of shape (n, C), got {sig.shape}")
    n, c = sig.shape
    if n < window:
        return np.empty((0, window, c), dtype=sig.dtype)
    starts = np.arange(0, n - window + 1, stride)
    view = np.lib.stride_tricks.sliding_window_view(sig, window, axis=0)  # (n-W+1, C, W)
    return np.ascontiguousarray(view[starts].transpose(0, 2, 1))


def highpass_coefficients(cutoff_hz: float, sample_rate_hz: float) -> tuple[float, float]:
    """``(b0, a1)`` of the first-order Butterworth high-pass ``y = b0 (x - x_prev) - a1 y_prev``."""
    k = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    return 1.0 / (1.0 + k), (k - 1.0) / (k + 1.0)


def highpass_matrix(length: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """The filter of ``highpass`` as a ``(length, length)`` lower-triangular float32 matrix.

    A linear time-invariant filter started from a known state is a linear map of the window,
    so ``y = H @ x``; one small matrix product replaces a Python loop over the samples.
    Row t is the response at t: the impulse response ``h`` convolved with the first
    differences of x (the steady-state start means x[0] contributes nothing by itself).
    """
    b0, a1 = highpass_coefficients(cutoff_hz, sample_rate_hz)
    # y[t] = sum_{j=1..t} b0 * (-a1)^(t-j) * (x[j] - x[j-1])
    t = np.arange(length)
    powers = np.where(t[:, None] >= t[None, :], (-a1) ** np.maximum(t[:, None] - t[None, :], 0),
                      0.0)
    g = b0 * powers                               # weight of difference d[j] = x[j] - x[j-1]
    g[:, 0] = 0.0                                 # there is no difference at j = 0
    h = g.copy()
    h[:, :-1] -= g[:, 1:]                         # x[j] enters d[j] (+) and d[j+1] (-)
    return h.astype(np.float32)


_HP_CACHE: dict[tuple[int, float, float], np.ndarray] = {}


def highpass(windows: np.ndarray, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Causal first-order high-pass of every window, from steady state at its first sample.

    ``windows`` is ``(k, W, C)``; the result is float32 of the same shape. Implemented as a
    matrix product per window (``highpass_matrix``), which gives the same numbers for a
    window alone or inside any batch because every window goes through the same product.
    """
    x = as_batch(windows).astype(np.float32)
    key = (x.shape[1], float(cutoff_hz), float(sample_rate_hz))
    h = _HP_CACHE.get(key)
    if h is None:
        h = _HP_CACHE.setdefault(key, highpass_matrix(*key))
    # A stacked matmul runs the same (W x W) @ (W x C) product for every window, so the
    # result of a window does not depend on the batch it came in (tests check this).
    return np.matmul(h, x)


def filtered(windows: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Float32 windows after the configured high-pass (or none)."""
    batch = as_batch(windows, cfg)
    if cfg.highpass_hz is None:
        return batch.astype(np.float32)
    return highpass(batch, cfg.highpass_hz, cfg.sample_rate_hz)


def channel_spread(windows: np.ndarray, cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``(offset, scale)`` of ``windows`` after the high-pass, float64, as
    ``cfg.normalisation`` defines them (mean and standard deviation, minimum and range, or
    0 and 1); ``ValueError`` for zero windows."""
    x = filtered(windows, cfg).reshape(-1, cfg.channels).astype(np.float64)
    if x.shape[0] == 0:
        raise ValueError("cannot fit normalisation on zero windows")
    if cfg.normalisation == "standard":
        return x.mean(axis=0), x.std(axis=0)
    if cfg.normalisation == "minmax":
        return x.min(axis=0), x.max(axis=0) - x.min(axis=0)
    return np.zeros(cfg.channels), np.ones(cfg.channels)


def fit_normalisation(windows: np.ndarray, cfg: PreprocessConfig) -> PreprocessConfig:
    """Return ``cfg`` with per-channel constants fitted on (training) ``windows``.

    Constants are computed after the high-pass, on exactly what the network will see.
    """
    offset, scale = channel_spread(windows, cfg)
    # A dead channel (constant) would divide by zero; scale 1 leaves it at its offset.
    scale = np.where(scale > 1e-6, scale, 1.0)
    return cfg.with_constants(offset.tolist(), scale.tolist())


def network_input(windows: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """The network's input for raw ``windows``: high-pass, then normalise; ``(k, W, C)`` float32."""
    if not cfg.fitted:
        raise ConfigError("preprocessing: normalisation constants are missing; "
                          "fit them with fit_normalisation on training windows")
    x = filtered(windows, cfg)
    if cfg.normalisation == "none":
        return x
    offset = np.asarray(cfg.offset, dtype=np.float32)
    inv_scale = np.float32(1.0) / np.asarray(cfg.scale, dtype=np.float32)
    return (x - offset) * inv_scale


def hudgins_features(windows: np.ndarray, threshold: float = 1.0) -> np.ndarray:
    """Hudgins' time-domain features per channel: ``(k, 4*C)`` float32.

    Order: MAV of every channel, then ZC, then SSC, then WL (``HUDGINS``).
    ZC counts sign changes whose step is at least ``threshold``; SSC counts slope-sign
    changes where either adjacent difference is at least ``threshold``; WL is the summed
    absolute difference. A sign is only taken outside ``SIGN_DEADBAND`` around zero.
    Counts are divided by the window length so windows of any W compare.
    """
    x = as_batch(windows).astype(np.float32)
    w = x.shape[1]
    thr = np.float32(threshold)
    d = np.diff(x, axis=1)                                     # (k, W-1, C)
    big = np.abs(d) >= thr
    mav = np.abs(x).mean(axis=1)
    zc = (sign_changes(x) & big).sum(axis=1)
    ssc = (sign_changes(d) & (big[:, :-1] | big[:, 1:])).sum(axis=1)
    wl = np.abs(d).sum(axis=1)
    inv_w = np.float32(1.0 / w)
    feats = np.concatenate([mav, zc.astype(np.float32) * inv_w,
                            ssc.astype(np.float32) * inv_w, wl * inv_w], axis=1)
    return feats.astype(np.float32)


def sign_changes(v: np.ndarray) -> np.ndarray:
    """Where consecutive values along axis 1 have opposite signs, each outside the dead band:
    ``(k, T-1, C)`` bool. Comparisons only, no product: exact for any float input."""
    eps = np.float32(SIGN_DEADBAND)
    pos, neg = v > eps, v < -eps
    return (pos[:, :-1] & neg[:, 1:]) | (neg[:, :-1] & pos[:, 1:])


def feature_signal(windows: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """The signal Hudgins' features are computed from: the network input ``x`` mapped back to
    signal units, ``x * scale + offset`` in float32 (``(k, W, C)``).

    This is, operation for operation, what the CRNN's in-graph features compute from the
    same input, so the two agree exactly (see the module's conventions).
    """
    x = network_input(windows, cfg)
    if cfg.normalisation == "none":
        return x
    scale = np.asarray(cfg.scale, dtype=np.float32)
    offset = np.asarray(cfg.offset, dtype=np.float32)
    return x * scale + offset


def feature_input(windows: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """The baseline's input for raw ``windows``: Hudgins features of ``feature_signal``.

    Needs fitted normalisation constants (as ``network_input`` does)."""
    return hudgins_features(feature_signal(windows, cfg), cfg.feature_threshold)
