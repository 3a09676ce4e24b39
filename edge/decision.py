"""The decision layer: from per-window class probabilities to "fire gesture g now" events.

Pure and deterministic: no clock, no threads, no I/O. Every call passes the timestamp of the
window it judges (the arrival stamp of the window's newest sample, ``time.monotonic_ns``), so
the same stream of (t_ns, probabilities) always gives the same decisions, in a test or on a
robot.

Steps, in order, for every window:

1. **Stop pre-empts everything.** If the window's most likely class is a stop gesture with
   probability >= ``stop_threshold``, ``Stop`` fires on this very window: no vote, no counter,
   no refractory period. Vote and counter histories are cleared.
2. **Rejection.** A window whose best probability is below ``threshold`` votes for nothing.
3. **Majority vote** over the last ``vote_window`` windows: a label wins only with a strict
   majority (more than half of the window), otherwise the result is "nothing".
4. **Confidence interval counter** (sign-sentence paper): gesture g is accepted after
   gamma consecutive results g, gamma = min{n : (1 - p_g)^n <= alpha} with alpha = 0.05 by
   default and p_g the (vote-averaged) probability of g in the newest result.
5. **Rest never commands.** An accepted rest gesture ends any hold and fires nothing.
6. **Hold, repeat, refractory.** An accepted gesture fires once it has been the voted result
   for ``min_hold_s`` and the newest window agrees with it (``require_agreement``); while it
   stays accepted it fires again every ``repeat_s`` (no repeat when ``repeat_s`` is 0). No two
   firings are closer than ``refractory_s`` (the motion-history paper sends one label per 35
   frames), except a stop, which is never held back.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from edge.commands import Command
from edge.errors import ConfigError

NS_PER_S = 1_000_000_000


def gamma_for(p: float, alpha: float = 0.05, cap: int | None = None) -> int:
    """Smallest n >= 1 with (1 - p)^n <= alpha: the consecutive results needed to accept.

    ``p`` outside (0, 1] needs infinitely many; that returns ``cap`` when given (so a caller can
    still bound the wait) and raises ``ValueError`` otherwise.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    if not math.isfinite(p) or p <= 0.0:
        if cap is None:
            raise ValueError(f"no finite n satisfies (1 - p)^n <= {alpha} for p = {p}")
        return cap
    if p >= 1.0:
        n = 1
    else:
        # 1 - 0.95 is 0.050000000000000044 in binary: compare with a relative tolerance so
        # p = 0.95 gives the textbook gamma = 1, not 2.
        bound = alpha * (1.0 + 1e-9)
        n = max(1, math.ceil(math.log(alpha) / math.log1p(-p)))
        while n > 1 and (1.0 - p) ** (n - 1) <= bound:
            n -= 1
        while (1.0 - p) ** n > bound:
            n += 1
    return n if cap is None else min(n, cap)


@dataclass(frozen=True)
class DecisionConfig:
    """Settings of the decision layer (one table of the device profile).

    Times are seconds; ``labels`` are the model's class names in output order.
    """

    labels: tuple[str, ...]
    # Below this best-class probability a window votes for nothing: a guess that weak is more
    # often a transition or noise than a gesture, and a wrong command moves a robot.
    threshold: float = 0.6
    # Majority vote over this many windows (1: off). Smooths single-window flicker.
    vote_window: int = 5
    # Confidence interval counter of the sign-sentence paper (off: accept the first result).
    ci_counter: bool = True
    ci_alpha: float = 0.05
    # Upper bound on gamma so a barely-above-threshold gesture is still accepted eventually.
    ci_max: int = 10
    rest: tuple[str, ...] = ()
    stop: tuple[str, ...] = ()
    # A stop acts on a single window, so it needs more confidence than an ordinary gesture.
    stop_threshold: float = 0.8
    # Holding a gesture repeats its command this often; 0 fires once per hold.
    repeat_s: float = 0.5
    # Minimum time between two firings: 35 frames of the motion-history paper, i.e. 175 ms of
    # 5 ms sensor frames. Keeps a flickering recogniser from jerking the arm back and forth.
    refractory_s: float = 0.175
    # A gesture must have been the voted result this long before it first fires. A 260 ms
    # window straddling a change of gesture mixes both, and such transition windows can look
    # like a third gesture for ~100 ms; a short hold lets them pass without a command.
    min_hold_s: float = 0.0
    # Fire only when the newest window itself (not rejected) agrees with the voted result, so
    # a command never goes out on a window that already shows something else.
    require_agreement: bool = True

    def __post_init__(self) -> None:
        if not self.labels:
            raise ConfigError("decision.labels is empty; give the model's class names")
        if len(set(self.labels)) != len(self.labels):
            raise ConfigError(f"decision.labels has duplicates: {list(self.labels)}")
        for name in ("threshold", "stop_threshold"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"decision.{name} = {value}; allowed: a probability in [0, 1]")
        if not 0.0 < self.ci_alpha < 1.0:
            raise ConfigError(f"decision.ci_alpha = {self.ci_alpha}; allowed: (0, 1)")
        if self.vote_window < 1:
            raise ConfigError(f"decision.vote_window = {self.vote_window}; allowed: >= 1")
        if self.ci_max < 1:
            raise ConfigError(f"decision.ci_max = {self.ci_max}; allowed: >= 1")
        for name in ("repeat_s", "refractory_s", "min_hold_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"decision.{name} = {value}; allowed: seconds >= 0")
        for name in ("rest", "stop"):
            unknown = [g for g in getattr(self, name) if g not in self.labels]
            if unknown:
                raise ConfigError(
                    f"decision.{name} names {unknown}, which are not model labels;"
                    f" allowed: {list(self.labels)}"
                )
        both = set(self.rest) & set(self.stop)
        if both:
            raise ConfigError(f"gestures {sorted(both)} are both rest and stop; pick one")


@dataclass(frozen=True)
class Verdict:
    """What the layer concluded about one window.

    ``label``/``confidence``: the window's own best class and probability (before voting);
    ``result``: the voted result (None: nothing won); ``accepted``: the gesture the counter
    has accepted (None while still counting; a rest gesture is reported when accepted);
    ``fire``: the gesture whose command should be sent now, or None; ``reason``: why,
    in a few words, for logs and tests.
    """

    t_ns: int
    label: str
    confidence: float
    result: str | None
    accepted: str | None
    fire: str | None
    is_stop: bool
    reason: str


@dataclass(frozen=True)
class Decision:
    """One decision as the pipeline hands it on: what was recognised and what to command.

    ``stage_ns`` holds the ``time.monotonic_ns`` stamp of every stage the item passed, in order
    (``sample`` is the arrival stamp of the window's newest sample, from the ring).
    """

    t_ns: int
    gesture: str | None
    confidence: float
    command: Command | None
    stage_ns: dict[str, int] = field(default_factory=dict)
    reason: str = ""
    #: ``Verdict.accepted``: the gesture the counter holds accepted (a rest gesture too), or
    #: None while it is still counting; the sentence layer spells from it.
    accepted: str | None = None
    #: The recogniser's class probabilities the decision was made from (the manifest's class
    #: order), or None for a decision no window made (a sentence's action); the live view
    #: (``app.view``) plots them. Never written after the decision is made.
    probabilities: np.ndarray | None = field(default=None, compare=False, repr=False)
    #: The sensor's index of the input decided: the window's first sample (EMG) or the
    #: frame's number (camera); None for a decision no input made.
    index: int | None = None

    def latencies_ns(self) -> dict[str, int]:
        """Time spent between consecutive stages, keyed ``"<from>-><to>"``, plus ``total``."""
        names = list(self.stage_ns)
        out = {
            f"{a}->{b}": self.stage_ns[b] - self.stage_ns[a]
            for a, b in zip(names, names[1:], strict=False)
        }
        if len(names) >= 2:
            out["total"] = self.stage_ns[names[-1]] - self.stage_ns[names[0]]
        return out


class DecisionLayer:
    """Turns a stream of per-window probabilities into firing events; see the module docstring.

    Not thread-safe: one pipeline stage owns it. ``update`` never blocks and costs O(k).
    """

    def __init__(self, config: DecisionConfig) -> None:
        self.config = config
        self._rest = frozenset(config.rest)
        self._stop = frozenset(config.stop)
        self._refractory_ns = round(config.refractory_s * NS_PER_S)
        self._repeat_ns = round(config.repeat_s * NS_PER_S)
        self._min_hold_ns = round(config.min_hold_s * NS_PER_S)
        self.reset()

    def reset(self) -> None:
        """Forget all history (votes, counter, hold, refractory)."""
        self._votes: deque[int | None] = deque(maxlen=self.config.vote_window)
        # Each window's top probability (its vote's, when it voted), beside its vote.
        self._confs: deque[float] = deque(maxlen=self.config.vote_window)
        self._run_label: str | None = None
        self._run_length = 0
        self._run_start: int = 0
        self._accepted: str | None = None
        self._fired_this_hold = False
        self._last_fire_ns: int | None = None
        self._last_hold_fire_ns: int | None = None
        self._last_t: int | None = None

    @property
    def holding(self) -> str | None:
        """The gesture currently accepted (held), or None."""
        return self._accepted

    def update(self, t_ns: int, probabilities: Sequence[float] | np.ndarray) -> Verdict:
        """Judge one window stamped ``t_ns`` with class ``probabilities`` (model order).

        Raises ``ValueError`` for a timestamp older than the previous one or a probability
        vector of the wrong length; both are bugs upstream, not conditions to paper over.
        """
        p = np.asarray(probabilities, dtype=np.float64).reshape(-1)
        if p.shape[0] != len(self.config.labels):
            raise ValueError(
                f"got {p.shape[0]} probabilities for {len(self.config.labels)} labels"
                f" {list(self.config.labels)}"
            )
        t_ns = int(t_ns)
        if self._last_t is not None and t_ns < self._last_t:
            raise ValueError(f"timestamps must not go back: {t_ns} after {self._last_t}")
        self._last_t = t_ns
        cfg = self.config
        best = int(np.argmax(p))
        label = cfg.labels[best]
        conf = float(p[best])

        # 1. Stop: a single confident window, never held back by anything.
        if label in self._stop and conf >= cfg.stop_threshold:
            held = self._accepted == label and self._fired_this_hold
            if held and not self._repeat_due(t_ns):
                return Verdict(t_ns, label, conf, label, label, None, True, "stop held")
            self._clear_history()
            self._accepted = label
            self._fired_this_hold = True
            self._last_fire_ns = t_ns
            self._last_hold_fire_ns = t_ns
            return Verdict(t_ns, label, conf, label, label, label, True, "stop")

        # 2. Rejection and 3. vote.
        self._votes.append(best if conf >= cfg.threshold else None)
        self._confs.append(conf)
        result, p_result = self._vote()

        # 4. Counter.
        if result is None:
            self._end_hold()
            self._run_label, self._run_length = None, 0
            reason = "rejected" if conf < cfg.threshold else "no majority"
            return Verdict(t_ns, label, conf, None, None, None, False, reason)
        if result == self._run_label:
            self._run_length += 1
        else:
            self._end_hold()
            self._run_label, self._run_length, self._run_start = result, 1, t_ns
        if result in self._stop:
            # A stop that won the vote but not the single-window test: never a motion command.
            return Verdict(t_ns, label, conf, result, None, None, False, "weak stop")
        needed = gamma_for(p_result, cfg.ci_alpha, cfg.ci_max) if cfg.ci_counter else 1
        if self._run_length < needed:
            return Verdict(
                t_ns, label, conf, result, None, None, False,
                f"counting {self._run_length}/{needed}",
            )
        self._accepted = result

        # 5. Rest.
        if result in self._rest:
            return Verdict(t_ns, label, conf, result, result, None, False, "rest")

        # 6. Hold, repeat, refractory.
        if cfg.require_agreement and (label != result or conf < cfg.threshold):
            return Verdict(t_ns, label, conf, result, result, None, False, "newest disagrees")
        if not self._fired_this_hold and t_ns - self._run_start < self._min_hold_ns:
            return Verdict(t_ns, label, conf, result, result, None, False, "onset hold")
        if self._refractory_ns and self._last_fire_ns is not None and (
            t_ns - self._last_fire_ns < self._refractory_ns
        ):
            return Verdict(t_ns, label, conf, result, result, None, False, "refractory")
        if not self._fired_this_hold:
            reason = "accepted"
        elif self._repeat_due(t_ns):
            reason = "repeat"
        else:
            return Verdict(t_ns, label, conf, result, result, None, False, "held")
        self._fired_this_hold = True
        self._last_fire_ns = t_ns
        self._last_hold_fire_ns = t_ns
        return Verdict(t_ns, label, conf, result, result, result, False, reason)

    def _repeat_due(self, t_ns: int) -> bool:
        last = self._last_hold_fire_ns
        return self._repeat_ns > 0 and (last is None or t_ns - last >= self._repeat_ns)

    def _vote(self) -> tuple[str | None, float]:
        counts: dict[int, int] = {}
        for v in self._votes:
            if v is not None:
                counts[v] = counts.get(v, 0) + 1
        if not counts:
            return None, 0.0
        winner, n = max(counts.items(), key=lambda kv: (kv[1], -kv[0]))
        # A strict majority of the whole vote window, so the first windows after a change
        # cannot win on their own.
        if 2 * n <= self.config.vote_window:
            return None, 0.0
        # p_g: mean probability of the winner over the windows that voted for it.
        # A window that voted for the winner had it as its top class, so its probability of
        # the winner is its top probability. Plain floats: a numpy mean of a 5-element list
        # costs more than the whole vote on a cold cache.
        total = 0.0
        for v, conf in zip(self._votes, self._confs, strict=True):
            if v == winner:
                total += conf
        return self.config.labels[winner], total / n

    def _end_hold(self) -> None:
        self._accepted = None
        self._fired_this_hold = False
        self._last_hold_fire_ns = None

    def _clear_history(self) -> None:
        self._votes.clear()
        self._confs.clear()
        self._run_label, self._run_length = None, 0
        self._end_hold()


@dataclass(frozen=True)
class DecisionSettings:
    """A profile's ``[decision]`` table; see ``DecisionConfig`` for the why of each field.

    It lives beside the layer it configures so that every caller (``edge-run``, the
    evaluators in ``export``) reads the same table the same way.
    """

    labels: tuple[str, ...] = ()  # empty: the map preset's labels (then the model's)
    threshold: float = 0.6
    vote_window: int = 5
    ci_counter: bool = True
    ci_alpha: float = 0.05
    ci_max: int = 10
    rest: tuple[str, ...] = ("neutral",)
    stop_threshold: float = 0.8
    repeat_s: float = 0.5
    refractory_s: float = 0.175
    min_hold_s: float = 0.2
    require_agreement: bool = True
