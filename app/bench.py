"""``edge-profile`` (``app.bench``): latency of every model variant here, and which to run.

    edge-profile --profile profiles/NAME.toml [--out profiles/reports/NAME.md] [--data ROOT]
                 [--queries N] [--warmup N] [--e2e-seconds S]

Measured the MLPerf single-stream way: one query at a time, warm-up untimed, at least 1024
timed queries, percentiles from an HDR histogram (microsecond resolution), on real windows
from the shared recordings. The process is pinned to ``device.cores`` cores with
``os.sched_setaffinity`` and every onnxruntime session gets explicit thread counts, so a
2-core budget is a 2-core measurement even on a bigger machine (a cgroup quota would not be:
it throttles, which shows up as tail latency).

Per variant (fp32, int8, baseline) and thread count (1, and 2 when the budget allows):
preprocessing alone, the whole ``predict``, and its share of the decision period. Then the
end-to-end latency, sample arrival to decision sent, from a short pipeline run with the
profile's variant, fed at the armband's real rate. The Markdown report ends with the choice
for this device and the numbers behind it.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.profile import Profile, check_model_fits_sensor, load_profile
from drivers.myo.recordings import find_recordings, read_recording
from drivers.ros import distro as ros_distro
from edge.acquisition import RingWindows
from edge.config import read_toml
from edge.decision import DecisionLayer
from edge.errors import ConfigError, DatasetError, GestureEdgeError, ModelError
from edge.pipeline import Pipeline, RecordingSink
from edge.ringbuffer import SampleRing

MIN_QUERIES = 1024  # MLPerf single-stream minimum
# Two variants whose accuracies differ by less than this are "as accurate" (points of %):
# below the spread between people in the held-out evaluation.
ACCURACY_TIE_POINTS = 1.0
# Two p90s closer than this (relative, plus absolute) are the same speed: run-to-run noise
# of a shared CPU is about that large.
SAME_SPEED = 0.05
SAME_SPEED_US = 10.0
# A variant whose p99 exceeds this share of the decision period is too slow for the device:
# recognition must leave the cores to the sensor, ROS and the other stages.
LATENCY_BUDGET = 0.2
# A 1-minute load average above this fraction of the pinned cores means other work competed.
LOAD_WARN = 0.5


@dataclass
class Latency:
    """Percentiles in microseconds of one measured series."""

    p50: float
    p90: float
    p99: float
    max: float
    mean: float
    count: int

    @classmethod
    def from_ns(cls, values_ns: list[int]) -> Latency:
        try:
            from hdrh.histogram import HdrHistogram
        except ImportError as exc:  # dev extra
            raise ConfigError(f"edge-profile needs hdrhistogram ({exc}); install the dev"
                              " extra: pip install -e '.[dev]'") from None
        hist = HdrHistogram(1, 60_000_000, 3)  # 1 us .. 60 s, 3 significant figures
        for v in values_ns:
            hist.record_value(max(1, round(v / 1000)))
        return cls(
            p50=hist.get_value_at_percentile(50), p90=hist.get_value_at_percentile(90),
            p99=hist.get_value_at_percentile(99), max=hist.get_max_value(),
            mean=hist.get_mean_value(), count=hist.get_total_count(),
        )


@dataclass
class VariantResult:
    variant: str
    threads: int
    kind: str
    fit: bool
    accuracy: float | None
    prepare: Latency
    predict: Latency
    accuracy_min: float | None = None
    cpu_us: float | None = None  # mean CPU time per predict, all threads


def pin_cores(n: int) -> list[int]:
    """Restrict this process to the first ``n`` cores it may use; returns them."""
    allowed = sorted(os.sched_getaffinity(0))
    if n > len(allowed):
        print(f"edge-profile: the profile asks for {n} cores but only {len(allowed)} are"
              f" available; measuring on {len(allowed)}", file=sys.stderr)
    chosen = allowed[:n]
    os.sched_setaffinity(0, chosen)
    return chosen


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


def _time(fn: Any, windows: np.ndarray, warmup: int, queries: int) -> tuple[list[int], float]:
    """Wall time (ns) of each of ``queries`` calls after ``warmup``, and mean CPU time (us).

    The CPU time is the process's (all threads, so ORT's pool counts too) divided by the
    queries: unlike wall time it hardly changes when other processes share the cores.
    """
    for i in range(warmup):
        fn(windows[i % len(windows)])
    out = []
    clock = time.perf_counter_ns
    cpu0 = time.process_time_ns()
    for i in range(queries):
        w = windows[i % len(windows)]
        t = clock()
        fn(w)
        out.append(clock() - t)
    cpu_us = (time.process_time_ns() - cpu0) / queries / 1000
    return out, cpu_us


def measure_variants(profile: Profile, windows: np.ndarray, cores: int, warmup: int,
                     queries: int) -> tuple[list[VariantResult], list[str]]:
    """Batch-1 latency of every variant the manifest has, at 1 and (if allowed) 2 threads."""
    from edge.inference import Classifier
    from edge.manifest import load_manifest

    manifest = load_manifest(profile.manifest_path)
    results: list[VariantResult] = []
    notes: list[str] = []
    for variant in ("fp32", "int8", "baseline"):
        if variant not in manifest.models:
            notes.append(f"{variant}: not in the manifest")
            continue
        entry = manifest.entry(variant)
        for threads in sorted({1, min(2, cores)}):
            # Unfit int8 is measured anyway (force) so the report can say what it would cost.
            clf = Classifier.from_manifest(profile.manifest_path, variant=variant,
                                           threads=threads, spinning=False, force=True)
            prepare, _ = _time(clf.prepare, windows, warmup, queries)
            predict, cpu_us = _time(clf.predict, windows, warmup, queries)
            mean, low = _accuracy(entry.accuracy)
            results.append(VariantResult(
                variant, threads, entry.kind, entry.fit, mean,
                Latency.from_ns(prepare), Latency.from_ns(predict), low, cpu_us))
    return results, notes


def _accuracy(acc: dict[str, Any]) -> tuple[float | None, float | None]:
    """(mean, worst person) in % of the first protocol that reports a mean (cross-subject)."""
    for value in acc.values():
        if isinstance(value, dict) and isinstance(value.get("mean"), (int, float)):
            scale = 100.0 if float(value["mean"]) <= 1.0 else 1.0
            low = value.get("min")
            return (float(value["mean"]) * scale,
                    float(low) * scale if isinstance(low, (int, float)) else None)
    return None, None


def stream_format(profile: Profile) -> tuple[float, int, np.dtype]:
    """Sample rate (the manifest's), channels and dtype (the sensor's) of the stream to feed.

    ``ConfigError`` when the profile's sensor does not give what the model was trained on.
    """
    from edge.manifest import load_manifest

    manifest = load_manifest(profile.manifest_path)
    check_model_fits_sensor(profile, manifest)
    return (float(manifest.preprocessing.sample_rate_hz), int(profile.sensor.channels),
            np.dtype(profile.sensor.dtype))


def end_to_end(profile: Profile, windows_signal: np.ndarray, seconds: float,
               variant: str, threads: int) -> tuple[Latency, dict[str, Latency], dict[str, Any]]:
    """Sample arrival to decision sent, over a ``seconds`` pipeline run fed at the model's rate.

    A feeder thread writes samples in pairs every 10 ms (as the armband's notifications
    arrive), stamped on write like the driver does; the sink only records.
    """
    from edge.inference import Classifier

    clf = Classifier.from_manifest(profile.manifest_path, variant=variant, threads=threads,
                                   spinning=profile.model.spinning, force=True)
    rate_hz, channels, dtype = stream_format(profile)
    ring = SampleRing(int(profile.pipeline.ring_s * rate_hz), channels, dtype)
    sink = RecordingSink()
    source = RingWindows(ring, window=clf.window, stride=profile.pipeline.stride,
                         reset_after_ns=profile.sensor.silence_reset_ms * 1_000_000)
    pipe = Pipeline(
        source, clf, DecisionLayer(profile.decision_config(tuple(clf.classes))),
        profile.mapper(), sink, queue_depth=profile.pipeline.queue_depth,
    )
    stop = threading.Event()

    def feed() -> None:
        period = round(2 * 1e9 / rate_hz)
        nxt = time.monotonic_ns()
        i = 0
        n = len(windows_signal)
        while not stop.is_set():
            nxt += period
            delay = (nxt - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic_ns()
            pair = windows_signal[[i % n, (i + 1) % n]]
            ring.write(pair, np.array([now - period // 2, now], dtype=np.int64))
            i += 2

    feeder = threading.Thread(target=feed, name="profile-feeder", daemon=True)
    pipe.start()
    feeder.start()
    time.sleep(seconds)
    stop.set()
    feeder.join(1.0)
    pipe.stop(drain=True)
    if pipe.failure is not None:
        raise ModelError(f"the pipeline failed during the end-to-end run: {pipe.failure}")
    decisions = sink.decisions[20:]  # the first half second is warm-up
    total = [d.stage_ns["sent"] - d.stage_ns["sample"] for d in decisions if "sent" in
             d.stage_ns]
    stages: dict[str, list[int]] = {}
    for d in decisions:
        for k, v in d.latencies_ns().items():
            if k != "total":
                stages.setdefault(k, []).append(v)
    # Two populations: windows ending on the newer sample of a pair (stamped at arrival) and
    # on the older one (stamped 5 ms before it arrived); report each separately.
    split_ns = 2_500_000
    newer = [d.stage_ns["sent"] - d.stage_ns["sample"] for d in decisions
             if d.stage_ns["acquired"] - d.stage_ns["sample"] < split_ns]
    older = [d.stage_ns["sent"] - d.stage_ns["sample"] for d in decisions
             if d.stage_ns["acquired"] - d.stage_ns["sample"] >= split_ns]
    stats: dict[str, Any] = pipe.stats.as_dict()
    stats["modes"] = {name: Latency.from_ns(v) for name, v in
                      (("newer sample of a pair", newer), ("older sample of a pair", older))
                      if v}
    return (Latency.from_ns(total), {k: Latency.from_ns(v) for k, v in stages.items()}, stats)


def choose(results: list[VariantResult], preferred: str = "int8", period_us: float = 25_000.0
           ) -> tuple[VariantResult, list[str]]:
    """The variant (and thread count) to run, and the reasons, in words with numbers.

    Rule: only variants the export marked fit; only those whose p99 stays within
    ``LATENCY_BUDGET`` of the decision period; then the most accurate across subjects (mean,
    then the worst person, each with a ``ACCURACY_TIE_POINTS`` tie band); then the fastest
    p90 (with a noise band), the profile's own variant and fewer threads breaking ties.
    """
    reasons: list[str] = []
    usable = [r for r in results if r.fit] or results
    unfit = sorted({r.variant for r in results if not r.fit})
    if unfit:
        reasons.append(f"{', '.join(unfit)} is marked unfit by the export's accuracy gate and"
                       " is not considered (it needs `force = true`).")
    budget = LATENCY_BUDGET * period_us
    fast = [r for r in usable if r.predict.p99 <= budget] or usable
    slow = sorted({f"{r.variant}/{r.threads}t" for r in usable if r not in fast})
    if slow:
        reasons.append(f"{', '.join(slow)}: p99 above {budget / 1000:.1f} ms"
                       f" ({LATENCY_BUDGET:.0%} of the {period_us / 1000:.0f} ms period).")
    worst_p99 = max(r.predict.p99 for r in fast)
    if worst_p99 <= budget:
        reasons.append(
            f"Latency does not decide much here: every candidate's p99 is at most"
            f" {worst_p99:.0f} us, {100 * worst_p99 / period_us:.1f} % of the"
            f" {period_us / 1000:.0f} ms decision period."
        )
    contenders = fast
    if all(r.accuracy is not None for r in fast):
        mean = {id(r): float(r.accuracy or 0.0) for r in fast}
        worst = {id(r): worst_or(r) for r in fast}
        best_mean = max(mean.values())
        contenders = [r for r in fast if best_mean - mean[id(r)] <= ACCURACY_TIE_POINTS]
        best_min = max(worst[id(r)] for r in contenders)
        contenders = [r for r in contenders if best_min - worst[id(r)] <= ACCURACY_TIE_POINTS]
        reasons.append(
            "Accuracy across subjects (held-out people), mean / worst person: "
            + ", ".join(sorted({f"{r.variant} {r.accuracy:.1f} / {worst_or(r):.1f} %"
                                for r in fast}))
            + f"; within {ACCURACY_TIE_POINTS:g} point(s) of the best on both: "
            + ", ".join(sorted({r.variant for r in contenders})) + "."
        )
    else:
        reasons.append("The manifest reports no accuracies; the choice is by latency alone.")
    fastest = min(contenders, key=lambda r: r.predict.p90)
    bound = fastest.predict.p90 * (1 + SAME_SPEED) + SAME_SPEED_US
    same = [r for r in contenders if r.predict.p90 <= bound]
    best = max(same, key=lambda r: (r.variant == preferred, -r.threads, -r.predict.p90))
    others = [r for r in contenders if r is not best]
    if others:
        reasons.append(
            f"Among those, {best.variant} at {best.threads} thread(s) is the fastest"
            + (" (within noise)" if len(same) > 1 else "")
            + f": p90 {best.predict.p90:.0f} us; "
            + ", ".join(f"{r.variant}/{r.threads}t {r.predict.p90:.0f} us" for r in others)
            + "."
        )
    return best, reasons


def worst_or(r: VariantResult) -> float:
    """The worst person's accuracy, or the mean when the manifest has no per-person figure."""
    value = r.accuracy_min if r.accuracy_min is not None else r.accuracy
    return float(value or 0.0)


def _row(r: VariantResult, period_us: float) -> str:
    acc = f"{r.accuracy:.1f} / {worst_or(r):.1f}" if r.accuracy is not None else "n/a"
    p, q = r.prepare, r.predict
    cpu = f"{r.cpu_us:.0f}" if r.cpu_us is not None else "n/a"
    return (f"| {r.variant} | {r.kind} | {r.threads} | {'yes' if r.fit else '**no**'} | {acc} "
            f"| {p.p50:.0f} / {p.p99:.0f} | {q.p50:.0f} | {q.p90:.0f} | {q.p99:.0f} "
            f"| {q.max:.0f} | {cpu} | {100 * q.mean / period_us:.1f} % |")


def report(profile: Profile, cores: list[int], results: list[VariantResult], notes: list[str],
           best: VariantResult, reasons: list[str], e2e: tuple[Latency, dict[str, Latency],
                                                             dict[str, Any]] | None,
           e2e_variant: str, queries: int, warmup: int, command: str,
           load: tuple[float, float] = (0.0, 0.0), rate_hz: float = 200.0) -> str:
    """The Markdown report; ``rate_hz`` is the stream's sample rate (the manifest's)."""
    period_us = profile.pipeline.stride / rate_hz * 1e6
    lines = [
        f"# Latency report: {profile.device.name}",
        "",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        "## Set-up",
        "",
        f"- CPU: {_cpu_name()}, pinned to cores {cores}"
        f" (`os.sched_setaffinity`) of {os.cpu_count()}; profile budget {profile.device.cores}"
        " cores.",
        f"- Python {platform.python_version()}, onnxruntime {_ort_version()}, numpy"
        f" {np.__version__}; sessions with explicit `intra_op_num_threads`, one inter-op"
        " thread, sequential execution, spinning off.",
        f"- ROS 2: {ros_distro.describe()} (the end-to-end rows do not use ROS).",
        f"- Model: `{profile.model.manifest}` (profile variant `{profile.model.variant}`).",
        f"- Queries: {warmup} untimed warm-up, then {queries} timed batch-1 queries per row, on"
        " real windows of the shared recordings; percentiles from an HDR histogram (us).",
        f"- Decision period: stride {profile.pipeline.stride} samples at {rate_hz:g} Hz ="
        f" {period_us / 1000:.0f} ms; \"share\" is mean predict time / period, i.e. the part"
        " of one core recognition takes.",
        f"- Load average (1 min) {load[0]:.2f} before and {load[1]:.2f} after the model"
        " measurements."
        + (f" **The machine was busy (more than {LOAD_WARN:g} x {len(cores)} cores): other"
           " processes shared these cores, so the figures are pessimistic; re-run on an idle"
           " machine before acting on small differences.**"
           if max(load) > LOAD_WARN * len(cores) else ""),
        "",
        "## Per model (batch 1, microseconds)",
        "",
        "| variant | kind | threads | fit | accuracy % mean / worst | preprocess p50 / p99"
        " | predict p50 | p90 | p99 | max | CPU mean | share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *[_row(r, period_us) for r in results],
        "",
        "`predict` includes preprocessing (high-pass, normalisation or features) and the"
        " onnxruntime call. \"CPU mean\" is the process CPU time per predict (all threads):"
        " unlike the wall-clock percentiles it barely moves when other processes compete, and"
        " a second thread that costs more CPU than it saves wall time is wasted on 2 cores.",
    ]
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    if e2e is not None:
        total, stages, stats = e2e
        lines += [
            "",
            f"## End to end (sample arrival to decision sent, `{e2e_variant}`)",
            "",
            f"A {total.count + 20}-decision pipeline run fed at 200 Hz in pairs every 10 ms"
            " (as the armband's notifications arrive), samples stamped on arrival; the first"
            " 20 decisions are warm-up. With a stride of 5, every other window ends on the"
            " first sample of a pair, stamped 5 ms before its notification arrived (that is"
            " when it was measured), so about 2.5 ms of `sample->acquired` on average is the"
            " armband's own batching, not this runtime.",
            "",
            "| span | p50 ms | p90 ms | p99 ms | max ms |",
            "|---|---|---|---|---|",
            f"| sample -> sent | {total.p50 / 1000:.2f} | {total.p90 / 1000:.2f} |"
            f" {total.p99 / 1000:.2f} | {total.max / 1000:.2f} |",
            *[f"| sample -> sent, window ends on the {k} ({v.count}) | {v.p50 / 1000:.2f} |"
              f" {v.p90 / 1000:.2f} | {v.p99 / 1000:.2f} | {v.max / 1000:.2f} |"
              for k, v in stats.get("modes", {}).items()],
            *[f"| {k} | {v.p50 / 1000:.2f} | {v.p90 / 1000:.2f} | {v.p99 / 1000:.2f} |"
              f" {v.max / 1000:.2f} |" for k, v in stages.items()],
            "",
            "The distribution is bimodal, so its p50 can land in either mode from run to run:"
            " read the two split rows. The runtime's own share is everything after"
            " `sample->acquired`.",
            "",
            f"Pipeline counters: windows {stats['windows']}, decisions {stats['decisions']},"
            f" dropped {stats['dropped']}, skipped windows {stats['skipped_windows']}.",
        ]
    lines += [
        "",
        "## Recommendation",
        "",
        f"**Run `variant = \"{best.variant}\"` with `intra_threads = {best.threads}`,"
        " `spinning = false`** on this device.",
        "",
        *[f"- {r}" for r in reasons],
        f"- Recognition takes {100 * best.predict.mean / period_us:.1f} % of one core at one"
        f" decision every {period_us / 1000:.0f} ms, p99 {best.predict.p99:.0f} us: far inside"
        " the period, so the queues do not drop work.",
    ]
    if profile.model.variant != best.variant or profile.model.intra_threads != best.threads:
        mine = next((r for r in results if r.variant == profile.model.variant
                     and r.threads == profile.model.intra_threads), None)
        lines.append(
            f"- The profile says `variant = \"{profile.model.variant}\"`, `intra_threads ="
            f" {profile.model.intra_threads}`"
            + (f": p90 {mine.predict.p90:.0f} us, {mine.predict.p90 - best.predict.p90:+.0f} us"
               f" against the choice ({100 * (mine.predict.p90 - best.predict.p90) / period_us:.2f}"
               " % of the period)" if mine is not None else "")
            + f". Change `[model]` in `{profile.path.name}` to the above, or keep it where"
            " another reason outweighs that difference."
        )
    lines += ["", "Re-run `make profile` after a new export or on new hardware.", ""]
    return "\n".join(lines)


def _cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what ``platform`` knows."""
    try:
        fields: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip().lower(), value.strip())
        # x86: "model name"; Raspberry Pi OS: "Model" (the board); older ARM: "Hardware".
        for key in ("model name", "model", "hardware"):
            if fields.get(key) and not fields[key].isdigit():
                return f"{fields[key]} ({platform.machine()})"
    except OSError:
        pass  # not Linux: fall back below
    return platform.processor() or platform.machine()


def _ort_version() -> str:
    import onnxruntime

    return str(onnxruntime.__version__)


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-profile``; returns the exit status (2 for a profile, model or data error)."""
    ap = argparse.ArgumentParser(prog="edge-profile", description=__doc__.split("\n")[0])
    ap.add_argument("--profile", required=True, type=Path)
    ap.add_argument("--out", type=Path, help="write the Markdown report here (default: print)")
    ap.add_argument("--data", type=Path, help="root of the shared data (default: the profile's"
                                              " replay script's recordings)")
    ap.add_argument("--queries", type=int, default=2000, help=f"timed queries (>= {MIN_QUERIES})")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--e2e-seconds", type=float, default=8.0,
                    help="length of the end-to-end pipeline run (0: skip)")
    args = ap.parse_args(argv)
    try:
        if args.queries < MIN_QUERIES:
            raise ConfigError(f"--queries {args.queries}: at least {MIN_QUERIES} (MLPerf"
                              " single-stream minimum) for a trustworthy p99")
        profile = load_profile(args.profile)
        cores = pin_cores(profile.device.cores)
        from edge.manifest import load_manifest

        manifest = load_manifest(profile.manifest_path)
        rate_hz, channels, _ = stream_format(profile)
        window = manifest.preprocessing.window
        windows = real_windows(profile, args.data, window, 256)
        load_before = os.getloadavg()[0]
        results, notes = measure_variants(profile, windows, len(cores), args.warmup,
                                          args.queries)
        if not results:
            raise ModelError(f"{profile.manifest_path}: no model variant to measure")
        period_us = profile.pipeline.stride / rate_hz * 1e6
        best, reasons = choose(results, profile.model.variant, period_us)
        e2e = None
        e2e_variant = f"{profile.model.variant}, {profile.model.intra_threads} thread(s)"
        if args.e2e_seconds > 0:
            signal = windows.reshape(-1, channels)
            e2e = end_to_end(profile, signal, args.e2e_seconds, profile.model.variant,
                             profile.model.intra_threads)
        load = (load_before, os.getloadavg()[0])
        command = "edge-profile " + " ".join(argv if argv is not None else sys.argv[1:])
        text = report(profile, cores, results, notes, best, reasons, e2e, e2e_variant,
                      args.queries, args.warmup, command, load, rate_hz)
    except GestureEdgeError as exc:
        print(f"edge-profile: {exc}", file=sys.stderr)
        return 2
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
        print(f"edge-profile: wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
