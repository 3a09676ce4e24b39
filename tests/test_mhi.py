"""Exact pixel values of the motion-history image against the paper's equations."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from edge.mhi import MotionHistory, mhi_levels


def frames(*values: int, size: tuple[int, int] = (4, 3)) -> list[np.ndarray]:
    w, h = size
    return [np.full((h, w), v, np.uint8) for v in values]


def reference(values: list[np.ndarray], tau: int, xi: int) -> list[np.ndarray]:
    """The equations in exact rationals: H = 255 on motion, else max(0, H - 255 / tau)."""
    delta = Fraction(255, tau)
    h = [[Fraction(0)] * values[0].shape[1] for _ in range(values[0].shape[0])]
    out = [np.zeros_like(values[0])]
    for prev, cur in zip(values, values[1:], strict=False):
        for i in range(cur.shape[0]):
            for j in range(cur.shape[1]):
                moved = abs(int(cur[i, j]) - int(prev[i, j])) >= xi
                h[i][j] = Fraction(255) if moved else max(Fraction(0), h[i][j] - delta)
        out.append(np.array([[math.floor(v + Fraction(1, 2)) for v in row] for row in h],
                            np.uint8))
    return out


def test_a_pixel_that_moves_once_decays_to_zero_after_exactly_ceil_255_over_delta_frames():
    tau = 35
    mh = MotionHistory(tau=tau, xi=10, size=(4, 3))
    mh.update(frames(0)[0])
    moved = np.zeros((3, 4), np.uint8)
    moved[1, 2] = 10  # exactly xi: moves (>=)
    img = mh.update(moved)
    assert img[1, 2] == 255 and img.sum() == 255
    still = []
    for _ in range(tau):
        still.append(int(mh.update(moved)[1, 2]))
    delta = 255 / tau
    assert math.ceil(255 / delta) == tau
    assert still[-1] == 0 and all(v > 0 for v in still[:-1])  # zero at exactly tau frames
    # 255 - k * 255 / 35, rounded half up, after k still frames
    assert still[:4] == [248, 240, 233, 226]
    assert still == [math.floor(Fraction(255 * (tau - k), tau) + Fraction(1, 2))
                     for k in range(1, tau + 1)]


def test_below_threshold_is_not_motion_and_first_frame_sets_nothing():
    mh = MotionHistory(tau=35, xi=10, size=(4, 3))
    assert mh.update(frames(200)[0]).max() == 0
    assert mh.update(frames(209)[0]).max() == 0  # |diff| = 9 < xi
    assert mh.update(frames(200)[0]).max() == 0
    assert mh.update(frames(190)[0]).min() == 255  # a fall of 10 is motion too
    assert mh.moving == 12


@pytest.mark.parametrize("tau, xi", [(35, 10), (7, 3), (1, 1), (255, 40)])
def test_random_sequences_match_the_equations_exactly(tau: int, xi: int):
    rng = np.random.default_rng(tau * 100 + xi)
    seq = [rng.integers(0, 256, (3, 5)).astype(np.uint8)]
    for _ in range(60):
        nxt = seq[-1].copy()
        change = rng.random((3, 5)) < 0.15
        nxt[change] = rng.integers(0, 256, int(change.sum()))
        seq.append(nxt)
    mh = MotionHistory(tau=tau, xi=xi, size=(5, 3))
    got = [mh.update(f) for f in seq]
    for k, (g, want) in enumerate(zip(got, reference(seq, tau, xi), strict=True)):
        np.testing.assert_array_equal(g, want, err_msg=f"frame {k}")


def test_motion_again_restarts_at_255_and_reset_forgets():
    mh = MotionHistory(tau=5, xi=10, size=(2, 1))
    a, b = np.array([[0, 0]], np.uint8), np.array([[50, 0]], np.uint8)
    mh.update(a)
    assert mh.update(b).tolist() == [[255, 0]]
    assert mh.update(b).tolist() == [[204, 0]]  # 255 * 4/5
    assert mh.update(a).tolist() == [[255, 0]]
    mh.reset()
    assert mh.update(b).tolist() == [[0, 0]]  # no previous frame after reset
    assert mh.image.tolist() == [[0, 0]]


def test_levels_and_bad_arguments():
    assert mhi_levels(35)[0] == 0 and mhi_levels(35)[35] == 255
    assert np.all(np.diff(mhi_levels(35).astype(int)) > 0)
    with pytest.raises(ValueError, match="tau"):
        MotionHistory(tau=0)
    with pytest.raises(ValueError, match="tau"):
        MotionHistory(tau=7.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="xi"):
        MotionHistory(xi=0)
    mh = MotionHistory(size=(4, 3))
    with pytest.raises(ValueError, match=r"expected uint8 \(3, 4\)"):
        mh.update(np.zeros((4, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        mh.update(np.zeros((3, 4), np.float32))
