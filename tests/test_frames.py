"""edge.frames: the newest-frame slot, its loss / overwrite / stale counts and its waiting read."""

import threading

import numpy as np
import pytest

from edge.errors import StaleDataError
from edge.frames import Frame, LatestFrame

IMAGE = np.zeros((4, 4, 3), np.uint8)


def frame(index: int, t_ns: int = 0) -> Frame:
    return Frame(IMAGE, index, t_ns, t_ns)


def test_read_gives_the_newest_frame_and_counts_the_ones_nobody_took():
    slot = LatestFrame()
    for i in range(5):
        slot.put(frame(i))
    assert slot.read(0.0).index == 4
    assert slot.overwritten == 4 and slot.written == 5 and slot.lost_upstream == 0
    slot.put(frame(5))
    assert slot.read(0.0).index == 5
    assert slot.overwritten == 4  # frame 4 was read before frame 5 replaced it


def test_a_frame_is_read_once():
    slot = LatestFrame()
    slot.put(frame(0))
    assert slot.read(0.0).index == 0
    assert slot.read(0.0) is None
    assert slot.newest().index == 0


def test_counter_jumps_are_counted_as_lost_exactly():
    slot = LatestFrame()
    for i in (0, 1, 4, 5, 9):
        slot.put(frame(i))
    assert slot.lost_upstream == 2 + 3
    with pytest.raises(ValueError, match="from 9 to 9"):
        slot.put(frame(9))


def test_stale_frame_is_refused_with_its_age_and_counted():
    slot = LatestFrame()
    slot.put(frame(7, t_ns=1_000_000_000))
    with pytest.raises(StaleDataError, match=r"frame 7 is 250 ms old, more than .* 200"):
        slot.read(0.0, max_age_ms=200, now_ns=1_250_000_000)
    assert slot.stale_refused == 1
    assert slot.read(0.0) is None  # refused, but taken: the same frozen frame is not offered again
    slot.put(frame(8, t_ns=1_240_000_000))
    assert slot.read(0.0, max_age_ms=200, now_ns=1_250_000_000).index == 8
    assert slot.stale_refused == 1


def test_a_waiting_reader_gets_a_frame_put_by_another_thread():
    slot = LatestFrame()
    writer = threading.Timer(0.05, slot.put, args=(frame(0),))
    writer.start()
    try:
        got = slot.read(timeout_s=10.0)
    finally:
        writer.join()
    assert got is not None and got.index == 0
