"""Rendered chessboard views of a board on the UR3's flange, seen by a fixed camera (tests only).

Every view starts from a board pose in front of the camera; the flange pose that holds the board
there goes through ``edge.kinematics.inverse``, and the joint angles are what a views.csv records,
so the calibration sees the board only through its image and the robot only through its joints.
The image: ``cv2.projectPoints`` of every square's outline (edges subdivided, so lens distortion
bends them as a lens would), filled with ``cv2.fillPoly`` at 1/16 px, blurred and noised.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.commands import UR3_JOINTS
from edge.handeye import Chessboard, invert
from edge.kinematics import forward, inverse

SIZE = (640, 480)
K_TRUE = np.array([[602.0, 0.0, 323.5], [0.0, 598.5, 237.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.04, 0.02, 0.0005, -0.0003, 0.0])
BOARD = Chessboard(9, 6, 0.03)
SUPERSAMPLE = 4
SHIFT_BITS = 4
SHIFT_SCALE = 1 << SHIFT_BITS
#: The board on the flange: 30 mm out along the tool axis, turned 20 deg, off-centre.
FLANGE_T_BOARD = np.eye(4)
FLANGE_T_BOARD[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(20)]))[0]
FLANGE_T_BOARD[:3, 3] = (-0.07, -0.04, 0.03)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """base_T_cam of a camera at ``eye`` looking at ``target`` (image y towards -z of base)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    t = np.eye(4)
    t[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    t[:3, 3] = eye
    return t


#: The camera 0.55 m from the middle of the arm's work space, looking down at it.
TARGET = np.array([0.28, 0.05, 0.22])
#: A UR3 elbow-up pose with the tool over the table, the branch views are taken in.
HOME = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
BASE_T_CAM = look_at(np.array([0.05, -0.42, 0.42]), TARGET)


@dataclass
class View:
    name: str
    joints: tuple[float, ...]
    cam_T_board: np.ndarray


def board_outline_points(board: Chessboard, steps: int = 4) -> tuple[np.ndarray, int]:
    """Outline points of every square (board frame), ``4 * steps`` per square, and the count."""
    s = board.square_m
    polys = []
    for i in range(board.cols + 1):
        for j in range(board.rows + 1):
            if (i + j) % 2 == 0:
                continue
            x0, y0 = (i - 1) * s, (j - 1) * s
            corners = [(x0, y0), (x0 + s, y0), (x0 + s, y0 + s), (x0, y0 + s)]
            for k in range(4):
                a, b = np.array(corners[k]), np.array(corners[(k + 1) % 4])
                for f in np.arange(steps) / steps:
                    polys.append((*(a + f * (b - a)), 0.0))
    return np.array(polys), 4 * steps


def render(cam_T_board: np.ndarray, rng: np.random.Generator, board: Chessboard = BOARD,
           noise: float = 2.0) -> np.ndarray:
    """A grey image of the board at ``cam_T_board`` through the true camera.

    Drawn at ``SUPERSAMPLE`` times the size and averaged down (INTER_AREA), so each pixel holds
    the area of board it covers, as a sensor's pixel does; then blurred and noised.
    """
    ss = SUPERSAMPLE
    img = np.full((SIZE[1] * ss, SIZE[0] * ss), 110, np.uint8)
    rvec = cv2.Rodrigues(cam_T_board[:3, :3])[0]
    tvec = cam_T_board[:3, 3]

    def to_big(points: np.ndarray) -> np.ndarray:
        uv = cv2.projectPoints(points, rvec, tvec, K_TRUE, DIST_TRUE)[0].reshape(-1, 2)
        # Pixel centres are at integers: pixel i spans [i - 0.5, i + 0.5), so its ss
        # sub-pixels' centres are at (u + 0.5) * ss - 0.5.
        return np.rint(((uv + 0.5) * ss - 0.5) * SHIFT_SCALE).astype(np.int32)

    # The white card the board is printed on, one square wider on every side.
    s = board.square_m
    card = np.array([(-2 * s, -2 * s, 0), ((board.cols + 1) * s, -2 * s, 0),
                     ((board.cols + 1) * s, (board.rows + 1) * s, 0),
                     (-2 * s, (board.rows + 1) * s, 0)])
    cv2.fillPoly(img, [to_big(card)], 235, cv2.LINE_8, SHIFT_BITS)
    pts, per = board_outline_points(board)
    cv2.fillPoly(img, list(to_big(pts).reshape(-1, per, 2)), 20, cv2.LINE_8, SHIFT_BITS)
    img = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    noisy = img.astype(np.float64) + rng.normal(0.0, noise, img.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def _rot(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def make_views(n: int, seed: int = 0, max_tilt_deg: float = 50.0,
               board: Chessboard = BOARD) -> list[View]:
    """``n`` reachable views with the whole board inside the image, from a seed."""
    rng = np.random.default_rng(seed)
    cam_T_target = invert(BASE_T_CAM) @ np.append(TARGET, 1.0)
    centre = np.array([(board.cols - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2,
                       0.0])
    views: list[View] = []
    while len(views) < n:
        tilt_axis = np.append(rng.normal(size=2), 0.0)
        tilt = _rot(tilt_axis / np.linalg.norm(tilt_axis)
                    * math.radians(rng.uniform(15, max_tilt_deg)))
        spin = _rot([0.0, 0.0, math.radians(rng.uniform(-30, 30))])
        cam_T_board = np.eye(4)
        cam_T_board[:3, :3] = tilt @ spin
        where = cam_T_target[:3] + rng.uniform(-0.1, 0.1, 3)
        cam_T_board[:3, 3] = where - cam_T_board[:3, :3] @ centre
        base_T_flange = BASE_T_CAM @ cam_T_board @ invert(FLANGE_T_BOARD)
        solutions = inverse(base_T_flange)
        if not solutions:
            continue
        corners = cv2.projectPoints(board.object_points(), cv2.Rodrigues(cam_T_board[:3, :3])[0],
                                    cam_T_board[:3, 3], K_TRUE, DIST_TRUE)[0].reshape(-1, 2)
        if not ((corners > 40).all() and (corners[:, 0] < SIZE[0] - 40).all()
                and (corners[:, 1] < SIZE[1] - 40).all()):
            continue
        # The camera must see the printed side: the board's z (into the card) away from it.
        if cam_T_board[2, 2] < 0.3:
            continue
        # The branch a real arm would be in: nearest an elbow-up pose over the table.
        q = min(solutions, key=lambda s: sum(abs(a - b) for a, b in zip(s, HOME, strict=True)))
        # What the calibration gets is the forward kinematics of these joints.
        cam_T_board = invert(BASE_T_CAM) @ forward(q) @ FLANGE_T_BOARD
        views.append(View(f"view{len(views):02d}.png", q, cam_T_board))
    return views


def write_views(folder: Path, views: list[View], seed: int = 0,
                board: Chessboard = BOARD) -> None:
    """The images and views.csv of ``views`` into ``folder``."""
    rng = np.random.default_rng(seed + 1000)
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "views.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", *UR3_JOINTS])
        for v in views:
            cv2.imwrite(str(folder / v.name), render(v.cam_T_board, rng, board))
            w.writerow([v.name, *(repr(float(a)) for a in v.joints)])
