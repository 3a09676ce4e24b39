"""Camera intrinsics and eye-to-hand calibration from chessboard views, and the result's file.

The camera is fixed; a chessboard is fixed on the UR3's flange. For each view the robot's
flange pose in the base frame (``base_T_flange``, from the joint states through
``edge.kinematics.forward``) and the board's pose in the camera (``cam_T_board``, PnP on the
detected corners with the intrinsics ``cv2.calibrateCamera`` found from the same views) are
known. The board is rigid on the flange, so ``flange_T_base_i @ base_T_cam @ cam_T_board_i`` is
the same for every view: AX = XB with ``A`` the flange's inverse motions. OpenCV's
``cv2.calibrateHandEye`` solves the eye-in-hand form; for eye-to-hand its documentation says to
pass the inverted flange poses (base -> flange), and what it returns as "camera to gripper" is
then the camera-to-base transform. Method: Tsai-Lenz (``CALIB_HAND_EYE_TSAI``), as the paper.

The residuals say how well the views agree: with ``base_T_cam`` found, each view gives its own
``flange_T_board``; their spread (mm, deg) around the mean, and the board corners re-projected
through the whole chain (base -> camera -> image) against where they were detected (px).

Blocks on OpenCV, on the calling thread: detection about 35 ms per 640x480 image here,
``calibrateCamera`` and the hand-eye solution tens of milliseconds for 20 views.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError, DatasetError
from edge.handpose import CameraIntrinsics

CALIBRATION_FILE = "camera-calibration.json"
CALIBRATION_FORMAT = 1
#: Zhang's method needs 3 views of a plane for the 4 pinhole parameters, the distortion adds 5
#: more, and the hand-eye solution needs 3 poses with 2 non-parallel rotation axes: below 5
#: usable views the answer is fitted to noise. 15 or more are recommended.
MIN_VIEWS = 5
#: Relative motions rotating less than this carry no axis (its direction is noise).
MIN_MOTION_ANGLE_DEG = 5.0
#: Tsai-Lenz needs two motions whose rotation axes differ; below this angle between the most
#: different pair the rotation is ill-conditioned.
MIN_AXIS_SPREAD_DEG = 10.0
#: Corner refinement: at most 7 px each side (15x15), stop at 1e-3 px or 50 iterations.
SUBPIX_MAX_HALF_WINDOW_PX = 7
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)


@dataclass(frozen=True)
class Chessboard:
    """A chessboard: ``cols x rows`` inner corners, ``square_m`` the side of a square."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ConfigError(
                f"chessboard {self.cols}x{self.rows} inner corners: need at least 3x3"
            )
        if self.cols % 2 == self.rows % 2:
            # With both even or both odd the board looks the same turned by 180 degrees, and
            # the detector may number its corners from either end: the pose would flip.
            raise ConfigError(
                f"chessboard {self.cols}x{self.rows} inner corners is symmetric under a half"
                " turn; use one even and one odd count (e.g. 9x6)"
            )
        if not self.square_m > 0:
            raise ConfigError(f"chessboard square must be > 0 m, got {self.square_m}")

    def object_points(self) -> np.ndarray:
        """(cols * rows, 3) float32 corner positions in the board frame (z = 0), row-major."""
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = grid * self.square_m
        return pts


def find_corners(image: np.ndarray, board: Chessboard) -> np.ndarray | None:
    """The board's inner corners (N, 1, 2) float32 in ``image`` (grey or BGR), or None.

    OpenCV's sector-based detector (``findChessboardCornersSB``) finds the board and numbers
    its corners the same way in every view (the colour of the corner squares tells the ends
    apart on an even x odd board); ``cornerSubPix`` then refines each corner. On the rendered
    views of tests/board_render.py the refined corners are about 0.1 px RMS from the truth and
    give focal lengths within 0.1 %, where the detector's own sub-pixel answer
    (``CALIB_CB_ACCURACY``) was 0.3 % long, 1.7 mm of depth at 0.55 m.
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    size = (board.cols, board.rows)
    found, corners = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    corners = corners.astype(np.float32).reshape(-1, 1, 2)
    grid = corners.reshape(board.rows, board.cols, 2)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
    )
    # The search window must stay inside the four squares around a corner, or it finds the
    # neighbouring corner's edges: a third of the smallest corner spacing, 2..7 px each side.
    half = int(max(2, min(SUBPIX_MAX_HALF_WINDOW_PX, spacing / 3)))
    return cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), SUBPIX_CRITERIA)


def _homogeneous(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(r)[0] if np.asarray(r).size == 3 else r
    out[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return out


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle (deg) of the rotation matrix ``r``."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))))


@dataclass(frozen=True)
class Intrinsics:
    """``cv2.calibrateCamera``'s answer: the matrix, distortion (k1 k2 p1 p2 k3), RMS (px)."""

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    width: int
    height: int
    rms_px: float
    per_view_rms_px: tuple[float, ...]

    @property
    def pinhole(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_matrix(self.camera_matrix, self.width, self.height)


def calibrate_intrinsics(
    corners: Sequence[np.ndarray], board: Chessboard, size: tuple[int, int]
) -> tuple[Intrinsics, list[np.ndarray]]:
    """Intrinsics from the corners of every view, and each view's ``cam_T_board`` (4x4).

    ``size`` is (width, height). Raises ``DatasetError`` with fewer than ``MIN_VIEWS`` views.
    """
    if len(corners) < MIN_VIEWS:
        raise DatasetError(
            f"{len(corners)} views with the board found; camera calibration needs at least"
            f" {MIN_VIEWS} (15 or more recommended): take more images"
        )
    obj = [board.object_points() for _ in corners]
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj, list(corners), size, None, None
    )
    poses = [_homogeneous(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
    per_view = []
    for o, c, r, t in zip(obj, corners, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - c) ** 2, axis=2)))))
    return Intrinsics(k, dist.reshape(-1), size[0], size[1], float(rms), tuple(per_view)), poses


def check_motions(base_T_flange: Sequence[np.ndarray]) -> float:
    """The largest angle (deg) between rotation axes of the flange's motions between views.

    Raises ``DatasetError`` when the motions cannot determine the hand-eye rotation: no motion
    rotates more than ``MIN_MOTION_ANGLE_DEG`` (pure translations) or all rotate about
    (nearly) parallel axes.
    """
    axes = []
    for i in range(len(base_T_flange)):
        for j in range(i + 1, len(base_T_flange)):
            rel = invert(base_T_flange[i]) @ base_T_flange[j]
            rvec = cv2.Rodrigues(rel[:3, :3])[0].reshape(3)
            angle = float(np.linalg.norm(rvec))
            if math.degrees(angle) >= MIN_MOTION_ANGLE_DEG:
                axes.append(rvec / angle)
    if not axes:
        raise DatasetError(
            f"the flange rotates less than {MIN_MOTION_ANGLE_DEG} deg between every pair of"
            " views (pure translations): hand-eye calibration needs rotations; tilt the wrist"
            " between views"
        )
    a = np.array(axes)
    cos = np.clip(np.abs(a @ a.T), 0.0, 1.0)  # an axis and its opposite are the same axis
    spread = float(np.degrees(np.arccos(cos.min())))
    if spread < MIN_AXIS_SPREAD_DEG:
        raise DatasetError(
            f"every flange rotation between views is about the same axis (largest angle between"
            f" axes {spread:.1f} deg, need {MIN_AXIS_SPREAD_DEG}): rotate the wrist about at"
            " least two different axes"
        )
    return spread


@dataclass(frozen=True)
class HandEyeResult:
    """``base_T_cam`` (camera points -> base points), ``flange_T_board`` and the residuals."""

    base_T_cam: np.ndarray
    flange_T_board: np.ndarray
    translation_residual_mm: tuple[float, ...]
    rotation_residual_deg: tuple[float, ...]
    reprojection_rms_px: tuple[float, ...]
    axis_spread_deg: float


def _mean_transform(ts: Sequence[np.ndarray]) -> np.ndarray:
    """Mean translation and the rotation nearest the mean rotation matrix (SVD projection)."""
    u, _, vt = np.linalg.svd(np.mean([t[:3, :3] for t in ts], axis=0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = np.mean([t[:3, 3] for t in ts], axis=0)
    return out


def calibrate_eye_to_hand(
    base_T_flange: Sequence[np.ndarray],
    cam_T_board: Sequence[np.ndarray],
    board: Chessboard,
    intrinsics: Intrinsics,
    corners: Sequence[np.ndarray],
) -> HandEyeResult:
    """Tsai-Lenz eye-to-hand: the fixed camera's pose in the base frame, with residuals.

    Raises ``DatasetError`` for too few views or degenerate motions (see ``check_motions``).
    """
    if len(base_T_flange) != len(cam_T_board) or len(base_T_flange) < MIN_VIEWS:
        raise DatasetError(
            f"{len(base_T_flange)} flange poses and {len(cam_T_board)} board poses: need the"
            f" same number, at least {MIN_VIEWS}"
        )
    spread = check_motions(base_T_flange)
    flange_T_base = [invert(t) for t in base_T_flange]
    r, t = cv2.calibrateHandEye(
        [f[:3, :3] for f in flange_T_base],
        [f[:3, 3].reshape(3, 1) for f in flange_T_base],
        [c[:3, :3] for c in cam_T_board],
        [c[:3, 3].reshape(3, 1) for c in cam_T_board],
        method=cv2.CALIB_HAND_EYE_TSAI,
    )
    base_T_cam = _homogeneous(r, t)
    per_view = [f @ base_T_cam @ c for f, c in zip(flange_T_base, cam_T_board, strict=True)]
    flange_T_board = _mean_transform(per_view)
    trans = tuple(float(np.linalg.norm(p[:3, 3] - flange_T_board[:3, 3]) * 1000) for p in per_view)
    rot = tuple(rotation_angle_deg(flange_T_board[:3, :3].T @ p[:3, :3]) for p in per_view)
    obj = board.object_points()
    reproj = []
    cam_T_base = invert(base_T_cam)
    for b, c in zip(base_T_flange, corners, strict=True):
        predicted = cam_T_base @ b @ flange_T_board
        rvec = cv2.Rodrigues(predicted[:3, :3])[0]
        proj, _ = cv2.projectPoints(
            obj, rvec, predicted[:3, 3], intrinsics.camera_matrix, intrinsics.dist_coeffs
        )
        reproj.append(float(np.sqrt(np.mean(np.sum((proj - c) ** 2, axis=2)))))
    return HandEyeResult(base_T_cam, flange_T_board, trans, rot, tuple(reproj), spread)


def calibration_to_dict(
    intrinsics: Intrinsics, result: HandEyeResult, board: Chessboard, images: Sequence[str]
) -> dict[str, Any]:
    """The JSON document ``edge-calibrate-camera`` writes (format in docs/handeye.md)."""

    def rounded(a: np.ndarray | Sequence[float], digits: int = 9) -> Any:
        return np.round(np.asarray(a, dtype=np.float64), digits).tolist()

    return {
        "format": CALIBRATION_FORMAT,
        "image_size": [intrinsics.width, intrinsics.height],
        "camera_matrix": rounded(intrinsics.camera_matrix),
        "dist_coeffs": rounded(intrinsics.dist_coeffs),
        "base_T_camera": rounded(result.base_T_cam),
        "flange_T_board": rounded(result.flange_T_board),
        "method": "opencv calibrateCamera + calibrateHandEye Tsai-Lenz, eye-to-hand",
        "board": {"type": "chessboard", "cols": board.cols, "rows": board.rows,
                  "square_m": board.square_m},
        "residuals": {
            "intrinsics_rms_px": round(intrinsics.rms_px, 4),
            "axis_spread_deg": round(result.axis_spread_deg, 2),
            "views": [
                {
                    "image": name,
                    "intrinsics_rms_px": round(i_rms, 4),
                    "chain_rms_px": round(c_rms, 4),
                    "translation_mm": round(tr, 3),
                    "rotation_deg": round(ro, 4),
                }
                for name, i_rms, c_rms, tr, ro in zip(
                    images, intrinsics.per_view_rms_px, result.reprojection_rms_px,
                    result.translation_residual_mm, result.rotation_residual_deg, strict=True
                )
            ],
        },
    }


def load_calibration(path: str | Path) -> tuple[CameraIntrinsics, np.ndarray, np.ndarray]:
    """(intrinsics, distortion, ``base_T_camera``) from a file ``edge-calibrate-camera`` wrote.

    Raises ``ConfigError`` naming the file and the field when it is not one.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"camera calibration {path}: {exc}; run edge-calibrate-camera") from None
    if doc.get("format") != CALIBRATION_FORMAT:
        raise ConfigError(
            f"camera calibration {path}: format {doc.get('format')!r}, expected"
            f" {CALIBRATION_FORMAT}; re-run edge-calibrate-camera"
        )
    try:
        k = np.array(doc["camera_matrix"], dtype=np.float64).reshape(3, 3)
        dist = np.array(doc["dist_coeffs"], dtype=np.float64).reshape(-1)
        base_T_cam = np.array(doc["base_T_camera"], dtype=np.float64).reshape(4, 4)
        width, height = (int(v) for v in doc["image_size"])
    except (KeyError, ValueError, TypeError) as exc:
        raise ConfigError(f"camera calibration {path}: bad or missing field ({exc})") from None
    return CameraIntrinsics.from_matrix(k, width, height), dist, base_T_cam
