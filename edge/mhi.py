"""Motion-history images (MHI): the paper's frame-based MHI, one new image per frame.

For a grey frame ``I(t)`` the binary motion mask is ``D(t) = |I(t) - I(t-1)| >= xi``; the MHI is

    H(t) = 255                          where D(t)
    H(t) = max(0, H(t-1) - delta)       elsewhere,   delta = 255 / tau

(the paper prints the division the wrong way round in one equation; ``255 / tau`` is the one
that makes a pixel fade from 255 to 0 in ``tau`` frames). With tau = 35 frames at 30 fps a
movement stays visible for 1.17 s, the recent part bright, the old part dark, so one image
holds the direction of a whole gesture.

Exactness: ``delta`` is not an integer (255 / 35 = 7.2857...), and a float recurrence would
round differently depending on how the CPU fuses and rounds. So the state is an integer: the
number of decay steps ``r`` a pixel has left (``tau`` when it moves, minus one per still frame,
never below 0). After ``k`` still frames the real-valued ``H`` is exactly ``255 * r / tau``
with ``r = max(0, tau - k)``; the uint8 image is that value rounded half up, computed once per
level into a lookup table with integer arithmetic: ``(2 * 255 * r + tau) // (2 * tau)``. Every
step (absdiff, compare, saturating subtract, table lookup) is integer, so the result is the
same on every instruction set. A pixel that moved once reads 0 after exactly
``ceil(255 / delta) = tau`` still frames.
"""

from __future__ import annotations

import cv2
import numpy as np

#: The paper's constants: 35 frames of memory (1.17 s at 30 fps) and a 10-grey-level motion
#: threshold, above the sensor noise of an indoor camera, below a moving arm's contrast.
TAU_FRAMES = 35
XI_GREY = 10
#: The MHI resolution the CNN sees: the 640x480 reader frame shrunk 10x (an integer factor, so
#: INTER_AREA averages whole 10x10 blocks); the arm is still tens of pixels long.
MHI_SIZE = (64, 48)


def mhi_levels(tau: int) -> np.ndarray:
    """The uint8 image value of each remaining-steps level ``r`` = 0..tau (rounded half up)."""
    r = np.arange(tau + 1, dtype=np.int64)
    return ((2 * 255 * r + tau) // (2 * tau)).astype(np.uint8)


class MotionHistory:
    """The MHI of a stream of grey frames of one size.

    ``update`` never blocks; at 64x48 it costs microseconds, at 640x480 well under a
    millisecond on one core (vectorised OpenCV, no per-pixel Python).
    """

    def __init__(self, tau: int = TAU_FRAMES, xi: int = XI_GREY,
                 size: tuple[int, int] = MHI_SIZE) -> None:
        if isinstance(tau, bool) or not isinstance(tau, int) or not 1 <= tau <= 255:
            raise ValueError(f"tau = {tau!r} frames; allowed: an integer 1..255 (the decay "
                             "state is one byte per pixel)")
        if isinstance(xi, bool) or not isinstance(xi, int) or not 1 <= xi <= 255:
            raise ValueError(f"xi = {xi!r} grey levels; allowed: an integer 1..255")
        w, h = size
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise ValueError(f"size = {size!r}; allowed: (width, height), positive integers")
        self.tau, self.xi, self.size = tau, xi, (w, h)
        # cv2.LUT takes a 256-entry table; levels above tau never occur.
        self._lut = np.full(256, 255, np.uint8)
        self._lut[:tau + 1] = mhi_levels(tau)
        self._steps = np.zeros((h, w), np.uint8)  # decay steps left per pixel, 0..tau
        self._prev: np.ndarray | None = None
        self._image = np.zeros((h, w), np.uint8)
        self.moving = 0  # pixels that moved in the last update

    @property
    def delta(self) -> float:
        """The paper's decay per frame, 255 / tau (for reports; the state is integer)."""
        return 255.0 / self.tau

    @property
    def image(self) -> np.ndarray:
        """The newest MHI (uint8, (height, width)); do not write to it."""
        return self._image

    def reset(self) -> None:
        """Forget all motion and the previous frame: the next frame starts a new history."""
        self._steps.fill(0)
        self._image.fill(0)
        self._prev = None
        self.moving = 0

    def update(self, gray: np.ndarray) -> np.ndarray:
        """Add one grey uint8 frame of ``size``; return the new MHI (a fresh uint8 array).

        The first frame after construction or ``reset`` has nothing to differ from: it sets
        no motion. Raises ``ValueError`` for a frame of another shape or dtype.
        """
        w, h = self.size
        if gray.dtype != np.uint8 or gray.shape != (h, w):
            raise ValueError(f"MHI frame is {gray.dtype} {gray.shape}; expected uint8 ({h}, {w})"
                             " (grey, already resized to the MHI size)")
        if self._prev is None:
            self._prev = gray.copy()
            self.moving = 0
            return self._image.copy()
        diff = cv2.absdiff(gray, self._prev)
        np.copyto(self._prev, gray)
        # Saturating uint8 subtract: a still pixel loses one step, never goes below 0.
        cv2.subtract(self._steps, 1, dst=self._steps)
        motion = diff >= self.xi
        self._steps[motion] = self.tau
        self.moving = int(np.count_nonzero(motion))
        cv2.LUT(self._steps, self._lut, dst=self._image)
        return self._image.copy()
