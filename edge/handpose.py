"""The hand's pose in the camera's and the robot base's frame, from 21 image landmarks.

Pure numpy; no I/O, no state; a few tens of microseconds per call, never blocks.

Input: the 21 landmarks of ``edge.hands.HandResult`` (MediaPipe's order: 0 wrist, 5 index
finger base (MCP), 9 middle, 13 ring, 17 little finger base), ``x, y`` in pixels of the frame
and, when given, ``z`` in pixels relative to the wrist's depth, scaled as ``x`` (MediaPipe's
convention, smaller is nearer).

Distance to the camera, two sources:

- **depth image** (a RealSense-style depth map aligned to the colour frame, metres): the
  median of the valid depths in a small window at each palm landmark, then each landmark is
  back-projected through the pinhole model with the intrinsics;
- **palm width** otherwise: the user's real palm width ``W`` (metres, index to little finger
  base) against its apparent width. MediaPipe's relative ``z`` is read as
  ``z_i = (Z_i - Z_wrist) * fx / Z_wrist``, so every landmark is ``Z_wrist * (1 + a_i)`` along
  its pixel's ray with ``a_i = (z_i - z_wrist) / fx``, and the palm's width is ``Z_wrist``
  times a width ``w / fx`` known from the image: ``Z_wrist = fx * W / w``. Exact under that
  reading of ``z`` for any tilt and position in the image (a tilted palm is not taken for a far
  one); without ``z`` the landmarks are taken at one depth, which is right only for a palm
  facing the camera (a tilted one looks narrower, so farther, and its tilt is lost).

Error of the palm-width estimate (first order, worst case): from ``Z = f W / w``,
``dZ / Z = dW / W + dw / w (+ df / f)``. The relative depth error is the relative error of the
palm width plus the landmark pixel error over the width in pixels. Example: a 640x480 camera
with ``fx = 600`` px, a palm of 80 mm known to +-5 mm (6 %) at 0.6 m is 80 px wide; landmarks
good to +-2 px per end (+-4 px on the width, 5 %) give 11 %, +-66 mm in depth (and the same
relative error in x and y, since they scale with Z). ``palm_width_depth_error`` computes it and
``HandPose.depth_error_m`` carries it with every palm-width estimate. With the user's width
unknown (adults' index-to-little MCP distance varies by about +-10 %) it is the dominant term.
The orientation does not depend on the distance (to first order).

Hand frame: origin at the palm centre (mean of wrist and the four finger bases); ``z`` the palm
normal, pointing out of the palm (``cross(index - wrist, little - wrist)`` for a right hand,
the opposite for a left); ``y`` from the wrist towards the finger bases, orthogonalised to
``z``; ``x = y cross z``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP, PINKY_MCP = 0, 5, 9, 13, 17
#: The landmarks whose mean is the palm centre: the wrist and the four finger bases, which do
#: not move when the fingers bend.
PALM_LANDMARKS = (WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP, PINKY_MCP)
#: An adult's index-to-little finger base distance is about 70-90 mm; a default only: measure
#: the user's (the error is proportional to how wrong this is).
DEFAULT_PALM_WIDTH_M = 0.08
#: Depth windows are (2 * radius + 1) px square: a depth map's holes and edges are noisy, the
#: median of a few pixels is not.
DEPTH_WINDOW_RADIUS_PX = 2
#: A palm narrower than this in the image gives a distance worse than +-50 % (2 px landmark
#: error over 8 px): refuse to estimate.
MIN_PALM_WIDTH_PX = 8.0

Source = Literal["depth", "palm-width"]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the frames the landmarks are in (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_matrix(cls, k: np.ndarray, width: int, height: int) -> CameraIntrinsics:
        k = np.asarray(k, dtype=np.float64)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), width, height)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera's intrinsics for frames resized (without crop) to ``width x height``."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height
        )

    def back_project(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) of pixels ``uv`` (N, 2) at depths ``depth_m`` (N,)."""
        x = (uv[:, 0] - self.cx) / self.fx * depth_m
        y = (uv[:, 1] - self.cy) / self.fy * depth_m
        return np.stack([x, y, depth_m], axis=1)


@dataclass(frozen=True)
class HandPose:
    """The hand's pose: ``transform`` (4x4) maps hand-frame points into the target frame.

    ``source`` says where the distance came from; ``depth_error_m`` is the first-order error of
    a palm-width estimate (0 for a depth image, whose error is the sensor's).
    """

    transform: np.ndarray
    source: Source
    depth_error_m: float

    @property
    def position(self) -> np.ndarray:
        return self.transform[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        return self.transform[:3, :3]


def palm_width_depth_error(
    depth_m: float, width_px: float, width_rel_error: float, pixel_error_px: float
) -> float:
    """First-order worst-case depth error (m) of ``Z = f W / w``.

    ``width_rel_error`` is the relative error of the palm width (0.06 for 5 mm in 80 mm),
    ``pixel_error_px`` the error of each landmark's position; the width in pixels then has up
    to twice that error.
    """
    return depth_m * (width_rel_error + 2.0 * pixel_error_px / width_px)


def palm_rotation(points: np.ndarray, handedness: str = "right") -> np.ndarray:
    """Rotation (3x3, columns x y z) of the hand frame from 21 3-D landmarks (camera frame).

    Raises ``ValueError`` when wrist, index and little finger bases are (nearly) collinear,
    which leaves the normal undefined.
    """
    wrist, index, pinky = points[WRIST], points[INDEX_MCP], points[PINKY_MCP]
    normal = np.cross(index - wrist, pinky - wrist)
    if handedness.lower() == "left":
        normal = -normal
    elif handedness.lower() != "right":
        raise ValueError(f"handedness must be 'left' or 'right', got {handedness!r}")
    size = float(np.linalg.norm(normal))
    span = float(np.linalg.norm(index - wrist) * np.linalg.norm(pinky - wrist))
    # Below 1 % of the largest possible area the three points are collinear within noise.
    if span == 0.0 or size < 0.01 * span:
        raise ValueError(
            "wrist, index and little finger bases are collinear (the palm is seen edge-on);"
            " no palm normal: skip this frame"
        )
    z = normal / size
    up = (index + pinky) / 2.0 - wrist
    y = up - np.dot(up, z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _depth_at(depth_m: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Median valid (finite, > 0) depth in a window around each pixel; NaN where none."""
    h, w = depth_m.shape[:2]
    r = DEPTH_WINDOW_RADIUS_PX
    out = np.full(len(uv), np.nan)
    for i, (u, v) in enumerate(np.rint(uv).astype(int)):
        patch = depth_m[max(v - r, 0) : min(v + r + 1, h), max(u - r, 0) : min(u + r + 1, w)]
        valid = patch[np.isfinite(patch) & (patch > 0)]
        if valid.size:
            out[i] = float(np.median(valid))
    return out


def landmarks_3d(
    landmarks: np.ndarray,
    intrinsics: CameraIntrinsics,
    palm_width_m: float = DEFAULT_PALM_WIDTH_M,
    depth_m: np.ndarray | None = None,
) -> tuple[np.ndarray, Source, float]:
    """The 21 landmarks in the camera frame (m), the distance's source and its width in px.

    With ``depth_m`` (an aligned depth map in metres, shape ``(height, width)`` of the
    intrinsics) every palm landmark with a valid depth is back-projected; when fewer than three
    of the wrist, index and little finger bases have one, the palm width is used instead.
    ``landmarks`` is ``(21, 2)`` or ``(21, 3)`` (with MediaPipe's relative ``z``).
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[0] != 21 or lm.shape[1] not in (2, 3):
        raise ValueError(f"need 21 landmarks of (x, y[, z]) pixels, got shape {lm.shape}")
    # Depth factors from the relative z: Z_i = Z_wrist * (1 + a_i), a_i = (z_i - z_wrist) / fx.
    a = (lm[:, 2] - lm[WRIST, 2]) / intrinsics.fx if lm.shape[1] == 3 else np.zeros(21)
    uv = lm[:, :2]
    rays = intrinsics.back_project(uv, np.ones(21))
    # Every landmark is Z_wrist * (1 + a_i) * ray_i, so the palm's width is Z_wrist times this.
    unit_width = float(
        np.linalg.norm((1 + a[INDEX_MCP]) * rays[INDEX_MCP] - (1 + a[PINKY_MCP]) * rays[PINKY_MCP])
    )
    width_px = unit_width * intrinsics.fx
    if depth_m is not None:
        if depth_m.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ValueError(
                f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]} but the intrinsics are"
                f" for {intrinsics.width}x{intrinsics.height}; align and resize it first"
            )
        z = _depth_at(depth_m, uv)
        if np.isfinite(z[[WRIST, INDEX_MCP, PINKY_MCP]]).all():
            # Landmarks without a depth of their own (fingertips off the map) take the
            # wrist's depth and their relative z.
            z = np.where(np.isfinite(z), z, z[WRIST] * (1 + a))
            return intrinsics.back_project(uv, z), "depth", width_px
    if width_px < MIN_PALM_WIDTH_PX:
        raise ValueError(
            f"the palm is {width_px:.1f} px wide, below {MIN_PALM_WIDTH_PX} px: too far or"
            " edge-on for a distance from its width"
        )
    if not palm_width_m > 0:
        raise ValueError(f"palm_width_m must be > 0, got {palm_width_m}; measure the user's")
    wrist_z = palm_width_m / unit_width
    return rays * (wrist_z * (1 + a))[:, None], "palm-width", width_px


def hand_pose(
    landmarks: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    handedness: str = "right",
    palm_width_m: float = DEFAULT_PALM_WIDTH_M,
    depth_m: np.ndarray | None = None,
    base_from_camera: np.ndarray | None = None,
    palm_width_rel_error: float = 0.06,
    pixel_error_px: float = 2.0,
) -> HandPose:
    """The hand's pose in the camera frame, or in the robot base frame with ``base_from_camera``.

    ``base_from_camera`` is the 4x4 camera-to-base transform ``edge-calibrate-camera`` writes
    (camera points -> base points). ``palm_width_rel_error`` and ``pixel_error_px`` only feed
    ``depth_error_m``. Raises ``ValueError`` for a palm seen edge-on or too small.
    """
    points, source, width_px = landmarks_3d(landmarks, intrinsics, palm_width_m, depth_m)
    t = np.eye(4)
    t[:3, :3] = palm_rotation(points, handedness)
    t[:3, 3] = points[list(PALM_LANDMARKS)].mean(axis=0)
    error = 0.0
    if source == "palm-width":
        error = palm_width_depth_error(
            float(t[2, 3]), width_px, palm_width_rel_error, pixel_error_px
        )
    if base_from_camera is not None:
        t = np.asarray(base_from_camera, dtype=np.float64) @ t
    return HandPose(t, source, error)
