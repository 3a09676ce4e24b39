import threading

import numpy as np
import pytest

from edge.errors import ConfigError, DataOverwrittenError
from edge.ringbuffer import SampleRing


def test_latest_returns_newest_in_order_across_wrap():
    ring = SampleRing(capacity=10, channels=2)
    for i in range(25):
        ring.write(np.array([i, -i], dtype=np.int16), t_ns=1000 + i)
    w = ring.latest(4)
    assert w.first_index == 21
    assert w.data[:, 0].tolist() == [21, 22, 23, 24]
    assert w.t_ns.tolist() == [1021, 1022, 1023, 1024]
    assert ring.head == 25 and ring.oldest == 15


def test_block_write_longer_than_capacity_keeps_newest():
    ring = SampleRing(capacity=4, channels=1)
    first = ring.write(np.arange(10, dtype=np.int16).reshape(-1, 1), np.arange(10))
    assert first == 0 and ring.head == 10
    assert ring.latest(4).data[:, 0].tolist() == [6, 7, 8, 9]


def test_read_refuses_overwritten_and_future_samples():
    ring = SampleRing(capacity=5, channels=1)
    ring.write(np.arange(8, dtype=np.int16).reshape(-1, 1), np.arange(8))
    assert ring.read(3, 5).data[:, 0].tolist() == [3, 4, 5, 6, 7]
    with pytest.raises(DataOverwrittenError, match="oldest held is 3"):
        ring.read(2, 2)
    with pytest.raises(ValueError, match="only 8 written"):
        ring.read(6, 3)


def test_gaps_recorded_where_they_happened():
    ring = SampleRing(capacity=100, channels=1)
    ring.write(np.zeros((4, 1), np.int16), np.arange(4))
    ring.mark_gap(2, t_ns=99)
    ring.write(np.zeros((2, 1), np.int16), np.arange(2))
    (gap,) = ring.gaps()
    assert (gap.index, gap.lost, gap.t_ns) == (4, 2, 99)
    assert ring.lost_total == 2
    assert ring.gaps(since=5) == []


def test_wait_for_wakes_on_write_and_times_out():
    ring = SampleRing(capacity=16, channels=1)
    assert ring.wait_for(0, timeout_s=0.01) is False
    got = []
    t = threading.Thread(target=lambda: got.append(ring.wait_for(2, timeout_s=5)))
    t.start()
    ring.write(np.zeros((3, 1), np.int16), np.arange(3))
    t.join(5)
    assert got == [True]


def test_concurrent_reader_sees_consistent_windows():
    ring = SampleRing(capacity=64, channels=8)
    stop = threading.Event()
    bad = []

    def reader():
        while not stop.is_set():
            w = ring.latest(52)
            if len(w.data) and not np.all(w.data[:, 0] == w.t_ns):
                bad.append(w.first_index)

    th = threading.Thread(target=reader)
    th.start()
    for i in range(5000):
        ring.write(np.full(8, i % 30000, np.int16), t_ns=i % 30000)
    stop.set()
    th.join(5)
    assert bad == []


def test_wrong_shape_and_bad_capacity_are_clear_errors():
    ring = SampleRing(capacity=4, channels=8)
    with pytest.raises(ValueError, match="8 channels"):
        ring.write(np.zeros((2, 7)), 0)
    with pytest.raises(ConfigError, match="capacity"):
        SampleRing(capacity=0, channels=8)


def test_writes_allocate_nothing_that_stays_and_a_held_window_costs_nothing() -> None:
    """Preallocated: a day of writing does not grow memory, whatever readers hold."""
    import tracemalloc

    ring = SampleRing(400, 8)
    pair = np.zeros((2, 8), dtype=np.int16)
    t = np.zeros(2, dtype=np.int64)
    for _ in range(500):  # warm up (numpy caches, the condition variable's internals)
        ring.write(pair, t)
    held = ring.latest(52)  # a reader holds a window while the writer goes on
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for i in range(20_000):  # 200 s of 200 Hz pairs, wrapping the ring 100 times
            pair[0, 0] = i % 100
            ring.write(pair, t)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 4096, f"memory grew by {after - before} bytes over 40 000 samples"
    assert held.data.shape == (52, 8) and ring.head == 500 * 2 + 40_000


def test_one_stamp_or_one_per_sample_and_a_wrong_count_is_named() -> None:
    ring = SampleRing(capacity=4, channels=1)
    ring.write(np.zeros((3, 1), np.int16), 7)  # one stamp for every row
    ring.write(np.zeros((3, 1), np.int16), np.array([1, 2, 3]))  # wraps the ring
    ring.write(np.zeros((1, 1), np.int16), np.int64(9))
    assert ring.latest(4).t_ns.tolist() == [1, 2, 3, 9]
    assert ring.latest(7).t_ns.tolist() == [1, 2, 3, 9]  # only 4 held
    with pytest.raises(ValueError, match=r"2 samples but stamps of shape \(3,\)"):
        ring.write(np.zeros((2, 1), np.int16), np.arange(3))


def test_a_wait_without_timeout_ends_when_its_reader_cancels_it() -> None:
    """``wake`` ends the cancelled wait only; another reader's wait goes on until its data."""
    ring = SampleRing(capacity=16, channels=1)
    cancel = threading.Event()
    results: dict[str, bool] = {}
    cancelled = threading.Thread(target=lambda: results.__setitem__(
        "cancelled", ring.wait_for(3, None, cancel.is_set)))
    plain = threading.Thread(target=lambda: results.__setitem__(
        "plain", ring.wait_for(3, None)))
    cancelled.start()
    plain.start()
    ring.write(np.zeros((2, 1), np.int16), 0)  # not yet the sample either waits for
    cancel.set()
    ring.wake()
    cancelled.join(10)
    assert not cancelled.is_alive() and results == {"cancelled": False}
    assert plain.is_alive()  # woken by the same wake, it found its sample missing
    ring.write(np.zeros((2, 1), np.int16), 0)
    plain.join(10)
    assert results == {"cancelled": False, "plain": True}
