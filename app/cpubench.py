"""CPU per unit of work on the EMG path, in-process: what ``profiles/reports/dev-2core-cpu.md``
quotes for one notification and one recognised window.

    python -m app.cpubench --data ../shared/data [--manifest models/emg-raw] [--windows 200]

Prints, as this thread's CPU time (``time.thread_time_ns``, so other processes' load does not
count, though it still cools the caches):

- the BLE per-notification path: ``SampleRing.write`` of one (2, 8) pair and the driver's whole
  EMG callback (``MyoDriver._on_emg``, against a transport that is never connected);
- per recognised window, each variant of the manifest at 1 thread: in a hot loop, paced like
  the runtime (one window every stride, 25 ms at 200 Hz and stride 5), and in batches of 40;
  and, when the ``onnx`` package is there, the fp32 graph cut at its first member's softmax.

Blocks for about ``windows`` x 25 ms per paced figure (some 30 s in all with the defaults).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.myo.driver import MyoDriver
from drivers.myo.recordings import read_recording
from drivers.myo.transport import NotificationCallback, Transport
from edge.inference import Classifier, session_options
from edge.ringbuffer import SampleRing

RECORDING = "myo-armband-dataset/PreTrainingDataset/Male0/training0/classe_5.dat"
STRIDE_S = 0.025  # a window every 5 samples at 200 Hz, as dev-2core runs


class _Unconnected(Transport):
    """A transport that is never used: the callbacks are called directly."""

    is_connected = False
    address = None

    async def connect(self, timeout_s: float = 10.0) -> None: ...
    async def disconnect(self) -> None: ...
    async def read(self, uuid: str) -> bytes: return b""
    async def write(self, uuid: str, data: bytes, *, response: bool = True) -> None: ...
    async def subscribe(self, uuid: str, callback: NotificationCallback) -> None: ...


def per_call_us(call: Callable[[int], Any], n: int, pace_s: float = 0.0) -> float:
    """Mean thread CPU of ``call(i)`` in microseconds over ``n`` calls after 20 warm-up calls;
    with ``pace_s``, sleeping that long before each (the caches go cold as in the runtime)."""
    for i in range(20):
        call(i)
    total = 0
    for i in range(n):
        if pace_s:
            time.sleep(pace_s)
        start = time.thread_time_ns()
        call(i)
        total += time.thread_time_ns() - start
    return total / n / 1e3


def _variant_figures(clf: Classifier, raw: np.ndarray, n: int) -> str:
    wins = [raw[i * 5:i * 5 + clf.window] for i in range(n)]
    batch = np.stack(wins[:40])
    hot = per_call_us(lambda i: clf.predict(wins[i % n]), n)
    paced = per_call_us(lambda i: clf.predict(wins[i % n]), n, STRIDE_S)
    batched = per_call_us(lambda i: clf.predict_batch(batch), max(1, n // 40)) / 40
    return (f"hot {hot:.0f} us, paced every {STRIDE_S * 1e3:.0f} ms {paced:.0f} us, in batches"
            f" of 40 {batched:.0f} us a window")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.cpubench", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="root of the shared data")
    ap.add_argument("--manifest", type=Path, default=Path("models/emg-raw"))
    ap.add_argument("--windows", type=int, default=200, help="windows per figure")
    args = ap.parse_args(argv)
    n = args.windows

    pair, stamps = np.zeros((2, 8), np.int16), np.zeros(2, np.int64)
    ring = SampleRing(2000, 8, np.int16)
    write_us = per_call_us(lambda i: ring.write(pair, stamps), 100_000)
    print(f"SampleRing.write, one notification: {write_us:.1f} us")
    driver = MyoDriver(_Unconnected(), emg_ring=SampleRing(2000, 8, np.int16))
    payload = bytes(range(16))
    callback_us = per_call_us(lambda i: driver._on_emg(i % 4, payload), 100_000)
    print(f"MyoDriver._on_emg, one notification: {callback_us:.1f} us")

    raw = read_recording(args.data / RECORDING)
    raw = np.tile(raw, (n * 5 // len(raw) + 2, 1))
    for variant in ("int8", "fp32", "baseline"):
        print(variant + ": " + _variant_figures(
            Classifier.from_manifest(args.manifest, variant, threads=1), raw, n))
    try:
        import onnx
        import onnx.utils
        import onnxruntime as ort
    except ImportError:
        print("member 0 alone: skipped (no onnx package)", file=sys.stderr)
        return 0
    clf = Classifier.from_manifest(args.manifest, "fp32", threads=1)
    graph = Path(clf.manifest.path).parent / clf.entry.file
    first = next(node.output[0] for node in onnx.load(str(graph)).graph.node
                 if node.op_type == "Softmax")
    cut = Path(f"/tmp/cpubench-member0-{graph.stem}.onnx")
    onnx.utils.extract_model(str(graph), str(cut), [clf.entry.input.name], [first])
    member = ort.InferenceSession(str(cut), sess_options=session_options(1),
                                  providers=["CPUExecutionProvider"])
    wins = [raw[i * 5:i * 5 + clf.window] for i in range(n)]

    def one(i: int) -> Any:
        return member.run([first], {clf.entry.input.name: clf.prepare(wins[i % n])})

    print(f"fp32, member 0 alone: hot {per_call_us(one, n):.0f} us, paced every"
          f" {STRIDE_S * 1e3:.0f} ms {per_call_us(one, n, STRIDE_S):.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
