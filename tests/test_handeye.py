"""edge-calibrate-camera on rendered chessboard views of a board on the UR3's flange.

The views come from tests/board_render.py: a known camera pose in the base frame, a known board
mount on the flange, joint angles from the inverse kinematics, images drawn so the detector has
to find the corners (noise 2 grey levels, blur, lens distortion). The calibration sees only
the images and the joint angles.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.calibrate_camera import calibrate_folder, parse_board
from edge.errors import ConfigError, DatasetError
from edge.handeye import (
    CALIBRATION_FILE,
    Chessboard,
    check_motions,
    load_calibration,
    rotation_angle_deg,
)
from edge.kinematics import forward
from tests.board_render import BASE_T_CAM, BOARD, FLANGE_T_BOARD, K_TRUE, make_views, write_views

ROOT = Path(__file__).resolve().parents[1]
SQUARE_MM = str(BOARD.square_m * 1000)


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "app.calibrate_camera", *map(str, args)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )


@pytest.fixture(scope="module")
def calibrated(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, subprocess.CompletedProcess[str]]:
    root = tmp_path_factory.mktemp("handeye")
    write_views(root / "views", make_views(20, seed=3), seed=3)
    profile = root / "profile" / "cam.toml"
    profile.parent.mkdir()
    profile.write_text("# a profile folder\n")
    done = run_cli(root / "views", "--profile", profile, "--board", "9x6",
                   "--square-mm", SQUARE_MM)
    return profile.parent / CALIBRATION_FILE, done


def test_recovers_camera_to_base_within_2mm_and_half_a_degree(calibrated) -> None:
    path, done = calibrated
    assert done.returncode == 0, done.stderr
    intrinsics, _, base_T_cam = load_calibration(path)
    error_mm = np.linalg.norm(base_T_cam[:3, 3] - BASE_T_CAM[:3, 3]) * 1000
    error_deg = rotation_angle_deg(base_T_cam[:3, :3].T @ BASE_T_CAM[:3, :3])
    print(f"camera-to-base error {error_mm:.2f} mm, {error_deg:.3f} deg")
    assert error_mm < 2.0
    assert error_deg < 0.5
    # The intrinsics and the board's mount on the flange come out too.
    assert intrinsics.fx == pytest.approx(K_TRUE[0, 0], rel=0.005)
    assert intrinsics.cy == pytest.approx(K_TRUE[1, 2], abs=2.0)
    doc = json.loads(path.read_text())
    flange_T_board = np.array(doc["flange_T_board"])
    assert np.linalg.norm(flange_T_board[:3, 3] - FLANGE_T_BOARD[:3, 3]) < 0.002


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovery_holds_for_other_view_sets(tmp_path: Path, seed: int) -> None:
    write_views(tmp_path, make_views(20, seed=seed), seed=seed)
    doc = calibrate_folder(tmp_path, BOARD)
    base_T_cam = np.array(doc["base_T_camera"])
    error_mm = np.linalg.norm(base_T_cam[:3, 3] - BASE_T_CAM[:3, 3]) * 1000
    error_deg = rotation_angle_deg(base_T_cam[:3, :3].T @ BASE_T_CAM[:3, :3])
    print(f"seed {seed}: camera-to-base error {error_mm:.2f} mm, {error_deg:.3f} deg")
    assert error_mm < 2.0 and error_deg < 0.5


def test_report_has_a_line_per_view_with_small_residuals(calibrated) -> None:
    path, done = calibrated
    assert "wrote" in done.stdout and str(path) in done.stdout
    views = json.loads(path.read_text())["residuals"]["views"]
    assert len(views) == 20
    assert sum(v["image"] in done.stdout for v in views) == 20
    # Noise of 2 grey levels moves corners by about 0.1 px: the whole chain from joint angles
    # to pixels agrees within a pixel, the board's mount within a few mm per view.
    assert max(v["chain_rms_px"] for v in views) < 1.0
    assert max(v["translation_mm"] for v in views) < 5.0


def test_too_few_views_is_refused(tmp_path: Path) -> None:
    write_views(tmp_path / "v", make_views(4, seed=5), seed=5)
    (tmp_path / "p.toml").write_text("")
    done = run_cli(tmp_path / "v", "--profile", tmp_path / "p.toml", "--square-mm", SQUARE_MM)
    assert done.returncode == 2
    assert "4 views" in done.stderr and "at least 5" in done.stderr
    assert not (tmp_path / CALIBRATION_FILE).exists()


def test_board_not_found_names_the_image(tmp_path: Path) -> None:
    folder = tmp_path / "v"
    write_views(folder, make_views(6, seed=6), seed=6)
    cv2.imwrite(str(folder / "view02.png"), np.full((480, 640), 128, np.uint8))
    (tmp_path / "p.toml").write_text("")
    done = run_cli(folder, "--profile", tmp_path / "p.toml", "--square-mm", SQUARE_MM)
    assert done.returncode == 2
    assert "view02.png" in done.stderr and "--skip-unfound" in done.stderr
    # Asked to, it calibrates on the other five and says which one it left out.
    done = run_cli(folder, "--profile", tmp_path / "p.toml", "--square-mm", SQUARE_MM,
                   "--skip-unfound")
    assert done.returncode == 0, done.stderr
    assert "skipped (board not found): ['view02.png']" in done.stdout
    assert json.loads((tmp_path / CALIBRATION_FILE).read_text())["skipped"] == ["view02.png"]
    # A board larger than the one shown is found in no image, and the error says so.
    done = run_cli(folder, "--profile", tmp_path / "p.toml", "--board", "11x6",
                   "--square-mm", SQUARE_MM)
    assert done.returncode == 2 and "6 of 6" in done.stderr


def test_bad_views_table_names_the_line(tmp_path: Path) -> None:
    folder = tmp_path / "v"
    folder.mkdir()
    (tmp_path / "p.toml").write_text("")
    with (folder / "views.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "shoulder_pan_joint"])
    done = run_cli(folder, "--profile", tmp_path / "p.toml", "--square-mm", "30")
    assert done.returncode == 2 and "missing column" in done.stderr and "elbow_joint" in done.stderr
    write_views(folder, make_views(1, seed=7), seed=7)
    text = (folder / "views.csv").read_text().splitlines()
    (folder / "views.csv").write_text("\n".join([text[0], text[1].replace(",", ",x", 1)]) + "\n")
    done = run_cli(folder, "--profile", tmp_path / "p.toml", "--square-mm", "30")
    assert done.returncode == 2 and "line 2" in done.stderr


def _poses(joint_sets: list[tuple[float, ...]]) -> list[np.ndarray]:
    return [forward(q) for q in joint_sets]


HOME = (0.3, -1.2, 1.4, -1.8, -1.57, 0.2)


def test_pure_translations_are_degenerate() -> None:
    # Shoulder lift and elbow moving together keep the wrist's orientation only approximately,
    # so build translations directly: the same flange rotation at several positions.
    base = forward(HOME)
    poses = []
    for dx in (0.0, 0.03, -0.02, 0.05, 0.01):
        p = base.copy()
        p[:3, 3] += (dx, -dx / 2, dx / 3)
        poses.append(p)
    with pytest.raises(DatasetError, match="pure translations"):
        check_motions(poses)


def test_rotations_about_one_axis_are_degenerate() -> None:
    # Only wrist 3 turns: every relative rotation is about the flange's z axis.
    sets = [(*HOME[:5], HOME[5] + math.radians(a)) for a in (0, 15, 30, 50, 70)]
    with pytest.raises(DatasetError, match="same axis"):
        check_motions(_poses(sets))
    # Turning wrist 2 as well gives a second axis.
    sets.append((*HOME[:4], HOME[4] + math.radians(25), HOME[5]))
    assert check_motions(_poses(sets)) > 10.0


def test_symmetric_board_is_refused() -> None:
    with pytest.raises(ConfigError, match="half turn"):
        Chessboard(8, 6, 0.03)
    with pytest.raises(ConfigError, match="COLSxROWS"):
        parse_board("9by6", 30.0)


def test_load_calibration_names_a_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / CALIBRATION_FILE
    bad.write_text(json.dumps({"format": 1, "camera_matrix": [[1, 0]]}))
    with pytest.raises(ConfigError, match=str(bad)):
        load_calibration(bad)


def test_load_calibration_refuses_another_format(tmp_path: Path) -> None:
    other = tmp_path / CALIBRATION_FILE
    other.write_text(json.dumps({"format": 2}))
    with pytest.raises(ConfigError, match="format 2, expected 1"):
        load_calibration(other)
