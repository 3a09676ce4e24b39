"""``edge-calibrate-camera``: camera intrinsics and the camera-to-base transform, into a profile.

    edge-calibrate-camera VIEWS_DIR --profile profiles/NAME.toml --board 9x6 --square-mm 25
                          [--views views.csv] [--skip-unfound] [--out FILE] [--json]

``VIEWS_DIR`` holds the board images (any format OpenCV reads) and ``views.csv``: a header
``image,shoulder_pan_joint,shoulder_lift_joint,elbow_joint,wrist_1_joint,wrist_2_joint,
wrist_3_joint`` and one row per image: its file name (relative to the folder) and the UR3's
joint positions in radians when it was taken (as ``/joint_states`` reports them). The
chessboard (``--board`` inner corners COLSxROWS, ``--square-mm``) is fixed on the flange, the
camera fixed in the cell (eye-to-hand).

The flange poses come from the joint states through ``edge.kinematics.forward``; intrinsics from
``cv2.calibrateCamera`` on the same views, board poses by PnP, then ``cv2.calibrateHandEye``
(Tsai-Lenz) on the inverted flange poses (``edge.handeye``). Writes ``camera-calibration.json``
beside the profile (``--out`` elsewhere) and prints the residual report (``--json``: the whole
document). Blocks for about 0.05 s per view (detection). Exit 0, or 2 with a message saying
what to fix (an unreadable image, the board not found in an image, fewer than 5 views, motions
that rotate about one axis only).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from edge.commands import UR3_JOINTS
from edge.errors import ConfigError, DatasetError, GestureEdgeError
from edge.handeye import (
    CALIBRATION_FILE,
    Chessboard,
    calibrate_eye_to_hand,
    calibrate_intrinsics,
    calibration_to_dict,
    find_corners,
)
from edge.kinematics import forward

VIEWS_FILE = "views.csv"
EXIT_OK, EXIT_BAD_INPUT = 0, 2


def read_views(path: Path) -> list[tuple[str, tuple[float, ...]]]:
    """(image name, six joint angles in radians) per row of a ``views.csv``.

    Raises ``DatasetError`` naming the file, the row and the field when it is malformed.
    """
    if not path.is_file():
        raise DatasetError(
            f"{path} not found: the views folder needs a {VIEWS_FILE} with columns"
            f" image,{','.join(UR3_JOINTS)}"
        )
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("image", *UR3_JOINTS) if c not in (reader.fieldnames or [])]
        if missing:
            raise DatasetError(
                f"{path}: missing column(s) {missing}; header must be"
                f" image,{','.join(UR3_JOINTS)}"
            )
        rows = []
        for n, row in enumerate(reader, start=2):
            try:
                q = tuple(float(row[j]) for j in UR3_JOINTS)
            except (TypeError, ValueError):
                raise DatasetError(
                    f"{path} line {n}: joint positions must be numbers (radians), got"
                    f" {[row[j] for j in UR3_JOINTS]}"
                ) from None
            if not all(math.isfinite(v) for v in q):
                raise DatasetError(f"{path} line {n}: joint positions {q} are not finite")
            rows.append((row["image"], q))
    return rows


def parse_board(text: str, square_mm: float) -> Chessboard:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(
            f"--board {text!r}: give the inner corners as COLSxROWS, e.g. 9x6"
        ) from None
    return Chessboard(cols, rows, square_mm / 1000.0)


def calibrate_folder(folder: Path, board: Chessboard, views_file: Path | None = None,
                     skip_unfound: bool = False) -> dict:
    """Detect, calibrate and return the calibration document (``calibration_to_dict``)."""
    views = read_views(views_file or folder / VIEWS_FILE)
    names, corners, flanges = [], [], []
    unfound: list[str] = []
    size: tuple[int, int] | None = None
    for name, q in views:
        image = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise DatasetError(f"image {folder / name} (listed in {VIEWS_FILE}) cannot be read")
        here = (image.shape[1], image.shape[0])
        if size is None:
            size = here
        elif here != size:
            raise DatasetError(
                f"image {name} is {here[0]}x{here[1]}, the first was {size[0]}x{size[1]}:"
                " every view must come from the same camera mode"
            )
        found = find_corners(image, board)
        if found is None:
            unfound.append(name)
            continue
        names.append(name)
        corners.append(found)
        flanges.append(forward(q))
    if unfound and not skip_unfound:
        raise DatasetError(
            f"the {board.cols}x{board.rows} chessboard was not found in {len(unfound)} of"
            f" {len(views)} image(s): {unfound}; check --board (inner corners) and the images,"
            " or pass --skip-unfound to calibrate without them"
        )
    if size is None:
        raise DatasetError(f"{VIEWS_FILE} in {folder} lists no views")
    intrinsics, cam_T_board = calibrate_intrinsics(corners, board, size)
    result = calibrate_eye_to_hand(flanges, cam_T_board, board, intrinsics, corners)
    doc = calibration_to_dict(intrinsics, result, board, names)
    doc["skipped"] = unfound
    return doc


def report(doc: dict) -> str:
    """The residual report: one line per view and the worst figures."""
    res = doc["residuals"]
    t = np.array(doc["base_T_camera"])
    lines = [
        f"camera at {np.round(t[:3, 3], 4).tolist()} m in the base frame;"
        f" fx {doc['camera_matrix'][0][0]:.1f} fy {doc['camera_matrix'][1][1]:.1f} px",
        f"intrinsics RMS {res['intrinsics_rms_px']:.3f} px; flange rotation axes spread"
        f" {res['axis_spread_deg']:.1f} deg; {len(res['views'])} views",
        "view: intrinsics px | chain px | board-on-flange mm, deg",
    ]
    for v in res["views"]:
        lines.append(
            f"  {v['image']}: {v['intrinsics_rms_px']:.3f} | {v['chain_rms_px']:.3f} |"
            f" {v['translation_mm']:.2f}, {v['rotation_deg']:.3f}"
        )
    worst_mm = max(v["translation_mm"] for v in res["views"])
    worst_px = max(v["chain_rms_px"] for v in res["views"])
    lines.append(f"worst: {worst_mm:.2f} mm, chain {worst_px:.2f} px")
    if doc.get("skipped"):
        lines.append(f"skipped (board not found): {doc['skipped']}")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-calibrate-camera", description=__doc__.split("\n")[0])
    p.add_argument("views_dir", type=Path, help="folder of board images and views.csv")
    p.add_argument("--profile", type=Path, required=True,
                   help="the profile whose folder gets camera-calibration.json")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square-mm", type=float, required=True, help="side of a square, mm")
    p.add_argument("--views", type=Path, default=None,
                   help=f"the joint-state table (default VIEWS_DIR/{VIEWS_FILE})")
    p.add_argument("--skip-unfound", action="store_true",
                   help="calibrate without the images where the board is not found")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output file (default PROFILE_DIR/{CALIBRATION_FILE})")
    p.add_argument("--json", action="store_true", help="print the whole document")
    return p


def main(argv: list[str] | None = None) -> int:
    """Calibrate, write the file, print the report; exit 0, or 2 naming what to fix."""
    args = _parser().parse_args(argv)
    try:
        if not args.profile.is_file():
            raise ConfigError(f"--profile {args.profile} is not a file; name the profile's .toml")
        if not args.views_dir.is_dir():
            raise DatasetError(f"views folder {args.views_dir} does not exist")
        board = parse_board(args.board, args.square_mm)
        doc = calibrate_folder(args.views_dir, board, args.views, args.skip_unfound)
        out = args.out or args.profile.parent / CALIBRATION_FILE
        out.write_text(json.dumps(doc, indent=1) + "\n")
    except (GestureEdgeError, cv2.error) as exc:
        sys.stderr.write(f"edge-calibrate-camera: {exc}\n")
        return EXIT_BAD_INPUT
    print(json.dumps(doc, indent=1) if args.json else report(doc))
    print(f"wrote {out}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
