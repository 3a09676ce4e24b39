"""``edge-profile`` (``app.bench``): the whole system's latency, CPU and memory, per setting.

    edge-profile --profile profiles/NAME.toml [--cores 0,1] [--duration S] [--warmup S]
                 [--stress N] [--quota CPUS] [--out DIR] [--data ROOT] [--settings V:T,...]
                 [--queries N]

For every model variant of the manifest (EMG: fp32, int8, baseline; a hand model: fp32 and the
gated int8 landmark network) at 1 and 2 inference threads (``--settings`` picks some), it runs
the real ``edge-run`` (``app.benchrun``): the sensor's replay looping at its true rate (the
simulated armband, or the camera replay of real photos or rendered clips), the pipeline, ROS 2
publishing to the simulated robots in their own processes, which stamp each command on
CLOCK_MONOTONIC. All of it is pinned to the given cores (``--cores``, default the first
``device.cores``); ``--stress N`` adds N busy processes on the same cores; ``--quota`` puts the
runtime in a cgroup v2 group with ``cpu.max`` where the machine allows it, and the report says
plainly when it does not. After ``--warmup`` seconds past the first decision, ``--duration``
seconds are measured: per-stage and end-to-end percentiles (``app.benchstats``), missed
deadlines, queue drops, CPU per thread and per process, resident memory, start to first
decision and command.

Before the runs, in this process, on the same real inputs (``app.benchwork``: EMG windows, or
one pass of the camera replay's frames in order): each variant's load time, batch-1 ``predict``
at one thread of each variant the runs compare (MLPerf single-stream: warm-up untimed, at least
1024 queries) and ONNX Runtime's own per-node profile, summarised as the heaviest operators.
The recommendation is ``choose``'s rule on the inference stage measured inside the real system:
only variants that pass the manifest's accuracy gate, within a latency budget (EMG: a fifth of
the decision period; a camera: the whole-frame goal, 33 ms), the most accurate where the
manifest has held-out figures for all, then the fastest. ``DIR`` (default
``profiles/reports/<device name>``) gets ``report.md``, ``report.json`` and PNG plots
(``app.benchreport``); ``settings.pipeline`` in the JSON names the acquisition
(``emg-window``, ``camera-frame`` for the hand models, ``camera-mhi`` for the motion-history
CNN). Blocks for about a minute per setting.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import platform
import random
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.affinity import CpuQuota, StressLoad, parse_cores, pin_to_cores
from app.benchreport import (
    GOAL_CAMERA_FRAME_P99_US,
    PIPELINES,
    goals,
    heaviest_ops,
    run_entry,
    write_report,
)
from app.benchrun import run_system
from app.benchstats import PERCENTILE_SOURCE, Percentiles, stage_series
from app.benchwork import Workload, workload
from app.profile import load_profile
from edge.cputime import machine_load
from edge.errors import ConfigError, DeviceError, GestureEdgeError, ModelError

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
    prepare: Latency | None  # window -> network input (unused by choose)
    predict: Latency
    accuracy_min: float | None = None
    cpu_us: float | None = None  # mean CPU time per predict, all threads
    # The calling thread's CPU time per predict by kind of frame (a hand tracker's tracking
    # and detection frames); empty for a workload with one kind of input.
    cpu_by_kind: dict[str, Percentiles] = field(default_factory=dict)


def pick_cores(n: int) -> list[int]:
    """The first ``n`` cores this process may use (all of them, with a warning, if fewer)."""
    allowed = sorted(os.sched_getaffinity(0))
    if n > len(allowed):
        print(f"edge-profile: the profile asks for {n} cores but only {len(allowed)} are"
              f" available; measuring on {len(allowed)}", file=sys.stderr)
    return allowed[:n]


def _time(fn: Any, inputs: Sequence[np.ndarray], warmup: int, queries: int,
          expensive: Callable[[], int] | None = None
          ) -> tuple[list[int], float, dict[str, list[int]]]:
    """Wall time (ns) of each of ``queries`` calls after ``warmup``, mean CPU time (us) and,
    with ``expensive`` (a counter of the recogniser's expensive calls), the calling thread's
    CPU time (ns) of each call split into ``detection`` (the counter moved) and ``tracking``.

    The mean CPU time is the process's (all threads, so ORT's pool counts too) divided by the
    queries: unlike wall time it hardly changes when other processes share the cores. The
    split is the calling thread's alone: at one inference thread ONNX Runtime runs there.
    """
    for i in range(warmup):
        fn(inputs[i % len(inputs)])
    out = []
    kinds: dict[str, list[int]] = {"tracking": [], "detection": []} if expensive else {}
    clock, thread_clock = time.perf_counter_ns, time.thread_time_ns
    cpu0 = time.process_time_ns()
    for i in range(queries):
        x = inputs[i % len(inputs)]
        before = expensive() if expensive else 0
        c = thread_clock()
        t = clock()
        fn(x)
        out.append(clock() - t)
        if expensive:
            kinds["detection" if expensive() != before else "tracking"].append(thread_clock() - c)
    cpu_us = (time.process_time_ns() - cpu0) / queries / 1000
    return out, cpu_us, kinds


def measure_variants(work: Workload, variants: Sequence[str], warmup: int, queries: int
                     ) -> list[VariantResult]:
    """Batch-1 ``predict`` of each of ``variants`` at one inference thread on the workload's
    real inputs, in order (a hand recogniser tracks and detects as in the running system).

    Blocks for ``warmup + queries`` predictions per variant: about a second for EMG, 10-50 s
    for a camera frame (5-25 ms each).
    """
    results = []
    for variant in variants:
        info = work.variants[variant]
        rec = work.open(variant, 1)
        count = None if work.detections is None else functools.partial(work.detections, rec)
        predict, cpu_us, kinds = _time(rec.predict, work.inputs, warmup, queries, count)
        results.append(VariantResult(
            variant, 1, info["kind"], info["fit"], info["accuracy_pct"], None,
            Latency.from_ns(predict), info["accuracy_worst_pct"], cpu_us,
            {k: Percentiles.from_ns(v) for k, v in kinds.items()}))
    return results


def choose(results: list[VariantResult], preferred: str = "int8", period_us: float = 25_000.0,
           budget_us: float | None = None, pipeline: str = "emg-window"
           ) -> tuple[VariantResult, list[str]]:
    """The variant (and thread count) to run, and the reasons, in words with numbers.

    Rule: only variants the export marked fit; only those whose p99 stays within
    ``budget_us`` (default ``LATENCY_BUDGET`` of the decision period); then the most accurate
    across subjects (mean, then the worst person, each with a ``ACCURACY_TIE_POINTS`` tie band)
    when every candidate has a held-out figure; then the fastest p90 (with a noise band), the
    profile's own variant and fewer threads breaking ties.
    """
    reasons: list[str] = []
    usable = [r for r in results if r.fit] or results
    unfit = sorted({r.variant for r in results if not r.fit})
    if unfit:
        reasons.append(f"{', '.join(unfit)} is marked unfit by the export's accuracy gate and"
                       " is not considered (it needs `force = true`).")
    budget = LATENCY_BUDGET * period_us if budget_us is None else budget_us
    fast = [r for r in usable if r.predict.p99 <= budget]
    slow = sorted({f"{r.variant}/{r.threads}t" for r in usable if r not in fast})
    if not fast:
        reasons.append(f"No candidate's p99 is within {budget / 1000:.1f} ms"
                       f" ({budget / period_us:.0%} of the {period_us / 1000:.0f} ms period):"
                       " all are considered, and none meets that budget here.")
        fast = usable
    elif slow:
        reasons.append(f"{', '.join(slow)}: p99 above {budget / 1000:.1f} ms"
                       f" ({budget / period_us:.0%} of the {period_us / 1000:.0f} ms period).")
    worst_p99 = max(r.predict.p99 for r in fast)
    if worst_p99 <= LATENCY_BUDGET * period_us:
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
            PIPELINES[pipeline].accuracy_words + ": "
            + ", ".join(sorted({f"{r.variant} {r.accuracy:.1f} / {worst_or(r):.1f} %"
                                for r in fast}))
            + f"; within {ACCURACY_TIE_POINTS:g} point(s) of the best on both: "
            + ", ".join(sorted({r.variant for r in contenders})) + "."
        )
    elif any(r.accuracy is not None for r in results):
        missing = sorted({r.variant for r in fast if r.accuracy is None})
        reasons.append(f"The manifest has no held-out accuracy for {', '.join(missing)}; the"
                       " accuracy gate decides which variants may run, and among those the"
                       " choice is by latency alone.")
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




# ---- models: load time and ONNX Runtime's per-node profile ------------------------------


def model_facts(work: Workload, queries: int, tmp: Path) -> dict[str, dict[str, Any]]:
    """Per variant: load time (us), fit, accuracy and the heaviest operators by kernel time.

    Blocks for one load and ``queries`` profiled predictions per variant (about a second for
    EMG, a few seconds for a camera).
    """
    from edge.inference import session_options

    out: dict[str, dict[str, Any]] = {}
    for variant, info in work.variants.items():
        t0 = time.perf_counter_ns()
        work.open(variant, 1)
        load_us = (time.perf_counter_ns() - t0) / 1000
        count = itertools.count()

        def options(variant: str = variant, count: Any = count) -> Any:
            so = session_options(1)
            so.enable_profiling = True
            so.profile_file_prefix = str(tmp / f"ort-{variant}-{next(count)}")
            return so

        rec, sessions = work.profiled(variant, options)
        for k in range(queries):
            rec.predict(work.inputs[k % len(work.inputs)])
        events: list[dict[str, Any]] = []
        for sess in sessions:
            events += json.loads(Path(sess.end_profiling()).read_text())
        out[variant] = {**info, "load_time_us": round(load_us),
                        "heaviest_ops": heaviest_ops(events)}
    return out


# ---- the real system, every setting ---------------------------------------------------------


def settings_to_run(facts: dict[str, dict[str, Any]], cores: int) -> list[tuple[str, int]]:
    """(variant, threads) pairs: every variant at 1 thread and, with 2+ cores, at 2."""
    return [(v, t) for v in facts for t in sorted({1, min(2, cores)})]


def _latency(values_ns: list[int]) -> Latency:
    """A ``Latency`` for ``choose`` from one span's samples (HDR percentiles, numpy mean)."""
    lat = Latency.from_ns(values_ns)
    lat.mean = float(np.mean(values_ns)) / 1000 if values_ns else 0.0
    return lat


def recommend(runs: list[dict[str, Any]], stage_ns: dict[str, list[dict[str, int]]],
              preferred: str, period_us: float, budget_us: float | None = None,
              pipeline: str = "emg-window") -> tuple[str, list[str]]:
    """The id of the run to recommend and why: ``choose``'s rule (only variants that pass the
    manifest's accuracy gate, accuracy first, then the fastest) on the inference stage measured
    inside the real system."""
    results = []
    for run in runs:
        series = stage_series(stage_ns[run["id"]])
        results.append(VariantResult(
            run["model"], run["threads"], run["kind"], run["fit"], run["accuracy_pct"],
            _latency(series["window_ready"]), _latency(series["inference"]),
            run["accuracy_worst_pct"]))
    best, reasons = choose(results, preferred, period_us, budget_us, pipeline)
    return f"{best.variant}/{best.threads}t", reasons


def _edge_run_args(args: argparse.Namespace, cores: list[int], variant: str, threads: int
                   ) -> list[str]:
    out = ["--profile", str(args.profile), "--cores", ",".join(map(str, cores)),
           "--model-override", f"{variant}:{threads}"]
    if args.data is not None:
        out += ["--data", str(args.data)]
    if args.realtime is not None:
        out += ["--realtime", str(args.realtime)]
    if args.source is not None:
        out += ["--source", args.source]
    if args.replay is not None:
        out += ["--replay", str(args.replay)]
    return out


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-profile``; returns the exit status (2 for a profile, model or data error,
    1 when a run failed). Blocks for every setting's run (about a minute each by default)."""
    ap = argparse.ArgumentParser(prog="edge-profile", description=__doc__.split("\n")[0])
    ap.add_argument("--profile", required=True, type=Path)
    ap.add_argument("--out", type=Path, help="folder for report.md, report.json and the plots"
                                             " (default profiles/reports/<device name>)")
    ap.add_argument("--data", type=Path, help="root of the shared data (default: the profile's"
                                              " replay script's recordings)")
    ap.add_argument("--cores", type=parse_cores,
                    help="pin to these cores (default: the first device.cores allowed)")
    ap.add_argument("--duration", type=float, default=30.0,
                    help="seconds measured per setting, after the warm-up")
    ap.add_argument("--warmup", type=float, default=5.0,
                    help="seconds after the first decision before measuring")
    ap.add_argument("--stress", type=int, default=0,
                    help="busy processes on the same cores (a loaded device)")
    ap.add_argument("--quota", type=float, help="a cgroup v2 CPU quota, in CPUs (e.g. 1.5)")
    ap.add_argument("--realtime", type=int, metavar="PRIORITY",
                    help="the runtime's threads under SCHED_FIFO at PRIORITY (1..99; 0: "
                         "normal), instead of the profile's device.realtime_priority")
    ap.add_argument("--queries", type=int, default=2000,
                    help=f"batch-1 queries per model and thread count (>= {MIN_QUERIES})")
    ap.add_argument("--source", choices=("sim", "ble"),
                    help="override sensor.source (sim: the simulated armband and the replay)")
    ap.add_argument("--replay", type=Path, help="override sensor.replay (simulator script)")
    ap.add_argument("--real-robots", action="store_true",
                    help="allow a profile whose robots.simulate is false (commands real robots)")
    ap.add_argument("--settings", help="only these, e.g. fp32:1,int8:1 (default: every variant"
                                       " at 1 and 2 threads)")
    args = ap.parse_args(argv)
    stress: StressLoad | None = None
    quota: CpuQuota | None = None
    try:
        if args.queries < MIN_QUERIES:
            raise ConfigError(f"--queries {args.queries}: at least {MIN_QUERIES} (MLPerf"
                              " single-stream minimum) for a trustworthy p99")
        if not (args.duration > 0 and args.warmup >= 0):
            raise ConfigError(f"--duration {args.duration} must be > 0 and --warmup"
                              f" {args.warmup} >= 0 seconds")
        profile = load_profile(args.profile)
        if profile.robots.targets and not profile.robots.simulate and not args.real_robots:
            # A profile run sends the replay's gestures as commands: never to real robots by
            # surprise.
            raise ConfigError(f"{profile.path.name}: robots.simulate is false, so the profile"
                              " runs would command the real robots; pass --real-robots to do"
                              " that knowingly, or profile a copy with simulate = true")
        cores = args.cores or pick_cores(profile.device.cores)
        pin_to_cores(cores)  # before any thread: ORT's pools and the runs inherit it
        if profile.robots.simulate and "ROS_DOMAIN_ID" not in os.environ:
            # Simulated robots get a domain of their own: another `make run` or test on this
            # machine must not answer this run's commands (215-232: ports clear of ephemeral).
            os.environ["ROS_DOMAIN_ID"] = str(random.randint(215, 232))
        out = args.out or Path("profiles/reports") / profile.device.name
        work = workload(profile, args.data, args.replay, LATENCY_BUDGET,
                        GOAL_CAMERA_FRAME_P99_US)
        period_us = work.period_us
        load_before = machine_load()["loadavg"]
        notes: list[str] = list(work.notes)
        with tempfile.TemporaryDirectory(prefix="edge-profile-") as tmpdir:
            tmp = Path(tmpdir)
            facts = model_facts(work, args.queries // 4, tmp)
            if not facts:
                raise ModelError(f"{profile.manifest_path}: no model variant to measure")
            settings = (_parse_settings(args.settings) if args.settings
                        else settings_to_run(facts, len(cores)))
            for variant, threads in settings:
                if variant not in facts:
                    raise ConfigError(f"--settings {variant}:{threads}: the manifest has no"
                                      f" {variant!r}; it has {sorted(facts)}")
            # The variants the runs compare, at one thread (the models table's figure).
            for r in measure_variants(work, sorted({v for v, _ in settings}), 200,
                                      args.queries):
                facts[r.variant]["predict_1_thread_us"] = {
                    "p50": r.predict.p50, "p99": r.predict.p99, "count": r.predict.count,
                    "cpu_mean": None if r.cpu_us is None else round(r.cpu_us, 1)}
                if r.cpu_by_kind:
                    facts[r.variant]["cpu_per_frame_us"] = {
                        k: v.as_dict() for k, v in r.cpu_by_kind.items()}
            if args.quota is not None:
                quota = CpuQuota.open(args.quota)
            if args.stress:
                stress = StressLoad(args.stress, cores)
                stress.start()
            runs: list[dict[str, Any]] = []
            stage_ns: dict[str, list[dict[str, int]]] = {}
            for variant, threads in settings:
                run_id = f"{variant}/{threads}t"
                print(f"edge-profile: running {run_id} ({args.warmup:g} + {args.duration:g} s)",
                      file=sys.stderr)
                run = run_system(_edge_run_args(args, cores, variant, threads), tmp,
                                 args.warmup, args.duration, quota, run_id.replace("/", "-"))
                f = facts[variant]
                runs.append(run_entry(run_id, variant, threads, run, round(period_us * 1000), {
                    "kind": f["kind"], "fit": f["fit"], "accuracy_pct": f["accuracy_pct"],
                    "accuracy_worst_pct": f["accuracy_worst_pct"]}))
                stage_ns[run_id] = run.stage_ns
                if stress is not None:
                    stress.check()
        best, reasons = recommend(runs, stage_ns, profile.model.variant, period_us,
                                  work.budget_us, work.pipeline)
        command = "edge-profile " + " ".join(argv if argv is not None else sys.argv[1:])
        replay = args.replay or profile.replay_path
        replay_name = replay.name if replay is not None else "-"
        report = {
            "schema": 1, "profile": profile.device.name, "command": command,
            "generated_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": {"cpu": _cpu_name(), "cpus": os.cpu_count(),
                        "python": platform.python_version(), "onnxruntime": _ort_version(),
                        "numpy": np.__version__},
            "settings": {
                "cores": cores, "duration_s": args.duration, "warmup_s": args.warmup,
                "stress": args.stress, "pipeline": work.pipeline, "rate_hz": work.rate_hz,
                "stride": work.stride, "period_us": period_us, "replay": replay_name,
                "percentiles": PERCENTILE_SOURCE,
                "realtime_priority": (profile.device.realtime_priority
                                      if args.realtime is None else args.realtime),
                "ros_domain_id": os.environ.get("ROS_DOMAIN_ID", "0"),
                "quota": {"requested_cpus": args.quota,
                          "applied": quota is not None and quota.path is not None,
                          "reason": quota.reason if quota is not None else "none asked"},
            },
            "load_before": load_before, "load_after": machine_load()["loadavg"],
            "runs": runs, "models": facts, "recommended": best,
            "recommendation_reasons": reasons, "notes": notes,
        }
        report["goals"] = goals(runs, best, args.stress, work.pipeline, facts)
        written = write_report(out, report, stage_ns)
    except GestureEdgeError as exc:
        print(f"edge-profile: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, DeviceError) else 2
    finally:
        if stress is not None:
            stress.stop()
        if quota is not None:
            quota.close()
    for path in written:
        print(f"edge-profile: wrote {path}", file=sys.stderr)
    return 0


def _parse_settings(text: str) -> list[tuple[str, int]]:
    out = []
    for part in text.split(","):
        variant, _, threads = part.strip().partition(":")
        if not threads.isdigit() or int(threads) < 1:
            raise ConfigError(f"--settings {text!r}: give VARIANT:THREADS pairs, e.g."
                              " fp32:1,int8:2")
        out.append((variant, int(threads)))
    return out


if __name__ == "__main__":
    sys.exit(main())
