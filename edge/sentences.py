"""Sentence commands from sequences of signs (the sign-sentence paper's language layer).

Pure and deterministic like ``edge.decision``: no clock, no threads, no device. It sits on top
of the decision layer and works with any recogniser whose labels a profile maps to sign
symbols (EMG gestures today, camera hand shapes later).

1. **Segmentation** (``Segmenter``). The input is the decision layer's accepted gesture of
   every window. A gesture is a sign once the layer has accepted it (it passed the confidence
   interval counter, gamma = min{gamma : (1 - p)^gamma <= P}, P = ``ci_alpha`` = 0.05,
   ``edge.decision.gamma_for``) *and* fires or holds it (past the onset hold, the newest
   window agreeing): the reasons "accepted", "held", "repeat", "refractory"; and once it has
   been held ``min_sign_s``. An accepted label the profile maps to no sign and not to rest is
   the unreadable sign ``UNKNOWN`` ("?"). A sentence starts with the first sign after rest
   (rest stands in for the paper's "hand lowered"), and ends after ``end_rest_s`` without a
   sign (a gesture held shorter than ``min_sign_s`` is none and does not keep the sentence
   open), at once on the explicit end sign (if the profile has one), or when it grows longer
   than ``max_signs``. A held sign counts once, and so does a sign re-accepted after a
   flicker: no code has the same sign twice in a row (``Codebook`` refuses one), so a
   doubled sign can only be a hold.
2. **Word correction** (``Corrector``). The observed sequence w is corrected to
   argmax_c P(c) P(w | c). P(w | c) is a pair hidden Markov model (``SignChannel``): each code
   sign is recognised as sign s with the recogniser's confusion probability (so a likely
   confusion costs less than an unlikely one), or deleted; a sign can be inserted. P(c) comes
   from the interaction state (``Codebook.prior``). One more hypothesis, "none of these"
   (a garbled sequence; uniformly random signs), competes with the commands.
3. **Verification.** Below ``posterior_threshold``, or when the runner-up is within
   ``min_ratio`` of the best, the answer is a request to repeat, never a guess.
4. **Output** (``SentenceEvent``): one record per sentence, JSON-ready for the events topic and
   the ``--events`` file. ``SentenceSink`` adapts the layer to the pipeline's ``CommandSink``.

``replay_sentences`` (or ``replay_verdicts``) + ``score_sentences`` are the evaluator behind
``edge-eval --pipeline sentences`` (``export.sentences_eval``): sentence accuracy, repeat rate
and wrong-command rate on top of per-sign accuracy.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge.commands import Command, Stop
from edge.decision import Decision, DecisionConfig, Verdict
from edge.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the edge group installs tomli on 3.10
    import tomli as tomllib

NS_PER_S = 1_000_000_000
SOURCES = ("paper", "assigned")
#: The pentomino codes follow the paper's rule: an ordered pair of two different signs.
PENTOMINO_GROUP = "pentomino"


# ---- codebook and interaction graph ---------------------------------------------------------


@dataclass(frozen=True)
class SentenceCommand:
    """One command of the codebook: its sign sequence, level and where the code comes from."""

    name: str
    text: str
    signs: tuple[str, ...]
    level: int
    group: str
    source: str
    #: Interaction state after the command is understood (None: stay in the current state).
    then: str | None
    #: The robot's spoken answer (optional speech; also in the event record).
    say: str


@dataclass(frozen=True)
class InteractionState:
    """Which commands are expected in one state, with their prior P(c | state) (sum 1)."""

    name: str
    prior: Mapping[str, float]


@dataclass(frozen=True)
class Codebook:
    """Commands and the interaction graph of one codebook file (see ``load_codebook``)."""

    symbols: tuple[str, ...]
    commands: Mapping[str, SentenceCommand]
    states: Mapping[str, InteractionState]
    initial_state: str
    path: Path | None = None

    def prior(self, state: str) -> Mapping[str, float]:
        """P(c | state) over the commands expected in ``state`` (others have prior 0)."""
        return self._state(state).prior

    def next_state(self, state: str, command: str) -> str:
        """The state after ``command`` was understood in ``state``."""
        self._state(state)
        then = self.commands[command].then
        return state if then is None else then

    def by_code(self, signs: Sequence[str]) -> SentenceCommand | None:
        for c in self.commands.values():
            if c.signs == tuple(signs):
                return c
        return None

    @property
    def max_length(self) -> int:
        return max(len(c.signs) for c in self.commands.values())

    def _state(self, state: str) -> InteractionState:
        try:
            return self.states[state]
        except KeyError:
            raise ConfigError(f"codebook {self.path}: no interaction state {state!r};"
                              f" states: {sorted(self.states)}") from None


def _check_keys(where: str, table: Mapping[str, Any], allowed: set[str],
                required: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown field {unknown[0]!r}; allowed: {sorted(allowed)}")
    missing = sorted(required - set(table))
    if missing:
        raise ConfigError(f"{where}: missing required field {missing[0]!r}")


def _string(where: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where} = {value!r}; allowed: a non-empty string")
    return value


def codebook_from_dict(doc: Mapping[str, Any], path: Path | None = None) -> Codebook:
    """Validate a parsed codebook; ``ConfigError`` names the file, the field and the value."""
    where = f"codebook {path}" if path else "codebook"
    _check_keys(where, doc, {"symbols", "initial_state", "command", "state"},
                {"symbols", "initial_state", "command", "state"})
    raw_symbols = doc["symbols"]
    if not isinstance(raw_symbols, list) or not raw_symbols:
        raise ConfigError(f"{where}: symbols = {raw_symbols!r}; allowed: a non-empty list of "
                          f"sign names")
    symbols = tuple(_string(f"{where}: symbols[{i}]", s) for i, s in enumerate(raw_symbols))
    if len(set(symbols)) != len(symbols):
        raise ConfigError(f"{where}: symbols {list(symbols)} has duplicates")

    raw_commands = doc["command"]
    if not isinstance(raw_commands, list) or not raw_commands:
        raise ConfigError(f"{where}: needs at least one [[command]] table")
    commands: dict[str, SentenceCommand] = {}
    codes: dict[tuple[str, ...], str] = {}
    for i, raw in enumerate(raw_commands):
        at = f"{where}: command[{i}]"
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{at} must be a table")
        _check_keys(at, raw, {"name", "text", "signs", "level", "group", "source", "then",
                              "say"}, {"name", "signs", "level", "source"})
        name = _string(f"{at}.name", raw["name"])
        at = f"{where}: command {name!r}"
        if name in commands:
            raise ConfigError(f"{at} is defined twice; command names must be unique")
        signs_raw = raw["signs"]
        if not isinstance(signs_raw, list) or not signs_raw:
            raise ConfigError(f"{at}: signs = {signs_raw!r}; allowed: a non-empty list")
        signs = tuple(str(s) if isinstance(s, int) and not isinstance(s, bool) else s
                      for s in signs_raw)
        bad = [s for s in signs if s not in symbols]
        if bad:
            raise ConfigError(f"{at}: signs {list(signs)} use {bad!r}, not a sign of this "
                              f"codebook; allowed: {list(symbols)}")
        for a, b in zip(signs, signs[1:], strict=False):
            if a == b:
                # A held sign counts once, so a doubled sign could never be told from a hold.
                raise ConfigError(f"{at}: signs {list(signs)} repeat sign {a!r} twice in a "
                                  f"row; a held sign counts once, so no code may do that")
        level = raw["level"]
        if level not in (1, 2) or isinstance(level, bool):
            raise ConfigError(f"{at}: level = {level!r}; allowed: 1 (a word) or 2 (a sentence)")
        if (level == 1) != (len(signs) == 1) or len(signs) > 3:
            raise ConfigError(f"{at}: level {level} with {len(signs)} signs {list(signs)};"
                              f" level 1 is one sign, level 2 two or three")
        group = _string(f"{at}.group", raw.get("group", name))
        if group == PENTOMINO_GROUP and len(signs) != 2:
            raise ConfigError(f"{at}: a pentomino is named by an ordered pair of different "
                              f"signs (the paper's rule), got {list(signs)}")
        source = raw["source"]
        if source not in SOURCES:
            raise ConfigError(f"{at}: source = {source!r}; allowed: {list(SOURCES)}")
        if signs in codes:
            raise ConfigError(f"{at}: signs {list(signs)} are already the code of "
                              f"{codes[signs]!r}; every code must be unique")
        codes[signs] = name
        then = raw.get("then")
        commands[name] = SentenceCommand(
            name=name, text=_string(f"{at}.text", raw.get("text", name)), signs=signs,
            level=level, group=group, source=source,
            then=None if then is None else _string(f"{at}.then", then),
            say=str(raw.get("say", "")))

    raw_states = doc["state"]
    if not isinstance(raw_states, Mapping) or not raw_states:
        raise ConfigError(f"{where}: needs at least one [state.<name>] table")
    groups: dict[str, list[str]] = {}
    for c in commands.values():
        groups.setdefault(c.group, []).append(c.name)
    states: dict[str, InteractionState] = {}
    for sname, raw in raw_states.items():
        at = f"{where}: state {sname!r}"
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{at} must be a table")
        _check_keys(at, raw, {"expects", "weights"}, {"expects"})
        expects = raw["expects"]
        if not isinstance(expects, list) or not expects:
            raise ConfigError(f"{at}: expects = {expects!r}; allowed: a non-empty list of "
                              f"command names or groups")
        weights: dict[str, float] = {}
        for item in expects:
            names = [item] if item in commands else groups.get(item)
            if names is None:
                raise ConfigError(f"{at}: expects {item!r}, which is neither a command nor a "
                                  f"group; commands: {sorted(commands)}, groups: {sorted(groups)}")
            for n in names:
                weights[n] = 1.0
        raw_w = raw.get("weights", {})
        if not isinstance(raw_w, Mapping):
            raise ConfigError(f"{at}: weights must be a table of command = weight")
        for n, w in raw_w.items():
            if n not in weights:
                raise ConfigError(f"{at}: weights names {n!r}, which the state does not expect;"
                                  f" expected: {sorted(weights)}")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not (
                    math.isfinite(w) and w > 0):
                raise ConfigError(f"{at}: weights.{n} = {w!r}; allowed: a number > 0")
            weights[n] = float(w)
        total = sum(weights.values())
        states[sname] = InteractionState(sname, {n: w / total for n, w in weights.items()})
    for c in commands.values():
        if c.then is not None and c.then not in states:
            raise ConfigError(f"{where}: command {c.name!r} then = {c.then!r}, not a state;"
                              f" states: {sorted(states)}")
    initial = doc["initial_state"]
    if initial not in states:
        raise ConfigError(f"{where}: initial_state = {initial!r}; allowed: {sorted(states)}")
    return Codebook(symbols, commands, states, initial, path)


def load_codebook(path: str | Path) -> Codebook:
    """Read and validate a codebook TOML file (format: ``profiles/sentences/codebook.toml``)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read codebook {path}: {exc.strerror}; check the path") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"codebook {path} is not valid TOML: {exc}") from None
    return codebook_from_dict(doc, path)


# ---- the recogniser as a noisy channel -----------------------------------------------------


@dataclass(frozen=True)
class Confusion:
    """A recogniser's confusion counts ``[true, predicted]`` over its ``labels``."""

    labels: tuple[str, ...]
    counts: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.counts, dtype=np.float64)
        n = len(self.labels)
        if c.shape != (n, n) or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise ConfigError(f"confusion {self.source or ''}: counts of shape {c.shape} for "
                              f"{n} labels {list(self.labels)}; need {n}x{n} counts >= 0")
        object.__setattr__(self, "counts", c)

    @classmethod
    def from_predictions(cls, y_true: Sequence[int] | np.ndarray,
                         y_pred: Sequence[int] | np.ndarray, labels: Sequence[str],
                         source: str = "") -> Confusion:
        """Count true/predicted class indices (e.g. ``edge-eval`` windows) into a matrix."""
        n = len(labels)
        counts = np.zeros((n, n), dtype=np.float64)
        np.add.at(counts, (np.asarray(y_true, int), np.asarray(y_pred, int)), 1.0)
        return cls(tuple(labels), counts, source)

    def to_json(self) -> dict[str, Any]:
        return {"labels": list(self.labels), "counts": self.counts.astype(int).tolist(),
                "source": self.source}

    @classmethod
    def from_json(cls, doc: Mapping[str, Any], source: str = "") -> Confusion:
        try:
            return cls(tuple(doc["labels"]), np.asarray(doc["counts"], dtype=np.float64),
                       str(doc.get("source", source)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"confusion {source}: expected {{'labels': [...], 'counts': "
                              f"[[...]]}} ({exc})") from None


#: The observed symbol of an accepted gesture that is neither a sign nor rest (e.g. a hand
#: open where the profile has no end sign): something was signed, but no sign was read.
UNKNOWN = "?"


class SignChannel:
    """P(observed signs | code): substitutions, insertions and deletions (a pair HMM).

    ``substitution[i, j]`` = P(observed symbol j | sign i was made and not deleted), over the
    signs and then ``UNKNOWN``; rows sum to 1. Each code sign is deleted with
    ``deletion_p``; before each observed symbol one more is inserted with ``insertion_p``
    (uniform over the observable symbols).
    """

    def __init__(self, symbols: Sequence[str], substitution: np.ndarray,
                 insertion_p: float, deletion_p: float) -> None:
        k = len(symbols)
        s = np.asarray(substitution, dtype=np.float64)
        if s.shape != (k, k + 1) or np.any(s <= 0) or not np.allclose(s.sum(axis=1), 1.0):
            raise ConfigError(f"substitution matrix of shape {s.shape} for signs {list(symbols)}"
                              f"; need {k}x{k + 1} positive rows summing to 1")
        for name, p in (("insertion_p", insertion_p), ("deletion_p", deletion_p)):
            if not 0.0 < p < 0.5:
                raise ConfigError(f"sentences.{name} = {p}; allowed: a probability in (0, 0.5)")
        self.symbols = tuple(symbols)
        self.index = {sym: i for i, sym in enumerate((*self.symbols, UNKNOWN))}
        self.substitution = s
        self.insertion_p = insertion_p
        self.deletion_p = deletion_p

    @classmethod
    def from_confusion(cls, confusion: Confusion, sign_of: Mapping[str, str],
                       symbols: Sequence[str], insertion_p: float, deletion_p: float,
                       pseudo_count: float = 1.0, rest: Sequence[str] = (),
                       power: float = 1.0) -> SignChannel:
        """Substitutions from the recogniser's confusion counts, mapped to signs.

        Rows are the labels mapped to signs; a prediction of another sign's label is that
        substitution, of a label that is neither a sign nor ``rest`` is ``UNKNOWN``, and of
        rest is not counted (a sign read as rest is a deletion, which ``deletion_p`` models).
        ``pseudo_count`` is added to every cell so a confusion never seen in the data is
        unlikely, not impossible. Rows are raised to ``power`` before normalising: a sign is
        the decision layer's vote and counter over many windows, so it is read wrong less
        often than a single window is (``power`` > 1 sharpens the window counts).
        """
        if not (math.isfinite(power) and power > 0):
            raise ConfigError(f"sentences.confusion_power = {power}; allowed: a number > 0")
        if pseudo_count <= 0:
            raise ConfigError(f"sentences.confusion_pseudo_count = {pseudo_count}; allowed: > 0")
        k = len(symbols)
        pos = {sym: i for i, sym in enumerate(symbols)}
        missing = [sym for sym in symbols if sym not in sign_of.values()]
        if missing:
            raise ConfigError(f"signs {missing} have no recogniser label; map one to each")
        unknown = [lb for lb in (*sign_of, *rest) if lb not in confusion.labels]
        if unknown:
            raise ConfigError(f"labels {unknown} are not in the confusion matrix's labels "
                              f"{list(confusion.labels)} ({confusion.source})")
        counts = np.zeros((k, k + 1))
        for ti, lt in enumerate(confusion.labels):
            if lt not in sign_of or sign_of[lt] not in pos:
                continue
            for pi, lp in enumerate(confusion.labels):
                if lp in rest:
                    continue
                col = pos[sign_of[lp]] if lp in sign_of and sign_of[lp] in pos else k
                counts[pos[sign_of[lt]], col] += confusion.counts[ti, pi]
        counts = (counts + pseudo_count) / (counts.sum(axis=1, keepdims=True) + pseudo_count)
        counts = counts ** power
        return cls(symbols, counts / counts.sum(axis=1, keepdims=True), insertion_p, deletion_p)

    @classmethod
    def uniform(cls, symbols: Sequence[str], accuracy: float, insertion_p: float,
                deletion_p: float) -> SignChannel:
        """Every sign right with ``accuracy``, every other observable symbol equally likely."""
        k = len(symbols)
        if k < 2 or not 0.0 < accuracy < 1.0:
            raise ConfigError(f"sentences.default_accuracy = {accuracy}; allowed: (0, 1)")
        s = np.full((k, k + 1), (1.0 - accuracy) / k)
        s[np.arange(k), np.arange(k)] = accuracy
        return cls(symbols, s, insertion_p, deletion_p)

    def likelihood(self, observed: Sequence[str], code: Sequence[str]) -> float:
        """P(observed | code), summed over every alignment (forward algorithm)."""
        w = [self.index[sym] for sym in observed]
        c = [self.index[sym] for sym in code]
        ins = self.insertion_p / len(self.index)
        keep = 1.0 - self.deletion_p
        f = np.zeros((len(w) + 1, len(c) + 1))
        f[0, 0] = 1.0
        for i in range(len(w) + 1):
            for j in range(len(c) + 1):
                if i == 0 and j == 0:
                    continue
                total = 0.0
                if i and j:
                    total += f[i - 1, j - 1] * keep * self.substitution[c[j - 1], w[i - 1]]
                if j:
                    total += f[i, j - 1] * self.deletion_p
                if i:
                    total += f[i - 1, j] * ins
                f[i, j] = total
        # No insertion after the last observed symbol: the sentence ended there.
        return float(f[len(w), len(c)] * (1.0 - self.insertion_p))

    def garbage_likelihood(self, observed: Sequence[str]) -> float:
        """P(observed | none of the commands): uniformly random observable symbols."""
        return float((1.0 / len(self.index)) ** len(observed))


# ---- correction and verification ----------------------------------------------------------


@dataclass(frozen=True)
class Correction:
    """The corrector's answer: the best command (None: repeat) and the top candidates."""

    command: str | None
    posterior: float
    candidates: tuple[tuple[str, float], ...]
    repeat: bool
    reason: str


class Corrector:
    """argmax_c P(c | state) P(w | c), or a request to repeat; see the module docstring."""

    def __init__(self, codebook: Codebook, channel: SignChannel, *,
                 posterior_threshold: float, min_ratio: float, garbage_prior: float) -> None:
        if set(channel.symbols) != set(codebook.symbols):
            raise ConfigError(f"sign channel symbols {list(channel.symbols)} differ from the "
                              f"codebook's {list(codebook.symbols)}")
        self.codebook = codebook
        self.channel = channel
        self.posterior_threshold = posterior_threshold
        self.min_ratio = min_ratio
        self.garbage_prior = garbage_prior

    def correct(self, signs: Sequence[str], state: str) -> Correction:
        """Decode one observed sign sequence in interaction ``state``. Never blocks; O(n m c)."""
        prior = self.codebook.prior(state)
        if not signs:
            return Correction(None, 0.0, (), True, "no sign")
        scores = {name: (1.0 - self.garbage_prior) * p
                  * self.channel.likelihood(signs, self.codebook.commands[name].signs)
                  for name, p in prior.items()}
        garbage = self.garbage_prior * self.channel.garbage_likelihood(signs)
        total = sum(scores.values()) + garbage
        ranked = sorted(((n, s / total) for n, s in scores.items()), key=lambda x: -x[1])
        top = tuple((n, round(p, 4)) for n, p in ranked[:3])
        best, p_best = ranked[0]
        if p_best < self.posterior_threshold:
            return Correction(None, p_best, top, True,
                              f"posterior {p_best:.2f} < {self.posterior_threshold}")
        if len(ranked) > 1 and ranked[1][1] * self.min_ratio > p_best:
            return Correction(None, p_best, top, True,
                              f"{best} and {ranked[1][0]} too close")
        return Correction(best, p_best, top, False, "understood")


# ---- segmentation --------------------------------------------------------------------------


@dataclass(frozen=True)
class ObservedSentence:
    """The signs of one segmented sentence, with the probability each was accepted with."""

    t_start_ns: int
    t_end_ns: int
    signs: tuple[str, ...]
    confidences: tuple[float, ...]
    ended_by: str  # "rest", "end sign", "length" or "finish"


class Segmenter:
    """Cuts the stream of accepted signs into sentences; see the module docstring.

    ``update`` takes, per window, the sign symbol the decision layer holds (None for no sign:
    rest or nothing accepted), whether that window is an accepted rest, and whether it is the
    end sign. A gesture held shorter than ``min_sign_s`` is no sign: it neither enters the
    sentence nor keeps the sentence open (only a sign that counts restarts the ``end_rest_s``
    clock), so a twitch during the rest after a sentence cannot join it to the next one.
    """

    def __init__(self, end_rest_s: float, max_signs: int, min_sign_s: float = 0.0) -> None:
        self.end_rest_ns = round(end_rest_s * NS_PER_S)
        self.min_sign_ns = round(min_sign_s * NS_PER_S)
        self.max_signs = max_signs
        self.reset()

    def reset(self) -> None:
        self._signs: list[str] = []
        self._conf: list[float] = []
        self._start_ns = 0
        self._last_sign_ns = 0
        self._held: str | None = None
        self._held_since_ns = 0
        self._held_counted = False
        # A sentence starts with the first sign *after rest*; the stream starts at rest.
        self._armed = True

    @property
    def in_sentence(self) -> bool:
        return bool(self._signs)

    def update(self, t_ns: int, sign: str | None, confidence: float, *, rest: bool = False,
               end: bool = False) -> ObservedSentence | None:
        """One window; returns the sentence this window ended, if any. Never blocks."""
        if end:
            self._held = None
            if self._signs:
                self._armed = False  # the next sentence waits for the hand to go down
                return self._close(t_ns, "end sign")
            return None
        if sign is None and rest:
            # Rest ends a hold; an uncertain window (nothing accepted) does not: a flicker in
            # the middle of a held sign must not make it count twice or start its hold anew.
            self._held = None
            self._armed = True
        if sign is not None and sign != self._held:
            self._held, self._held_since_ns, self._held_counted = sign, t_ns, False
        if sign is None or t_ns - self._held_since_ns < self.min_sign_ns:
            # No sign (yet): rest, an uncertain window, or a hold shorter than min_sign_s (a
            # transition between two gestures, or a twitch at rest). Replayed real EMG has
            # 0.1-0.3 s bursts of a gesture inside neutral recordings; when they restarted the
            # clock, 2 s of rest did not end the sentence and the next one joined it.
            if self._signs and t_ns - self._last_sign_ns >= self.end_rest_ns:
                self._armed = True
                return self._close(t_ns, "rest")
            return None
        self._last_sign_ns = t_ns
        if self._held_counted:
            return None
        self._held_counted = True
        if not self._signs:
            if not self._armed:
                return None
            self._start_ns = self._held_since_ns
        elif self._signs[-1] == sign:
            return None  # the same sign re-accepted after a flicker: still one hold
        self._signs.append(sign)
        self._conf.append(float(confidence))
        if len(self._signs) > self.max_signs:
            # Longer than any code allows: end it (it will ask to repeat) rather than grow.
            self._armed = False
            return self._close(t_ns, "length")
        return None

    def finish(self, t_ns: int) -> ObservedSentence | None:
        """End of the stream: close an open sentence."""
        return self._close(t_ns, "finish") if self._signs else None

    def _close(self, t_ns: int, why: str) -> ObservedSentence:
        out = ObservedSentence(self._start_ns, t_ns, tuple(self._signs), tuple(self._conf), why)
        self._signs, self._conf = [], []
        return out


# ---- the profile section and the layer ------------------------------------------------------


@dataclass(frozen=True)
class SentenceSettings:
    """The ``[sentences]`` table of a profile (typed like ``edge.config``'s sections).

    ``signs`` maps recogniser labels to the codebook's sign symbols; ``end`` is the label of
    the explicit end sign; ``rest`` the labels that are rest (empty: the decision table's).
    ``actions`` maps command names to a recogniser gesture whose mapped robot command the
    sentence sends through the ordinary command path (``[map]``); other commands are events.
    """

    codebook: str
    signs: dict[str, str]
    end: str | None = None
    rest: tuple[str, ...] = ()
    # Rest this long after the last sign ends the sentence (the paper's lowered hand). Longer
    # than a change between two signs (transition windows, ~0.1-0.3 s), short enough to wait.
    end_rest_s: float = 1.0
    # A sign counts once it has been held this long: a change between two gestures, or
    # from a gesture to rest, passes through windows that look like a third gesture for a
    # moment, and a deliberate sign is held longer than that.
    min_sign_s: float = 0.4
    # No code is longer than 3 signs; a longer sequence is garbled and ends early.
    max_signs: int = 4
    # JSON confusion counts of the recogniser ({"labels", "counts"}); None: default_accuracy.
    confusion: str | None = None
    confusion_pseudo_count: float = 1.0
    # Window confusions raised to this power (SignChannel.from_confusion): > 1 because a sign
    # is voted and counted over many windows.
    confusion_power: float = 1.0
    default_accuracy: float = 0.9
    insertion_p: float = 0.03
    deletion_p: float = 0.03
    # Below this posterior the robot asks to repeat: a wrong command moves a robot, a repeat
    # costs a few seconds.
    posterior_threshold: float = 0.8
    # The best candidate must be this many times likelier than the runner-up, else repeat.
    min_ratio: float = 4.0
    # Prior mass of "none of the commands" (a garbled sequence).
    garbage_prior: float = 0.05
    actions: dict[str, str] = field(default_factory=dict)
    # The sign gestures' own commands (``[map]``) do not reach the robot while spelling;
    # a stop always does.
    gesture_commands: bool = False
    speak: bool = False

    def __post_init__(self) -> None:
        for name in ("codebook",):
            _string(f"sentences.{name}", getattr(self, name))
        if not isinstance(self.signs, Mapping) or not self.signs:
            raise ConfigError(f"sentences.signs = {self.signs!r}; allowed: a table "
                              f"<recogniser label> = \"<sign>\"")
        for label, sign in self.signs.items():
            _string(f"sentences.signs.{label}", sign)
        if not (math.isfinite(self.min_sign_s) and 0.0 <= self.min_sign_s < self.end_rest_s):
            raise ConfigError(f"sentences.min_sign_s = {self.min_sign_s}; allowed: seconds in "
                              f"[0, end_rest_s = {self.end_rest_s})")
        for name in ("end_rest_s", "confusion_pseudo_count", "min_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"sentences.{name} = {value}; allowed: a number > 0")
        if self.min_ratio < 1.0:
            raise ConfigError(f"sentences.min_ratio = {self.min_ratio}; allowed: >= 1")
        for name in ("posterior_threshold", "garbage_prior", "default_accuracy"):
            value = getattr(self, name)
            if not 0.0 < value < 1.0:
                raise ConfigError(f"sentences.{name} = {value}; allowed: a probability in (0, 1)")
        if self.max_signs < 1:
            raise ConfigError(f"sentences.max_signs = {self.max_signs}; allowed: >= 1")
        if self.end is not None and self.end in self.signs:
            raise ConfigError(f"sentences.end = {self.end!r} is also mapped to a sign in "
                              f"sentences.signs; the end sign must be a label of its own")

    def check(self, labels: Sequence[str], codebook: Codebook,
              decision: DecisionConfig | None = None) -> None:
        """Check the section against the recogniser's labels, the codebook and the decision
        settings; ``ConfigError`` names the field and the allowed values."""
        labels = tuple(labels)
        named = list(self.signs) + list(self.rest) + ([self.end] if self.end else [])
        unknown = [x for x in named if x not in labels]
        if unknown:
            raise ConfigError(f"sentences names labels {unknown}, which the recogniser does not "
                              f"have; allowed: {list(labels)}")
        bad = sorted({s for s in self.signs.values() if s not in codebook.symbols})
        if bad:
            raise ConfigError(f"sentences.signs maps to {bad}, not signs of codebook "
                              f"{codebook.path}; allowed: {list(codebook.symbols)}")
        missing = [s for s in codebook.symbols if s not in self.signs.values()]
        if missing:
            raise ConfigError(f"codebook signs {missing} have no recogniser label in "
                              f"sentences.signs; every sign needs one")
        unknown_cmd = sorted(set(self.actions) - set(codebook.commands))
        if unknown_cmd:
            raise ConfigError(f"sentences.actions names {unknown_cmd}, not commands of "
                              f"{codebook.path}; allowed: {sorted(codebook.commands)}")
        if self.max_signs < codebook.max_length:
            raise ConfigError(f"sentences.max_signs = {self.max_signs} is shorter than the "
                              f"longest code ({codebook.max_length} signs)")
        if decision is not None and not decision.ci_counter:
            # The paper verifies every sign with the counter before it enters a sentence.
            raise ConfigError("decision.ci_counter = false, but sentences need every sign to "
                              "pass the confidence counter; set decision.ci_counter = true")

    def resolve(self, relative: str, base: Path | None) -> Path:
        p = Path(relative)
        return p if p.is_absolute() or base is None else base / p


def sentence_settings_from_dict(table: Mapping[str, Any]) -> SentenceSettings:
    """Build the ``[sentences]`` table; unknown fields and bad values are ``ConfigError``."""
    allowed = {f for f in SentenceSettings.__dataclass_fields__}
    _check_keys("[sentences]", table, allowed, {"codebook", "signs"})
    kwargs = dict(table)
    for name in ("rest",):
        if name in kwargs:
            if not isinstance(kwargs[name], list):
                raise ConfigError(f"sentences.{name} = {kwargs[name]!r}; allowed: a list")
            kwargs[name] = tuple(kwargs[name])
    for name in ("signs", "actions"):
        if name in kwargs and not isinstance(kwargs[name], Mapping):
            raise ConfigError(f"sentences.{name} = {kwargs[name]!r}; allowed: a table")
        if name in kwargs:
            kwargs[name] = dict(kwargs[name])
    for name, value in kwargs.items():
        default = SentenceSettings.__dataclass_fields__[name].default
        if isinstance(default, bool) and not isinstance(value, bool):
            raise ConfigError(f"sentences.{name} = {value!r}; allowed: true or false")
        if isinstance(default, float) and (isinstance(value, bool)
                                           or not isinstance(value, (int, float))):
            raise ConfigError(f"sentences.{name} = {value!r}; allowed: a number")
        if isinstance(default, float):
            kwargs[name] = float(value)
    return SentenceSettings(**kwargs)


@dataclass(frozen=True)
class SentenceEvent:
    """One sentence record, for the events topic and the ``--events`` JSONL (``to_json``)."""

    t_ns: int
    t_start_ns: int
    sentence: str | None
    text: str
    signs: tuple[str, ...]
    corrected: bool
    posterior: float
    candidates: tuple[tuple[str, float], ...]
    repeat: bool
    state: str
    next_state: str
    say: str
    ended_by: str
    reason: str

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["type"] = "sentence"
        d["signs"] = list(self.signs)
        d["posterior"] = round(self.posterior, 4)
        d["candidates"] = [{"sentence": n, "posterior": p} for n, p in self.candidates]
        return d

    def line(self) -> str:
        """A decision line for the run's output."""
        signs = " ".join(self.signs) or "-"
        if self.repeat:
            return f"sentence [{signs}] -> please repeat ({self.reason})"
        fix = " (corrected)" if self.corrected else ""
        return (f"sentence [{signs}] -> {self.sentence}{fix} p={self.posterior:.2f}"
                f"  state {self.state} -> {self.next_state}")


REPEAT_SAY = "Sorry, please repeat."


class SentenceLayer:
    """Accepted gestures in, sentence events out: segmentation, correction, dialogue state.

    Not thread-safe: one pipeline stage owns it. ``update`` never blocks.
    """

    def __init__(self, settings: SentenceSettings, codebook: Codebook, corrector: Corrector,
                 labels: Sequence[str], rest: Sequence[str] = ()) -> None:
        settings.check(labels, codebook)
        self.settings = settings
        self.codebook = codebook
        self.corrector = corrector
        self._rest = frozenset(settings.rest or rest)
        self.segmenter = Segmenter(settings.end_rest_s, settings.max_signs, settings.min_sign_s)
        self.state = codebook.initial_state

    def set_state(self, state: str) -> None:
        """Move the dialogue to ``state`` (e.g. the robot took the initiative and asked)."""
        self.codebook.prior(state)  # raises ConfigError for an unknown state
        self.state = state

    def update(self, t_ns: int, accepted: str | None, confidence: float) -> SentenceEvent | None:
        """One window's accepted label (``Verdict.accepted``); the event it ends, if any."""
        s = self.settings
        if accepted is not None and accepted == s.end:
            return self._feed(t_ns, None, confidence, rest=False, end=True)
        if accepted is None or accepted in self._rest:
            return self._feed(t_ns, None, confidence, rest=accepted is not None)
        return self._feed(t_ns, s.signs.get(accepted, UNKNOWN), confidence, rest=False)

    def _feed(self, t_ns: int, sign: str | None, confidence: float, *, rest: bool,
              end: bool = False) -> SentenceEvent | None:
        observed = self.segmenter.update(t_ns, sign, confidence, rest=rest, end=end)
        return None if observed is None else self.judge(observed)

    def update_decision(self, decision: Decision) -> SentenceEvent | None:
        """``update`` for a pipeline ``Decision`` (its ``accepted`` is ``Verdict.accepted``)."""
        return self.update(decision.t_ns, accepted_sign_label(decision.reason, decision.accepted),
                           decision.confidence)

    def update_verdict(self, verdict: Verdict) -> SentenceEvent | None:
        return self.update(verdict.t_ns, accepted_sign_label(verdict.reason, verdict.accepted),
                           verdict.confidence)

    def finish(self, t_ns: int) -> SentenceEvent | None:
        observed = self.segmenter.finish(t_ns)
        return None if observed is None else self.judge(observed)

    def judge(self, observed: ObservedSentence) -> SentenceEvent:
        """Correct and verify one observed sentence and advance the dialogue state."""
        state = self.state
        c = self.corrector.correct(observed.signs, state)
        if c.repeat or c.command is None:
            return SentenceEvent(observed.t_end_ns, observed.t_start_ns, None, "",
                                 observed.signs, False, c.posterior, c.candidates, True, state,
                                 state, REPEAT_SAY, observed.ended_by, c.reason)
        cmd = self.codebook.commands[c.command]
        self.state = self.codebook.next_state(state, cmd.name)
        return SentenceEvent(observed.t_end_ns, observed.t_start_ns, cmd.name, cmd.text,
                             observed.signs, cmd.signs != observed.signs, c.posterior,
                             c.candidates, False, state, self.state, cmd.say,
                             observed.ended_by, c.reason)


def build_layer(settings: SentenceSettings, labels: Sequence[str], *,
                base: Path | None = None, decision: DecisionConfig | None = None,
                confusion: Confusion | None = None) -> SentenceLayer:
    """Load the codebook (and confusion file) the settings name and build the layer.

    Relative paths resolve against ``base`` (the profile's folder). ``confusion`` overrides
    ``settings.confusion``. Reads files; raises ``ConfigError`` naming what is wrong.
    """
    codebook = load_codebook(settings.resolve(settings.codebook, base))
    settings.check(labels, codebook, decision)
    if confusion is None and settings.confusion is not None:
        path = settings.resolve(settings.confusion, base)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"sentences.confusion {path} cannot be read: {exc}") from None
        confusion = Confusion.from_json(doc, str(path))
    rest = settings.rest or (decision.rest if decision is not None else ())
    if confusion is not None:
        channel = SignChannel.from_confusion(confusion, settings.signs, codebook.symbols,
                                             settings.insertion_p, settings.deletion_p,
                                             settings.confusion_pseudo_count,
                                             settings.rest or rest, settings.confusion_power)
    else:
        channel = SignChannel.uniform(codebook.symbols, settings.default_accuracy,
                                      settings.insertion_p, settings.deletion_p)
    corrector = Corrector(codebook, channel, posterior_threshold=settings.posterior_threshold,
                          min_ratio=settings.min_ratio, garbage_prior=settings.garbage_prior)
    return SentenceLayer(settings, codebook, corrector, labels, rest)


# ---- the pipeline adapter -------------------------------------------------------------------


class CommandSink(Protocol):
    def send(self, decision: Decision) -> None: ...


#: Decision reasons (``edge.decision``) for which the accepted gesture is a sign of the
#: sentence: the layer fires it, or holds it and the newest window agrees ("refractory"
#: comes after the agreement and onset checks, so it too means a held sign). A gesture the
#: counter accepted but that is still in its onset hold ("onset hold") or that the newest
#: window contradicts ("newest disagrees") is not a sign yet: windows straddling a change
#: of gesture look like a third gesture for ~0.1-0.3 s, and the onset hold is what keeps
#: those transitions out (replayed real EMG showed them: a released fist read as radial
#: deviation for a moment).
_SIGN_REASONS = frozenset({"accepted", "repeat", "held", "refractory"})


def accepted_sign_label(reason: str, accepted: str | None) -> str | None:
    """The accepted label the sentence layer takes from a verdict with ``reason``: the held
    gesture for the firing reasons, the rest gesture for "rest", else None (no sign)."""
    if reason in _SIGN_REASONS or reason == "rest":
        return accepted
    return None


class SentenceSink:
    """A ``CommandSink`` that spells sentences from the decisions it is sent.

    Every decision goes on to ``inner`` (it is the watchdog's heartbeat), with its gesture
    command removed unless ``settings.gesture_commands`` (a stop always passes). A sentence
    event goes to ``on_event``; a command that ``settings.actions`` maps to a gesture goes to
    ``inner`` as a decision of its own, with the command ``command_for(gesture, t_ns)`` gives
    (the profile's ``GestureMapper.command``). ``send`` blocks as long as ``inner.send`` does.
    """

    def __init__(self, inner: CommandSink, layer: SentenceLayer, *,
                 on_event: Callable[[SentenceEvent], None] | None = None,
                 command_for: Callable[[str, int], Command | None] | None = None,
                 speaker: Speaker | None = None) -> None:
        self.inner = inner
        self.layer = layer
        self.on_event = on_event
        self.command_for = command_for
        self.speaker = speaker
        self.events: list[SentenceEvent] = []

    def send(self, decision: Decision) -> None:
        keep = self.layer.settings.gesture_commands or isinstance(decision.command, Stop)
        self.inner.send(decision if keep else replace(decision, command=None))
        event = self.layer.update_decision(decision)
        if event is not None:
            self._emit(event, decision)

    def finish(self, t_ns: int, *, act: bool = True) -> SentenceEvent | None:
        """Close a sentence still open at the end of the stream and report it.

        With ``act`` False its mapped robot command is not sent: at shutdown the robots are
        being stopped, and a sentence cut short by the stop must not move one afterwards.
        Blocks as long as ``inner.send`` does (``act``) or not at all.
        """
        event = self.layer.finish(t_ns)
        if event is not None:
            self._emit(event, None, act=act)
        return event

    def _emit(self, event: SentenceEvent, decision: Decision | None, *,
              act: bool = True) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)
        if self.speaker is not None and event.say:
            self.speaker.say(event.say)
        if not act:
            return
        gesture = self.layer.settings.actions.get(event.sentence or "")
        if gesture is None or self.command_for is None:
            return
        command = self.command_for(gesture, event.t_ns)
        if command is not None:
            stages = dict(decision.stage_ns) if decision is not None else {}
            self.inner.send(Decision(event.t_ns, f"sentence:{event.sentence}", event.posterior,
                                     command, stages, "sentence"))


class Speaker:
    """Optional speech through ``espeak-ng`` (the paper spoke through ROS sound_play).

    ``say`` starts the program and returns at once (it never waits for the speech); without
    ``espeak-ng`` on PATH, ``Speaker.find()`` returns None and nothing is spoken.
    """

    def __init__(self, program: str) -> None:
        self.program = program
        self._current: subprocess.Popen[bytes] | None = None

    @classmethod
    def find(cls) -> Speaker | None:
        program = shutil.which("espeak-ng")
        return None if program is None else cls(program)

    def say(self, text: str) -> None:
        if self._current is not None and self._current.poll() is None:
            self._current.terminate()  # a new answer replaces one still being spoken
        self._current = subprocess.Popen([self.program, text], stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL)


# ---- evaluation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ScriptedSentence:
    """One sentence of an evaluation script: the command spelled, in which state, and when
    (``t_start_ns`` .. ``t_end_ns``: its signs and the rest after them)."""

    command: str
    state: str
    t_start_ns: int
    t_end_ns: int


def _edit_distance(a: Sequence[str], b: Sequence[str]) -> int:
    d = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        prev, d[0] = d[0], i
        for j, y in enumerate(b, 1):
            prev, d[j] = d[j], min(d[j] + 1, d[j - 1] + 1, prev + (x != y))
    return d[len(b)]


def replay_sentences(t_ns: np.ndarray, probabilities: np.ndarray, layer: SentenceLayer,
                     decision: Any, script: Sequence[ScriptedSentence]) -> list[SentenceEvent]:
    """Run per-window probabilities through ``decision`` (a ``DecisionLayer``) and ``layer``.

    Before the first window of each scripted sentence the layer is put in the sentence's
    state, as the dialogue would have it. Returns every event. CPU only, no blocking.
    """
    return replay_verdicts((decision.update(t, p) for t, p in
                            zip(t_ns.tolist(), probabilities, strict=True)), layer, script)


def replay_verdicts(verdicts: Iterable[Verdict], layer: SentenceLayer,
                    script: Sequence[ScriptedSentence]) -> list[SentenceEvent]:
    """``replay_sentences`` from the decision layer's verdicts, which do not depend on the
    sentence settings: a settings sweep computes them once per person and replays only this."""
    events: list[SentenceEvent] = []
    starts = sorted(script, key=lambda s: s.t_start_ns)
    k = 0
    last_t: int | None = None
    for verdict in verdicts:
        last_t = verdict.t_ns
        while k < len(starts) and last_t >= starts[k].t_start_ns:
            if not layer.segmenter.in_sentence:
                layer.set_state(starts[k].state)
            k += 1
        event = layer.update_verdict(verdict)
        if event is not None:
            events.append(event)
    if last_t is not None:
        last = layer.finish(int(last_t))
        if last is not None:
            events.append(last)
    return events


def score_sentences(script: Sequence[ScriptedSentence], events: Sequence[SentenceEvent],
                    codebook: Codebook) -> dict[str, Any]:
    """Sentence accuracy, repeat rate, wrong-command rate, missed rate and sign accuracy.

    An event belongs to the scripted sentence whose interval holds its start. A sentence is
    *right* if its events are exactly its command, *wrong* if any of its events names another
    command (a wrong command reached the robot), *repeat* if the robot asked to repeat and
    nothing wrong was done, *missed* if it gave no event. Events outside every interval are
    counted as ``spurious`` (and a spurious command as ``spurious_commands``). Sign accuracy:
    1 - edit distance / code length of the first event's observed signs, summed over sentences.
    ``signs_right_rate``: sentences given as one event whose observed signs are exactly the
    code, i.e. every sign read right. It bounds what a layer that never guesses can reach;
    only word correction (a likely confusion undone) gets above it.
    """
    ordered = sorted(script, key=lambda s: s.t_start_ns)
    buckets: list[list[SentenceEvent]] = [[] for _ in ordered]
    spurious: list[SentenceEvent] = []
    for e in events:
        for i, s in enumerate(ordered):
            if s.t_start_ns <= e.t_start_ns < s.t_end_ns:
                buckets[i].append(e)
                break
        else:
            spurious.append(e)
    outcome = {"right": 0, "wrong": 0, "repeat": 0, "missed": 0}
    corrected_right = signs_right = 0
    sign_errors = sign_total = 0
    rows = []
    for s, evs in zip(ordered, buckets, strict=True):
        code = codebook.commands[s.command].signs
        sign_total += len(code)
        named = [e.sentence for e in evs if not e.repeat]
        if any(n != s.command for n in named):
            result = "wrong"
        elif named == [s.command]:
            result = "right"
            corrected_right += any(e.corrected for e in evs)
        elif evs:
            result = "repeat"
        else:
            result = "missed"
        outcome[result] += 1
        observed = evs[0].signs if evs else ()
        signs_right += len(evs) == 1 and observed == code
        sign_errors += min(len(code), _edit_distance(observed, code))
        rows.append({"command": s.command, "state": s.state, "result": result,
                     "events": [e.to_json() for e in evs]})
    n = len(ordered)
    rate = (lambda k: k / n) if n else (lambda k: float("nan"))
    return {
        "sentences": n,
        "sentence_accuracy": rate(outcome["right"]),
        "repeat_rate": rate(outcome["repeat"]),
        "wrong_command_rate": rate(outcome["wrong"]),
        "missed_rate": rate(outcome["missed"]),
        "corrected_right": corrected_right,
        "sign_accuracy": 1.0 - sign_errors / sign_total if sign_total else float("nan"),
        "signs_right_rate": rate(signs_right),
        "counts": outcome,
        "spurious": len(spurious),
        "spurious_commands": sum(not e.repeat for e in spurious),
        "rows": rows,
    }
