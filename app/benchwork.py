"""What ``edge-profile`` feeds each pipeline in its own process: real inputs, variants, models.

One ``Workload`` per acquisition of the model kind (``edge.modelkinds``): ``"window"`` (EMG:
raw windows cut from the shared recordings) and ``"frame"`` (a camera: the frames of the
profile's replay script, in the order the replay shows them, so a hand recogniser tracks and
detects as it does in the running system). ``workload(profile, data)`` picks it. The rest of
``edge-profile`` (``app.bench``) is the same for both: load time, batch-1 ``predict``, ONNX
Runtime's per-node profile, the real system per setting, the report.

The variants a workload offers are those its manifest holds (EMG: fp32, int8, baseline), and
for a hand model also the gated int8 landmark network beside the chain's fp32 one
(``models/hands/int8_gate.json``), which ``edge.hand_models`` loads as variant ``int8``.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.profile import Profile, check_model_fits_sensor
from drivers.myo.recordings import find_recordings, read_recording
from edge.config import read_toml
from edge.errors import ConfigError, DatasetError, ModelError

# The in-process figures cut this many real EMG windows (every gesture, seeded positions).
EMG_WINDOWS = 256
EMG_VARIANTS = ("fp32", "int8", "baseline")

# (variant, threads) -> a recogniser with ``predict(input)``.
Opener = Callable[[str, int], Any]
# (variant, one SessionOptions per session) -> the recogniser and its sessions, built from those
# options (ONNX Runtime's profiler is switched on through them).
Profiled = Callable[[str, Callable[[], Any]], tuple[Any, list[Any]]]


@dataclass
class Workload:
    """One profile's pipeline as ``edge-profile`` measures it.

    ``rate_hz`` is samples (EMG) or frames (camera) per second and ``stride`` the inputs per
    decision (EMG: samples between windows; a camera decides on every frame), so a decision is
    due every ``period_us``. ``budget_us`` is the inference p99 above which ``choose`` does not
    consider a variant. ``variants`` maps each variant to ``kind``, ``fit`` (the manifest's
    accuracy gate), ``accuracy_pct`` and ``accuracy_worst_pct`` (None where the manifest has no
    held-out figure for it) and, where there is one, ``gate`` (what the gate measured).
    """

    pipeline: str               # settings.pipeline of report.json: "emg-window" |
    #                             "camera-frame" (hands) | "camera-mhi" (motion history)
    rate_hz: float
    stride: int
    inputs: Sequence[np.ndarray]
    variants: dict[str, dict[str, Any]]
    open: Opener
    profiled: Profiled
    budget_us: float
    notes: list[str] = field(default_factory=list)
    # For a recogniser with two kinds of frame (a hand tracker runs the palm detector only on a
    # frame with no tracked hand): how many of the expensive kind it has run so far.
    detections: Callable[[Any], int] | None = None

    @property
    def period_us(self) -> float:
        return self.stride / self.rate_hz * 1e6


def workload(profile: Profile, data: Path | None, replay: Path | None, budget_share: float,
             frame_budget_us: float) -> Workload:
    """The profile's workload; ``ConfigError``/``DatasetError``/``ModelError`` with the reason.

    ``budget_share`` is the share of the decision period an EMG variant's inference p99 may take;
    ``frame_budget_us`` the camera's whole-frame goal, which a frame recogniser's inference
    alone must not exceed. Blocks while the inputs are read (EMG recordings, a few photos).
    """
    from edge.manifest import load_manifest

    manifest = load_manifest(profile.manifest_path)
    check_model_fits_sensor(profile, manifest)
    acquisition = manifest.model_kind.acquisition
    if acquisition == "frame":
        return _frame_workload(profile, manifest, data, replay, frame_budget_us)
    if acquisition == "window":
        return _emg_workload(profile, manifest, data, budget_share)
    raise ConfigError(f"{manifest.path}: model kind {manifest.kind!r} takes {acquisition!r}"
                      " inputs; edge-profile measures 'window' and 'frame' acquisitions")


# ---- EMG: raw windows ------------------------------------------------------------------------


def real_windows(profile: Profile, data: Path | None, window: int, count: int) -> np.ndarray:
    """``count`` raw (W, 8) windows cut from the shared recordings (every gesture)."""
    root = (data / profile.sensor.data_subdir) if data is not None else None
    if root is None and profile.replay_path is not None and profile.replay_path.is_file():
        table = read_toml(profile.replay_path, "replay script")
        root = (profile.replay_path.parent / str(table.get("root", "."))).resolve()
    if root is None or not root.is_dir():
        raise DatasetError(f"recordings not found at {root}; pass --data with the folder that"
                           " holds myo-armband-dataset")
    files = find_recordings(root)[:28]
    if not files:
        raise DatasetError(f"no classe_<i>.dat recordings under {root}")
    out = []
    rng = np.random.default_rng(0)
    signals = [read_recording(f) for f in files]
    for i in range(count):
        sig = signals[i % len(signals)]
        start = int(rng.integers(0, len(sig) - window))
        out.append(sig[start:start + window])
    return np.stack(out)


def emg_accuracy(acc: dict[str, Any]) -> tuple[float | None, float | None]:
    """(mean, worst person) in % of the first protocol that reports a mean (cross-subject)."""
    for value in acc.values():
        if isinstance(value, dict) and isinstance(value.get("mean"), (int, float)):
            scale = 100.0 if float(value["mean"]) <= 1.0 else 1.0
            low = value.get("min")
            return (float(value["mean"]) * scale,
                    float(low) * scale if isinstance(low, (int, float)) else None)
    return None, None


def _emg_workload(profile: Profile, manifest: Any, data: Path | None, budget_share: float
                  ) -> Workload:
    import onnxruntime as ort

    from edge.inference import Classifier
    from edge.manifest import verify_file

    variants: dict[str, dict[str, Any]] = {}
    for variant in EMG_VARIANTS:
        if variant in manifest.models:
            entry = manifest.entry(variant)
            mean, low = emg_accuracy(entry.accuracy)
            variants[variant] = {"kind": entry.kind, "fit": entry.fit, "accuracy_pct": mean,
                                 "accuracy_worst_pct": low}
    notes = [f"{v}: not in the manifest" for v in EMG_VARIANTS if v not in variants]

    def open_(variant: str, threads: int) -> Any:
        # Unfit int8 is measured anyway (force) so the report can say what it would cost.
        return Classifier.from_manifest(manifest.path, variant=variant, threads=threads,
                                        spinning=False, force=True)

    def profiled(variant: str, options: Callable[[], Any]) -> tuple[Any, list[Any]]:
        sessions = [ort.InferenceSession(str(verify_file(stage, manifest)), options(),
                                         providers=["CPUExecutionProvider"])
                    for stage in manifest.entry(variant).stages]
        return Classifier(manifest, variant, sessions), sessions

    rate_hz = float(manifest.preprocessing.sample_rate_hz)
    stride = int(profile.pipeline.stride)
    return Workload(
        "emg-window", rate_hz, stride,
        real_windows(profile, data, manifest.preprocessing.window, EMG_WINDOWS), variants,
        open_, profiled, budget_share * stride / rate_hz * 1e6, notes)


# ---- camera: the replay's frames -------------------------------------------------------------


class _NoWaitClock:
    """A clock that is always at the deadline asked for: the replay hands out its frames at once,
    in its own order, with its own stamps (nothing here looks at the stamps)."""

    def __init__(self) -> None:
        self.now_ns = 0

    def monotonic_ns(self) -> int:
        return self.now_ns

    def sleep_until_ns(self, deadline_ns: int, stop: threading.Event) -> bool:
        self.now_ns = max(self.now_ns, deadline_ns)
        return True


def replay_frames(profile: Profile, data: Path | None, replay: Path | None
                  ) -> tuple[list[np.ndarray], float]:
    """One pass of the camera replay as the sensor hands it on (size and colour of the profile),
    and its frame rate. Frames showing the same image are one array (a pass of eight photos at
    15 fps is 240 frames but eight images in memory). ``ConfigError`` for a profile whose camera
    is not a replay and no ``replay``: a live camera gives no repeatable input to measure on."""
    from drivers.camera.backends import EndOfStream
    from drivers.camera.camera import convert
    from drivers.camera.config import Backend
    from drivers.camera.replay import ReplayBackend

    cfg = profile.sensor
    if replay is not None:
        cfg = cfg.with_replay(replay.resolve())
    if cfg.backend is not Backend.REPLAY:
        raise ConfigError(f"{profile.path.name}: sensor.backend = {str(cfg.backend)!r}; edge-"
                          "profile measures a camera pipeline on a replay (photos or clips): pass"
                          " --replay SCRIPT (e.g. profiles/camera-demo-script.toml)")
    cfg = dataclasses.replace(cfg, loop=False, faults=type(cfg.faults)())
    backend = ReplayBackend.from_config(cfg, base_dir=profile.path.parent, data_root=data,
                                        clock=_NoWaitClock())
    backend.open()
    frames: list[np.ndarray] = []
    converted: dict[int, np.ndarray] = {}
    try:
        while True:
            raw = backend.grab(1.0)
            if raw is None:
                continue
            key = id(raw.image)  # the backend decodes an image once and hands it on again
            if key not in converted:
                converted[key] = convert(raw, cfg.size, cfg.color)
            frames.append(converted[key])
    except EndOfStream:
        pass  # one pass played
    finally:
        backend.close()
    if not frames:
        raise DatasetError(f"camera replay {cfg.replay} gave no frame")
    return frames, float(backend.script.fps)


def held_out_pct(acc: dict[str, Any]) -> float | None:
    """A frame model's held-out accuracy in %: real photos (a missed hand wrong), else its test
    rows, else held-out renders' clips scored (the MHI CNN); None when the manifest has none."""
    photos = acc.get("test_photos")
    if isinstance(photos, dict) and isinstance(photos.get("accuracy_all_photos"), (int, float)):
        return 100.0 * float(photos["accuracy_all_photos"])
    test = acc.get("test")
    if isinstance(test, dict) and isinstance(test.get("accuracy"), (int, float)):
        return 100.0 * float(test["accuracy"])
    renders = acc.get("held-out-renders")  # the MHI CNN: clips scored on held-out renders
    if isinstance(renders, dict) and isinstance(renders.get("clips_scored"), (int, float)):
        return 100.0 * float(renders["clips_scored"])
    return None


def _frame_workload(profile: Profile, manifest: Any, data: Path | None, replay: Path | None,
                    budget_us: float) -> Workload:
    import json

    import onnxruntime as ort

    from edge.hand_models import (
        INT8_GATE_NAME,
        KINDS,
        HandRecogniser,
        int8_landmark_model,
        load_hand_manifest,
        verified,
    )
    from edge.inference import load_recogniser

    frames, fps = replay_frames(profile, data, replay)
    variants: dict[str, dict[str, Any]] = {}
    for variant, entry in manifest.models.items():
        variants[variant] = {"kind": entry.kind, "fit": entry.fit,
                             "accuracy_pct": held_out_pct(entry.accuracy),
                             "accuracy_worst_pct": None}
    notes: list[str] = []
    hand = manifest.kind in KINDS
    if hand and "int8" not in variants:
        hm = load_hand_manifest(manifest.path)
        folder = hm.chain["hand_landmark"].path.parent
        try:
            int8_landmark_model(folder)
        except ModelError as exc:  # absent, or failed its gate: not a variant to run
            notes.append(f"int8 (landmark network): not measured: {exc}")
        else:
            gate = json.loads((folder / INT8_GATE_NAME).read_text())
            variants["int8"] = {
                "kind": f"{manifest.models['fp32'].kind} (int8 landmark network)", "fit": True,
                # The gate compares fp32 and int8 on validation photos the classifier was fitted
                # on, so it is a gate, not a held-out figure.
                "accuracy_pct": None, "accuracy_worst_pct": None,
                "gate": {k: gate.get(k) for k in ("mean_px", "max_mean_px", "loss_points",
                                                   "max_loss_points", "presence_flips",
                                                   "max_presence_flips", "fit")}}

    def open_(variant: str, threads: int) -> Any:
        return load_recogniser(manifest.path, variant=variant, threads=threads, spinning=False,
                               force=True)

    def profiled(variant: str, options: Callable[[], Any]) -> tuple[Any, list[Any]]:
        rec = open_(variant, 1)
        if not isinstance(rec, HandRecogniser):
            return rec, []  # a recogniser whose sessions are its own: no per-node profile
        hm = rec.hand_manifest
        landmarks = verified(hm.chain["hand_landmark"], hm)
        if variant == "int8":
            landmarks = int8_landmark_model(landmarks.parent)
        parts = ((rec.tracker.detector, verified(hm.chain["palm_detection"], hm)),
                 (rec.tracker.landmarks, landmarks),
                 (rec.classifier, verified(hm.chain["classifier"], hm)))
        sessions = []
        for part, path in parts:
            # The same file again, with the profiler on: input and output names are unchanged.
            part.session = ort.InferenceSession(str(path), options(),
                                                providers=["CPUExecutionProvider"])
            sessions.append(part.session)
        return rec, sessions

    def detections(rec: Any) -> int:
        return int(rec.tracker.stats.detections_run)

    # The motion-history pipeline reads rendered clips and no hands: its report says so.
    pipeline = "camera-mhi" if manifest.kind == "mhi" else "camera-frame"
    return Workload(pipeline, fps, 1, frames, variants, open_, profiled, budget_us, notes,
                    detections if hand else None)
