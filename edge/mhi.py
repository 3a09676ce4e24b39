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

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.errors import ConfigError, ModelError
from edge.manifest import read_manifest_json
from edge.mhi_map import MHI_NONE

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

    def update(self, gray: np.ndarray, elapsed: int = 1) -> np.ndarray:
        """Add one grey uint8 frame of ``size``; return the new MHI (a fresh uint8 array).

        ``elapsed`` is the number of frame periods since the previous frame: 1, or 1 + the
        frames the camera lost in between. Still pixels decay by that many steps (the history
        is time since the last motion), and the pixels that differ from the previous frame
        are the motion of the whole gap. The first frame after construction or ``reset`` has
        nothing to differ from: it sets no motion. Raises ``ValueError`` for a frame of another
        shape or dtype, or an ``elapsed`` below 1.
        """
        w, h = self.size
        if gray.dtype != np.uint8 or gray.shape != (h, w):
            raise ValueError(f"MHI frame is {gray.dtype} {gray.shape}; expected uint8 ({h}, {w})"
                             " (grey, already resized to the MHI size)")
        if isinstance(elapsed, bool) or not isinstance(elapsed, int) or elapsed < 1:
            raise ValueError(f"elapsed = {elapsed!r} frame periods; allowed: an integer >= 1")
        if self._prev is None:
            self._prev = gray.copy()
            self.moving = 0
            return self._image.copy()
        diff = cv2.absdiff(gray, self._prev)
        np.copyto(self._prev, gray)
        # Saturating uint8 subtract: a still pixel loses one step a frame period, never goes
        # below 0 (more than tau periods empty the history whatever it held).
        cv2.subtract(self._steps, min(elapsed, 255), dst=self._steps)
        motion = diff >= self.xi
        self._steps[motion] = self.tau
        self.moving = int(np.count_nonzero(motion))
        cv2.LUT(self._steps, self._lut, dst=self._image)
        return self._image.copy()


# --------------------------------------------------------------------------------------------
# Recognition: segment gestures by motion, classify the MHI at a gesture's end.

#: Manifest kind and schema of an MHI model folder (the v2 shape: a ``kind`` says which
#: pipeline reads it).
MANIFEST_KIND = "mhi"
MANIFEST_SCHEMA = 2
MODEL_KIND = "mhi-cnn"
MHI_INPUT = "mhi"
MHI_OUTPUT = "probs"
NONE_LABEL = MHI_NONE


@dataclass(frozen=True)
class MhiSettings:
    """The preprocessing and decision constants an MHI model was trained with (its manifest's
    ``preprocessing``); the runtime must use the same ones."""

    tau: int = TAU_FRAMES
    xi: int = XI_GREY
    size: tuple[int, int] = MHI_SIZE
    # Below this confidence a movement is invalid (the paper rejects invalid movements by a
    # confidence threshold): a wrong command moves a robot arm, a missed one costs a repeat.
    # The default; the export chooses the manifest's by cross-validation (export.mhi_train).
    threshold: float = 0.7
    # A frame is "moving" when at least this fraction of MHI pixels moved: 0.6 % of 64x48 is
    # 18 pixels, more than camera noise leaves after the 10x area downscale or a small object
    # crossing the background, less than a forearm moving a few pixels.
    motion_fraction: float = 0.006
    # Once moving, a frame still counts as moving down to this fraction (hysteresis: the slow
    # turning points of a wave or a circle move few pixels; 8 pixels of 64x48).
    still_fraction: float = 0.0025
    # Frames below the still fraction that end a gesture: 5 frames (0.17 s at 30 fps) bridge
    # the slow turning points of a wave without waiting long after a real end.
    quiet_frames: int = 5
    # Movements shorter than this (a twitch, a passing object) are not gestures: the paper's
    # shortest gestures take 20 frames.
    min_gesture_frames: int = 8

    def __post_init__(self) -> None:
        MotionHistory(self.tau, self.xi, self.size)  # validates tau, xi, size
        checks = {"threshold": 0.0 <= self.threshold <= 1.0,
                  "motion_fraction": 0.0 < self.motion_fraction < 1.0,
                  "still_fraction": 0.0 < self.still_fraction <= self.motion_fraction,
                  "quiet_frames": self.quiet_frames >= 1,
                  "min_gesture_frames": self.min_gesture_frames >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"mhi.{name} = {getattr(self, name)!r} is out of range")

    def to_dict(self) -> dict[str, Any]:
        return {"tau": self.tau, "xi": self.xi, "size": list(self.size),
                "threshold": self.threshold, "motion_fraction": self.motion_fraction,
                "still_fraction": self.still_fraction,
                "quiet_frames": self.quiet_frames, "min_gesture_frames": self.min_gesture_frames,
                "input": "grey (ITU-R 601 luma), INTER_AREA to size, MHI / 255 as float32 "
                         "[batch, 1, height, width]"}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "preprocessing") -> MhiSettings:
        known = {f for f in cls.__dataclass_fields__}
        try:
            kw = {k: (tuple(v) if k == "size" else v) for k, v in d.items() if k in known}
            return cls(**kw)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc


class MotionSegmenter:
    """Decides, frame by frame, when to classify the MHI: when a movement of at least
    ``min_gesture_frames`` moving frames (started above ``motion_fraction`` of the pixels,
    continued above ``still_fraction``) is followed by ``quiet_frames`` still ones (the end of
    a gesture), and every ``tau`` moving frames of a movement that does not end (a held or
    repeated gesture). Pure: no clock, no image."""

    def __init__(self, settings: MhiSettings) -> None:
        self.settings = settings
        w, h = settings.size
        self.min_moving = max(1, int(round(settings.motion_fraction * w * h)))
        self.min_still = max(1, int(round(settings.still_fraction * w * h)))
        self.reset()

    def reset(self) -> None:
        self.active = 0  # moving frames in the current movement (since its start or a fire)
        self.quiet = 0

    def step(self, moving_pixels: int) -> bool:
        """One frame's moving-pixel count; True when the MHI should be classified now."""
        s = self.settings
        if moving_pixels >= (self.min_still if self.active else self.min_moving):
            self.active += 1
            self.quiet = 0
            if self.active >= s.tau:  # a movement as long as the MHI's memory: classify it
                self.active = 0
                return True
            return False
        if self.active == 0:
            return False
        self.quiet += 1
        if self.quiet < s.quiet_frames:
            return False
        fire = self.active >= s.min_gesture_frames
        self.reset()
        return fire


def gray_for_mhi(image: np.ndarray, size: tuple[int, int], color: str = "rgb") -> np.ndarray:
    """A camera frame (``(H, W, 3)`` in ``color`` order, or grey ``(H, W)``) as the MHI's grey
    input: luma, then INTER_AREA to ``size`` (averaging, which also averages camera noise)."""
    if image.ndim == 3:
        code = cv2.COLOR_RGB2GRAY if color == "rgb" else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def triggered_mhis(frames: Iterable[np.ndarray], settings: MhiSettings,
                   color: str = "bgr") -> tuple[list[tuple[int, np.ndarray]], np.ndarray]:
    """Run a clip through the MHI and the segmenter as ``MhiRecogniser.push`` does: the
    (frame number, MHI) pairs it would classify, and the last MHI. Training takes its
    samples here, so it sees exactly what the runtime classifies."""
    history = MotionHistory(settings.tau, settings.xi, settings.size)
    segmenter = MotionSegmenter(settings)
    picked = []
    mhi = history.image
    for k, image in enumerate(frames):
        mhi = history.update(gray_for_mhi(image, settings.size, color))
        if segmenter.step(history.moving):
            picked.append((k, mhi))
    return picked, mhi


def network_input(mhi: np.ndarray) -> np.ndarray:
    """MHIs ``(H, W)`` or ``(k, H, W)`` uint8 as the CNN's input ``(k, 1, H, W)`` float32."""
    x = np.asarray(mhi, np.float32) / np.float32(255.0)
    return x.reshape(-1, 1, *x.shape[-2:])


@dataclass(frozen=True)
class MhiModelEntry:
    variant: str
    file: str
    sha256: str
    input_shape: tuple[int | str, ...]
    fit: bool
    raw: dict[str, Any]


@dataclass(frozen=True)
class MhiManifest:
    path: Path
    classes: tuple[str, ...]
    settings: MhiSettings
    models: dict[str, MhiModelEntry]
    raw: dict[str, Any]


def parse_mhi_manifest(data: Any, path: Path) -> MhiManifest:
    """Validate an MHI model manifest (schema 2, kind ``mhi``); ``ModelError`` names the field."""
    def fail(where: str, msg: str) -> ModelError:
        return ModelError(f"manifest {path}: field '{where}' {msg}")

    if not isinstance(data, Mapping):
        raise ModelError(f"manifest {path}: must be a JSON object")
    if data.get("schema_version") != MANIFEST_SCHEMA or data.get("kind") != MANIFEST_KIND:
        raise fail("schema_version/kind", f"are {data.get('schema_version')!r}/"
                   f"{data.get('kind')!r}; an MHI model has {MANIFEST_SCHEMA}/{MANIFEST_KIND!r}"
                   " (is this an EMG model? use it with the EMG pipeline)")
    classes = data.get("classes")
    if (not isinstance(classes, list) or len(classes) < 2 or NONE_LABEL not in classes
            or not all(isinstance(c, str) and c for c in classes)
            or len(set(classes)) != len(classes)):
        raise fail("classes", f"must list distinct names including {NONE_LABEL!r}, got {classes!r}")
    pre = data.get("preprocessing")
    if not isinstance(pre, Mapping):
        raise fail("preprocessing", f"must be an object, got {pre!r}")
    try:
        settings = MhiSettings.from_dict(pre, f"manifest {path}: preprocessing")
    except ConfigError as exc:
        raise ModelError(str(exc)) from exc
    w, h = settings.size
    models_obj = data.get("models")
    if not isinstance(models_obj, Mapping) or not models_obj:
        raise fail("models", "must name at least one model")
    models = {}
    for variant, obj in models_obj.items():
        at = f"models.{variant}"
        if variant not in ("fp32", "int8") or not isinstance(obj, Mapping):
            raise fail(at, "must be fp32 or int8, an object")
        for key, kind in (("file", str), ("sha256", str), ("kind", str), ("input", dict)):
            if not isinstance(obj.get(key), kind):
                raise fail(f"{at}.{key}", f"must be a {kind.__name__}, got {obj.get(key)!r}")
        if obj["kind"] != MODEL_KIND:
            raise fail(f"{at}.kind", f"is {obj['kind']!r}; expected {MODEL_KIND!r}")
        shape = tuple(obj["input"].get("shape", ()))
        if shape != ("batch", 1, h, w):
            raise fail(f"{at}.input.shape", f"is {list(shape)}; preprocessing.size {w}x{h} "
                       f"gives ['batch', 1, {h}, {w}]")
        fit = obj.get("fit", True)
        if not isinstance(fit, bool):
            raise fail(f"{at}.fit", f"must be true or false, got {fit!r}")
        models[variant] = MhiModelEntry(variant, obj["file"], obj["sha256"], shape, fit,
                                        dict(obj))
    return MhiManifest(path, tuple(classes), settings, models, dict(data))


def load_mhi_manifest(path: str | Path) -> MhiManifest:
    """Read and validate the ``manifest.json`` of an MHI model folder (or the file itself)."""
    p, data = read_manifest_json(path, "MHI manifest", "pass a folder written by python -m "
                                 "export.mhi_train (models/mhi)")
    return parse_mhi_manifest(data, p)


def gated_variant(where: Path, models: Mapping[str, Any], variant: str, force: bool,
                  gate: Any) -> Any:
    """``models[variant]``; ``ModelError`` if there is none, or if the export's accuracy gate
    marked it unfit (``entry.fit``) and not ``force``. ``gate(entry)`` gives the gate record
    the message shows."""
    if variant not in models:
        raise ModelError(f"{where}: no variant {variant!r}; has {sorted(models)}")
    entry = models[variant]
    if not entry.fit and not force:
        raise ModelError(f"{where}: the {variant} model is marked unfit by the accuracy gate "
                         f"({gate(entry)}); use variant='fp32'")
    return entry


@dataclass(frozen=True)
class Recognition:
    """One decision of the recogniser: ``label`` is None when rejected (below threshold, the
    ``none`` class, or the label fired less than ``tau`` frames ago)."""

    label: str | None
    best: str
    confidence: float
    frame: int
    t_ns: int
    reason: str  # "fired", "below-threshold", "none-class", "repeat-within-tau"


class MhiRecogniser:
    """Frame -> MHI -> CNN (onnxruntime) -> label at the end of a gesture.

    ``push`` blocks for one MHI update (tens of microseconds at 64x48, plus the grey + resize
    of the camera frame) and, on the frames the segmenter picks, one CNN run (well under a
    millisecond); it is meant for the pipeline's single recognition thread. A label fires at
    most once per ``tau`` frames (per label: a different gesture may fire at once).
    """

    def __init__(self, manifest: MhiManifest, session: Any, variant: str,
                 color: str = "rgb") -> None:
        self.manifest = manifest
        self.variant = variant
        self.session = session
        self.settings = manifest.settings
        self.classes = manifest.classes
        self.color = color
        self.history = MotionHistory(self.settings.tau, self.settings.xi, self.settings.size)
        self.segmenter = MotionSegmenter(self.settings)
        self.frames = 0
        self._last_fired: dict[str, int] = {}
        self._last_index: int | None = None  # the camera's number of the last frame pushed
        #: The CNN's probabilities of the newest classification (None before the first one).
        self.last_probabilities: np.ndarray | None = None
        # The newest decisions, for diagnostics; bounded so a long run does not grow memory.
        self.decisions: deque[Recognition] = deque(maxlen=256)

    @classmethod
    def from_manifest(cls, path: str | Path, variant: str = "int8", threads: int = 1,
                      force: bool = False, color: str = "rgb") -> MhiRecogniser:
        """Load ``variant`` of the MHI model at ``path``, checking its sha256 and input shape.

        Raises ``ModelError`` on a missing or changed file, or an int8 model the export gate
        marked unfit (unless ``force``). Blocks while onnxruntime optimises (tens of ms).
        """
        import onnxruntime as ort

        from edge.inference import session_options, sha256_file

        manifest = load_mhi_manifest(path)
        entry = gated_variant(manifest.path, manifest.models, variant, force,
                              lambda e: e.raw.get("gate"))
        file = manifest.path.parent / entry.file
        if not file.is_file():
            raise ModelError(f"{file}: model file named in {manifest.path} is missing")
        if sha256_file(file) != entry.sha256:
            raise ModelError(f"{file}: sha256 differs from {manifest.path}; the file is corrupt "
                             "or from another export")
        session = ort.InferenceSession(str(file), sess_options=session_options(threads),
                                       providers=["CPUExecutionProvider"])
        got = session.get_inputs()[0]
        if got.name != MHI_INPUT or list(got.shape[1:]) != list(entry.input_shape[1:]):
            raise ModelError(f"{file}: input {got.name} {got.shape}, manifest "
                             f"{MHI_INPUT} {list(entry.input_shape)}")
        return cls(manifest, session, variant, color)

    def reset(self) -> None:
        """Start afresh: no motion history, no movement in progress, no label fired."""
        self.history.reset()
        self.segmenter.reset()
        self._last_fired.clear()
        self._last_index = None

    def classify(self, mhi: np.ndarray) -> np.ndarray:
        """Class probabilities ``(n_classes,)`` of one MHI."""
        (probs,) = self.session.run([MHI_OUTPUT], {MHI_INPUT: network_input(mhi)})
        return np.asarray(probs[0], np.float32)

    def push(self, image: np.ndarray, t_ns: int = 0,
             index: int | None = None) -> Recognition | None:
        """One camera frame; a ``Recognition`` on the frames a gesture ended, else None.

        ``index`` is the camera's frame number (``Frame.index``): when frames were lost
        before this one, the MHI decays for them too and the segmenter counts them with the
        motion of the last frame seen, so a lost frame shortens no trail and no movement; a
        gap of tau frames or more starts afresh (the history holds nothing older). Without it
        every frame is taken to follow the previous one.
        """
        lost = 0
        if index is not None:
            if self._last_index is not None and index > self._last_index + 1:
                lost = index - self._last_index - 1
            self._last_index = index
        self.frames += lost
        index = self.frames
        self.frames += 1
        due = False
        if lost >= self.settings.tau:
            # Longer than the MHI's memory: nothing of before is left to decay or to end, and
            # this frame has no previous one to differ from. Start afresh (labels fired before
            # are more than tau frames old, so the per-label limit has nothing to hold back).
            self.history.reset()
            self.segmenter.reset()
            lost = 0
        for _ in range(lost):
            due = self.segmenter.step(self.history.moving) or due
        mhi = self.history.update(gray_for_mhi(image, self.settings.size, self.color),
                                  elapsed=1 + lost)
        due = self.segmenter.step(self.history.moving) or due
        if not due:
            return None
        probs = self.last_probabilities = self.classify(mhi)
        i = int(np.argmax(probs))
        best, conf = self.classes[i], float(probs[i])
        if best == NONE_LABEL:
            reason = "none-class"
        elif conf < self.settings.threshold:
            reason = "below-threshold"
        elif index - self._last_fired.get(best, -10**9) < self.settings.tau:
            reason = "repeat-within-tau"  # one label per tau frames, per label
        else:
            reason = "fired"
            self._last_fired[best] = index
        rec = Recognition(best if reason == "fired" else None, best, conf, index, t_ns, reason)
        self.decisions.append(rec)
        return rec


# --------------------------------------------------------------------------------------------
# Model kind "mhi" for the runtime (edge.modelkinds): edge-run's pipeline calls
# ``predict(frame)`` once per camera frame and hands the probabilities to the decision layer.

#: The frame rate the MHI constants are counted in: tau = 35 frames is the paper's 1.17 s at
#: 30 fps, and the renders the CNN learnt from play at 30 fps (export.render_gestures.FPS). At
#: another rate the same gesture leaves a different trail and tau another memory.
MHI_FPS = 30.0


class FiringFrameRecogniser:
    """A recogniser that decides by itself, as the pipeline's recogniser
    (``edge.pipeline.Recogniser``): ``predict(frame)`` pushes one camera frame into
    ``recogniser`` (an object with ``push(frame, index=)``, ``last_probabilities``,
    ``classes``, ``variant``, ``settings.threshold`` and ``reset``) and returns its
    probabilities on the frame a label fires, and certainty of ``rest_label`` on every other
    frame. So the decision layer needs no vote or counter, and ``check_decision`` refuses a
    decision table that would drop or delay the one-frame firings. Frame-stateful: the
    pipeline's single recognition thread is the only caller.
    """

    window = 1
    channels = 3
    #: Named in the errors of ``check_decision``.
    model_name = "this model"
    #: How the recogniser limits repeats (why ``decision.refractory_s`` must be 0).
    repeat_rule = "the recogniser limits repeats itself"

    def __init__(self, recogniser: Any, manifest: Any, rest_label: str) -> None:
        self.recogniser = recogniser
        self.manifest = manifest  # the edge.manifest.Manifest (kind, preprocessing)
        self.variant = recogniser.variant
        self.classes: tuple[str, ...] = recogniser.classes
        self._rest = np.zeros(len(self.classes), np.float32)
        self._rest[self.classes.index(rest_label)] = 1.0

    def predict(self, frame: np.ndarray, index: int | None = None) -> np.ndarray:
        """Probabilities for one frame; ``index`` is the camera's frame number, so frames lost
        before it still count (the recogniser's ``push``)."""
        rec = self.recogniser.push(np.asarray(frame), index=index)
        if rec is None or rec.label is None or self.recogniser.last_probabilities is None:
            return self._rest.copy()
        return self.recogniser.last_probabilities.copy()

    def predict_indexed(self, frame: np.ndarray, index: int) -> np.ndarray:
        """``predict`` with the frame's number (``edge.pipeline`` calls it when it exists)."""
        return self.predict(frame, index)

    def reset(self) -> None:
        """Forget the frames seen (edge-run calls it after its start-up probe frame)."""
        self.recogniser.reset()

    def check_decision(self, config: Any) -> None:
        """``ConfigError`` naming the field when a decision table (``edge.decision.
        DecisionConfig``) would drop or delay the recogniser's one-frame firings."""
        limit = self.recogniser.settings.threshold
        problems = {
            "threshold": (config.threshold > limit,
                          f"at most the model's threshold {limit:g} (it would reject labels the"
                          " recogniser fired)"),
            "stop_threshold": (config.stop_threshold > limit,
                               f"at most the model's threshold {limit:g} (a fired stop would "
                               "not stop)"),
            # A firing is one frame between rest frames: it never has a strict majority of a
            # longer vote, never a run of gamma results, never lasts a hold.
            "vote_window": (config.vote_window != 1, "1 (a firing is one frame)"),
            "ci_counter": (config.ci_counter, "false (a firing is one frame)"),
            "min_hold_s": (config.min_hold_s > 0, "0 (a firing is one frame)"),
            # The recogniser's rate limit is per label or per gesture; a global one would drop
            # a different gesture made right after.
            "refractory_s": (config.refractory_s > 0, f"0 ({self.repeat_rule})"),
        }
        for name, (bad, allowed) in problems.items():
            if bad:
                raise ConfigError(f"decision.{name} = {getattr(config, name)!r} does not fit "
                                  f"{self.model_name}; allowed: {allowed}")


class MhiFrameRecogniser(FiringFrameRecogniser):
    """``MhiRecogniser`` as the pipeline's recogniser (``FiringFrameRecogniser``).

    ``predict(frame)`` returns probabilities over ``classes``: the CNN's own on the frame a
    label fires (its best class is that label, at least the manifest's threshold), and
    certainty of ``none`` on every other frame (no gesture ended, or the recogniser rejected
    it: below threshold, the none class, the same label within ``tau`` frames;
    ``recogniser.decisions`` keeps those). A profile's ``decision.threshold`` must not exceed
    the manifest's (see ``check_decision``).

    Blocks as ``MhiRecogniser.push``: one MHI update per frame, one CNN run at a gesture's end.
    """

    model_name = "an MHI model"
    # The paper's rate limit is per label, which the recogniser applies (tau frames).
    repeat_rule = "the recogniser limits each label to one per tau frames"

    def __init__(self, recogniser: MhiRecogniser, manifest: Any) -> None:
        super().__init__(recogniser, manifest, NONE_LABEL)


def register_frame_kind(name: str, parse: Any, input_shape: Any, check_sensor: Any,
                        recogniser: Any) -> None:
    """Register a camera model kind whose recogniser takes whole frames (MHI, dyn3d): no
    per-frame ``prepare``, the newest frame of a latest-frame slot."""
    from edge.modelkinds import ModelKind, register_model_kind

    def not_prepared(frame: np.ndarray, settings: Any, model: str) -> np.ndarray:
        raise ModelError(f"{name} models run through their recogniser (edge.inference."
                         "load_recogniser): one frame is not an input on its own")

    register_model_kind(ModelKind(
        name=name, parse=parse, input_shape=input_shape, prepare=not_prepared,
        sensor_kinds=("camera",), check_sensor=check_sensor, acquisition="frame",
        recogniser=recogniser))


def _mhi_input_shape(settings: MhiSettings, model: str) -> tuple[int, ...]:
    w, h = settings.size
    return (1, h, w)


def check_rgb_camera(sensor: Any, size: tuple[int, int], model: str) -> None:
    """``ConfigError`` unless the camera gives RGB frames of ``size``'s aspect ratio: the
    frame-sequence models (MHI, dyn3d) shrink whole RGB frames to ``size`` without a crop."""
    color = str(getattr(sensor, "color", "rgb"))
    if color != "rgb":
        # The MHI converts RGB to luma and the dyn3d clips are RGB: BGR frames would weigh red
        # and blue the wrong way round (which pixels pass xi, the hand's skin tones).
        raise ConfigError(f"sensor.color = {color!r} does not fit {model} (its recogniser "
                          "takes RGB frames); set sensor.color = \"rgb\"")
    w, h = size
    width, height = getattr(sensor, "width", None), getattr(sensor, "height", None)
    if not (isinstance(width, int) and isinstance(height, int)) or width * h != height * w:
        # The frame is shrunk without a crop: another aspect ratio would squash the person,
        # and the trails or motions the network learnt would change shape.
        raise ConfigError(f"sensor.width x height = {width} x {height} does not fit "
                          f"{model} of {w} x {h} (aspect {w}:{h}); use a camera size of that "
                          f"aspect, e.g. {10 * w} x {10 * h}")


def _mhi_check_camera(settings: MhiSettings, sensor: Any) -> None:
    check_rgb_camera(sensor, settings.size, "an MHI model")
    fps = getattr(sensor, "fps", None)
    if fps is None or float(fps) != MHI_FPS:
        raise ConfigError(f"sensor.fps = {fps!r} does not fit an MHI model: tau = "
                          f"{settings.tau} frames is counted at {MHI_FPS:g} fps; set sensor.fps"
                          f" = {MHI_FPS:g}")


def _mhi_recogniser(manifest: Any, variant: str, threads: int) -> MhiFrameRecogniser:
    rec = MhiRecogniser.from_manifest(manifest.path, variant, threads=threads, color="rgb")
    return MhiFrameRecogniser(rec, manifest)


register_frame_kind(MANIFEST_KIND, MhiSettings.from_dict, _mhi_input_shape, _mhi_check_camera,
                    _mhi_recogniser)
