"""Camera replay: a TOML script of images, folders and videos (or one video file), paced on the
monotonic clock, with the faults of the simulated armband.

A script has the shape of the EMG replay scripts (``firmware_sim.myo.sources``)::

    root = "../../shared/data/hand-photos"   # relative to the script; edge-run --data replaces it
    fps = 10                                 # optional; else the profile's camera.fps
    [[segment]]
    file = "images/a.jpg"     # one image shown for the whole segment
    seconds = 2.0
    label = "fingers_5"       # optional; every frame of the segment carries it
    [[segment]]
    folder = "images/person3" # its images in name order, spread evenly over the segment
    seconds = 4.0
    [[segment]]
    video = "clips/wave.mp4"  # the video's frames at the script's rate (looping if shorter)
    seconds = 3.0

A segment lasts ``seconds * fps`` frames, rounded half up (at least one). Frame ``i`` of the
whole replay is due at ``t0 + i / fps`` on the monotonic clock, computed from ``i`` each time,
so a replay never drifts however long it runs; a frame whose deadline passed more than one
period ago when the reader gets to it is skipped (a real camera does not wait for a slow reader
either) and counted, and its index is not reused, so the slot counts it as lost.
"""

from __future__ import annotations

import math
import random
import sys
import threading
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.camera.backends import (
    CameraBackend,
    CameraDisconnectedError,
    Clock,
    EndOfStream,
    MonotonicClock,
    RawFrame,
)
from drivers.camera.config import CameraConfig, CameraFaults, ColorOrder
from edge.errors import ConfigError, DatasetError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the edge group installs tomli on 3.10
    import tomli as tomllib

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
_SOURCE_KEYS = ("file", "folder", "video")


@dataclass(frozen=True)
class Segment:
    """Frames ``start`` .. ``start + frames - 1`` of one pass of the replay.

    An image segment shows ``images`` (one for a file, a folder's in name order); a video
    segment plays ``video`` at the replay's rate.
    """

    start: int
    frames: int
    label: str | None
    images: tuple[Path, ...] = ()
    video: Path | None = None
    video_fps: float = 0.0

    def image_for(self, k: int) -> Path:
        """The image of the segment's ``k``-th frame.

        Frame ``k`` of ``frames`` shows image ``k * n // frames`` of ``n``: each image is shown
        for ``frames / n`` frames, give or take one, in name order (with more images than
        frames, images are skipped evenly).
        """
        return self.images[k * len(self.images) // self.frames]

    def video_frame_for(self, k: int, fps: Fraction) -> int:
        """The video frame shown at the segment's ``k``-th frame: the one due at ``k / fps``."""
        return int(Fraction(k) / fps * Fraction(self.video_fps).limit_denominator(1001))


@dataclass(frozen=True)
class ReplayScript:
    path: Path
    root: Path
    fps: Fraction
    segments: tuple[Segment, ...]

    @property
    def frames(self) -> int:
        """Frames in one pass."""
        last = self.segments[-1]
        return last.start + last.frames

    @property
    def seconds(self) -> float:
        return float(self.frames / self.fps)

    def locate(self, index: int) -> tuple[Segment, int]:
        """The segment of frame ``index`` of a pass and the frame's number inside it."""
        for seg in self.segments:
            if index < seg.start + seg.frames:
                return seg, index - seg.start
        raise IndexError(f"frame {index} is past the replay's {self.frames} frames")


def _fps(value: float) -> Fraction:
    # A Fraction keeps deadlines exact integers for any run length (30000/1001 stays exact).
    return Fraction(value).limit_denominator(1001)


def folder_images(folder: Path) -> tuple[Path, ...]:
    """The images of ``folder`` in name order; ``DatasetError`` if it holds none."""
    if not folder.is_dir():
        raise DatasetError(f"image folder {folder} does not exist; check the script's root")
    images = tuple(sorted(p for p in folder.iterdir()
                          if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()))
    if not images:
        raise DatasetError(f"image folder {folder} holds no {'/'.join(IMAGE_SUFFIXES)} images")
    return images


def video_info(path: Path) -> tuple[float, int]:
    """(frames per second, frame count) of a video file; ``DatasetError`` if unreadable."""
    if not path.is_file():
        raise DatasetError(f"video {path} does not exist; check the path or the script's root")
    cap = cv2.VideoCapture(str(path))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if not fps > 0 or count <= 0:
        raise DatasetError(f"video {path}: OpenCV reads {count} frames at {fps} fps from it; is it"
                           " a video OpenCV's FFmpeg build can decode?")
    return fps, count


def load_script(path: Path, *, default_fps: float, root: Path | None = None) -> ReplayScript:
    """Read and check a replay script: every file, folder and video it names must exist.

    ``root`` replaces the script's own ``root`` (``edge-run --data``). Raises ``ConfigError``
    naming the script and the field, ``DatasetError`` naming a missing file.
    """
    try:
        doc: dict[str, Any] = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"camera replay script {path} cannot be read: {exc.strerror}; check "
                          "camera.replay or --replay") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"camera replay script {path} is not valid TOML: {exc}") from None
    where = f"camera replay script {path}"
    unknown = sorted(set(doc) - {"root", "fps", "segment"})
    if unknown:
        raise ConfigError(f"{where}: unknown field {unknown[0]!r}; allowed: fps, root, segment")
    if root is None:
        root_value = doc.get("root", ".")
        if not isinstance(root_value, str):
            raise ConfigError(f"{where}: root = {root_value!r} must be a folder path string")
        root = (path.parent / Path(root_value).expanduser()).resolve()
    fps_value = doc.get("fps", default_fps)
    if isinstance(fps_value, bool) or not isinstance(fps_value, (int, float)) or not (
            0 < fps_value <= 120):
        raise ConfigError(f"{where}: fps = {fps_value!r} is not allowed; allowed: frames/s in"
                          " (0, 120]")
    fps = _fps(float(fps_value))
    table = doc.get("segment")
    if not isinstance(table, list) or not table:
        raise ConfigError(f"{where}: needs at least one [[segment]] table")
    segments: list[Segment] = []
    start = 0
    for i, seg in enumerate(table):
        at = f"{where}: segment {i + 1}"
        unknown = sorted(set(seg) - {*_SOURCE_KEYS, "seconds", "label"})
        if unknown:
            raise ConfigError(f"{at}: unknown field {unknown[0]!r}; allowed: file, folder, video,"
                              " seconds, label")
        sources = [k for k in _SOURCE_KEYS if k in seg]
        if len(sources) != 1:
            raise ConfigError(f"{at} names {sources or 'no source'}; give exactly one of file,"
                              " folder, video")
        kind = sources[0]
        value = seg[kind]
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{at}: {kind} = {value!r} must be a path string")
        seconds = seg.get("seconds")
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or seconds <= 0:
            raise ConfigError(f"{at}: seconds = {seconds!r} is not allowed; allowed: seconds > 0")
        label = seg.get("label")
        if label is not None and not isinstance(label, str):
            raise ConfigError(f"{at}: label = {label!r} must be a string")
        # Half up (2.5 -> 3), not round()'s half to even: the same seconds always give the same
        # frames, whatever the neighbouring integer is.
        frames = max(1, math.floor(Fraction(seconds) * fps + Fraction(1, 2)))
        target = root / value
        if kind == "file":
            if not target.is_file():
                raise DatasetError(f"{at}: image {target} does not exist; check the script's root"
                                   " (or edge-run --data)")
            segments.append(Segment(start, frames, label, images=(target,)))
        elif kind == "folder":
            segments.append(Segment(start, frames, label, images=folder_images(target)))
        else:
            video_fps, _ = video_info(target)
            segments.append(Segment(start, frames, label, video=target, video_fps=video_fps))
        start += frames
    return ReplayScript(path, root, fps, tuple(segments))


def video_script(path: Path) -> ReplayScript:
    """One video file as a replay: each of its frames once, at its own frame rate."""
    fps, count = video_info(path)
    segment = Segment(0, count, None, video=path, video_fps=fps)
    return ReplayScript(path, path.parent, _fps(fps), (segment,))


class _VideoReader:
    """Sequential decoding of one video with random access by frame number (reopens to go back)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._cap: cv2.VideoCapture | None = None
        self._next = 0  # number of the frame the next cap.read() returns
        self._last: np.ndarray | None = None
        self.count: int | None = None  # learnt when a read hits the end

    def frame(self, number: int) -> np.ndarray:
        if self.count is not None:
            number %= self.count
        if self._last is not None and number == self._next - 1:
            return self._last
        if self._cap is None or number < self._next:
            self.release()
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        while True:
            ok, image = self._cap.read()
            if not ok:
                if self._next == 0:
                    raise DatasetError(f"video {self.path} yields no frame; is it corrupt?")
                self.count = self._next  # the real length (CAP_PROP_FRAME_COUNT can be off)
                return self.frame(number)
            self._next += 1
            if self._next - 1 == number:
                self._last = image
                return image

    def release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._last = None


class ReplayBackend(CameraBackend):
    """Plays a ``ReplayScript`` as a camera on absolute monotonic deadlines, with faults.

    Frames carry the script's frame number as their index and their deadline as their capture
    time, as a camera stamps a frame when it was exposed, not when it was read. ``loop``
    starts over at the end (the index keeps growing); otherwise ``grab`` raises ``EndOfStream``
    after the last frame. The first ``open`` fixes ``t0``; a later ``open`` (a reconnect after the
    disconnect fault) keeps it, so the frames of the outage are skipped, as a live camera's are.
    """

    name = "replay"

    def __init__(self, script: ReplayScript, *, loop: bool = False,
                 faults: CameraFaults | None = None, clock: Clock | None = None) -> None:
        self.script = script
        self.loop = loop
        self.faults = faults or CameraFaults()
        self.clock: Clock = clock or MonotonicClock()
        self._interrupt = threading.Event()
        self._t0_ns: int | None = None
        self._next = 0
        self._videos: dict[Path, _VideoReader] = {}
        self._image: tuple[Path, np.ndarray] | None = None
        self._disconnected = False
        self.dropped = 0       # frames withheld by the drop fault
        self.skipped_late = 0  # frames whose deadline had passed by more than a period
        self.delivered = 0
        self.stalled = False

    @classmethod
    def from_config(cls, config: CameraConfig, *, base_dir: Path, data_root: Path | None,
                    clock: Clock) -> ReplayBackend:
        path = config.replay_path(base_dir)
        if path.suffix.lower() == ".toml":
            root = (data_root / config.data_subdir).resolve() if data_root is not None else None
            script = load_script(path, default_fps=config.fps, root=root)
        else:
            script = video_script(path)
        return cls(script, loop=config.loop, faults=config.faults, clock=clock)

    def deadline_ns(self, index: int) -> int:
        """When frame ``index`` is due (``open`` must have run)."""
        assert self._t0_ns is not None, "deadline_ns before open"
        fps = self.script.fps
        return self._t0_ns + index * 1_000_000_000 * fps.denominator // fps.numerator

    def open(self) -> None:
        self._interrupt.clear()
        if self._t0_ns is None:
            self._t0_ns = self.clock.monotonic_ns()

    def _drops(self, index: int) -> bool:
        # Decided by (seed, index) alone, so lateness or a reconnect never shifts the pattern.
        return random.Random(f"{self.faults.seed}:{index}").random() < self.faults.drop

    def grab(self, timeout_s: float) -> RawFrame | None:
        clock, faults = self.clock, self.faults
        now = clock.monotonic_ns()
        give_up_ns = now + int(timeout_s * 1e9)
        period_ns = self.deadline_ns(1) - self.deadline_ns(0)
        while True:
            index = self._next
            if not self.loop and index >= self.script.frames:
                raise EndOfStream(f"replay {self.script.path.name} ended after {index} frames")
            deadline = self.deadline_ns(index)
            elapsed_s = (deadline - self.deadline_ns(0)) / 1e9
            if (faults.disconnect_after_s is not None and not self._disconnected
                    and elapsed_s >= faults.disconnect_after_s):
                self._disconnected = True
                raise CameraDisconnectedError(
                    f"replay camera disconnected at frame {index} (fault disconnect_after_s ="
                    f" {faults.disconnect_after_s:g})")
            if faults.stall_after_s is not None and elapsed_s >= faults.stall_after_s:
                self.stalled = True  # a frozen camera: open, silent, until stopped
                clock.sleep_until_ns(give_up_ns, self._interrupt)
                return None
            now = clock.monotonic_ns()
            if now - deadline > period_ns:
                self.skipped_late += 1
                self._next += 1
                continue
            if deadline > give_up_ns:
                clock.sleep_until_ns(give_up_ns, self._interrupt)
                return None
            if not clock.sleep_until_ns(deadline, self._interrupt):
                return None
            self._next += 1
            if faults.drop and self._drops(index):
                self.dropped += 1
                continue
            segment, k = self.script.locate(index % self.script.frames)
            self.delivered += 1
            return RawFrame(self._load(segment, k), ColorOrder.BGR, index=index, t_ns=deadline,
                            label=segment.label)

    def _load(self, segment: Segment, k: int) -> np.ndarray:
        if segment.video is not None:
            reader = self._videos.get(segment.video)
            if reader is None:
                reader = self._videos[segment.video] = _VideoReader(segment.video)
            return reader.frame(segment.video_frame_for(k, self.script.fps))
        path = segment.image_for(k)
        if self._image is not None and self._image[0] == path:
            return self._image[1]  # shown again: decoded once (the sensor never writes to it)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"image {path} cannot be decoded; is it a valid image file?")
        self._image = (path, image)
        return image

    def interrupt(self) -> None:
        self._interrupt.set()

    def close(self) -> None:
        for reader in self._videos.values():
            reader.release()
        self._videos.clear()
        self._image = None

    def stats(self) -> dict[str, object]:
        return {"dropped_fault": self.dropped, "skipped_late": self.skipped_late,
                "delivered": self.delivered, "stalled_fault": self.stalled,
                "script_frames": self.script.frames, "script_fps": float(self.script.fps)}
