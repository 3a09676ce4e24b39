"""``edge-record``: record a Myo stream to an ``.npz``, or a labelled gesture set to a folder.

Stream recording::

    edge-record --source sim --replay PATH [--mode raw|filtered|smoothed] --seconds S --out rec.npz
    edge-record --source ble [--address A | --name N] --seconds S --out rec.npz

The npz holds ``emg`` (N x 8; int16, uint16 in smoothed mode), ``t_ns`` (N, int64 arrival
times), ``rate_hz`` (nominal), ``measured_rate_hz``, ``mode``, ``dropped`` (lost
notifications, settled when the recording ends: see docs/reliability.md), ``gaps`` (k x 3:
sample index, samples lost, t_ns), ``imu`` (M x 10 float32),
``imu_t_ns`` and ``stats`` (the driver's stats as JSON).

Gesture recording (``--gesture NAME[,NAME...] [--cycles K]``) prompts on the terminal and writes
``<out>/<person>/<session>/classe_<i>.dat`` (int16 little-endian, 8 channels interleaved, as the
shared dataset) with i = cycle * n_gestures + gesture, plus ``classes.json`` naming the
classes (``{"classes": [...], "files": {...}}``, what ``export`` reads), so the export side can
train on a user's own gesture set. Later runs into the same folder add cycles or gestures
(files are renamed to keep the layout when the set grows).

``--source sim`` runs the simulated armband in this process unless ``--hci`` names a running
``edge-sim-myo`` (``tcp-client:127.0.0.1:PORT``). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from drivers.myo.driver import MyoDriver
from drivers.myo.transport import Transport, make_transport
from edge.errors import ConfigError, GestureEdgeError

SIDECAR = "classes.json"  # the name export.data looks for


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="edge-record", description=__doc__.split("\n")[0])
    ap.add_argument("--source", choices=("sim", "ble"), required=True,
                    help="sim: simulated armband; ble: a real armband through bleak")
    ap.add_argument("--replay", default=None,
                    help="sim only: .dat recording or .toml script (default: synthetic signal)")
    ap.add_argument("--loop", action="store_true", help="sim only: repeat the replay")
    ap.add_argument("--hci", default=None,
                    help="sim only: HCI spec of a running edge-sim-myo (tcp-client:HOST:PORT)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--address", default=None, help="armband address")
    which.add_argument("--name", default=None, help="armband advertised name (among several)")
    ap.add_argument("--adapter", default=None, help="ble only: BlueZ adapter, e.g. hci1")
    ap.add_argument("--mode", default="raw", choices=("raw", "filtered", "smoothed"))
    ap.add_argument("--seconds", type=float, default=None,
                    help="stream: how long to record; gesture: per repetition (default 5)")
    ap.add_argument("--out", type=Path, required=True,
                    help="stream: the .npz file; gesture: the dataset root folder")
    ap.add_argument("--no-imu", action="store_true", help="do not subscribe to the IMU")
    ap.add_argument("--gesture", default=None,
                    help="record labelled repetitions of these comma-separated gestures")
    ap.add_argument("--cycles", type=int, default=1, help="gesture: repetitions of each")
    ap.add_argument("--person", default="User0", help="gesture: person folder name")
    ap.add_argument("--session", default="training0", help="gesture: session folder name")
    ap.add_argument("--countdown", type=float, default=3.0,
                    help="gesture: seconds of countdown before each repetition")
    ap.add_argument("--rest", type=float, default=2.0,
                    help="gesture: seconds of rest between repetitions")
    ap.add_argument("--timeout", type=float, default=20.0,
                    help="seconds to wait for the armband to stream")
    return ap


@contextmanager
def _transport(args: argparse.Namespace) -> Iterator[tuple[Transport, object | None]]:
    """The transport for ``--source``, with the in-process simulator when one is needed."""
    if args.source == "ble":
        if args.replay or args.hci:
            raise ConfigError("--replay and --hci only apply to --source sim")
        yield make_transport("bleak", address=args.address, name=args.name,
                             adapter=args.adapter), None
        return
    if args.hci:
        yield make_transport("bumble", hci=args.hci, address=args.address, name=args.name), None
        return
    from firmware_sim.myo import SimConfig, SimulatorThread  # only the simulator needs bumble

    with SimulatorThread(SimConfig(replay=args.replay, loop=args.loop)) as sim:
        yield make_transport("bumble", hci=sim.hci), sim


def _progress(out: TextIO, text: str) -> None:
    out.write("\r" + text.ljust(78))
    out.flush()


def record_stream(driver: MyoDriver, seconds: float, sim: object | None, out: TextIO
                  ) -> dict[str, object]:
    """Collect ``seconds`` of stream (or until a replay ends) from a started driver, then
    stop it (blocks up to its 5 s stop timeout) so that the loss counts are settled."""
    ring = driver.emg_ring
    # From the stream's first sample (a replay starts there), not from when start() returned.
    first, imu_first = ring.oldest, driver.imu_ring.oldest
    t_start = time.monotonic() - (ring.head - first) / driver.rate_hz
    ended = getattr(sim, "stream_ended", None)
    while True:
        elapsed = time.monotonic() - t_start
        if elapsed >= seconds:
            break
        if ended is not None and ended.is_set():
            time.sleep(0.1)  # let the last notifications in flight arrive
            break
        stats = driver.stats()
        _progress(out, f"  {elapsed:5.1f}/{seconds:g} s  {ring.head - first:6d} samples  "
                       f"{stats['lost_notifications']} lost  {stats['state']}")
        # Progress every 0.2 s, but wake on time for the end: a recording of S seconds holds
        # S seconds of samples, not up to 0.2 s more.
        time.sleep(min(0.2, seconds - elapsed))
    n = ring.head - first
    imu_n = driver.imu_ring.head - imu_first
    # Stop before taking the stats: closing the link settles the loss suspicions still open
    # (a loss only the timing shows is known up to 0.5 s later), so "dropped" counts every
    # loss detectable in what arrived until the link closed.
    driver.stop()
    window = ring.read(first, n)
    imu = driver.imu_ring.read(imu_first, imu_n)
    # those recorded while recording
    gaps = [g for g in ring.gaps(since=first) if g.index <= first + n]
    span = (window.t_ns[-1] - window.t_ns[0]) / 1e9 if n > 1 else 0.0
    stats = driver.stats()
    out.write("\n")
    return {
        "emg": window.data,
        "t_ns": window.t_ns,
        "rate_hz": float(driver.rate_hz),
        "measured_rate_hz": float((n - 1) / span) if span > 0 else 0.0,
        "mode": driver.emg_mode.name.lower(),
        "dropped": int(stats["lost_notifications"]),
        "gaps": np.array([(g.index - first, g.lost, g.t_ns) for g in gaps],
                         dtype=np.int64).reshape(-1, 3),
        "imu": imu.data,
        "imu_t_ns": imu.t_ns,
        "stats": json.dumps(stats),
    }


def _load_sidecar(folder: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """Classes and recordings already in ``folder`` (empty for a new folder)."""
    path = folder / SIDECAR
    if not path.exists():
        if any(folder.glob("classe_*.dat")):
            raise ConfigError(f"{folder} holds classe_*.dat files but no {SIDECAR}; record a"
                              " new gesture set into another --session or --person folder")
        return [], []
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        classes = list(doc["classes"])
        recordings = [dict(r, file=name) for name, r in doc.get("files", {}).items()]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path} cannot be read as an edge-record sidecar ({exc}); move it"
                          " away or record into another --session folder") from exc
    return classes, recordings


def _relayout(folder: Path, classes: list[str], recordings: list[dict[str, Any]]) -> None:
    """Name every recording ``classe_<cycle * n_classes + class>.dat`` for the current set.

    Adding a gesture changes n_classes, so files recorded earlier are renamed (through
    temporary names, so no rename overwrites a file still to be moved).
    """
    n = len(classes)
    staged: list[tuple[Path, dict[str, Any]]] = []
    for rec in recordings:
        tmp = folder / f".{rec['file']}.relayout"
        (folder / rec["file"]).rename(tmp)
        staged.append((tmp, rec))
    for tmp, rec in staged:
        rec["class"] = classes.index(rec["gesture"])
        rec["file"] = f"classe_{rec['cycle'] * n + rec['class']}.dat"
        tmp.rename(folder / rec["file"])


def record_gestures(driver: MyoDriver, args: argparse.Namespace, out: TextIO) -> Path:
    """Prompt through cycles x gestures and write one .dat per repetition.

    Gestures already in the folder's ``classes.json`` get further cycles; new ones are added
    to the set, so a person can record one gesture per run.
    """
    gestures = [g.strip() for g in args.gesture.split(",") if g.strip()]
    if not gestures or len(set(gestures)) != len(gestures):
        raise ConfigError(f"--gesture {args.gesture!r} must name distinct gestures")
    if args.cycles < 1:
        raise ConfigError(f"--cycles must be at least 1, got {args.cycles}")
    if driver.emg_mode.name.lower() == "smoothed":
        raise ConfigError("gesture recordings are 200 Hz like the dataset: use --mode raw")
    seconds = args.seconds if args.seconds is not None else 5.0
    folder = args.out / args.person / args.session
    folder.mkdir(parents=True, exist_ok=True)
    classes, recordings = _load_sidecar(folder)
    classes += [g for g in gestures if g not in classes]
    done = {g: sum(1 for r in recordings if r["gesture"] == g) for g in classes}
    ring = driver.emg_ring
    n_samples = int(round(seconds * driver.rate_hz))
    total = args.cycles * len(gestures)
    step = 0
    for cycle in range(args.cycles):
        for name in gestures:
            step += 1
            out.write(f"\n[{step}/{total}] gesture '{name}' (repetition {cycle + 1}/"
                      f"{args.cycles})\n")
            left = args.countdown
            while left > 0:
                _progress(out, f"  get ready: {left:.0f}")
                time.sleep(min(1.0, left))
                left -= 1.0
            _progress(out, f"  GO: hold '{name}' for {seconds:g} s")
            first = ring.head
            lost_before = ring.lost_total
            while not ring.wait_for(first + n_samples - 1, 0.25):
                got = ring.head - first
                _progress(out, f"  recording '{name}': {got / driver.rate_hz:4.1f}/{seconds:g} s"
                               f"  [{'#' * (20 * got // n_samples):<20}]")
                if driver.state == "disconnected" and ring.head == first:
                    out.write("\n  armband disconnected; waiting for it to come back...\n")
            data = ring.read(first, n_samples).data.astype("<i2")
            rec: dict[str, Any] = {"gesture": name, "cycle": done[name], "samples": n_samples,
                                   "lost_samples": ring.lost_total - lost_before,
                                   "file": f"new_{len(recordings)}.dat"}
            done[name] += 1
            data.tofile(folder / rec["file"])
            recordings.append(rec)
            _progress(out, f"  got {n_samples} samples of '{name}'")
            out.write("\n")
            if args.rest > 0 and step < total:
                _progress(out, f"  relax for {args.rest:g} s")
                time.sleep(args.rest)
    _relayout(folder, classes, recordings)
    sidecar = {
        # "classes" is what export reads (export.data.find_classes): file i is class i % n
        "classes": classes,
        "rate_hz": driver.rate_hz,
        "mode": driver.emg_mode.name.lower(),
        "layout": "classe_<cycle * n_classes + class>.dat, int16 LE, 8 channels interleaved",
        "files": {r["file"]: {k: v for k, v in r.items() if k != "file"}
                  for r in sorted(recordings, key=lambda r: int(r["file"][7:-4]))},
    }
    (folder / SIDECAR).write_text(json.dumps(sidecar, indent=2) + "\n", encoding="utf-8")
    out.write(f"edge-record: {folder} now holds {len(recordings)} recordings of "
              f"{len(classes)} gestures: {', '.join(classes)}\n")
    return folder


def main(argv: list[str] | None = None) -> int:
    """Record, print a summary to stderr; exit 0, or 2 with a message saying what to fix."""
    args = _parser().parse_args(argv)
    err = sys.stderr
    logging.basicConfig(level=logging.WARNING, stream=err, format="edge-record: %(message)s")
    try:
        if args.gesture is None:
            if args.seconds is None or args.seconds <= 0:
                raise ConfigError("--seconds must be a positive number for a stream recording")
            if args.out.suffix != ".npz":
                raise ConfigError(f"--out {args.out} must end in .npz for a stream recording")
        ring_s = (args.seconds or 5.0) * max(1, args.cycles) * 2 + 30
        with _transport(args) as (transport, sim):
            driver = MyoDriver(transport, emg_mode=args.mode, imu=not args.no_imu,
                               ring_seconds=ring_s)
            err.write(f"edge-record: connecting ({args.source}) ...\n")
            driver.start(timeout_s=args.timeout)
            try:
                stats = driver.stats()
                err.write(f"edge-record: streaming from {stats['address']} firmware "
                          f"{stats['firmware']} battery {stats['battery']} %\n")
                if args.gesture is None:
                    rec = record_stream(driver, args.seconds, sim, err)
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    np.savez(args.out, **rec)  # type: ignore[arg-type]
                    err.write(f"edge-record: wrote {args.out}: {len(rec['t_ns'])} samples at "
                              f"{rec['measured_rate_hz']:.1f} Hz, {rec['dropped']} lost"
                              " notifications\n")
                else:
                    folder = record_gestures(driver, args, err)
                    err.write(f"edge-record: wrote {folder}\n")
            finally:
                driver.stop()
    except GestureEdgeError as exc:
        err.write(f"\nedge-record: {exc}\n")
        return 2
    except KeyboardInterrupt:
        err.write("\nedge-record: interrupted; nothing written for the unfinished part\n")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
