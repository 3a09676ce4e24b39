"""edge.handpose against synthetic projections of a known 3-D hand.

The hand is 21 points in its own frame (metres; palm in the z = 0 plane, so the frame the
module defines is the identity there), placed in front of a pinhole camera and projected; the
landmarks carry MediaPipe's relative z (pixels, scaled as x at the wrist's depth).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.handeye import rotation_angle_deg
from edge.handpose import (
    INDEX_MCP,
    PALM_LANDMARKS,
    PINKY_MCP,
    WRIST,
    CameraIntrinsics,
    hand_pose,
    palm_width_depth_error,
)

CAMERA = CameraIntrinsics(fx=600.0, fy=598.0, cx=320.0, cy=240.0, width=640, height=480)


def right_hand() -> np.ndarray:
    """21 points of a right hand (m): x towards the thumb, y to the fingers, z out of the palm."""
    pts = np.zeros((21, 3))
    pts[WRIST] = (0.0, -0.04, 0.0)
    bases = {INDEX_MCP: (0.038, 0.045), 9: (0.013, 0.05), 13: (-0.012, 0.047),
             PINKY_MCP: (-0.038, 0.04)}
    for base, (x, y) in bases.items():
        pts[base] = (x, y, 0.0)
        for k in (1, 2, 3):  # the fingers bent a little towards the palm side (+z)
            pts[base + k] = (x, y + 0.025 * k, 0.006 * k * k)
    for k, (x, y) in enumerate([(0.03, -0.025), (0.05, -0.005), (0.065, 0.01), (0.075, 0.025)]):
        pts[1 + k] = (x, y, 0.01 * k)
    return pts


PALM_WIDTH_M = float(np.linalg.norm(right_hand()[INDEX_MCP] - right_hand()[PINKY_MCP]))


def camera_T_hand(distance_m: float, tilt_deg: float, axis: tuple[float, float, float],
                  offset: tuple[float, float] = (0.05, -0.03)) -> np.ndarray:
    """The palm facing the camera (its normal towards -z), fingers up, then tilted."""
    face = np.diag([1.0, -1.0, -1.0])  # hand x -> image right, y -> up, z -> the camera
    a = np.asarray(axis, dtype=np.float64)
    tilt = cv2.Rodrigues(a / np.linalg.norm(a) * math.radians(tilt_deg))[0]
    t = np.eye(4)
    t[:3, :3] = tilt @ face
    t[:3, 3] = (*offset, distance_m)
    return t


def project(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(21, 3) landmarks: pixels and MediaPipe's relative z, of hand points under pose t."""
    cam = (t[:3, :3] @ pts.T).T + t[:3, 3]
    u = CAMERA.fx * cam[:, 0] / cam[:, 2] + CAMERA.cx
    v = CAMERA.fy * cam[:, 1] / cam[:, 2] + CAMERA.cy
    z = (cam[:, 2] - cam[WRIST, 2]) * CAMERA.fx / cam[WRIST, 2]
    return np.stack([u, v, z], axis=1)


def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = (t[:3, :3] @ right_hand().T).T + t[:3, 3]
    return pts[list(PALM_LANDMARKS)].mean(axis=0), t[:3, :3]


def depth_image(t: np.ndarray) -> np.ndarray:
    """A depth map (m) with each landmark's true depth on a small disc, holes (0) elsewhere."""
    depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
    lm = project(t, right_hand())
    cam_z = ((t[:3, :3] @ right_hand().T).T + t[:3, 3])[:, 2]
    for (u, v, _), z in zip(lm, cam_z, strict=True):
        cv2.circle(depth, (int(round(u)), int(round(v))), 2, float(z), -1)
    return depth


POSES = [(0.45, 0.0, (1, 0, 0)), (0.6, 35.0, (1, 0, 0)), (0.7, 40.0, (0, 1, 0)),
         (0.5, 30.0, (1, 1, 0.3))]


@pytest.mark.parametrize(("distance", "tilt", "axis"), POSES)
def test_depth_image_gives_the_pose(distance: float, tilt: float, axis: tuple) -> None:
    t = camera_T_hand(distance, tilt, axis)
    pose = hand_pose(project(t, right_hand()), CAMERA, depth_m=depth_image(t))
    centre, rotation = truth(t)
    assert pose.source == "depth" and pose.depth_error_m == 0.0
    # Only the depth map's float32 and the 5x5 window's rounding remain.
    assert np.linalg.norm(pose.position - centre) < 1e-3
    assert rotation_angle_deg(pose.rotation.T @ rotation) < 0.5


@pytest.mark.parametrize(("distance", "tilt", "axis"), POSES)
def test_palm_width_gives_the_pose_with_the_true_width(distance: float, tilt: float,
                                                       axis: tuple) -> None:
    t = camera_T_hand(distance, tilt, axis)
    pose = hand_pose(project(t, right_hand()), CAMERA, palm_width_m=PALM_WIDTH_M)
    centre, rotation = truth(t)
    assert pose.source == "palm-width"
    # Exact landmarks with MediaPipe's relative z and the true width: the inversion is exact
    # at any tilt and place in the image (what is left is rounding).
    assert np.linalg.norm(pose.position - centre) < 1e-6
    assert rotation_angle_deg(pose.rotation.T @ rotation) < 0.01


def test_without_relative_z_only_a_palm_facing_the_camera_is_exact() -> None:
    facing = camera_T_hand(0.5, 0.0, (1, 0, 0))
    pose = hand_pose(project(facing, right_hand())[:, :2], CAMERA, palm_width_m=PALM_WIDTH_M)
    assert np.linalg.norm(pose.position - truth(facing)[0]) < 1e-6
    # Tilted 35 deg, the flat reading loses the tilt: the palm looks narrower, so farther.
    tilted = camera_T_hand(0.6, 35.0, (0, 1, 0))
    pose = hand_pose(project(tilted, right_hand())[:, :2], CAMERA, palm_width_m=PALM_WIDTH_M)
    centre, rotation = truth(tilted)
    assert pose.position[2] > centre[2] + 0.05
    assert rotation_angle_deg(pose.rotation.T @ rotation) > 30.0


def test_the_stated_error_covers_a_wrong_width_and_noisy_landmarks() -> None:
    rng = np.random.default_rng(0)
    for distance, tilt, axis in POSES:
        t = camera_T_hand(distance, tilt, axis)
        centre, _ = truth(t)
        for width_error in (-0.1, 0.1):
            lm = project(t, right_hand())
            lm[:, :2] += rng.uniform(-1.0, 1.0, (21, 2))
            pose = hand_pose(lm, CAMERA, palm_width_m=PALM_WIDTH_M * (1 + width_error),
                             palm_width_rel_error=0.1, pixel_error_px=1.0)
            # The derived bound: relative width error + 2 px / width in px, of the distance.
            assert abs(pose.position[2] - centre[2]) <= pose.depth_error_m
            # And the bound is not vacuous: the width error alone is 10 % of the distance.
            assert pose.depth_error_m < 0.2 * distance


def test_error_formula() -> None:
    # 80 mm known to 6 %, 80 px wide, 2 px per landmark: 6 % + 5 % of 0.6 m.
    assert palm_width_depth_error(0.6, 80.0, 0.06, 2.0) == pytest.approx(0.066)


def test_base_frame_is_the_camera_pose_composed() -> None:
    t = camera_T_hand(0.5, 20.0, (0, 1, 0))
    base_T_cam = np.eye(4)
    base_T_cam[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 1.0]))[0]
    base_T_cam[:3, 3] = (0.4, -0.5, 0.6)
    lm = project(t, right_hand())
    in_cam = hand_pose(lm, CAMERA, depth_m=depth_image(t))
    in_base = hand_pose(lm, CAMERA, depth_m=depth_image(t), base_from_camera=base_T_cam)
    assert np.allclose(in_base.transform, base_T_cam @ in_cam.transform)


def test_left_hand_normal_points_out_of_its_palm() -> None:
    mirror = np.diag([-1.0, 1.0, 1.0])  # a left hand is a right hand mirrored in x
    left = right_hand() @ mirror.T
    t = camera_T_hand(0.5, 25.0, (1, 0, 0))
    cam = (t[:3, :3] @ left.T).T + t[:3, 3]
    lm = project(np.eye(4), cam)
    pose = hand_pose(lm, CAMERA, handedness="left", palm_width_m=PALM_WIDTH_M)
    # The palm faces the camera: its normal points back towards it (negative z).
    assert pose.rotation[2, 2] < -0.8
    as_right = hand_pose(lm, CAMERA, handedness="right", palm_width_m=PALM_WIDTH_M)
    assert as_right.rotation[2, 2] > 0.8


def test_palm_seen_edge_on_or_too_small_is_refused() -> None:
    # Turned about the finger axis on the optical axis: edge-on.
    t = camera_T_hand(0.5, 90.0, (0, 1, 0), offset=(0.0, 0.0))
    lm = project(t, right_hand())
    with pytest.raises(ValueError, match="edge-on|collinear"):
        hand_pose(lm[:, :2], CAMERA)  # no relative z: the three points are collinear
    far = project(camera_T_hand(8.0, 0.0, (1, 0, 0)), right_hand())
    with pytest.raises(ValueError, match="px wide"):
        hand_pose(far, CAMERA)
    with pytest.raises(ValueError, match="21 landmarks"):
        hand_pose(np.zeros((20, 2)), CAMERA)


def test_intrinsics_scale_with_the_frame() -> None:
    half = CAMERA.scaled(320, 240)
    assert (half.fx, half.fy, half.cx, half.cy) == (300.0, 299.0, 160.0, 120.0)
    # A pixel seen at half size back-projects to the same ray.
    ray = CAMERA.back_project(np.array([[400.0, 100.0]]), np.ones(1))
    assert np.allclose(half.back_project(np.array([[200.0, 50.0]]), np.ones(1)), ray)
