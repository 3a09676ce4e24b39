"""Adaptation to a new wearer without labels: the normalisation re-estimated on their stream.

The armband's per-electrode amplitudes differ from person to person (skin, fat, how tight the
band sits) and the model's input normalisation was fitted on the training people. Here the
first ``seconds`` of a wearer's own stream (no labels: whatever they happen to do) give new
per-channel constants, computed exactly as ``edge.preprocess.fit_normalisation`` computes the
training ones (after the high-pass, on what the network sees), and the model then runs with
them. Methods (``ADAPT_METHODS``; the profile's ``model.adaptation``):

- ``none``: the training constants, always;
- ``gain``: one factor for all channels, the geometric mean over channels of the wearer's
  spread over the training spread (the offset re-estimated too); the channel pattern stays
  the training population's;
- ``channel``: every channel's offset and spread re-estimated (per-electrode amplitude
  normalisation, the dataset authors' later method at the input);
- ``channel-half``, ``channel-quarter``: halfway (a quarter of the way), in the logarithm,
  from the training spread to the wearer's (shrinkage towards the population);
- ``pattern``, ``pattern-half``: per-electrode gains that make the wearer's active windows
  match the training population's gesture patterns (the orientation template's, see
  ``pattern_gains``), all or half of the way; the overall level stays the training one.
  The spread-based methods follow whatever mix of gestures the first minute happened to
  hold; this one compares every window with the gesture it is closest to.

Which one a model ships with is chosen by leave-persons-out cross-validation inside the
training people (``python -m export.adapt_cv``) and recorded in its manifest; the figures
and the choice are in docs/adaptation.md. Batch-norm statistics are not re-estimated: the
exported graphs fold batch norm into the convolutions, and the runtime has no torch.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from edge.errors import ConfigError
from edge.orientation import ChannelTemplate, channel_levels, level_pattern
from edge.preprocess import PreprocessConfig, as_batch, channel_spread

#: The methods, in order of how much they change (see the module's docstring).
ADAPT_METHODS = ("none", "gain", "channel", "channel-half", "channel-quarter", "pattern",
                 "pattern-half")
#: The methods that need the manifest's orientation template (its gesture patterns).
PATTERN_METHODS = ("pattern", "pattern-half")
#: How far each per-channel method moves the spread towards the wearer's, in the logarithm.
_SHRINK = {"channel": 1.0, "channel-half": 0.5, "channel-quarter": 0.25, "pattern": 1.0,
           "pattern-half": 0.5}
#: ``pattern_gains`` stops after this many rounds of assigning windows to gestures.
PATTERN_ROUNDS = 20
#: Seconds of the wearer's stream the constants are estimated on by default: the first minute
#: of use, as the issue and the dataset's authors' later work put it.
DEFAULT_SECONDS = 60.0
#: The manifest's record of the cross-validated choice (``export.adapt_cv --manifest``).
MANIFEST_KEY = "adaptation"


def check_method(method: str, where: str = "adaptation") -> str:
    if method not in ADAPT_METHODS:
        raise ConfigError(f"{where}: {method!r} is not one of {list(ADAPT_METHODS)}")
    return method


def require_template(method: str, template: ChannelTemplate | None) -> None:
    """``ConfigError`` when ``method`` needs the orientation template and there is none."""
    if method in PATTERN_METHODS and template is None:
        raise ConfigError(f"adaptation {method!r} needs the model's orientation template "
                          f"(its gesture patterns); add it with `python -m "
                          f"export.orientation_sweep --model MODEL --data DATA "
                          f"--fit-template` or choose another method")


def resolve_method(manifest: Mapping[str, Any], method: str, where: str) -> str:
    """``method`` checked; ``model`` becomes the method ``manifest`` (a raw manifest dict)
    records (``ConfigError`` naming ``where``, the setting, when it records none)."""
    if method == "model":
        choice = manifest_choice(manifest)
        if choice is None:
            raise ConfigError(f"{where} = \"model\", but the model records no adaptation "
                              f"choice; run `python -m export.adapt_cv --data DATA --manifest "
                              f"MODEL` or name a method ({', '.join(ADAPT_METHODS[1:])})")
        method = str(choice["method"])
    return check_method(method, where)


def pattern_gains(template: ChannelTemplate, windows: np.ndarray) -> np.ndarray | None:
    """Log gains ``(C,)`` (mean zero over channels) of the electrodes of the wearer whose raw
    ``windows`` ``(k, W, C)`` these are, relative to the training population: alternately
    assign every active window to the template gesture whose channel pattern is nearest
    once the current gains are taken out, and set the gains to the mean residual. ``None``
    when fewer active windows than gestures were seen (nothing to estimate from)."""
    x = as_batch(windows)
    act = template.active(x)
    if int(act.sum()) < len(template.patterns):
        return None
    pat = level_pattern(channel_levels(x[act], template.mode), template.offset)
    gains = np.zeros(template.channels)
    for _ in range(PATTERN_ROUNDS):
        d = (((pat - gains)[:, None, :] - template.patterns[None]) ** 2).sum(-1)
        residual = pat - template.patterns[d.argmin(axis=1)]
        new = residual.mean(axis=0)
        new -= new.mean()
        if np.allclose(new, gains, atol=1e-9):
            break
        gains = new
    return gains


def adapted(cfg: PreprocessConfig, windows: np.ndarray, method: str,
            template: ChannelTemplate | None = None) -> PreprocessConfig:
    """``cfg`` (fitted on the training people) with constants re-estimated on one wearer's
    unlabelled raw ``windows`` ``(k, W, C)`` by ``method`` (``pattern`` methods need the
    model's orientation ``template``). A dead channel (no spread) keeps its training
    constants, so one broken electrode does not blow the others up."""
    check_method(method)
    if method == "none" or cfg.normalisation == "none":
        return cfg
    if not cfg.fitted:
        raise ConfigError("adaptation: the model's preprocessing has no fitted constants to "
                          "adapt (re-export the model)")
    base_off = np.asarray(cfg.offset, np.float64)
    base_scale = np.asarray(cfg.scale, np.float64)
    if method in PATTERN_METHODS:
        require_template(method, template)
        assert template is not None
        gains = pattern_gains(template, windows)
        if gains is None:
            return cfg
        return cfg.with_constants(base_off.tolist(),
                                  (base_scale * np.exp(gains * _SHRINK[method])).tolist())
    offset, scale = channel_spread(windows, cfg)
    alive = scale > 1e-6 * base_scale
    if not alive.any():
        return cfg
    offset = np.where(alive, offset, base_off)
    ratio = np.where(alive, scale / base_scale, 1.0)
    if method == "gain":
        g = float(np.exp(np.log(ratio[alive]).mean()))
        new_scale = base_scale * g
    else:
        new_scale = base_scale * ratio ** _SHRINK[method]
    return cfg.with_constants(offset.tolist(), new_scale.tolist())


class _Recognises(Protocol):
    preprocessing: Any

    def predict(self, window: np.ndarray) -> np.ndarray: ...


class NormalisationAdapter:
    """Collects the first ``seconds`` of a wearer's windows, then gives the adapted constants.

    ``observe`` takes every window the pipeline classifies (overlapping, at the manifest's
    stride) and keeps the non-overlapping ones (one in ``window // stride``), so the
    estimate weighs every sample once. It returns the new ``PreprocessConfig`` once, when
    enough has been seen, and ``None`` otherwise. ``request_reset`` (any thread: a
    reconnection, a new orientation) starts the collection over at the next window; the
    constants in use go back to the training ones. Before the first window it is a no-op."""

    def __init__(self, cfg: PreprocessConfig, method: str, seconds: float = DEFAULT_SECONDS,
                 on_adapted: Callable[[dict[str, Any]], None] | None = None,
                 template: ChannelTemplate | None = None) -> None:
        check_method(method)
        require_template(method, template)
        self.template = template
        if not seconds > 0:
            raise ConfigError(f"adaptation seconds: must be > 0, got {seconds}")
        self.base = cfg
        self.method = method
        self.seconds = float(seconds)
        self.every = max(1, cfg.window // cfg.stride)
        self.need = max(1, int(round(seconds * cfg.sample_rate_hz / (self.every * cfg.stride))))
        self.current = cfg
        self.resets = 0
        self._kept: list[np.ndarray] = []
        self._count = 0
        self._done = method == "none"
        self._reset = threading.Event()
        # Called on the thread that calls ``observe`` with ``diagnostics()`` and the new
        # constants, once they are in use.
        self.on_adapted = on_adapted

    @property
    def adapted(self) -> bool:
        return self._done and self.method != "none"

    def observe(self, window: np.ndarray) -> PreprocessConfig | None:
        if self._reset.is_set():
            self._reset.clear()
            self._start_over()
        if self._done:
            return None
        if self._count % self.every == 0:
            self._kept.append(np.array(window, copy=True))
        self._count += 1
        if len(self._kept) < self.need:
            return None
        self.current = adapted(self.base, np.stack(self._kept), self.method, self.template)
        self._kept = []
        self._done = True
        if self.on_adapted is not None:
            self.on_adapted({**self.diagnostics(), "offset": list(self.current.offset),
                             "scale": list(self.current.scale)})
        return self.current

    def request_reset(self) -> None:
        if self.method != "none":
            self._reset.set()

    def _start_over(self) -> None:
        if self._count == 0 and not self._done:
            return   # nothing collected yet (the first connection): nothing to redo
        self.resets += 1
        self._kept, self._count, self._done = [], 0, False
        self.current = self.base

    def diagnostics(self) -> dict[str, Any]:
        """``method``, ``seconds``, ``adapted``, ``collected_s`` (of the wearer's stream),
        ``resets``."""
        kept = 0 if self.method == "none" else self.need if self._done else len(self._kept)
        collected = kept * self.every * self.base.stride / self.base.sample_rate_hz
        return {"method": self.method, "seconds": self.seconds, "adapted": self.adapted,
                "collected_s": round(collected, 3), "resets": self.resets}


class AdaptedRecogniser:
    """A recogniser whose input normalisation follows ``adapter``: every window goes to the
    adapter first; once it has adapted, the wrapped recogniser runs with the new constants
    (and with the training ones again after a reset). Other attributes pass through."""

    def __init__(self, inner: _Recognises, adapter: NormalisationAdapter) -> None:
        self.inner = inner
        self.adapter = adapter

    def predict(self, window: np.ndarray) -> np.ndarray:
        self.adapter.observe(window)
        if self.inner.preprocessing is not self.adapter.current:
            self.inner.preprocessing = self.adapter.current
        return self.inner.predict(window)

    def reset_adaptation(self) -> None:
        """Estimate again from the next window (a reconnection or a new orientation)."""
        self.adapter.request_reset()

    def run_summary(self) -> str:
        a = self.adapter
        d = a.diagnostics()
        if a.method == "none":
            return "adaptation none (training normalisation)"
        state = ("adapted" if a.adapted
                 else f"collecting ({d['collected_s']:.1f} of {a.seconds:g} s)")
        return f"adaptation {a.method} ({state}, {a.resets} restarts)"

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def manifest_choice(manifest: Mapping[str, Any]) -> dict[str, Any] | None:
    """The manifest's ``adaptation`` record (the cross-validated choice), if any."""
    rec = manifest.get(MANIFEST_KEY)
    return dict(rec) if isinstance(rec, Mapping) else None
