"""edge.cputime: per-thread CPU from /proc, checked against the threads' own CPU clocks."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from edge.cputime import (
    CLOCK_TICK_S,
    ThreadCpuMeter,
    ThreadTime,
    compare,
    parse_stat,
    read_thread_times,
)
from edge.errors import DeviceError

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def test_parse_stat_counts_fields_after_the_last_parenthesis() -> None:
    # comm may hold spaces and parentheses; utime 150 and stime 50 ticks are fields 14 and 15.
    line = "4242 (we(ird) name) S 1 4242 4242 0 -1 4194560 100 0 0 0 150 50 0 0 20 0 3 0"
    comm, cpu_s = parse_stat(line)
    assert comm == "we(ird) name"
    assert cpu_s == pytest.approx(200 * CLOCK_TICK_S)
    with pytest.raises(ValueError, match="not a /proc stat line"):
        parse_stat("garbage")


def test_compare_groups_by_name_and_counts_new_threads_from_zero() -> None:
    before = {1: ThreadTime(1, "pool", 1.0), 2: ThreadTime(2, "pool", 2.0)}
    after = {1: ThreadTime(1, "pool", 1.5), 2: ThreadTime(2, "pool", 2.5),
             3: ThreadTime(3, "late", 0.2)}
    report = compare(before, after, wall_s=2.0)
    assert [(s.name, s.tids) for s in report.threads] == [("pool", (1, 2)), ("late", (3,))]
    assert report.by_name() == {"pool": 50.0, "late": 10.0}
    assert report.total_percent == pytest.approx(60.0)
    assert "| pool | 50.0 |" in report.table()
    with pytest.raises(ValueError, match="wall_s"):
        compare(before, after, wall_s=0.0)


def test_a_busy_thread_shows_its_own_cpu_time_and_an_idle_one_none() -> None:
    """What /proc says of a spinning thread equals what its own CPU clock says."""
    go, done, release = threading.Event(), threading.Event(), threading.Event()
    burnt: list[float] = []

    def busy() -> None:
        go.wait()
        start = time.thread_time()
        while time.thread_time() - start < 0.3:  # 0.3 s of CPU, however long that takes
            sum(range(1000))
        burnt.append(time.thread_time() - start)
        done.set()
        release.wait()

    workers = [threading.Thread(target=busy, name="test-busy"),
               threading.Thread(target=release.wait, name="test-idle")]
    for worker in workers:
        worker.start()
    try:
        meter = ThreadCpuMeter()
        go.set()
        assert done.wait(60.0), "the busy thread never got 0.3 s of CPU"
        report = meter.sample()
    finally:
        release.set()
        for worker in workers:
            worker.join(5.0)
    assert report is not None
    shares = {s.name: s for s in report.threads}
    # utime and stime are each truncated to a tick, and a reading can fall inside a tick.
    assert shares["test-busy"].cpu_s == pytest.approx(burnt[0], abs=4 * CLOCK_TICK_S)
    assert shares["test-idle"].cpu_s <= 2 * CLOCK_TICK_S
    assert report.threads[0].name == "test-busy"
    assert shares["test-busy"].percent == pytest.approx(
        100 * shares["test-busy"].cpu_s / report.wall_s)


def test_a_missing_process_is_named() -> None:
    with pytest.raises(DeviceError, match="no process 999999999"):
        read_thread_times(999_999_999)


def test_meter_with_a_frozen_clock_reports_nothing() -> None:
    meter = ThreadCpuMeter(clock=lambda: 5.0)
    assert meter.sample() is None
