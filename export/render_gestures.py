"""``edge-render-gestures``: rendered clips of the ten arm gestures of the motion-history paper.

No real video of these gestures exists here, so they are rendered: an articulated figure
(torso, head, upper arms, forearms, hands) faces the camera and performs one gesture with
either arm, at a random speed (20-35 frames, in the paper's proportions: 495 clips of 20-25
frames, 2410 of 25-30, 1665 of 30-35), size and position, with camera noise, a lighting drift,
distractor motion and the paper's augmentations (brightness, shift, zoom, perspective, each
drawn at random and combined). "none" clips hold invalid movements (a small fidget, a hand to
the head and back, a tremor, a distractor alone) that must give no command.

Layout written (what ``drivers.camera`` replays and ``edge-eval --pipeline mhi`` reads)::

    DIR/labels.csv            clip,label,arm,frames,gesture_start,gesture_frames
    DIR/clips/<clip>/0000.png ... one folder of frames per clip
    DIR/replay.toml           a camera replay script playing every clip once, labelled

Directions are the person's own: "left" is the person's left (the image's right, since the
person faces the camera), "inward" towards their body. Each clip starts with the arm still at
the gesture's first pose (``gesture_start`` frames) and ends still at its last pose, so the
recogniser sees the end of the movement. A clip is a function of ``(seed, clip number)``
alone: the same command writes the same images on this machine.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.errors import ConfigError, DatasetError
from edge.mhi_map import MHI10_GESTURES, MHI10_LABELS, MHI_NONE

GESTURES, NONE_LABEL, LABELS = MHI10_GESTURES, MHI_NONE, MHI10_LABELS
FPS = 30
#: The paper's gesture lengths: frames 20-25 (495 clips), 25-30 (2410), 30-35 (1665).
LENGTH_BINS = ((20, 24), (25, 29), (30, 35))
LENGTH_WEIGHTS = (495, 2410, 1665)
#: Still frames before the gesture and after it: the recogniser needs a few quiet frames to
#: see that a gesture ended, and the replay needs a pause between clips.
LEAD_FRAMES = 6
TAIL_FRAMES = 12
DEFAULT_SIZE = (160, 120)
LABELS_FILE = "labels.csv"
SCRIPT_FILE = "replay.toml"

# Body geometry in shoulder widths (image y grows downwards).
UPPER_ARM = 0.75
FOREARM = 0.7
REACH = UPPER_ARM + FOREARM - 1e-3
REST = np.array([0.15, 1.35])  # the hand hanging beside the hip, relative to its shoulder


@dataclass(frozen=True)
class ClipInfo:
    clip: str
    label: str
    arm: str
    frames: int
    gesture_start: int
    gesture_frames: int


def _ease(p: np.ndarray) -> np.ndarray:
    # A bell-shaped speed profile (start and end at rest), as human reaching movements have.
    return 0.5 - 0.5 * np.cos(np.pi * p)


def _line(a: tuple[float, float], b: tuple[float, float]) -> Callable[[np.ndarray], np.ndarray]:
    a_, b_ = np.array(a), np.array(b)
    return lambda p: a_ + np.outer(_ease(p), b_ - a_)


def _path(label: str, out: float, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """The hand's path over phase 0..1 relative to its shoulder; ``out`` is +1 towards the
    arm's own side (away from the body), -1 towards the body's midline."""
    j = lambda: rng.uniform(-0.08, 0.08)  # noqa: E731 - a person never repeats a path exactly
    # x offsets that reach the other side are measured from the shoulder (0.5 from the centre).
    if label in ("up", "down"):
        low, high = (out * 0.3 + j(), 0.35 + j()), (out * 0.2 + j(), -1.15 + j())
        return _line(low, high) if label == "up" else _line(high, low)
    if label in ("left", "right"):
        # The person's left is image +x; ``out`` is +1 on the image side of the arm.
        y = 0.25 + j()
        mid = -out * 0.5  # image x of the body's midline, from this shoulder
        a, b = (mid - 0.8 + j(), y), (mid + 0.8 + j(), y)
        return _line(a, b) if label == "left" else _line(b, a)
    if label in ("inward", "outward"):
        far, near = (out * 1.05 + j(), 0.9 + j()), (-out * 0.4 + j(), 0.15 + j())
        return _line(far, near) if label == "inward" else _line(near, far)
    if label == "start":  # a wave: the raised hand swings side to side twice
        cx, cy, amp = out * 0.4 + j(), -0.6 + j(), 0.3 + j()
        return lambda p: np.stack([cx + amp * np.sin(4 * np.pi * p),
                                   cy + 0.05 * np.cos(8 * np.pi * p)], 1)
    if label == "stop":  # the straight arm raised sideways to shoulder height, palm out
        a0, a1 = math.radians(85 + 5 * j()), math.radians(5 + 50 * j())
        return lambda p: np.stack([out * REACH * 0.97 * np.cos(a0 + (a1 - a0) * _ease(p)),
                                   REACH * 0.97 * np.sin(a0 + (a1 - a0) * _ease(p))], 1)
    if label in ("open", "close"):  # one circle: counter-clockwise in the image, or clockwise
        cx, cy, r = out * 0.45 + j(), 0.1 + j(), 0.38 + j()
        turn = -1.0 if label == "open" else 1.0
        return lambda p: np.stack([cx + r * np.sin(turn * 2 * np.pi * _ease(p)),
                                   cy - r * np.cos(turn * 2 * np.pi * _ease(p))], 1)
    # none: an invalid movement, small or unlike any gesture.
    rest = REST * np.array([out, 1.0])
    kind = rng.integers(4)
    if kind == 0:  # a fidget: the resting hand drifts a little and back
        d = rng.uniform(-0.25, 0.25, 2)
        return lambda p: rest + np.outer(np.sin(np.pi * p), d)
    if kind == 1:  # a hand to the face and half way back
        face = np.array([-out * 0.45 + j(), -0.55 + j()])
        mid = np.array([out * 0.3, 0.6])
        return lambda p: mid + np.outer(np.sin(np.pi * p) ** 2, face - mid)
    if kind == 2:  # a tremor around a held pose
        c = np.array([out * 0.5 + j(), 0.3 + j()])
        return lambda p: c + 0.04 * np.stack([np.sin(37 * p), np.cos(23 * p)], 1)
    return lambda p: np.tile(rest, (len(p), 1))  # still: the distractor alone moves


def elbow_for(shoulder: np.ndarray, hand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-link inverse kinematics: (elbow, reachable hand), the elbow bent downwards."""
    v = hand - shoulder
    d = float(np.hypot(*v))
    if d > REACH:
        v, d = v * (REACH / d), REACH
    d = max(d, 1e-6)
    base = math.atan2(v[1], v[0])
    cos_b = (UPPER_ARM ** 2 + d ** 2 - FOREARM ** 2) / (2 * UPPER_ARM * d)
    b = math.acos(max(-1.0, min(1.0, cos_b)))
    options = [shoulder + UPPER_ARM * np.array([math.cos(base + s * b), math.sin(base + s * b)])
               for s in (1.0, -1.0)]
    elbow = max(options, key=lambda e: e[1])
    return elbow, shoulder + v


def _gesture_length(rng: np.random.Generator) -> int:
    w = np.asarray(LENGTH_WEIGHTS, float)
    lo, hi = LENGTH_BINS[rng.choice(len(LENGTH_BINS), p=w / w.sum())]
    return int(rng.integers(lo, hi + 1))


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    top, bottom = rng.uniform(60, 200, 3), rng.uniform(40, 180, 3)
    t = np.linspace(0, 1, h)[:, None, None]
    img = (top * (1 - t) + bottom * t).repeat(w, 1)
    for _ in range(int(rng.integers(1, 5))):  # furniture, doors, posters
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        x1, y1 = x0 + int(rng.integers(8, w // 2)), y0 + int(rng.integers(8, h // 2))
        cv2.rectangle(img, (x0, y0), (x1, y1), rng.uniform(30, 230, 3).tolist(), -1)
    return img.astype(np.float32)


def _contrasting(rng: np.random.Generator, bg: np.ndarray) -> list[float]:
    """A colour at least 50 grey levels from the background's mean: a camera sees a person
    against a wall, not a figure painted in the wall's colour (who would be invisible to any
    camera method)."""
    colour = rng.uniform(20, 235, 3)
    if abs(colour.mean() - bg.mean()) < 50:  # move it 80 levels away, towards mid-grey
        target = bg.mean() + (80 if bg.mean() < 128 else -80)
        colour = np.clip(colour - colour.mean() + target, 0, 255)
    return colour.tolist()


def _augmentation(rng: np.random.Generator, w: int, h: int) -> tuple[np.ndarray, float, float]:
    """The paper's augmentations, each applied with probability 1/2, combined: a homography
    (zoom, shift, perspective) and a brightness gain and offset."""
    m = np.eye(3)
    if rng.random() < 0.5:  # zoom about the centre
        z = rng.uniform(0.85, 1.15)
        m = np.array([[z, 0, (1 - z) * w / 2], [0, z, (1 - z) * h / 2], [0, 0, 1]]) @ m
    if rng.random() < 0.5:  # shift
        m = np.array([[1, 0, rng.uniform(-0.1, 0.1) * w], [0, 1, rng.uniform(-0.1, 0.1) * h],
                      [0, 0, 1]]) @ m
    if rng.random() < 0.5:  # perspective: the corners moved by up to 6 %
        src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        dst = src + rng.uniform(-0.06, 0.06, (4, 2)).astype(np.float32) * np.float32([w, h])
        m = cv2.getPerspectiveTransform(src, dst) @ m
    gain, offset = 1.0, 0.0
    if rng.random() < 0.5:  # brightness
        gain, offset = rng.uniform(0.7, 1.3), rng.uniform(-25, 25)
    return m, gain, offset


def render_clip(seed: int, number: int, label: str,
                size: tuple[int, int] = DEFAULT_SIZE) -> tuple[list[np.ndarray], ClipInfo]:
    """The BGR uint8 frames of clip ``number`` of ``seed`` showing ``label``, and its record."""
    if label not in LABELS:
        raise ConfigError(f"gesture {label!r} is not one of {list(LABELS)}")
    rng = np.random.default_rng([seed, number])
    w, h = size
    arm = "left" if rng.random() < 0.5 else "right"
    out = 1.0 if arm == "left" else -1.0  # the person's left arm is on the image's right
    n = _gesture_length(rng)
    hand_path = _path(label, out, rng)
    phase = np.concatenate([np.zeros(LEAD_FRAMES), np.linspace(0, 1, n), np.ones(TAIL_FRAMES)])
    hands = hand_path(phase)
    # Figure: shoulder width in pixels (size) and the neck's place (position).
    unit = h * rng.uniform(0.22, 0.3)
    neck = np.array([w * rng.uniform(0.38, 0.62), h * rng.uniform(0.3, 0.4)])
    bg = _background(rng, w, h)
    shirt, skin = _contrasting(rng, bg), _contrasting(rng, bg)
    warp, gain, offset = _augmentation(rng, w, h)
    noise_sd = rng.uniform(1.0, 3.5)
    light = rng.uniform(-0.12, 0.12)  # lighting drift over the clip
    distract = rng.random() < 0.5
    if distract:  # something small crossing the background: a fly, a far passer-by's hand
        d0 = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        dv = rng.uniform(-1.5, 1.5, 2) * w / 160
        dr, dc = max(1, int(rng.integers(1, 4) * w / 160)), rng.uniform(0, 255, 3).tolist()
    thick = max(2, int(round(unit * 0.3)))
    frames = []
    total = len(phase)
    for k in range(total):
        img = bg.copy()
        if distract:
            c = d0 + dv * k
            cv2.circle(img, (int(c[0]), int(c[1])), dr, dc, -1, cv2.LINE_AA)
        o = neck

        def px(q: Sequence[float], o: np.ndarray = o) -> tuple[int, int]:
            return int(round(o[0] + unit * q[0])), int(round(o[1] + unit * q[1]))

        torso = [(-0.5, 0.0), (0.5, 0.0), (0.38, 1.5), (-0.38, 1.5)]
        cv2.fillPoly(img, [np.array([px(q) for q in torso], np.int32)], shirt, cv2.LINE_AA)
        cv2.circle(img, px((0.0, -0.45)), int(unit * 0.3), skin, -1, cv2.LINE_AA)
        for side in (-1.0, 1.0):
            shoulder = np.array([0.5 * side, 0.0])
            if side == out:
                target = shoulder + hands[k]
            else:  # the other arm hangs still
                target = shoulder + REST * np.array([side, 1.0])
            elbow, hand = elbow_for(shoulder, target)
            cv2.line(img, px(shoulder), px(elbow), shirt, thick, cv2.LINE_AA)
            cv2.line(img, px(elbow), px(hand), skin, max(2, thick - 1), cv2.LINE_AA)
            cv2.circle(img, px(hand), max(2, int(unit * 0.14)), skin, -1, cv2.LINE_AA)
        img = cv2.warpPerspective(img, warp, (w, h), borderMode=cv2.BORDER_REFLECT)
        img = img * (gain * (1 + light * k / total)) + offset
        img = img + rng.normal(0, noise_sd, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    info = ClipInfo(f"{number:05d}_{label}", label, arm, total, LEAD_FRAMES, n)
    return frames, info


def clip_labels(seed: int, clips: int) -> list[str]:
    """Labels of clips 0..clips-1: every label equally often, in a seeded order."""
    labels = [LABELS[i % len(LABELS)] for i in range(clips)]
    np.random.default_rng([seed, 1 << 30]).shuffle(labels)
    return labels


def write_dataset(out: Path, seed: int, clips: int,
                  size: tuple[int, int] = DEFAULT_SIZE) -> list[ClipInfo]:
    """Render ``clips`` clips into ``out`` (frame folders, labels.csv, replay.toml).

    Blocks for roughly 10 ms per frame at 160x120 on one loaded core.
    """
    if clips < 1:
        raise ConfigError(f"--clips {clips}; allowed: at least 1")
    out.mkdir(parents=True, exist_ok=True)
    infos = []
    for number, label in enumerate(clip_labels(seed, clips)):
        frames, info = render_clip(seed, number, label, size)
        folder = out / "clips" / info.clip
        folder.mkdir(parents=True, exist_ok=True)
        for k, frame in enumerate(frames):
            if not cv2.imwrite(str(folder / f"{k:04d}.png"), frame):
                raise DatasetError(f"cannot write {folder / f'{k:04d}.png'}; is {out} writable?")
        infos.append(info)
    with open(out / LABELS_FILE, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["clip", "label", "arm", "frames", "gesture_start", "gesture_frames"])
        for i in infos:
            wr.writerow([i.clip, i.label, i.arm, i.frames, i.gesture_start, i.gesture_frames])
    lines = [f"# edge-render-gestures --seed {seed} --clips {clips} --size {size[0]}x{size[1]}",
             'root = "."', f"fps = {FPS}"]
    for i in infos:
        # seconds = frames / fps: each image of the folder is shown for exactly one frame.
        lines += ["", "[[segment]]", f'folder = "clips/{i.clip}"', f"seconds = {i.frames / FPS!r}",
                  f'label = "{i.label}"']
    (out / SCRIPT_FILE).write_text("\n".join(lines) + "\n")
    return infos


def read_labels(root: Path) -> list[ClipInfo]:
    """The clips of a rendered dataset folder; ``DatasetError`` if it is not one."""
    path = root / LABELS_FILE
    if not path.is_file():
        raise DatasetError(f"{path} not found; --dataset must be a folder written by "
                           "edge-render-gestures")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        return [ClipInfo(r["clip"], r["label"], r["arm"], int(r["frames"]),
                         int(r["gesture_start"]), int(r["gesture_frames"])) for r in rows]
    except (KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: malformed row ({exc}); re-render the dataset") from exc


def read_clip(root: Path, info: ClipInfo) -> list[np.ndarray]:
    """The BGR frames of one clip, in order."""
    folder = root / "clips" / info.clip
    files = sorted(folder.glob("*.png"))
    if len(files) != info.frames:
        raise DatasetError(f"{folder} holds {len(files)} frames, {LABELS_FILE} says "
                           f"{info.frames}; re-render the dataset")
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in files]
    return [f for f in frames if f is not None]


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}; expected WIDTHxHEIGHT") from None
    if not (32 <= w <= 1920 and 32 <= h <= 1080):
        raise argparse.ArgumentTypeError(f"--size {text!r}; allowed: 32..1920 x 32..1080")
    return w, h


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-render-gestures", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, required=True, help="a clip is a function of seed and"
                    " its number: use another seed for a fresh held-out set")
    ap.add_argument("--clips", type=int, required=True, help="clips to render (labels balanced)")
    ap.add_argument("--out", type=Path, required=True, help="folder to write")
    ap.add_argument("--size", type=_size, default=DEFAULT_SIZE, help="WIDTHxHEIGHT (160x120)")
    args = ap.parse_args(argv)
    try:
        infos = write_dataset(args.out, args.seed, args.clips, args.size)
    except (ConfigError, DatasetError) as exc:
        print(f"edge-render-gestures: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(infos)} clips, {sum(i.frames for i in infos)} frames to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
