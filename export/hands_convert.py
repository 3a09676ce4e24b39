"""Convert MediaPipe's palm-detection and hand-landmark networks (TFLite) to ONNX.

``make export-hands`` runs this in a conversion-only venv (``pip install '.[hands-convert]'``:
mediapipe 0.10.21, tensorflow-cpu, tf2onnx; never in the edge runtime's venv). It finds the
four ``.tflite`` files inside the installed ``mediapipe`` wheel, checks each against the sha256
recorded below (the files of 0.10.21 on x86_64; 0.10.18 on aarch64 ships the same bytes), runs
``python -m tf2onnx.convert --tflite X --output Y --opset 13`` on each, and writes
``models/hands/{palm_detection,hand_landmark}_{full,lite}.onnx`` and a ``NOTICE`` with the
source wheel and both hashes. The runtime (``edge.hands``) then needs only onnxruntime.

    python -m export.hands_convert [--out models/hands] [--mediapipe-dir DIR]

Converting takes about a minute per file on 2 cores; tf2onnx is deterministic for a fixed
version, so a rerun writes the same ONNX bytes.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from edge.errors import GestureEdgeError, ModelError
from edge.inference import sha256_file

DEFAULT_OUT = Path("models/hands")
SOURCE_WHEEL = "mediapipe==0.10.21"

#: sha256 of the files in the mediapipe 0.10.21 wheel (cp311 manylinux_2_28_x86_64), relative
#: to the package's folder. A different hash means a different network: the pipeline's
#: constants (anchors, input sizes) were read for these, so the conversion refuses others.
TFLITE_SHA256 = {
    "modules/palm_detection/palm_detection_full.tflite":
        "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54",
    "modules/palm_detection/palm_detection_lite.tflite":
        "e9a4aaddf90dda56a87235303cf00e4c2d3fb28725f68fd88772997dac905c18",
    "modules/hand_landmark/hand_landmark_full.tflite":
        "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3",
    "modules/hand_landmark/hand_landmark_lite.tflite":
        "048edd3645c9bf7397d19a9f6e3a42957d6e414c9bea6598030a2e9b624156e6",
}
OPSET = 13


def find_mediapipe_dir() -> Path:
    """The installed ``mediapipe`` package folder, found without importing it."""
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or spec.origin is None:
        raise ModelError(
            f"mediapipe is not installed in {sys.executable}; the conversion needs "
            f"'{SOURCE_WHEEL}' (pip install '.[hands-convert]' in a separate venv), or pass "
            "--mediapipe-dir pointing at an unpacked wheel's mediapipe/ folder")
    return Path(spec.origin).parent


def check_sources(mp_dir: Path) -> dict[str, Path]:
    """Every expected ``.tflite`` under ``mp_dir`` with its hash checked; name -> path."""
    found: dict[str, Path] = {}
    for rel, want in TFLITE_SHA256.items():
        path = mp_dir / rel
        if not path.is_file():
            raise ModelError(f"{path} is missing: {SOURCE_WHEEL} ships it; later mediapipe "
                             "versions (1.x) do not. Install that exact version.")
        got = sha256_file(path)
        if got != want:
            raise ModelError(f"{path} has sha256 {got}, expected {want} (the {SOURCE_WHEEL} "
                             "file the pipeline's constants were read for)")
        found[Path(rel).stem] = path
    return found


def convert(src: Path, dst: Path) -> None:
    """tf2onnx on one file; blocks for the conversion (about a minute)."""
    cmd = [sys.executable, "-m", "tf2onnx.convert", "--tflite", str(src), "--output", str(dst),
           "--opset", str(OPSET)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or not dst.is_file():
        raise ModelError(f"tf2onnx failed on {src} (exit {proc.returncode}):\n"
                         f"{proc.stderr[-2000:]}")


def write_notice(out: Path, sources: dict[str, Path]) -> None:
    lines = [
        "MediaPipe hand networks, converted to ONNX",
        "",
        "The ONNX files in this folder are conversions of TensorFlow Lite models from",
        f"Google's MediaPipe ({SOURCE_WHEEL}, wheel cp311-cp311-manylinux_2_28_x86_64),",
        "licensed under the Apache License, Version 2.0",
        "(https://www.apache.org/licenses/LICENSE-2.0). Copyright The MediaPipe Authors.",
        "",
        "Modification: the networks were converted with tf2onnx "
        f"(`python -m tf2onnx.convert --tflite X --output Y --opset {OPSET}`, run by",
        "`make export-hands`); weights and structure are otherwise unchanged.",
        "hand_landmark_full_int8.onnx is hand_landmark_full.onnx quantised to int8 by",
        "`python -m export.hands_int8` (static QDQ, per-channel; see int8_gate.json).",
        "",
        "source file (inside the wheel)                         sha256 of the .tflite",
    ]
    for name, path in sources.items():
        rel = next(r for r in TFLITE_SHA256 if Path(r).stem == name)
        lines.append(f"mediapipe/{rel:<50} {sha256_file(path)}")
    lines += ["", "converted file                  sha256 of the .onnx"]
    for name in sources:
        lines.append(f"{name + '.onnx':<31} {sha256_file(out / (name + '.onnx'))}")
    (out / "NOTICE").write_text("\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.hands_convert",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--mediapipe-dir", type=Path,
                    help="the mediapipe/ package folder (default: the installed one)")
    args = ap.parse_args(argv)
    try:
        mp_dir = args.mediapipe_dir or find_mediapipe_dir()
        sources = check_sources(mp_dir)
        args.out.mkdir(parents=True, exist_ok=True)
        for name, src in sources.items():
            print(f"converting {src} -> {args.out / (name + '.onnx')}", flush=True)
            convert(src, args.out / (name + ".onnx"))
        write_notice(args.out, sources)
    except GestureEdgeError as exc:
        print(f"hands_convert: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}/ (4 ONNX files, NOTICE)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
