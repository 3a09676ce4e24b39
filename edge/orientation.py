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

``OrientationDetector`` finds the orientation from a wearer's first 20 s of activity,
with no labels: it keeps every ``every``-th window whose activity (mean absolute value about
the window's mean) exceeds a rest level, until it holds ``windows_needed`` of them (so the
vote spans several seconds of activity, usually more than one gesture), then scores every
orientation by how confident the model is on those windows turned back by it (mean top
probability) and keeps the best. As-worn wins ties: another orientation must beat it by
``margin``, so a wearer who put it on as in training is not turned by noise.

Known limit, measured on the release model's six test persons (docs/orientation.md): the
model's confidence finds every orientation of the people it recognises well (about 90 % as
recorded) and undoes it exactly, but on the three it recognises worst (58-76 %) it is more
confident under a wrong orientation, even for recordings worn as in training, and accuracy
falls. Keep detection switchable and off by default until a better criterion exists.

Sub-electrode rotations (the armband between two whole-electrode positions) are not
representable as a permutation, and the detector does not handle them: it returns the whole
orientation under which the model is most confident, which need not be a neighbour. One
measurement: a test person's recordings rotated by 2.5 electrodes (rotated by 2, then each
channel averaged with its neighbour) were detected as ``rot+6``. Training with
sub-electrode augmentation (interpolated channels) would be the way to tolerate them; it is
not done.

Only numpy is imported: the edge runtime loads this module. Nothing here blocks: the
detector runs the model on the ``2 * C`` orientations of one window in every ``every``
active windows (16 windows per 20 at the defaults, so under one extra model call per window
on average). With the defaults a decision needs 800 active windows, 20 s of activity at the
runtime's 25 ms stride; until then the last decided orientation (as-worn at first) is
applied.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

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
