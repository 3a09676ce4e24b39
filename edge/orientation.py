"""How an armband is worn: rotation by whole electrodes and direction, found without labels.

The Myo's eight electrodes sit in a ring around the forearm. Put on one electrode further
round, every channel records what its neighbour recorded in training (the channels are
circularly shifted); put on the other way round, the ring's order is reversed. A model
trained on one way of wearing it is close to chance on the others, so the runtime undoes
the wearer's orientation before the model.

An ``Orientation`` is one of the ``2 * C`` symmetries of the ring (the dihedral group): a
rotation ``k`` (electrodes) and a direction. ``Orientation.apply`` maps windows recorded in
that orientation back to the training orientation; ``Orientation.wear`` does the opposite
(it makes a recording look as if the armband had been worn that way, for tests and for
training augmentation). ``apply(wear(x)) == x`` exactly: both only permute channels.

Two label-free criteria are here:

- **Channel pattern** (``ChannelTemplate``, ``detect_pattern``, ``PatternDetector``: the
  one ``edge-eval --orientation auto|stream`` and the runtime use). Each active window's
  per-channel level (mean absolute value about the window's mean; the envelope's mean in
  smoothed mode) becomes a pattern, ``log(level + 1)`` minus its mean over channels (so an
  overall gain does not matter). The training population's mean pattern of every gesture
  is the template, stored in the model's manifest (``orientation``). An orientation is
  scored by how far the wearer's windows, turned back by it, are from the nearest template
  pattern (a soft minimum over the gestures, averaged over windows); the lowest wins. It
  uses no model output, so it does not trust a model that is confidently wrong on a person
  it recognises poorly, which is where the confidence criterion failed. One gesture alone
  fixes little (its loudest electrode, not the ring's direction): the vote needs several
  gestures, so the streaming detector keeps revising its choice over the first minute of
  activity. Chosen by leave-one-person-out cross-validation on the 16 non-test people
  (``python -m export.orientation_sweep --cv``, docs/orientation.md).
- **Model confidence** (``detect``, ``OrientationDetector``): the orientation under which
  the model's mean top probability is highest. Kept for comparison (``edge-eval
  --orientation confidence``): on three of the six test persons it turns an armband that
  was worn as in training, since the model is confidently wrong on them.

Sub-electrode rotations (the armband between two whole-electrode positions) are not a
permutation and cannot be undone exactly. The pattern criterion then sees a pattern half
way between two whole rotations, and picks one of the two neighbours (measured in
docs/orientation.md), which leaves the model half an electrode off; training with
sub-electrode augmentation (interpolated channels) would be the way to tolerate that, and
is not done.

Only numpy is imported: the edge runtime loads this module. Nothing here blocks: a pattern
score is 16 x gestures x 8 numbers per window (microseconds); the confidence detector runs
the model on the ``2 * C`` orientations of one window in every ``every`` active windows.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from edge.errors import ConfigError

#: Mean absolute value (ADC units, about the window's mean) above which a raw Myo window is
#: taken as activity. Rest windows of the shared recordings are below 3.8 in 95 % of cases and
#: every gesture's median is above 9: rest tells nothing about the orientation (all channels
#: are at the noise floor), so it is left out of the vote.
ACTIVITY_MAV = 4.0
#: Active windows the detector collects before it decides.
WINDOWS_NEEDED = 40
#: Of the active windows, the detector keeps every ``EVERY``-th: at the runtime's 25 ms stride
#: 40 windows then span 20 s of activity. A vote on one gesture alone is easily fooled (a
#: rotated gesture can look like another gesture, confidently); 20 s usually hold several.
#: Chosen by ``python -m export.orientation_sweep --choose`` on the release model's training
#: people streamed as recorded (three orientations each): found 56 % (40 x 5), 74 % (40 x 10),
#: 85 % (40 x 20), 85 % (80 x 10). Those people trained the model, so the figure flatters it.
EVERY = 20
#: How much higher (in mean top probability) another orientation must score than as-worn to
#: be chosen: the model's confidence varies by a few hundredths between near-equivalent
#: orientations on a correctly worn armband, and turning a correctly worn armband costs most.
MARGIN = 0.02


@dataclass(frozen=True, order=True)
class Orientation:
    """A rotation by ``rotation`` electrodes (0 <= rotation < channels), reversed or not."""

    rotation: int = 0
    reversed: bool = False
    channels: int = 8

    def __post_init__(self) -> None:
        if self.channels < 1:
            raise ConfigError(f"orientation: channels must be >= 1, got {self.channels}")
        if not 0 <= self.rotation < self.channels:
            raise ConfigError(f"orientation: rotation must be in 0..{self.channels - 1} "
                              f"electrodes, got {self.rotation}")

    @property
    def permutation(self) -> np.ndarray:
        """``p`` with ``apply(x)[..., j] == x[..., p[j]]``: training channel j was recorded
        on channel ``p[j]`` by this wearer."""
        j = np.arange(self.channels)
        step = -1 if self.reversed else 1
        return (step * j + self.rotation) % self.channels

    @property
    def is_identity(self) -> bool:
        return self.rotation == 0 and not self.reversed

    def apply(self, windows: np.ndarray) -> np.ndarray:
        """Windows ``(..., C)`` recorded in this orientation, turned back to the training
        orientation (a copy)."""
        x = np.asarray(windows)
        if x.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} channels in the last axis, "
                             f"got shape {x.shape}")
        return x[..., self.permutation]

    def wear(self, windows: np.ndarray) -> np.ndarray:
        """Windows ``(..., C)`` of the training orientation as this wearer would record them
        (the inverse of ``apply``; a copy)."""
        x = np.asarray(windows)
        if x.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} channels in the last axis, "
                             f"got shape {x.shape}")
        return x[..., np.argsort(self.permutation)]

    def label(self) -> str:
        """``as-worn``, ``rot+2``, ``reversed``, ``reversed rot+3``: for logs and reports."""
        if self.is_identity:
            return "as-worn"
        parts = (["reversed"] if self.reversed else []) + (
            [f"rot+{self.rotation}"] if self.rotation else [])
        return " ".join(parts)

    def to_dict(self) -> dict[str, object]:
        return {"rotation": self.rotation, "reversed": self.reversed, "label": self.label()}

    @classmethod
    def from_label(cls, label: str, channels: int = 8) -> Orientation:
        """The inverse of ``label``: ``as-worn``, ``rot+2``, ``reversed``, ``reversed rot+3``."""
        for o in all_orientations(channels):
            if o.label() == label.strip():
                return o
        raise ConfigError(f"orientation {label!r}: expected as-worn, rot+K, reversed or "
                          f"reversed rot+K with K in 1..{channels - 1}")


def all_orientations(channels: int = 8) -> list[Orientation]:
    """The ``2 * channels`` orientations, as-worn first."""
    return [Orientation(k, rev, channels) for rev in (False, True) for k in range(channels)]


def window_activity(windows: np.ndarray) -> np.ndarray:
    """Mean absolute value of each window ``(k, W, C)`` about its own per-channel mean: ``(k,)``.

    Removing the window's mean stands in for the high-pass here (only a level is needed), so
    the detector needs no filter constants."""
    x = np.asarray(windows, dtype=np.float32)
    if x.ndim == 2:
        x = x[None]
    return np.abs(x - x.mean(axis=1, keepdims=True)).mean(axis=(1, 2))


def confidence_scores(probabilities: Callable[[np.ndarray], np.ndarray], windows: np.ndarray,
                      candidates: Sequence[Orientation]) -> np.ndarray:
    """Mean top probability of the model on ``windows`` turned back by each candidate.

    ``probabilities`` maps raw windows ``(k, W, C)`` to class probabilities ``(k, n)`` (for
    example ``edge.inference.Classifier.predict_batch``); it is called once, on all the
    candidates' windows stacked."""
    x = np.asarray(windows)
    stacked = np.concatenate([o.apply(x) for o in candidates], axis=0)
    probs = np.asarray(probabilities(stacked))
    top = probs.max(axis=1).reshape(len(candidates), len(x))
    return top.mean(axis=1)


def choose(scores: np.ndarray, candidates: Sequence[Orientation],
           margin: float = MARGIN) -> Orientation:
    """The best-scoring candidate, unless it beats as-worn (if a candidate) by < ``margin``."""
    best = int(np.argmax(scores))
    ident = [i for i, o in enumerate(candidates) if o.is_identity]
    if ident and scores[best] - scores[ident[0]] < margin:
        return candidates[ident[0]]
    return candidates[best]


def detect(probabilities: Callable[[np.ndarray], np.ndarray], windows: np.ndarray,
           channels: int = 8, margin: float = MARGIN,
           activity_mav: float = ACTIVITY_MAV) -> tuple[Orientation, dict[str, float]]:
    """The orientation of unlabelled raw ``windows`` ``(k, W, C)`` and every candidate's score.

    Only windows with activity above ``activity_mav`` vote; with none, as-worn is returned
    (with an empty score table) since nothing can be told from rest."""
    x = np.asarray(windows)
    active = x[window_activity(x) > activity_mav]
    candidates = all_orientations(channels)
    if len(active) == 0:
        return candidates[0], {}
    scores = confidence_scores(probabilities, active, candidates)
    chosen = choose(scores, candidates, margin)
    return chosen, {o.label(): float(s) for o, s in zip(candidates, scores, strict=True)}


def detect_labelled(probabilities: Callable[[np.ndarray], np.ndarray], windows: np.ndarray,
                    labels: np.ndarray, channels: int = 8
                    ) -> tuple[Orientation, dict[str, float]]:
    """With labels (a calibration gesture the user was asked to make): the orientation under
    which the model gives the true classes the highest mean probability, and every
    candidate's score. Several orientations can tie when the gestures recorded do not tell
    them apart (one gesture with one loud electrode fixes only where that electrode goes);
    the first of them in ``all_orientations`` order (as-worn first) is returned."""
    x = np.asarray(windows)
    y = np.asarray(labels)
    candidates = all_orientations(channels)
    probs = np.asarray(probabilities(np.concatenate([o.apply(x) for o in candidates])))
    true_p = probs[np.arange(len(probs)), np.tile(y, len(candidates))]
    scores = true_p.reshape(len(candidates), len(x)).mean(axis=1)
    best = candidates[int(np.argmax(scores))]
    return best, {o.label(): float(s) for o, s in zip(candidates, scores, strict=True)}


class OrientationDetector:
    """Finds a wearer's orientation from the first active windows of a stream.

    Feed every raw window (``(W, C)``, as the model receives them) to ``observe``; it returns
    ``None`` until it has scored ``windows_needed`` active windows (one in ``every``), then
    the detected ``Orientation`` (the same one on every later call). Call ``reset`` when the
    armband may have been taken off and put on again (a reconnection): detection starts
    over, and ``orientation`` falls back to the last detected one until the new decision.
    ``observe`` does not block: a kept window is scored at once under every orientation (one
    model call on ``2 * C`` windows) and only running sums are stored, so the cost is spread
    over the stream and there is no spike when the decision falls.
    """

    def __init__(self, probabilities: Callable[[np.ndarray], np.ndarray], channels: int = 8,
                 windows_needed: int = WINDOWS_NEEDED, every: int = EVERY,
                 margin: float = MARGIN, activity_mav: float = ACTIVITY_MAV) -> None:
        if windows_needed < 1 or every < 1:
            raise ConfigError(f"orientation detector: windows_needed and every must be >= 1, "
                              f"got {windows_needed} and {every}")
        self._probabilities = probabilities
        self.channels = channels
        self.windows_needed = windows_needed
        self.every = every
        self.margin = margin
        self.activity_mav = activity_mav
        self._candidates = all_orientations(channels)
        self._sums = np.zeros(len(self._candidates))
        self._kept = 0
        self._active_seen = 0
        self._decided: Orientation | None = None
        self._last: Orientation = Orientation(channels=channels)
        self.scores: dict[str, float] = {}

    @property
    def decided(self) -> bool:
        return self._decided is not None

    @property
    def orientation(self) -> Orientation:
        """The orientation to apply now: the decided one, else the last decided (as-worn at
        first)."""
        return self._decided or self._last

    def observe(self, window: np.ndarray) -> Orientation | None:
        """Take one raw window ``(W, C)``; the decided orientation once there is one."""
        if self._decided is not None:
            return self._decided
        w = np.asarray(window)
        if w.ndim != 2 or w.shape[1] != self.channels:
            raise ValueError(f"expected one window of shape (W, {self.channels}), "
                             f"got {w.shape}")
        if window_activity(w)[0] <= self.activity_mav:
            return None
        keep = self._active_seen % self.every == 0
        self._active_seen += 1
        if not keep:
            return None
        self._sums += confidence_scores(self._probabilities, w[None], self._candidates)
        self._kept += 1
        if self._kept < self.windows_needed:
            return None
        scores = self._sums / self._kept
        self._decided = choose(scores, self._candidates, self.margin)
        self.scores = {o.label(): float(v)
                       for o, v in zip(self._candidates, scores, strict=True)}
        return self._decided

    def reset(self) -> None:
        """Start over (armband reconnected); keeps the last decision as the fallback."""
        if self._decided is not None:
            self._last = self._decided
        self._decided = None
        self._sums[:] = 0.0
        self._kept = 0
        self._active_seen = 0
        self.scores = {}

    def diagnostics(self) -> dict[str, object]:
        """What to publish: the orientation, whether decided, progress and the scores."""
        return {"orientation": self.orientation.to_dict(), "decided": self.decided,
                "scored_windows": self._kept, "windows_needed": self.windows_needed,
                "scores": dict(self.scores)}


# ---- the channel-pattern criterion ---------------------------------------------------------

#: ``log(level + PATTERN_OFFSET)``: the offset (ADC units in raw mode) keeps channels at the
#: noise floor from dominating the pattern through the log.
PATTERN_OFFSET = 1.0
#: Softness (in squared pattern distance) of the minimum over the template's gestures: 0 is
#: the hard nearest gesture. Leave-one-person-out on the 16 non-test people (``python -m
#: export.orientation_sweep --data ../shared/data --cv``; found after the first 20 s / 60 s of
#: activity / the whole session, of 16): 0 -> 12 / 13 / 15, 0.5 -> 13 / 15 / 15,
#: 1.0 -> 14 / 14 / 15, 2.0 -> 13 / 14 / 13.
PATTERN_SOFTNESS = 0.5
#: Rest windows of the training population below this share have their activity below the
#: template's activity threshold (rest says nothing about orientation).
REST_QUANTILE = 0.95
#: The streaming detector's first decision: after this many active windows (20 s of
#: activity at the runtime's 25 ms stride) ...
STREAM_FIRST_WINDOWS = 800
#: ... revised with every active window until this many (the first minute of activity),
#: then frozen. Leave-one-person-out on the 16 non-test people, streamed in recorded order
#: (the first minute holds the first cycle or two of the seven gestures): found 7/16 after
#: 10 s, 13/16 after 20 s, 13/16 after 40 s, 15/16 after 60 s and after the whole session.
STREAM_LAST_WINDOWS = 2400
#: The manifest key the template lives under.
MANIFEST_KEY = "orientation"
PATTERN_METHOD = "channel-pattern"


def channel_levels(windows: np.ndarray, mode: str = "raw") -> np.ndarray:
    """Per-channel level of each window ``(k, W, C)`` -> ``(k, C)``: the mean absolute value
    about the window's own mean for raw EMG (the mean removal stands in for the high-pass),
    the mean for the smoothed mode's envelope (already rectified)."""
    x = np.asarray(windows, dtype=np.float32)
    if x.ndim == 2:
        x = x[None]
    if mode == "smoothed":
        return x.mean(axis=1)
    return np.abs(x - x.mean(axis=1, keepdims=True)).mean(axis=1)


def level_pattern(levels: np.ndarray, offset: float = PATTERN_OFFSET) -> np.ndarray:
    """``log(level + offset)`` minus its mean over channels: a gain-free channel pattern."""
    lg = np.log(np.maximum(np.asarray(levels, dtype=np.float64), 0.0) + offset)
    return lg - lg.mean(axis=-1, keepdims=True)


def orientation_permutations(channels: int) -> np.ndarray:
    """``(16, C)`` int64: ``all_orientations(channels)``'s permutations, in that order."""
    return np.stack([o.permutation for o in all_orientations(channels)]).astype(np.int64)


@dataclass(frozen=True, eq=False)
class ChannelTemplate:
    """The training population's mean channel pattern of every gesture (``patterns``,
    ``(G, C)``), the activity threshold below which a window is rest, and how to score."""

    patterns: np.ndarray
    activity: float
    mode: str = "raw"
    offset: float = PATTERN_OFFSET
    softness: float = PATTERN_SOFTNESS
    fitted_on: tuple[str, ...] = ()
    _perms: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.patterns, dtype=np.float64)
        if p.ndim != 2 or len(p) < 2 or p.shape[1] < 2:
            raise ConfigError(f"orientation template: patterns must be (gestures >= 2, "
                              f"channels >= 2), got shape {p.shape}")
        if not np.isfinite(p).all():
            raise ConfigError("orientation template: patterns hold a non-finite value")
        if not (self.activity >= 0 and self.offset > 0 and self.softness >= 0):
            raise ConfigError(f"orientation template: need activity >= 0, offset > 0, "
                              f"softness >= 0; got {self.activity}, {self.offset}, "
                              f"{self.softness}")
        if self.mode not in ("raw", "smoothed"):
            raise ConfigError(f"orientation template: mode {self.mode!r} is not raw or smoothed")
        object.__setattr__(self, "patterns", p)
        object.__setattr__(self, "_perms", orientation_permutations(p.shape[1]))

    @property
    def channels(self) -> int:
        return int(self.patterns.shape[1])

    @classmethod
    def fit(cls, windows: np.ndarray, labels: np.ndarray, mode: str = "raw", rest: int = 0,
            fitted_on: Sequence[str] = ()) -> ChannelTemplate:
        """From labelled training windows ``(k, W, C)``: every class's mean pattern over its
        active windows, and the activity threshold (``REST_QUANTILE`` of the ``rest`` class's
        window activity)."""
        y = np.asarray(labels)
        lv = channel_levels(windows, mode)
        act = lv.mean(axis=1)
        if not np.any(y == rest):
            raise ConfigError(f"orientation template: no window of the rest class {rest}")
        threshold = float(np.quantile(act[y == rest], REST_QUANTILE))
        pat = level_pattern(lv)
        keep = act > threshold
        classes = [c for c in np.unique(y) if np.any(keep & (y == c))]
        return cls(np.stack([pat[keep & (y == c)].mean(axis=0) for c in classes]), threshold,
                   mode, fitted_on=tuple(fitted_on))

    def active(self, windows: np.ndarray) -> np.ndarray:
        """Which windows ``(k, W, C)`` carry activity (mean level above the threshold)."""
        return channel_levels(windows, self.mode).mean(axis=1) > self.activity

    def window_scores(self, windows: np.ndarray) -> np.ndarray:
        """``(k, 2C)``: for each window and orientation (``all_orientations`` order), the
        soft minimum over the template's gestures of the squared distance between the
        window's pattern turned back by that orientation and the gesture's (lower fits
        better). Rest windows are scored too; leave them out with ``active``."""
        x = np.asarray(windows)
        if x.ndim == 2:
            x = x[None]
        if x.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} channels in the last axis, "
                             f"got shape {x.shape}")
        pat = level_pattern(channel_levels(x, self.mode), self.offset)     # (k, C)
        turned = pat[:, self._perms]                                     # (k, O, C)
        d = ((turned[:, :, None, :] - self.patterns[None, None]) ** 2).sum(-1)  # (k, O, G)
        dmin = d.min(axis=2)
        if self.softness == 0:
            return dmin
        return dmin - self.softness * np.log(
            np.exp(-(d - dmin[..., None]) / self.softness).sum(axis=2))

    def to_dict(self) -> dict[str, Any]:
        return {"method": PATTERN_METHOD, "mode": self.mode, "activity": self.activity,
                "offset": self.offset, "softness": self.softness,
                "patterns": [[round(float(v), 6) for v in row] for row in self.patterns],
                "fitted_on": list(self.fitted_on)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "orientation") -> ChannelTemplate:
        """Validated: a missing or bad field is named with its value."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
        if data.get("method") != PATTERN_METHOD:
            raise ConfigError(f"{where}.method: {data.get('method')!r} is not "
                              f"{PATTERN_METHOD!r}")
        try:
            patterns = np.asarray(data["patterns"], dtype=np.float64)
            return cls(patterns, float(data["activity"]), str(data.get("mode", "raw")),
                       float(data.get("offset", PATTERN_OFFSET)),
                       float(data.get("softness", PATTERN_SOFTNESS)),
                       tuple(data.get("fitted_on", ())))
        except KeyError as exc:
            raise ConfigError(f"{where}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None


def template_of(manifest: Mapping[str, Any], where: str = "manifest") -> ChannelTemplate | None:
    """The orientation template a manifest (its raw dict) carries, or None."""
    data = manifest.get(MANIFEST_KEY)
    return None if data is None else ChannelTemplate.from_dict(data, f"{where}.{MANIFEST_KEY}")


def pattern_choice(sums: np.ndarray, candidates: Sequence[Orientation]) -> Orientation:
    """The orientation with the lowest summed score; ties go to the first (as-worn first)."""
    return candidates[int(np.argmin(sums))]


def detect_pattern(template: ChannelTemplate, windows: np.ndarray
                   ) -> tuple[Orientation, dict[str, float]]:
    """The orientation of unlabelled ``windows`` ``(k, W, C)`` by the channel pattern, and
    every candidate's mean score (lower fits better). With no active window, as-worn and an
    empty table."""
    x = np.asarray(windows)
    candidates = all_orientations(template.channels)
    active = x[template.active(x)]
    if len(active) == 0:
        return candidates[0], {}
    scores = template.window_scores(active).mean(axis=0)
    return (pattern_choice(scores, candidates),
            {o.label(): float(s) for o, s in zip(candidates, scores, strict=True)})


class PatternDetector:
    """The runtime's detector: the channel pattern over a wearer's first active windows.

    ``observe(window)`` takes every raw window ``(W, C)``; rest windows are ignored. After
    ``first`` active windows it decides (``decided``), then revises the decision with every
    active window until ``last`` (``settled``: frozen from then on), because early windows
    often hold one or two gestures, too few to fix the ring's direction. ``orientation`` is
    what to apply now: the current decision, or, before the first one, the last settled
    orientation (as-worn at first). ``reset()`` (a reconnection: the armband may have been
    taken off) starts over and keeps the last decision as that fallback. ``observe`` costs
    microseconds and never blocks; only running sums are kept.
    """

    def __init__(self, template: ChannelTemplate, first: int = STREAM_FIRST_WINDOWS,
                 last: int = STREAM_LAST_WINDOWS,
                 on_change: Callable[[dict[str, object]], None] | None = None) -> None:
        if not 1 <= first <= last:
            raise ConfigError(f"orientation detector: need 1 <= first <= last active "
                              f"windows, got first {first}, last {last}")
        self.template = template
        self.first = first
        self.last = last
        self._candidates = all_orientations(template.channels)
        self._sums = np.zeros(len(self._candidates))
        self._seen = 0
        self._current: Orientation | None = None
        self._fallback = self._candidates[0]
        self.changes = 0
        self.resets = 0
        # Called (on the thread that calls ``observe``) with ``diagnostics()`` whenever the
        # applied orientation changes, and when a decision is first reached or settled.
        self.on_change = on_change
        self._reset_requested = False

    @property
    def decided(self) -> bool:
        return self._current is not None

    @property
    def settled(self) -> bool:
        return self._seen >= self.last

    @property
    def orientation(self) -> Orientation:
        return self._current or self._fallback

    def observe(self, window: np.ndarray) -> Orientation | None:
        """Take one raw window ``(W, C)``; the current decision, None before the first."""
        if self._reset_requested:
            self._reset_requested = False
            self.reset()
        if self.settled:
            return self._current
        w = np.asarray(window)
        if w.ndim != 2 or w.shape[1] != self.template.channels:
            raise ValueError(f"expected one window of shape (W, {self.template.channels}), "
                             f"got {w.shape}")
        if not self.template.active(w)[0]:
            return self._current
        self._sums += self.template.window_scores(w)[0]
        self._seen += 1
        if self._seen >= self.first:
            before, first_time = self.orientation, self._current is None
            new = pattern_choice(self._sums, self._candidates)
            if self._current is not None and new != self._current:
                self.changes += 1
            self._current = new
            if self.on_change is not None and (first_time or new != before or self.settled):
                self.on_change(self.diagnostics())
        return self._current

    def request_reset(self) -> None:
        """Ask for ``reset`` from another thread (the sensor's, on a reconnection): it
        happens at the next ``observe``, on the thread that owns the detector."""
        self._reset_requested = True

    def reset(self) -> None:
        """Start over (armband reconnected); the last decision is the fallback until the
        new one. Nothing to redo (no active window seen yet) is not counted."""
        if self._seen == 0 and self._current is None:
            return
        if self._current is not None:
            self._fallback = self._current
        self._current = None
        self._sums[:] = 0.0
        self._seen = 0
        self.resets += 1

    def scores(self) -> dict[str, float]:
        if self._seen == 0:
            return {}
        return {o.label(): float(v / self._seen)
                for o, v in zip(self._candidates, self._sums, strict=True)}

    def diagnostics(self) -> dict[str, object]:
        """What to publish: the orientation, whether decided / settled, progress, changes."""
        return {"orientation": self.orientation.to_dict(), "decided": self.decided,
                "settled": self.settled, "active_windows": self._seen,
                "first": self.first, "last": self.last, "changes": self.changes,
                "resets": self.resets, "method": PATTERN_METHOD}


class _Predicts(Protocol):
    def predict(self, window: np.ndarray) -> np.ndarray: ...


class OrientedRecogniser:
    """A recogniser that undoes the wearer's orientation before the model.

    Every window goes to ``detector.observe`` first, then the model gets it turned back by
    ``detector.orientation``. Attributes of the wrapped recogniser (``classes``, ``window``,
    ``channels``, ``manifest``...) are passed through. ``reset`` on a reconnection. When the
    applied orientation changes, an adaptation behind it (``edge.adaptation``) starts over."""

    def __init__(self, inner: _Predicts, detector: PatternDetector) -> None:
        self.inner = inner
        self.detector = detector

    def predict(self, window: np.ndarray) -> np.ndarray:
        before = self.detector.orientation
        self.detector.observe(window)
        turn = self.detector.orientation
        if turn != before:
            # What an adaptation behind us collected was in the old channel order.
            restart = getattr(self.inner, "reset_adaptation", None)
            if callable(restart):
                restart()
        return self.inner.predict(turn.apply(window))

    def reset_orientation(self) -> None:
        """The armband reconnected (it may have been taken off): detect again. Safe from any
        thread; takes effect at the next window."""
        self.detector.request_reset()

    def run_summary(self) -> str:
        """For ``edge-run``'s summary: what the detector found."""
        d = self.detector
        state = ("settled" if d.settled else "decided" if d.decided
                 else f"not decided ({d.diagnostics()['active_windows']} of {d.first} active "
                      f"windows)")
        text = (f"orientation {d.orientation.label()} ({PATTERN_METHOD}, {state}, "
                f"{d.changes} changes, {d.resets} re-checks after a reconnection)")
        inner = getattr(self.inner, "run_summary", None)
        return f"{text}; {inner()}" if callable(inner) else text

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)
