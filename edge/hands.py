"""Hand tracking on onnxruntime: MediaPipe's palm detector and hand-landmark network.

The two networks are MediaPipe's own (``models/hands/*.onnx``, converted from the
``mediapipe==0.10.21`` wheel by ``make export-hands``); everything around them is here, in
numpy and OpenCV, with the parameters of MediaPipe's graphs (``palm_detection_cpu``,
``hand_landmark_cpu``, ``hand_landmark_tracking_cpu``; the constants below name where each
comes from). One frame goes:

1. palm detection (only when tracking is lost): the whole image letterboxed to 192x192 RGB in
   [0, 1]; 2016 SSD anchors; boxes and 7 palm keypoints decoded; sigmoid scores (logits
   clipped at +-100) kept above 0.5; weighted non-maximum suppression at IoU 0.3; the
   letterbox removed;
2. a rotated region of interest from the palm: rotation so that wrist (keypoint 0) -> middle
   finger base (keypoint 2) points up, scaled 2.6, shifted -0.5 of its height, squared;
3. the landmark network on that region warped (perspective, as MediaPipe's OpenCV converter)
   to 224x224; 21 landmarks projected back into the image; hand presence (threshold 0.5) and
   handedness;
4. tracking: the next frame's region comes from these landmarks (scale 2.0, shift -0.1), so
   the detector, the expensive half, runs again only when presence drops below 0.5.

Coordinates in results are pixels of the frame given; ``z`` is MediaPipe's (the network's
value / 224 / ``normalize_z`` 0.4, scaled as x) in pixels, relative to the wrist's depth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from edge.errors import ModelError
from edge.inference import session_options

# --- palm_detection_cpu.pbtxt: ImageToTensorCalculator, SsdAnchorsCalculator,
# TensorsToDetectionsCalculator, NonMaxSuppressionCalculator -------------------------------
PALM_INPUT_SIZE = 192
ANCHOR_NUM_LAYERS = 4
ANCHOR_STRIDES = (8, 16, 16, 16)
ANCHOR_MIN_SCALE = 0.1484375
ANCHOR_MAX_SCALE = 0.75
ANCHOR_OFFSET = 0.5
ANCHOR_ASPECT_RATIOS = (1.0,)
#: SsdAnchorsCalculatorOptions' default: one extra anchor per position at the geometric mean
#: of this layer's and the next layer's scale.
ANCHOR_INTERPOLATED_ASPECT_RATIO = 1.0
NUM_ANCHORS = 2016
PALM_NUM_COORDS = 18  # box x, y, w, h then 7 keypoints x, y
PALM_NUM_KEYPOINTS = 7
#: Logits are clipped before the sigmoid so exp() cannot overflow on a wild output.
SCORE_CLIP = 100.0
#: A palm is accepted above this probability (min_score_thresh; the solution's
#: min_detection_confidence default is the same 0.5).
PALM_SCORE_THRESHOLD = 0.5
#: Boxes overlapping more than this (IoU) are one palm, merged by score-weighted average.
NMS_IOU_THRESHOLD = 0.3

# --- palm_detection_detection_to_roi.pbtxt -----------------------------------------------
PALM_ROI_KEYPOINTS = (0, 2)  # wrist centre -> middle finger MCP
ROI_TARGET_ANGLE_RAD = math.pi / 2
PALM_ROI_SCALE = 2.6  # the palm box covers the palm only; the landmark net needs the fingers
PALM_ROI_SHIFT_Y = -0.5  # fingers lie beyond the palm, towards the rotated "up"

# --- hand_landmark_cpu.pbtxt -------------------------------------------------------------
LANDMARK_INPUT_SIZE = 224
NUM_LANDMARKS = 21
#: Below this presence the landmarks are not a hand: tracking is lost (ThresholdingCalculator,
#: and the solution's min_tracking_confidence default).
PRESENCE_THRESHOLD = 0.5
LANDMARK_NORMALIZE_Z = 0.4  # TensorsToLandmarksCalculator's normalize_z

# --- hand_landmark_landmarks_to_roi.pbtxt (tracking) --------------------------------------
#: The landmarks the tracking region is fitted to: wrist, thumb base, and the two lower joints
#: of every finger (the fingertips move too much to bound the next frame's hand).
TRACK_LANDMARKS = (0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18)
TRACK_ROI_SCALE = 2.0
TRACK_ROI_SHIFT_Y = -0.1
WRIST, INDEX_MCP, MIDDLE_MCP, RING_MCP = 0, 5, 9, 13


def ssd_anchors() -> np.ndarray:
    """The palm detector's 2016 anchor centres, ``(2016, 2)`` as x, y in [0, 1].

    As MediaPipe's SsdAnchorsCalculator with the palm options: consecutive layers with the same
    stride share one feature map, each adding its anchors per position (2 per layer: aspect
    ratio 1.0 and the interpolated scale); with ``fixed_anchor_size`` every anchor is 1 x 1,
    so only the centres matter. Order: feature map, row, column, anchor.
    """
    centres: list[tuple[float, float]] = []
    layer = 0
    while layer < ANCHOR_NUM_LAYERS:
        per_position = 0
        last = layer
        while last < ANCHOR_NUM_LAYERS and ANCHOR_STRIDES[last] == ANCHOR_STRIDES[layer]:
            per_position += len(ANCHOR_ASPECT_RATIOS)
            if ANCHOR_INTERPOLATED_ASPECT_RATIO > 0:
                per_position += 1
            last += 1
        stride = ANCHOR_STRIDES[layer]
        rows = math.ceil(PALM_INPUT_SIZE / stride)
        cols = math.ceil(PALM_INPUT_SIZE / stride)
        for y in range(rows):
            for x in range(cols):
                c = ((x + ANCHOR_OFFSET) / cols, (y + ANCHOR_OFFSET) / rows)
                centres.extend([c] * per_position)
        layer = last
    return np.asarray(centres, dtype=np.float32)


@dataclass(frozen=True)
class PalmDetection:
    """One palm in normalised coordinates of the image it was found in."""

    score: float
    box: np.ndarray  # xmin, ymin, xmax, ymax
    keypoints: np.ndarray  # (7, 2) x, y


def sigmoid_scores(logits: np.ndarray) -> np.ndarray:
    # float64: exp(100) overflows float32, and a clipped logit must still give a finite score.
    x = np.clip(np.asarray(logits, dtype=np.float64), -SCORE_CLIP, SCORE_CLIP)
    return 1.0 / (1.0 + np.exp(-x))


def decode_boxes(raw: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``(N, 4)`` xmin, ymin, xmax, ymax and keypoints ``(N, 7, 2)`` from ``(N, 18)``.

    Raw values are offsets in input pixels (x, y, w, h, then keypoint x, y): divided by 192
    and added to the anchor centre (anchors are 1 x 1, so no further scaling).
    """
    raw = np.asarray(raw, dtype=np.float32).reshape(-1, PALM_NUM_COORDS)
    s = float(PALM_INPUT_SIZE)
    cx = raw[:, 0] / s + anchors[:, 0]
    cy = raw[:, 1] / s + anchors[:, 1]
    w = raw[:, 2] / s
    h = raw[:, 3] / s
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    kp = raw[:, 4:].reshape(-1, PALM_NUM_KEYPOINTS, 2) / s + anchors[:, None, :]
    return boxes, kp


def iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Intersection over union of one box with each of ``boxes`` (xmin, ymin, xmax, ymax)."""
    ix = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    iy = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = ix * iy
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(scores: np.ndarray, boxes: np.ndarray, keypoints: np.ndarray,
                 iou_threshold: float = NMS_IOU_THRESHOLD,
                 max_detections: int | None = None) -> list[PalmDetection]:
    """MediaPipe's WEIGHTED non-maximum suppression.

    The best remaining box gathers every remaining box overlapping it by more than
    ``iou_threshold`` (itself included); the merged box and keypoints are their
    score-weighted mean, and it keeps the best box's score. The rest go round again.
    """
    order = np.argsort(-scores, kind="stable")
    out: list[PalmDetection] = []
    while order.size:
        best = order[0]
        overlap = iou(boxes[best], boxes[order])
        group = order[overlap > iou_threshold]
        if group.size == 0:  # a degenerate (zero-area) best box overlaps nothing, not even itself
            group = order[:1]
        w = scores[group][:, None]
        box = (boxes[group] * w).sum(0) / w.sum()
        kp = (keypoints[group] * w[:, :, None]).sum(0) / w.sum()
        out.append(PalmDetection(float(scores[best]), box, kp))
        order = order[(overlap <= iou_threshold) & (order != best)]
        if max_detections is not None and len(out) >= max_detections:
            break
    return out


@dataclass(frozen=True)
class RotatedRect:
    """A region of the image in pixels: centre, size and rotation (radians, clockwise on
    screen since y points down, as MediaPipe's NormalizedRect)."""

    cx: float
    cy: float
    width: float
    height: float
    rotation: float

    def corners(self) -> np.ndarray:
        """``(4, 2)`` corners in OpenCV's ``boxPoints`` order (bottom-left, top-left,
        top-right, bottom-right for rotation 0), the order MediaPipe maps to the tensor."""
        return cv2.boxPoints(((self.cx, self.cy), (self.width, self.height),
                              math.degrees(self.rotation))).astype(np.float32)


def normalize_radians(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def rotation_from(p0: np.ndarray, p1: np.ndarray) -> float:
    """Rotation that turns the vector p0 -> p1 (pixels, y down) to point straight up."""
    return normalize_radians(ROI_TARGET_ANGLE_RAD
                             - math.atan2(-(float(p1[1]) - float(p0[1])),
                                          float(p1[0]) - float(p0[0])))


def transform_rect(rect: RotatedRect, scale: float, shift_y: float) -> RotatedRect:
    """MediaPipe's RectTransformationCalculator (shift_x 0, square_long), in pixels.

    The shift is along the rect's own (rotated) y axis, by ``shift_y`` of its height; then the
    long side becomes both sides; then both are scaled.
    """
    dy = rect.height * shift_y
    cx = rect.cx - dy * math.sin(rect.rotation)
    cy = rect.cy + dy * math.cos(rect.rotation)
    side = max(rect.width, rect.height) * scale
    return RotatedRect(cx, cy, side, side, rect.rotation)


def palm_roi(det: PalmDetection, width: int, height: int) -> RotatedRect:
    """The landmark network's region for a palm found in a ``width`` x ``height`` image."""
    kp = det.keypoints * np.array([width, height], dtype=np.float32)
    b = det.box
    rect = RotatedRect((b[0] + b[2]) / 2 * width, (b[1] + b[3]) / 2 * height,
                       (b[2] - b[0]) * width, (b[3] - b[1]) * height,
                       rotation_from(kp[PALM_ROI_KEYPOINTS[0]], kp[PALM_ROI_KEYPOINTS[1]]))
    return transform_rect(rect, PALM_ROI_SCALE, PALM_ROI_SHIFT_Y)


def landmarks_roi(landmarks_px: np.ndarray) -> RotatedRect:
    """The next frame's region from this frame's landmarks (pixels), as MediaPipe's
    HandLandmarksToRectCalculator followed by its scale 2.0 / shift -0.1 transformation."""
    lm = landmarks_px[:, :2].astype(np.float64)
    mid = (lm[INDEX_MCP] + lm[RING_MCP]) / 2
    mid = (mid + lm[MIDDLE_MCP]) / 2
    rotation = rotation_from(lm[WRIST], mid)
    pts = lm[list(TRACK_LANDMARKS)]
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    c, s = math.cos(-rotation), math.sin(-rotation)
    rel = pts - centre
    proj = np.stack([rel[:, 0] * c - rel[:, 1] * s, rel[:, 0] * s + rel[:, 1] * c], axis=1)
    plo, phi = proj.min(0), proj.max(0)
    pc = (plo + phi) / 2
    cr, sr = math.cos(rotation), math.sin(rotation)
    cx = pc[0] * cr - pc[1] * sr + centre[0]
    cy = pc[0] * sr + pc[1] * cr + centre[1]
    size = phi - plo
    rect = RotatedRect(float(cx), float(cy), float(size[0]), float(size[1]), rotation)
    return transform_rect(rect, TRACK_ROI_SCALE, TRACK_ROI_SHIFT_Y)


def letterbox_rect(width: int, height: int) -> tuple[RotatedRect, tuple[float, float]]:
    """The whole image as a square region (padded on its short side) and the padding
    (x, y) as a fraction of the padded side on each edge, as ImageToTensor's keep_aspect_ratio.
    """
    side = float(max(width, height))
    pad_x = (1.0 - width / side) / 2
    pad_y = (1.0 - height / side) / 2
    return RotatedRect(width / 2, height / 2, side, side, 0.0), (pad_x, pad_y)


def warp_to_tensor(image_rgb: np.ndarray, rect: RotatedRect, size: int,
                   border: int) -> tuple[np.ndarray, np.ndarray]:
    """``rect`` of the image warped to ``size`` x ``size``, as float32 in [0, 1], batch of 1,
    NHWC; and the 3x3 matrix from image pixels to tensor pixels."""
    src = rect.corners()
    dst = np.array([[0, size], [0, 0], [size, 0], [size, size]], dtype=np.float32)
    m = cv2.getPerspectiveTransform(src, dst)
    out = cv2.warpPerspective(image_rgb, m, (size, size), flags=cv2.INTER_LINEAR,
                              borderMode=border, borderValue=(0, 0, 0))
    return (out.astype(np.float32) * (1.0 / 255.0))[None], m


def project_landmarks(raw: np.ndarray, rect: RotatedRect) -> np.ndarray:
    """Landmarks ``(21, 3)`` in tensor pixels (0..224) back into image pixels
    (LandmarkProjectionCalculator: about the rect's centre, rotated, scaled by its size)."""
    lm = np.asarray(raw, dtype=np.float64).reshape(NUM_LANDMARKS, 3) / LANDMARK_INPUT_SIZE
    x = lm[:, 0] - 0.5
    y = lm[:, 1] - 0.5
    c, s = math.cos(rect.rotation), math.sin(rect.rotation)
    out = np.empty((NUM_LANDMARKS, 3))
    out[:, 0] = (x * c - y * s) * rect.width + rect.cx
    out[:, 1] = (x * s + y * c) * rect.height + rect.cy
    out[:, 2] = lm[:, 2] / LANDMARK_NORMALIZE_Z * rect.width
    return out


@dataclass(frozen=True)
class HandResult:
    """One hand in one frame.

    ``landmarks`` ``(21, 3)`` float64: x, y in pixels of the frame, z in pixels relative to
    the wrist's depth (smaller is nearer the camera). ``handedness`` is "left" or "right" for
    the hand as it is in the world, given whether the frame was mirrored; ``handedness_score``
    its probability. ``roi`` is the region the landmark network saw; ``palm`` the detection
    it came from when the detector ran this frame (None when tracked).
    """

    landmarks: np.ndarray
    presence: float
    handedness: str
    handedness_score: float
    roi: RotatedRect
    palm: PalmDetection | None = None

    @property
    def tracked(self) -> bool:
        return self.palm is None

    def bbox(self) -> tuple[float, float, float, float]:
        """xmin, ymin, xmax, ymax of the landmarks, pixels."""
        lo = self.landmarks[:, :2].min(0)
        hi = self.landmarks[:, :2].max(0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def cpu_session(path: Path, threads: int) -> ort.InferenceSession:
    """An onnxruntime CPU session of ``path`` with the runtime's low-latency options."""
    if not path.is_file():
        raise ModelError(f"{path} not found; the hand networks are committed under models/hands/ "
                         "(regenerate with `make export-hands`)")
    return ort.InferenceSession(str(path), session_options(threads),
                                providers=["CPUExecutionProvider"])


@dataclass
class TrackerStats:
    frames: int = 0
    detections_run: int = 0  # frames on which the palm detector ran
    hands: int = 0  # hands returned, summed over frames
    lost: int = 0  # tracked hands whose presence fell below the threshold


class PalmDetector:
    """The palm network with its pre- and post-processing; ``detect(image_rgb)`` blocks for one
    onnxruntime run (about 14-19 ms on one x86 core for the full model)."""

    def __init__(self, model: str | Path, threads: int = 1,
                 score_threshold: float = PALM_SCORE_THRESHOLD) -> None:
        self.session = cpu_session(Path(model), threads)
        inp = self.session.get_inputs()[0]
        if list(inp.shape[1:]) != [PALM_INPUT_SIZE, PALM_INPUT_SIZE, 3]:
            raise ModelError(f"{model}: input {inp.name} has shape {inp.shape}, expected "
                             f"[1, {PALM_INPUT_SIZE}, {PALM_INPUT_SIZE}, 3] (NHWC RGB)")
        self.input_name = inp.name
        outs = {o.name: o.shape for o in self.session.get_outputs()}
        # Identify the two outputs by their last dimension: 18 box values or 1 score.
        self.boxes_name = next(n for n, s in outs.items() if s[-1] == PALM_NUM_COORDS)
        self.scores_name = next(n for n, s in outs.items() if s[-1] == 1)
        self.anchors = ssd_anchors()
        self.score_threshold = score_threshold

    def detect(self, image_rgb: np.ndarray, max_detections: int | None = None
               ) -> list[PalmDetection]:
        """Palms in the image, normalised to the image (letterbox removed), best first."""
        h, w = image_rgb.shape[:2]
        rect, (pad_x, pad_y) = letterbox_rect(w, h)
        tensor, _ = warp_to_tensor(image_rgb, rect, PALM_INPUT_SIZE, cv2.BORDER_CONSTANT)
        raw_boxes, raw_scores = self.session.run([self.boxes_name, self.scores_name],
                                                 {self.input_name: tensor})
        scores = sigmoid_scores(raw_scores.reshape(-1))
        keep = scores >= self.score_threshold
        if not keep.any():
            return []
        boxes, kps = decode_boxes(raw_boxes.reshape(-1, PALM_NUM_COORDS)[keep],
                                  self.anchors[keep])
        dets = weighted_nms(scores[keep], boxes, kps, max_detections=max_detections)
        return [unletterbox(d, pad_x, pad_y) for d in dets]


def unletterbox(det: PalmDetection, pad_x: float, pad_y: float) -> PalmDetection:
    """A detection in letterboxed coordinates mapped to the original image's."""
    scale = np.array([1 - 2 * pad_x, 1 - 2 * pad_y], dtype=np.float32)
    pad = np.array([pad_x, pad_y], dtype=np.float32)
    box = ((det.box.reshape(2, 2) - pad) / scale).reshape(4)
    return PalmDetection(det.score, box, (det.keypoints - pad) / scale)


class LandmarkNet:
    """The landmark network; ``run(image_rgb, rect)`` blocks for one onnxruntime run (about
    4-8 ms on one x86 core for the full model)."""

    def __init__(self, model: str | Path, threads: int = 1) -> None:
        self.session = cpu_session(Path(model), threads)
        inp = self.session.get_inputs()[0]
        if list(inp.shape[1:]) != [LANDMARK_INPUT_SIZE, LANDMARK_INPUT_SIZE, 3]:
            raise ModelError(f"{model}: input {inp.name} has shape {inp.shape}, expected "
                             f"[1, {LANDMARK_INPUT_SIZE}, {LANDMARK_INPUT_SIZE}, 3] (NHWC RGB)")
        self.input_name = inp.name
        # tflite's output order (hand_landmark_cpu's SplitTensorVectorCalculator): landmarks
        # (63), presence (1), handedness (1), world landmarks (63); tf2onnx keeps it.
        names = [o.name for o in self.session.get_outputs()]
        if len(names) != 4:
            raise ModelError(f"{model}: {len(names)} outputs {names}, expected 4 (landmarks, "
                             "presence, handedness, world landmarks)")
        self.output_names = names[:3]

    def run(self, image_rgb: np.ndarray, rect: RotatedRect
            ) -> tuple[np.ndarray, float, float]:
        """Landmarks in image pixels ``(21, 3)``, presence and P(MediaPipe label "Left")."""
        tensor, _ = warp_to_tensor(image_rgb, rect, LANDMARK_INPUT_SIZE, cv2.BORDER_REPLICATE)
        raw, presence, handed = self.session.run(self.output_names, {self.input_name: tensor})
        return project_landmarks(raw, rect), float(presence.reshape(-1)[0]), \
            float(handed.reshape(-1)[0])


MODELS_DIR = Path(__file__).resolve().parent.parent / "models" / "hands"


class HandTracker:
    """Palm detection + landmarks with MediaPipe's tracking, on onnxruntime.

    ``process(frame_rgb)`` takes one RGB uint8 image (H, W, 3) and returns the hands found,
    best first (``process_one`` the first or None). It blocks for one landmark run per tracked
    hand, plus one palm-detector run when fewer than ``max_hands`` hands are tracked
    (``static=True`` detects on every frame, for unrelated photos). Not thread-safe: one
    tracker per camera stream.

    ``mirrored``: whether frames are mirrored (a selfie view). MediaPipe's handedness assumes
    they are; on a camera looking at the user unmirrored, its "Left" is the right hand.
    """

    def __init__(self, palm_model: str | Path = MODELS_DIR / "palm_detection_full.onnx",
                 landmark_model: str | Path = MODELS_DIR / "hand_landmark_full.onnx",
                 *, max_hands: int = 1, static: bool = False, mirrored: bool = False,
                 threads: int = 1, presence_threshold: float = PRESENCE_THRESHOLD) -> None:
        if max_hands < 1:
            raise ValueError(f"max_hands must be >= 1, got {max_hands}")
        self.detector = PalmDetector(palm_model, threads)
        self.landmarks = LandmarkNet(landmark_model, threads)
        self.max_hands = max_hands
        self.static = static
        self.mirrored = mirrored
        self.presence_threshold = presence_threshold
        self._tracked: list[RotatedRect] = []
        self.stats = TrackerStats()

    def reset(self) -> None:
        """Forget tracked hands: the next frame runs the detector."""
        self._tracked = []

    def _hand(self, image: np.ndarray, rect: RotatedRect, palm: PalmDetection | None
              ) -> HandResult | None:
        lm, presence, p_left = self.landmarks.run(image, rect)
        if presence < self.presence_threshold:
            return None
        # MediaPipe labels the hand of a mirrored image: its "Left" (p_left > 0.5) is the
        # left hand only when the frame is mirrored.
        left_label = p_left > 0.5
        is_left = left_label if self.mirrored else not left_label
        score = p_left if left_label else 1.0 - p_left
        return HandResult(lm, presence, "left" if is_left else "right", score, rect, palm)

    def process(self, frame_rgb: np.ndarray) -> list[HandResult]:
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {frame_rgb.dtype} "
                             f"{frame_rgb.shape}")
        self.stats.frames += 1
        h, w = frame_rgb.shape[:2]
        hands: list[HandResult] = []
        if not self.static:
            for rect in self._tracked:
                hand = self._hand(frame_rgb, rect, None)
                if hand is None:
                    self.stats.lost += 1
                else:
                    hands.append(hand)
        if len(hands) < self.max_hands:
            self.stats.detections_run += 1
            for det in self.detector.detect(frame_rgb):
                if len(hands) >= self.max_hands:
                    break
                rect = palm_roi(det, w, h)
                if any(_same_hand(rect, hd.roi) for hd in hands):
                    continue
                hand = self._hand(frame_rgb, rect, det)
                if hand is not None:
                    hands.append(hand)
        self._tracked = [] if self.static else [landmarks_roi(hd.landmarks) for hd in hands]
        self.stats.hands += len(hands)
        return hands

    def process_one(self, frame_rgb: np.ndarray) -> HandResult | None:
        hands = self.process(frame_rgb)
        return hands[0] if hands else None


#: A new palm whose region overlaps a tracked hand's by more than this (IoU of the axis-aligned
#: bounds) is that hand again (AssociationNormRectCalculator's min_similarity_threshold).
SAME_HAND_IOU = 0.5


def _same_hand(a: RotatedRect, b: RotatedRect) -> bool:
    def bounds(r: RotatedRect) -> np.ndarray:
        c = r.corners()
        return np.concatenate([c.min(0), c.max(0)])

    return bool(iou(bounds(a), bounds(b)[None])[0] > SAME_HAND_IOU)


# --- features for the classifiers ----------------------------------------------------------
def keypoint_features(landmarks: np.ndarray) -> np.ndarray:
    """42 values: the 21 (x, y) relative to the wrist, divided by the largest absolute value
    (the layout of ``hand-landmarks/keypoint.csv``). A degenerate hand (all points on the
    wrist) gives zeros."""
    xy = np.asarray(landmarks, dtype=np.float64)[:, :2]
    rel = (xy - xy[0]).reshape(-1)
    m = np.abs(rel).max()
    return (rel / m if m > 0 else rel).astype(np.float32)


def point_history_features(points: Sequence[tuple[float, float]] | np.ndarray, width: int,
                           height: int) -> np.ndarray:
    """32 values: 16 fingertip points (pixels) relative to the first, divided by the image
    width and height (the layout of ``hand-landmarks/point_history.csv``)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    rel = (p - p[0]) / np.array([width, height], dtype=np.float64)
    return rel.reshape(-1).astype(np.float32)
