"""edge.frames: the newest-frame slot, its loss / overwrite / stale counts and its waiting read."""

import threading
import time

import numpy as np
import pytest

from edge.acquisition import Acquired, LatestFrames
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


def test_a_read_without_timeout_ends_when_its_reader_cancels_it() -> None:
    """``wake`` ends the cancelled read only; another reader's read goes on until a frame."""
    slot = LatestFrame()
    cancel = threading.Event()
    results: dict[str, object] = {}
    cancelled = threading.Thread(target=lambda: results.__setitem__(
        "cancelled", slot.read(None, cancelled=cancel.is_set)))
    plain = threading.Thread(target=lambda: results.__setitem__("plain", slot.read(None)))
    cancelled.start()
    plain.start()
    cancel.set()
    slot.wake()
    cancelled.join(10)
    assert not cancelled.is_alive() and results == {"cancelled": None}
    assert plain.is_alive()  # woken by the same wake, it found no frame and waits on
    slot.put(frame(0))
    plain.join(10)
    assert not plain.is_alive()
    got = results["plain"]
    assert isinstance(got, Frame) and got.index == 0


def test_a_cancelled_read_takes_no_frame() -> None:
    slot = LatestFrame()
    slot.put(frame(0))
    assert slot.read(None, cancelled=lambda: True) is None
    assert slot.read(0.0).index == 0  # still unseen: the cancelled read did not take it


def test_latest_frames_blocked_without_timeout_ends_on_interrupt_and_a_frame_wakes_it() -> None:
    """What the pipeline's acquisition thread does for a camera: wait with no timeout."""
    slot = LatestFrame()
    acq = LatestFrames(slot, max_age_ms=1e12, reset_after_ns=1)
    got: list[object] = []
    reader = threading.Thread(target=lambda: got.append(acq.next(None)))
    reader.start()
    slot.put(frame(0, t_ns=time.monotonic_ns()))  # nothing polls: only this put wakes it
    reader.join(10)
    assert not reader.is_alive() and len(got) == 1
    first = got[0]
    assert isinstance(first, Acquired) and first.first_index == 0
    reader = threading.Thread(target=lambda: got.append(acq.next(None)))
    reader.start()
    acq.interrupt()
    reader.join(10)
    assert not reader.is_alive() and got[1] is None
    slot.put(frame(1, t_ns=time.monotonic_ns()))
    assert acq.next(None) is None  # final: an interrupted source reads nothing more
