"""``python -m export.render_dynamic``: 20-frame dynamic hand-gesture clips from real parts.

No real video of waving or beckoning exists here, so the clips are composed, not filmed:

* the hand is a **real hand crop** from ``hand-photos`` (its labelled box, cut by
  ``edge.crops.crop_hand`` at ``edge.crops.BOX_SCALE``, under a feathered elliptical mask);
* it moves over a **real photo background**: a region of another photo of the same split part
  that does not overlap that photo's hand box;
* the motion of the trajectory classes (clockwise, counter-clockwise, move) is a **real index
  fingertip trajectory** of ``hand-landmarks/point_history.csv`` (16 points resampled to 20
  frames); "still" is a real "stop" row (a fingertip held still, with its real tremor);
* waving (side to side, the wrist swinging the hand) and beckoning (a backward curl: the hand
  tilting back and shrinking away, then returning) are the paper's two dynamic gestures; their
  motion is drawn from a parametric model with a real "stop" row's tremor added;
* every clip gets the paper's augmentations: a random, centre or corner crop of the frame with
  scale jitter, the same for its 20 frames.

The hand shape (finger count) is drawn at random for every class: the gesture is the motion.

Train and held-out clips come from **disjoint source photos and trajectory rows**: ``--part
train`` draws from the training + validation photos of ``export.hands_eval.photo_split`` (frame
blocks of a session stay on one side) and the training + validation rows of the trajectory
split (blocks of 20 rows), ``--part test`` from the test ones only. A clip is a function of
``(seed, clip number, part, the data)`` alone.

Layout written::

    DIR/clips.npz    clips (n, 20, 48, 64, 3) uint8 RGB, labels (n,) int64
    DIR/labels.csv   clip,label,hand_photo,background_photo,trajectory_row,crop
    DIR/info.json    classes, seed, part, data paths, clip count
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.crops import box_rect, crop_hand
from edge.errors import ConfigError, DatasetError
from export.hands_data import (
    Photo,
    load_feature_csv,
    load_photos,
    row_groups,
    stratified_split,
)
from export.hands_eval import photo_split
from export.jobs import exit_status

DYN_CLASSES = ("wave", "beckon", "clockwise", "counter_clockwise", "move", "still")
#: The paper's clip: 20 frames (its buffer queue of 20) of 48x64 RGB.
FRAMES = 20
CLIP_SIZE = (64, 48)  # width, height
#: Frames are composed on a larger canvas, then cropped (the augmentation) and resized with
#: INTER_AREA: the hand's edges are antialiased as a camera's downscaled image is.
CANVAS = (160, 120)
#: point_history.csv class -> our class (0 stop, 1 clockwise, 2 counter-clockwise, 3 move).
TRAJECTORY_OF = {"still": 0, "clockwise": 1, "counter_clockwise": 2, "move": 3}
#: The split seed of ``models/hand-fingers`` (export.hands_train): the same held-out photos.
SPLIT_SEED = 0
PARTS = ("train", "test")
CROP_MODES = ("random", "centre", "top-left", "top-right", "bottom-left", "bottom-right")
ARCHIVE, LABELS_FILE, INFO_FILE = "clips.npz", "labels.csv", "info.json"
HAND_CROP_PX = 96


@dataclass(frozen=True)
class Sources:
    """The real parts one split part draws from."""

    photos_root: Path
    photos: list[Photo]
    photo_rows: np.ndarray  # indices into photos
    trajectories: np.ndarray  # (n, 16, 2) fingertip points, relative, / image width, height
    trajectory_classes: np.ndarray  # (n,) point_history class
    trajectory_rows: np.ndarray  # indices into trajectories
    part: str


def load_sources(photos_root: Path, point_history: Path, part: str,
                 split_seed: int = SPLIT_SEED) -> Sources:
    """The photos and trajectory rows of ``part`` ("train": training + validation rows of both
    splits, "test": their test rows)."""
    if part not in PARTS:
        raise ConfigError(f"part {part!r} is not one of {list(PARTS)}")
    photos = load_photos(photos_root)
    tr, va, te = photo_split(photos, split_seed)
    x, y = load_feature_csv(point_history, 32, 4)
    ttr, tva, tte = stratified_split(y, row_groups(len(y)), split_seed)
    photo_rows = np.sort(np.concatenate([tr, va])) if part == "train" else np.sort(te)
    traj_rows = np.sort(np.concatenate([ttr, tva])) if part == "train" else np.sort(tte)
    return Sources(Path(photos_root), photos, photo_rows, x.reshape(-1, 16, 2), y, traj_rows,
                   part)


def _read_rgb(src: Sources, i: int) -> np.ndarray:
    path = src.photos_root / "images" / src.photos[i].filename
    bgr = cv2.imread(str(path))
    if bgr is None:
        raise DatasetError(f"{path} is not a readable image; is {src.photos_root} a "
                           "hand-photos folder?")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def hand_sprite(image_rgb: np.ndarray, box: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The hand of a labelled box as an RGB crop and a float alpha mask in [0, 1]: an ellipse
    of the box's proportions inside the crop, feathered over a few pixels (no segmentation
    exists for these photos; the ellipse keeps most of the box's own background out)."""
    rect = box_rect(box)
    crop = crop_hand(image_rgb, rect, HAND_CROP_PX)
    x0, y0, x1, y1 = box
    s = HAND_CROP_PX / rect.width
    axes = (max(2, int(0.5 * (x1 - x0) * s)), max(2, int(0.5 * (y1 - y0) * s)))
    mask = np.zeros((HAND_CROP_PX, HAND_CROP_PX), np.float32)
    c = HAND_CROP_PX // 2
    cv2.ellipse(mask, (c, c), axes, 0, 0, 360, 1.0, -1, cv2.LINE_AA)
    return crop, cv2.GaussianBlur(mask, (0, 0), 2.5)


def background(image_rgb: np.ndarray, box: Sequence[int], rng: np.random.Generator
               ) -> np.ndarray:
    """A canvas-sized region of a photo that avoids its hand box (the farthest of a few
    random 4:3 windows when none avoids it), resized to ``CANVAS``."""
    h, w = image_rgb.shape[:2]
    bx0, by0, bx1, by1 = box
    best, best_overlap = None, math.inf
    for _ in range(12):
        wh = int(h * rng.uniform(0.4, 0.7))
        ww = min(w, int(wh * CANVAS[0] / CANVAS[1]))
        x0, y0 = int(rng.integers(0, w - ww + 1)), int(rng.integers(0, h - wh + 1))
        overlap = (max(0, min(x0 + ww, bx1) - max(x0, bx0))
                   * max(0, min(y0 + wh, by1) - max(y0, by0)))
        if overlap < best_overlap:
            best, best_overlap = (x0, y0, ww, wh), overlap
        if overlap == 0:
            break
    assert best is not None
    x0, y0, ww, wh = best
    return cv2.resize(image_rgb[y0:y0 + wh, x0:x0 + ww], CANVAS, interpolation=cv2.INTER_AREA)


def _resample(points: np.ndarray, n: int = FRAMES) -> np.ndarray:
    """16 trajectory points -> ``n`` by linear interpolation over the same time span."""
    t0, t1 = np.linspace(0, 1, len(points)), np.linspace(0, 1, n)
    return np.stack([np.interp(t1, t0, points[:, 0]), np.interp(t1, t0, points[:, 1])], 1)


@dataclass(frozen=True)
class Motion:
    """Per frame: hand centre (canvas px), scale, in-plane rotation (deg), vertical squash."""

    centre: np.ndarray  # (FRAMES, 2)
    scale: np.ndarray
    rotation_deg: np.ndarray
    squash: np.ndarray


def _pick_row(src: Sources, cls: int, rng: np.random.Generator) -> int:
    rows = src.trajectory_rows[src.trajectory_classes[src.trajectory_rows] == cls]
    if len(rows) == 0:
        raise DatasetError(f"no point_history rows of class {cls} in the {src.part} part")
    return int(rows[rng.integers(len(rows))])


def motion(label: str, src: Sources, rng: np.random.Generator) -> tuple[Motion, int]:
    """The hand's motion for ``label`` and the trajectory row it used."""
    cw, ch = CANVAS
    # One gain for every class: point_history is relative to its camera's image, and the
    # hand here is nearer the camera; "still" keeps its tiny real amplitude.
    gain = rng.uniform(3.0, 4.5)
    t = np.arange(FRAMES) / FRAMES
    ones = np.ones(FRAMES)
    if label in TRAJECTORY_OF:
        row = _pick_row(src, TRAJECTORY_OF[label], rng)
        path = _resample(src.trajectories[row]) * np.array([cw, ch]) * gain
        scale, rot, squash = ones.copy(), np.zeros(FRAMES), ones.copy()
    else:
        row = _pick_row(src, TRAJECTORY_OF["still"], rng)  # real tremor on the model motion
        tremor = _resample(src.trajectories[row]) * np.array([cw, ch]) * gain
        cycles, phase = rng.uniform(1.2, 2.5), rng.uniform(0, 2 * np.pi)
        wave = np.sin(2 * np.pi * cycles * t + phase)
        if label == "wave":  # side to side, the wrist swinging the hand about its base
            amp = rng.uniform(0.12, 0.25) * cw
            path = np.stack([amp * wave, 0.04 * ch * np.cos(4 * np.pi * cycles * t)], 1)
            rot, scale, squash = rng.uniform(10, 25) * wave, ones.copy(), ones.copy()
        elif label == "beckon":  # a backward curl: tilts back (squash), moves away (shrinks)
            curl = 0.5 - 0.5 * np.cos(2 * np.pi * cycles * t + phase)
            path = np.stack([np.zeros(FRAMES), -rng.uniform(0.02, 0.08) * ch * curl], 1)
            scale = 1 - rng.uniform(0.15, 0.3) * curl
            squash = 1 - rng.uniform(0.3, 0.55) * curl
            rot = rng.uniform(-8, 8) * curl
        else:
            raise ConfigError(f"gesture {label!r} is not one of {list(DYN_CLASSES)}")
        path = path + tremor
    # Place the path so that it lies inside the canvas where it can.
    lo, hi = path.min(0), path.max(0)
    margin = np.array([0.2 * cw, 0.25 * ch])
    start = np.array([rng.uniform(margin[i] - lo[i], max(margin[i] - lo[i],
                                                          (cw, ch)[i] - margin[i] - hi[i]))
                      for i in range(2)])
    return Motion(path + start, scale, rot, squash), row


def _crop_window(mode: str, rng: np.random.Generator) -> tuple[int, int, int, int]:
    """The paper's crops: (x, y, w, h) of a 4:3 window of the canvas, scale-jittered."""
    cw, ch = CANVAS
    z = rng.uniform(0.75, 1.0)
    w, h = int(round(cw * z)), int(round(ch * z))
    if mode == "random":
        x, y = int(rng.integers(0, cw - w + 1)), int(rng.integers(0, ch - h + 1))
    elif mode == "centre":
        x, y = (cw - w) // 2, (ch - h) // 2
    else:
        x = 0 if "left" in mode else cw - w
        y = 0 if "top" in mode else ch - h
    return x, y, w, h


def compose(sprite: tuple[np.ndarray, np.ndarray], bg: np.ndarray, m: Motion,
            hand_px: float, window: tuple[int, int, int, int], noise_sd: float,
            rng: np.random.Generator) -> np.ndarray:
    """The clip's ``(FRAMES, H, W, 3)`` uint8 RGB frames: the sprite warped along ``m`` over
    ``bg``, each frame cropped to ``window`` and resized to ``CLIP_SIZE``."""
    crop, mask = sprite
    x, y, w, h = window
    c = HAND_CROP_PX / 2
    out = np.empty((FRAMES, CLIP_SIZE[1], CLIP_SIZE[0], 3), np.uint8)
    base = bg.astype(np.float32)
    for k in range(FRAMES):
        s = hand_px / HAND_CROP_PX * m.scale[k]
        a = np.deg2rad(m.rotation_deg[k])
        # sprite pixel -> canvas: centre, squash vertically (the tilt), rotate, scale, move.
        rs = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * s
        lin = rs @ np.diag([1.0, m.squash[k]])
        aff = np.hstack([lin, (m.centre[k] - lin @ np.array([c, c]))[:, None]])
        hand = cv2.warpAffine(crop, aff, CANVAS, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        alpha = cv2.warpAffine(mask, aff, CANVAS, flags=cv2.INTER_LINEAR)[..., None]
        frame = base * (1 - alpha) + hand * alpha
        small = cv2.resize(frame[y:y + h, x:x + w], CLIP_SIZE, interpolation=cv2.INTER_AREA)
        small = small + rng.normal(0, noise_sd, small.shape)
        out[k] = np.clip(small, 0, 255).astype(np.uint8)
    return out


@dataclass(frozen=True)
class ClipRecord:
    clip: str
    label: str
    hand_photo: str
    background_photo: str
    trajectory_row: int
    crop: str


def render_clip(src: Sources, seed: int, number: int, label: str
                ) -> tuple[np.ndarray, ClipRecord]:
    """Clip ``number`` of ``seed`` showing ``label``: ``(FRAMES, 48, 64, 3)`` uint8 RGB."""
    if label not in DYN_CLASSES:
        raise ConfigError(f"gesture {label!r} is not one of {list(DYN_CLASSES)}")
    rng = np.random.default_rng([seed, number, PARTS.index(src.part)])
    hand_i, bg_i = (int(src.photo_rows[j]) for j in rng.choice(len(src.photo_rows), 2,
                                                               replace=False))
    hand_photo, bg_photo = src.photos[hand_i], src.photos[bg_i]
    sprite = hand_sprite(_read_rgb(src, hand_i), hand_photo.box)
    bg = background(_read_rgb(src, bg_i), bg_photo.box, rng)
    m, row = motion(label, src, rng)
    mode = CROP_MODES[int(rng.integers(len(CROP_MODES)))]
    window = _crop_window(mode, rng)
    hand_px = CANVAS[1] * rng.uniform(0.4, 0.6)
    frames = compose(sprite, bg, m, hand_px, window, rng.uniform(0.5, 2.5), rng)
    rec = ClipRecord(f"{number:05d}_{label}", label, hand_photo.filename, bg_photo.filename,
                     row, mode)
    return frames, rec


def clip_labels(seed: int, clips: int) -> list[str]:
    """Labels of clips 0..clips-1: every class equally often, in a seeded order."""
    labels = [DYN_CLASSES[i % len(DYN_CLASSES)] for i in range(clips)]
    np.random.default_rng([seed, 1 << 30]).shuffle(labels)
    return labels


def render_set(src: Sources, seed: int, clips: int, log: Any = print
               ) -> tuple[np.ndarray, np.ndarray, list[ClipRecord]]:
    """``clips`` clips (n, FRAMES, 48, 64, 3) uint8, their class indices and records.

    Blocks for about 10 ms per clip on one core (two JPEG reads and 20 small warps)."""
    if clips < 1:
        raise ConfigError(f"--clips {clips}; allowed: at least 1")
    xs = np.empty((clips, FRAMES, CLIP_SIZE[1], CLIP_SIZE[0], 3), np.uint8)
    recs = []
    for n, label in enumerate(clip_labels(seed, clips)):
        xs[n], rec = render_clip(src, seed, n, label)
        recs.append(rec)
        if (n + 1) % 500 == 0:
            log(f"  rendered {n + 1}/{clips} clips")
    y = np.array([DYN_CLASSES.index(r.label) for r in recs], np.int64)
    return xs, y, recs


def write_set(out: Path, src: Sources, seed: int, clips: int, point_history: Path,
              log: Any = print) -> list[ClipRecord]:
    """Render into ``out`` (clips.npz, labels.csv, info.json)."""
    xs, y, recs = render_set(src, seed, clips, log)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / ARCHIVE, clips=xs, labels=y)
    with open(out / LABELS_FILE, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["clip", "label", "hand_photo", "background_photo", "trajectory_row",
                     "crop"])
        for r in recs:
            wr.writerow([r.clip, r.label, r.hand_photo, r.background_photo, r.trajectory_row,
                         r.crop])
    info = {"classes": list(DYN_CLASSES), "seed": seed, "part": src.part, "clips": clips,
            "frames": FRAMES, "size": list(CLIP_SIZE), "photos": str(src.photos_root),
            "point_history": str(point_history), "split_seed": SPLIT_SEED,
            "what": "synthetic clips composed from real hand crops, real photo backgrounds and "
                    "real fingertip trajectories (not video of people)"}
    (out / INFO_FILE).write_text(json.dumps(info, indent=1) + "\n")
    return recs


def read_set(root: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(clips, labels, info) of a folder written by ``write_set``."""
    path, info_path = root / ARCHIVE, root / INFO_FILE
    if not path.is_file() or not info_path.is_file():
        raise DatasetError(f"{root} holds no {ARCHIVE} + {INFO_FILE}; render it with "
                           "python -m export.render_dynamic")
    info = json.loads(info_path.read_text())
    if tuple(info.get("classes", ())) != DYN_CLASSES:
        raise DatasetError(f"{info_path}: classes {info.get('classes')}, expected "
                           f"{list(DYN_CLASSES)}; re-render the set")
    with np.load(path) as z:
        return z["clips"], z["labels"], info


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.render_dynamic",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--photos", type=Path, required=True, help="hand-photos folder "
                    "(images/ + labels.csv), e.g. ../shared/data/hand-photos")
    ap.add_argument("--point-history", type=Path, required=True,
                    help="point_history.csv, e.g. ../shared/data/hand-landmarks/point_history.csv")
    ap.add_argument("--part", choices=PARTS, required=True,
                    help="which disjoint part of the photos and trajectory rows to draw from")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--clips", type=int, required=True, help="clips (classes balanced)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    def job() -> None:
        src = load_sources(args.photos, args.point_history, args.part)
        recs = write_set(args.out, src, args.seed, args.clips, args.point_history)
        print(f"wrote {len(recs)} clips ({args.part} part, seed {args.seed}) to {args.out}")

    return exit_status("render_dynamic", job)


if __name__ == "__main__":
    raise SystemExit(main())
