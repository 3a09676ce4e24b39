"""The decision layer: rejection, vote, confidence counter, rest, hold/repeat/refractory, stop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.decision import Decision, DecisionConfig, DecisionLayer, gamma_for
from edge.errors import ConfigError

LABELS = ("rest", "close", "open", "stop")
MS = 1_000_000
FRAME = 25 * MS  # one window every 5 samples at 200 Hz


def probs(label: str, p: float) -> np.ndarray:
    """A probability vector with ``p`` on ``label`` and the rest spread evenly."""
    out = np.full(len(LABELS), (1.0 - p) / (len(LABELS) - 1))
    out[LABELS.index(label)] = p
    return out


def layer(**kw: object) -> DecisionLayer:
    base: dict[str, object] = dict(
        labels=LABELS, rest=("rest",), stop=("stop",), threshold=0.6, vote_window=1,
        ci_counter=False, repeat_s=0.0, refractory_s=0.0,
    )
    base.update(kw)
    return DecisionLayer(DecisionConfig(**base))  # type: ignore[arg-type]


def run(d: DecisionLayer, seq: list[tuple[str, float]], t0: int = 0) -> list[str | None]:
    return [d.update(t0 + i * FRAME, probs(g, p)).fire for i, (g, p) in enumerate(seq)]


@pytest.mark.parametrize(
    ("p", "gamma"),
    [(0.95, 1), (0.99, 1), (1.0, 1), (0.9, 2), (0.8, 2), (0.7, 3), (0.6, 4), (0.5, 5), (0.3, 9)],
)
def test_gamma_matches_definition(p: float, gamma: int) -> None:
    assert gamma_for(p) == gamma


@given(st.floats(min_value=1e-3, max_value=1.0), st.floats(min_value=1e-3, max_value=0.5))
def test_gamma_is_the_smallest_n(p: float, alpha: float) -> None:
    n = gamma_for(p, alpha)
    assert (1 - p) ** n <= alpha * (1 + 1e-9)
    assert n == 1 or (1 - p) ** (n - 1) > alpha * (1 + 1e-9)


def test_gamma_of_zero_needs_a_cap() -> None:
    with pytest.raises(ValueError):
        gamma_for(0.0)
    assert gamma_for(0.0, cap=7) == 7


def test_rejection_below_threshold_fires_nothing() -> None:
    d = layer()
    assert run(d, [("close", 0.55)] * 10) == [None] * 10
    assert d.update(10 * FRAME, probs("close", 0.65)).fire == "close"


def test_rest_never_commands_even_when_certain() -> None:
    d = layer(repeat_s=0.1)
    verdicts = [d.update(i * FRAME, probs("rest", 1.0)) for i in range(50)]
    assert all(v.fire is None for v in verdicts)
    assert verdicts[-1].accepted == "rest" and verdicts[-1].reason == "rest"


def test_majority_vote_needs_strict_majority_of_the_window() -> None:
    d = layer(vote_window=5)
    # Two of five windows: no majority yet; the third makes it.
    fires = run(d, [("close", 0.9), ("close", 0.9), ("close", 0.9)])
    assert fires == [None, None, "close"]
    # Flicker between two classes never reaches a majority of 5.
    d = layer(vote_window=5)
    flicker = [("close", 0.9), ("open", 0.9), ("close", 0.5), ("open", 0.5)] * 5
    assert run(d, flicker) == [None] * 20


def test_vote_outvotes_a_single_wrong_window() -> None:
    d = layer(vote_window=3)
    fires = run(d, [("close", 0.9)] * 2 + [("open", 0.9)] + [("close", 0.9)])
    assert fires == [None, "close", None, None]  # held: no repeat configured
    assert d.holding == "close"


def test_ci_counter_waits_gamma_consecutive_results() -> None:
    d = layer(ci_counter=True)
    # p = 0.7 -> gamma = 3: fires on the third consecutive result.
    assert run(d, [("close", 0.7)] * 3) == [None, None, "close"]
    # p = 0.96 -> gamma = 1: at once.
    d = layer(ci_counter=True)
    assert run(d, [("open", 0.96)]) == ["open"]


def test_ci_counter_restarts_on_interruption() -> None:
    d = layer(ci_counter=True)
    seq = [("close", 0.7)] * 2 + [("close", 0.3)] + [("close", 0.7)] * 3
    assert run(d, seq) == [None, None, None, None, None, "close"]


def test_ci_counter_is_capped() -> None:
    d = layer(ci_counter=True, threshold=0.0, ci_max=4)
    # p = 0.3 would need 9 results; the cap accepts after 4.
    assert run(d, [("close", 0.3)] * 4)[-1] == "close"


def test_hold_repeats_at_the_set_rate() -> None:
    d = layer(repeat_s=0.1)  # every 4 frames of 25 ms
    fires = run(d, [("close", 0.9)] * 9)
    assert [i for i, f in enumerate(fires) if f] == [0, 4, 8]


def test_no_repeat_fires_once_per_hold() -> None:
    d = layer(repeat_s=0.0)
    fires = run(d, [("close", 0.9)] * 5 + [("rest", 0.9)] + [("close", 0.9)] * 3)
    assert fires == ["close", None, None, None, None, None, "close", None, None]


def test_refractory_period_delays_the_next_gesture() -> None:
    d = layer(refractory_s=0.175)  # 7 frames of 25 ms
    fires = run(d, [("close", 0.9)] + [("open", 0.9)] * 9)
    assert fires[0] == "close"
    assert [i for i, f in enumerate(fires) if f == "open"] == [7]


def test_onset_hold_lets_short_blips_pass() -> None:
    d = layer(min_hold_s=0.1)  # 4 frames of 25 ms
    # A 3-window blip of "open" between rests never fires; a held "close" fires after 100 ms.
    seq = [("rest", 0.9)] + [("open", 0.9)] * 3 + [("rest", 0.9)] + [("close", 0.9)] * 6
    fires = run(d, seq)
    assert [(i, f) for i, f in enumerate(fires) if f] == [(9, "close")]


def test_newest_window_must_agree_with_the_vote() -> None:
    seq = [("close", 0.9)] * 2 + [("open", 0.9)] + [("close", 0.9)]
    # Vote over 3 is "close" from the 2nd window; the 3rd window (open) holds the firing back.
    assert run(layer(vote_window=3, repeat_s=0.025, require_agreement=True), seq) == [
        None, "close", None, "close"]
    assert run(layer(vote_window=3, repeat_s=0.025, require_agreement=False), seq) == [
        None, "close", "close", "close"]


def test_stop_preempts_vote_counter_and_refractory() -> None:
    d = layer(vote_window=5, ci_counter=True, refractory_s=1.0)
    run(d, [("close", 0.9)] * 5)
    assert d.holding == "close"
    v = d.update(5 * FRAME, probs("stop", 0.85))
    assert v.fire == "stop" and v.is_stop
    assert d.holding == "stop"
    # The motion gesture that was held must be recognised afresh after the stop.
    assert run(d, [("close", 0.9)] * 2, t0=6 * FRAME) == [None, None]


def test_weak_stop_is_not_a_motion_command() -> None:
    d = layer(stop_threshold=0.9)
    verdicts = [d.update(i * FRAME, probs("stop", 0.8)) for i in range(10)]
    assert all(v.fire is None for v in verdicts)


def test_stop_held_repeats_only_at_the_repeat_rate() -> None:
    d = layer(repeat_s=0.1)
    fires = run(d, [("stop", 0.95)] * 9)
    assert [i for i, f in enumerate(fires) if f] == [0, 4, 8]


def test_time_must_not_go_back() -> None:
    d = layer()
    d.update(10, probs("rest", 0.9))
    with pytest.raises(ValueError, match="go back"):
        d.update(5, probs("rest", 0.9))


def test_wrong_probability_length_is_an_error() -> None:
    with pytest.raises(ValueError, match="4 labels"):
        layer().update(0, [0.5, 0.5])


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(threshold=1.5), "threshold"),
        (dict(vote_window=0), "vote_window"),
        (dict(rest=("nope",)), "rest"),
        (dict(stop=("rest",)), "both rest and stop"),
        (dict(refractory_s=-1.0), "refractory_s"),
    ],
)
def test_bad_config_names_the_field(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        layer(**kw)


def test_decision_latencies_follow_stage_order() -> None:
    dec = Decision(0, "close", 0.9, None, {"sample": 100, "acquired": 150, "sent": 400})
    assert dec.latencies_ns() == {"sample->acquired": 50, "acquired->sent": 250, "total": 300}


# ---- properties over random decision streams ----------------------------------------------

windows = st.lists(
    st.tuples(
        st.sampled_from(LABELS),
        st.floats(min_value=0.0, max_value=1.0),
        st.integers(min_value=0, max_value=60 * MS),
    ),
    max_size=120,
)
configs = st.fixed_dictionaries(
    dict(
        threshold=st.floats(0.3, 0.95),
        vote_window=st.integers(1, 7),
        ci_counter=st.booleans(),
        repeat_s=st.sampled_from([0.0, 0.05, 0.2, 0.5]),
        refractory_s=st.sampled_from([0.0, 0.05, 0.175, 0.5]),
        stop_threshold=st.floats(0.5, 0.99),
        min_hold_s=st.sampled_from([0.0, 0.1, 0.2]),
        require_agreement=st.booleans(),
    )
)


def stream(d: DecisionLayer, seq: list[tuple[str, float, int]]) -> list[tuple[int, object]]:
    t, out = 0, []
    for g, p, dt in seq:
        t += dt
        v = d.update(t, probs(g, p))
        out.append((t, v))
    return out


@settings(max_examples=200, deadline=None)
@given(configs, windows)
def test_deterministic_replay(cfg: dict[str, object], seq: list[tuple[str, float, int]]) -> None:
    a = stream(layer(**cfg), seq)
    b = stream(layer(**cfg), seq)
    assert a == b


@settings(max_examples=200, deadline=None)
@given(configs, windows)
def test_stream_properties(cfg: dict[str, object], seq: list[tuple[str, float, int]]) -> None:
    d = layer(**cfg)
    refractory_ns = round(float(cfg["refractory_s"]) * 1e9)  # type: ignore[arg-type]
    last_any: int | None = None
    for t, v in stream(d, seq):
        assert v.fire != "rest"  # rest never commands
        if v.fire is None:
            continue
        if v.fire == "stop":
            # A stop fires only on a confident stop window.
            assert v.label == "stop" and v.confidence >= cfg["stop_threshold"]
        else:
            # Motion: never inside the refractory period of any earlier firing.
            assert v.confidence >= 0.0 and v.result == v.fire
            if last_any is not None:
                assert t - last_any >= refractory_ns
        last_any = t


@settings(max_examples=200, deadline=None)
@given(configs, windows, st.floats(0.0, 1.0))
def test_confident_stop_always_fires_unless_already_held(
    cfg: dict[str, object], seq: list[tuple[str, float, int]], p: float
) -> None:
    d = layer(**cfg)
    out = stream(d, seq)
    t = (out[-1][0] if out else 0) + FRAME
    held = d.holding == "stop"
    v = d.update(t, probs("stop", p))
    if p >= float(cfg["stop_threshold"]) and not held:  # type: ignore[arg-type]
        assert v.fire == "stop"
    if p < float(cfg["stop_threshold"]):  # type: ignore[arg-type]
        assert v.fire is None or v.fire != "stop"


@settings(max_examples=200, deadline=None)
@given(configs, st.lists(st.floats(0.0, 1.0), max_size=60))
def test_motion_needs_gamma_consecutive_results(cfg: dict[str, object], ps: list[float]) -> None:
    cfg = dict(cfg, vote_window=1, ci_counter=True)
    d = layer(**cfg)
    run_len = 0
    for i, p in enumerate(ps):
        v = d.update(i * FRAME, probs("close", p))
        run_len = run_len + 1 if p >= float(cfg["threshold"]) else 0  # type: ignore[arg-type]
        if v.fire == "close":
            assert run_len >= min(gamma_for(p, 0.05), 10)
            assert not math.isnan(v.confidence)
