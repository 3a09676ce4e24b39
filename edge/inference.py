"""The edge classifier: an ONNX model and its manifest, run with onnxruntime only.

``Classifier.from_manifest`` verifies the file's sha256 and its input shape against the
manifest, refuses an int8 model the export marked unfit (unless ``force``), and builds one
onnxruntime session with explicit thread counts, spinning off, sequential execution and
graph optimisation done at load (the shipped files are unoptimised so that the optimised
graph matches the CPU it runs on).

``predict(window)`` takes one input exactly as the sensor gives it (raw samples ``(W, C)``
for EMG) and applies the preprocessing the manifest's model kind selects
(``edge.modelkinds``; ``edge.preprocess`` for ``emg``) with the manifest's constants, so the
runtime cannot disagree with training. A model that is a chain of sessions (manifest version
2) runs them in turn, each file checked against its own hash. A one-session model's
``predict`` runs with its input and output bound to arrays made once (``_BoundRun``), not
converted and allocated again for each window; ``predict_batch`` uses ``session.run``.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from edge.errors import ModelError
from edge.manifest import VARIANTS, Manifest, Stage, load_manifest, verify_file
from edge.manifest import sha256_file as sha256_file  # re-exported: export.package uses it

# How the manifest's dtypes appear in onnxruntime's input types.
ORT_TYPES = {"float32": "tensor(float)", "uint8": "tensor(uint8)"}
NUMPY_TYPES = {"float32": np.float32, "uint8": np.uint8}


def session_options(threads: int = 1, spinning: bool = False) -> ort.SessionOptions:
    """Options for low, steady latency on a small CPU.

    Spinning threads burn a core between sensor ticks and raise tail latency on 2 cores,
    so it is off by default; one inter-op thread and sequential execution because these
    graphs are a chain with nothing to run in parallel.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    flag = "1" if spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", flag)
    so.add_session_config_entry("session.inter_op.allow_spinning", flag)
    return so


def _check_input(sess: ort.InferenceSession, entry: Stage, path: Path) -> None:
    inputs = sess.get_inputs()
    if len(inputs) != 1:
        raise ModelError(f"{path}: expected one input, the model has "
                         f"{[i.name for i in inputs]}")
    got = inputs[0]
    if got.name != entry.input.name:
        raise ModelError(f"{path}: input is named {got.name!r}, the manifest says "
                         f"{entry.input.name!r}")
    if got.type != ORT_TYPES[entry.input.dtype]:
        raise ModelError(f"{path}: input type {got.type}, the manifest says"
                         f" {entry.input.dtype} ({ORT_TYPES[entry.input.dtype]})")
    shape = list(got.shape)
    want = list(entry.input.shape)
    # The batch dimension must be symbolic (dynamic): a model frozen at batch 1 would fail
    # the batch API; the rest must equal the manifest exactly.
    if len(shape) != len(want) or isinstance(shape[0], int) or shape[1:] != want[1:]:
        raise ModelError(f"{path}: input shape {shape} does not match the manifest's {want} "
                         f"(first dimension dynamic)")
    outputs = [o.name for o in sess.get_outputs()]
    if entry.output not in outputs:
        raise ModelError(f"{path}: no output {entry.output!r}; the model has {outputs}")


def _open_stage(manifest: Manifest, stage: Stage, threads: int, spinning: bool
                ) -> ort.InferenceSession:
    """One checked session: the file exists, has the manifest's hash and input."""
    model_path = verify_file(stage, manifest)
    try:
        session = ort.InferenceSession(str(model_path), sess_options=session_options(
            threads, spinning), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelError(f"{model_path}: onnxruntime cannot load it ({exc})") from exc
    _check_input(session, stage, model_path)
    return session


class _BoundRun:
    """One input ``(1, ...)`` and one float32 output ``(1, n)`` of a session bound to arrays
    made once, for the runtime's one window at a time.

    ``session.run`` converts the input dict and allocates its outputs on every call; bound,
    each window is a copy into ``x``, ``run_with_iobinding`` and a copy out of ``y`` (about
    5 % of a paced CRNN window here, the same numbers; tests compare both). A lock
    keeps two threads from sharing the arrays at once.
    """

    def __init__(self, session: ort.InferenceSession, name: str, output: str,
                 dtype: type, shape: tuple[int, ...], n_out: int) -> None:
        self.session = session
        self.x = np.zeros((1, *shape), dtype=dtype)
        self.y = np.zeros((1, n_out), dtype=np.float32)
        self.binding = session.io_binding()
        self.binding.bind_input(name, "cpu", 0, dtype, list(self.x.shape), self.x.ctypes.data)
        self.binding.bind_output(output, "cpu", 0, np.float32, list(self.y.shape),
                                 self.y.ctypes.data)
        self._lock = threading.Lock()

    @classmethod
    def for_session(cls, session: ort.InferenceSession, name: str, output: str, dtype: type,
                    shape: tuple[int, ...]) -> _BoundRun | None:
        """A binding when the input's shape after the batch is fixed and the output is float32
        of a fixed width ``(batch, n)``; else None (the caller uses ``session.run``)."""
        out = next(o for o in session.get_outputs() if o.name == output)
        dims = list(out.shape)
        if (out.type != "tensor(float)" or len(dims) != 2 or not isinstance(dims[1], int)
                or not all(isinstance(d, int) and d > 0 for d in shape)):
            return None
        return cls(session, name, output, dtype, shape, dims[1])

    def run(self, x: np.ndarray) -> np.ndarray:
        with self._lock:
            np.copyto(self.x, x, casting="same_kind")
            self.session.run_with_iobinding(self.binding)
            return self.y.copy()


class Classifier:
    """One model variant of a manifest, ready to classify raw EMG windows.

    Each ``predict`` blocks for one preprocessing + inference: about half a millisecond for
    the CRNN on one x86 core, a few milliseconds on a Cortex-A72. The onnxruntime session
    accepts concurrent ``run`` calls, but the pipeline's single recognition thread is the
    intended caller (with ``threads=1`` there is nothing to gain from more).
    """

    def __init__(self, manifest: Manifest, variant: str,
                 sessions: ort.InferenceSession | list[ort.InferenceSession]) -> None:
        self.manifest = manifest
        self.variant = variant
        self.entry = manifest.entry(variant)
        self.sessions = list(sessions) if isinstance(sessions, list) else [sessions]
        self.session = self.sessions[0]
        self.kind = manifest.model_kind
        self.preprocessing = manifest.preprocessing
        self.classes: tuple[str, ...] = manifest.classes
        stages = self.entry.stages or (Stage(self.entry.file, self.entry.sha256,
                                             self.entry.size_bytes, self.entry.input,
                                             self.entry.output),)
        self._io = [(st.input.name, st.output, NUMPY_TYPES[st.input.dtype]) for st in stages]
        self._bound = (_BoundRun.for_session(self.session, *self._io[0],
                                             tuple(stages[0].input.shape[1:]))
                       if len(self.sessions) == 1 else None)

    @classmethod
    def from_manifest(cls, path: str | Path, variant: str = "int8", threads: int = 1,
                      spinning: bool = False, force: bool = False) -> Classifier:
        """Load ``variant`` (``int8``, ``fp32`` or ``baseline``) of the manifest at ``path``.

        ``path`` is ``manifest.json`` or its folder. Raises ``ModelError`` when the file is
        missing, its sha256 or input shape differ from the manifest, or int8 is marked unfit
        and ``force`` is false. Blocks while onnxruntime optimises the graph (tens of ms).
        """
        if variant not in VARIANTS:
            raise ModelError(f"variant {variant!r} is not one of {list(VARIANTS)}")
        manifest = load_manifest(path)
        entry = manifest.entry(variant)
        if variant == "int8" and not entry.fit and not force:
            gate = entry.extra.get("gate", {})
            raise ModelError(
                f"{manifest.path}: the int8 model is marked unfit (accuracy gate: {gate}); "
                f"use variant='fp32', or force=True to run it anyway")
        sessions = [_open_stage(manifest, stage, threads, spinning) for stage in entry.stages]
        return cls(manifest, variant, sessions)

    @property
    def window(self) -> int:
        """Samples per window (EMG kinds); 1 for kinds that take one frame."""
        return int(getattr(self.preprocessing, "window", 1))

    @property
    def channels(self) -> int:
        return int(getattr(self.preprocessing, "channels", 1))

    def prepare(self, windows: np.ndarray) -> np.ndarray:
        """Model input for one acquired input or a batch (EMG: ``(W, C)`` or ``(k, W, C)``)."""
        x = self.kind.prepare(windows, self.preprocessing, self.entry.kind)
        return np.asarray(x, dtype=self._io[0][2])

    def run_prepared(self, x: np.ndarray) -> np.ndarray:
        """Probabilities ``(k, n_classes)`` for already prepared input (every session)."""
        for session, (name, output, dtype) in zip(self.sessions, self._io, strict=True):
            (x,) = session.run([output], {name: np.asarray(x, dtype=dtype)})
        return np.asarray(x, dtype=np.float32)

    def predict(self, window: np.ndarray) -> np.ndarray:
        """Class probabilities ``(n_classes,)`` for one input (EMG: one raw window ``(W, C)``)."""
        w = np.asarray(window)
        x = self.prepare(w)
        if x.shape[0] != 1 or (self.kind.acquisition == "window" and w.ndim != 2):
            raise ValueError(f"predict takes one input (EMG: one window (W, C)); got shape"
                             f" {w.shape}; use predict_batch for a batch")
        if self._bound is not None:
            return self._bound.run(x)[0]
        return self.run_prepared(x)[0]

    def predict_batch(self, windows: np.ndarray) -> np.ndarray:
        """Class probabilities ``(k, n_classes)`` for raw windows ``(k, W, C)``."""
        return self.run_prepared(self.prepare(windows))


def load_recogniser(path: str | Path, variant: str = "int8", threads: int = 1,
                    spinning: bool = False, force: bool = False) -> Any:
    """The recogniser of the manifest at ``path``: a ``Classifier``, or the object the model
    kind builds when its chain is more than a sequence of sessions (``ModelKind.recogniser``:
    the hand models). Raises ``ModelError`` as ``Classifier.from_manifest``; blocks while
    onnxruntime loads the files (tens of ms each)."""
    manifest = load_manifest(path)
    build = manifest.model_kind.recogniser
    if build is not None:
        return build(manifest, variant, threads)
    return Classifier.from_manifest(manifest.path, variant, threads, spinning, force)
