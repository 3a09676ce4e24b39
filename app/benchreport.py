"""What ``edge-profile`` writes: ``report.json`` (every figure), ``report.md`` and PNG plots.

``run_entry`` turns one measured setting (``app.benchrun.SystemRun``) into one entry of the
JSON's ``runs``; ``write_report`` writes the three outputs into a folder. Units are in the keys
(``_us``, ``_pct``, ``_mb``, ``_s``); every latency object holds ``p50 p90 p95 p99 p999 max
count`` in microseconds. Plots need matplotlib (the export extra); without it the report says
so and the JSON and Markdown are still written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.benchrun import SystemRun
from app.benchstats import (
    PERCENTILE_SOURCE,
    latency_table,
    lost_windows,
    missed_deadlines,
    stage_series,
)

# Goals of issue 12 for EMG at 200 Hz, stride 5, on 2 pinned cores (reported, never asserted).
GOAL_WINDOW_TO_PUBLISH_P99_US = 2000.0
GOAL_RUNTIME_CPU_PCT = 10.0
GOAL_START_TO_FIRST_DECISION_S = 3.0
GOAL_MISSED_PCT_UNDER_STRESS = 0.1   # no missed deadline in 99.9 % of windows
# The camera issues' per-frame goal: a whole frame, from its capture stamp to the command handed
# to ROS 2, within one frame period of a 30 fps camera (33 ms) at p99.
GOAL_CAMERA_FRAME_P99_US = 33_000.0
# The hand issue's per-frame CPU goals (issue 9), 2 pinned cores at 640x480: a tracking frame
# (landmarks + classifier) within 10 ms p99, a frame that runs the palm detector within 30 ms.
GOAL_TRACKING_FRAME_P99_US = 10_000.0
GOAL_DETECTION_FRAME_P99_US = 30_000.0
# A 1-minute load average above this fraction of the pinned cores means other work competed.
LOAD_WARN = 0.5
# Heaviest operators listed per model.
TOP_OPS = 6


def run_entry(run_id: str, model: str, threads: int, run: SystemRun, period_ns: int,
              extra: dict[str, Any]) -> dict[str, Any]:
    """One ``runs`` entry of ``report.json`` (``extra`` adds fields such as fit, accuracy)."""
    lat, unmatched = latency_table(run.stage_ns, run.command_ns, run.receipts_ns)
    c = run.counters
    drops = {k.removeprefix("dropped_"): v for k, v in c.items() if k.startswith("dropped_")}
    # Drops and skips are whole-run counts; inside the window, lost windows show as gaps.
    missed = missed_deadlines(run.stage_ns, period_ns, lost_windows(run.stage_ns, period_ns))
    cpu = run.runtime_cpu
    return {
        "id": run_id, "model": model, "threads": threads, **extra,
        "window_s": round((run.window_ns[1] - run.window_ns[0]) / 1e9, 2),
        "latency_us": {k: v.as_dict() for k, v in lat.items()},
        "receipts_unmatched": unmatched,
        "missed_deadlines": missed["count"],
        "missed_deadlines_pct": missed["missed_pct"],
        "late_windows": missed["late"],
        "lost_windows": missed["lost_windows"],
        "windows_in_window": missed["windows"],
        "queue_drops_whole_run": drops,
        "skipped_windows_whole_run": c.get("skipped_windows"),
        "windows_whole_run": c.get("windows"),
        "cpu_pct_of_one_core": round(cpu.total_percent, 2),
        "cpu_pct_of_one_core_by_thread": cpu.by_name(),
        "simulators_cpu_pct_of_one_core": run.simulators_cpu,
        "simulators_cpu_pct_of_one_core_total": round(sum(run.simulators_cpu.values()), 2),
        "rss_mb": run.rss_mb, "peak_rss_mb": run.peak_rss_mb,
        "simulators_rss_mb": run.simulators_rss_mb,
        "start_to_first_decision_us": _since(run.started_ns, run.first_decision_ns),
        "start_to_first_command_published_us": _since(run.started_ns, run.first_command_ns),
        "start_to_first_command_received_us": _since(run.started_ns, run.first_receipt_ns),
        "load_avg_before": run.load_before, "load_avg_after": run.load_after,
        "machine_busy_pct_of_all_cpus": run.machine_busy_pct,
        "cpu_timeline": run.timeline,
        "missed_times_s": [round((t - run.window_ns[0]) / 1e9, 3) for t in missed["times_ns"]],
        "exit_status": run.exit_status,
        "notes": run.notes,
    }


def _since(start: int, t: int | None) -> float | None:
    return None if t is None else round((t - start) / 1000.0, 0)


@dataclass(frozen=True)
class PipelineText:
    """What the report says that depends on the acquisition (``settings.pipeline``)."""

    unit: str          # one input decided on: "window" | "frame"
    end_to_end: tuple[str, str]  # the span the goal and the histogram show, and its words
    source: str        # the sensor of each run, ``{replay}`` and ``{rate}`` filled in
    goal_note: str     # what the goal figures measure
    spans_note: str    # how to read the per-stage table
    start_note: str    # what comes before the first command
    cpu_note: str      # what the runtime's CPU holds
    accuracy_note: str  # what the models table's accuracy is
    accuracy_words: str  # how the recommendation names that accuracy (mean / worst)


PIPELINES: dict[str, PipelineText] = {
    "emg-window": PipelineText(
        unit="window",
        end_to_end=("window_to_publish", "window ready -> published"),
        source="the simulated armband (bumble, HCI over TCP) looping `{replay}` at {rate:g} Hz",
        goal_note="`window ready -> published` is the runtime's own latency (the window was"
        " cut, then recognised, decided and handed to ROS 2). The armband's batching (two"
        " samples per notification) and the 260 ms window come before it; the users' tolerance"
        " for the whole controller delay is about 100-125 ms (Farrell and Weir, 2007).",
        spans_note="`window_ready` is sample arrival -> window cut: every other window ends on"
        " the older sample of a notification pair, stamped when it was measured, 5 ms before it"
        " arrived, so this span is bimodal by the armband's design.",
        start_note="Python imports, model load, simulators, BLE connection, ROS discovery; the"
        " first command also waits for the replay's first gesture, as the script opens with"
        " rest",
        cpu_note="The simulated armband is a separate process; the runtime's BLE client is in"
        " the runtime.",
        accuracy_note="Accuracy is the manifest's cross-subject figure on held-out people:"
        " the mean and the worst person.",
        accuracy_words="Accuracy across subjects (held-out people), mean / worst person",
    ),
    "camera-frame": PipelineText(
        unit="frame",
        end_to_end=("sample_to_publish", "frame arrival -> published"),
        source="the camera replay (`drivers.camera` backend `replay`, real photos decoded with"
        " OpenCV and resized to the profile's size) looping `{replay}` at {rate:g} frames/s on"
        " the monotonic clock",
        goal_note="`frame arrival -> published` (`sample_to_publish`) is the whole frame: from"
        " the frame's capture stamp (the replay stamps each frame with its deadline, as a camera"
        " stamps its exposure) through waiting in the newest-frame slot, hand detection or"
        " tracking, classification and the decision, to the command handed to ROS 2; the"
        " camera issues ask for 33 ms at p99. The tracking and detection figures are the"
        " calling thread's CPU time per frame in `edge-profile`'s own batch-1 runs over the"
        " replay (see Models); a detection runs on the first frame of each photo only, so its"
        " p99 rests on few frames and is near its maximum.",
        spans_note="`window_ready` is frame capture -> taken from the newest-frame slot by the"
        " pipeline; `inference` is the hand recogniser: landmarks and the classifier on a"
        " tracked frame, palm detection first on a frame with no tracked hand (the first frame"
        " of each photo here), so this span is bimodal by design. The base's driver re-sends a"
        " velocity in force at a fixed rate, and the simulated base stamps every twist it"
        " receives: a re-sent twist matches no command (`receipts_unmatched`) unless it"
        " arrives between a command's decision and that command's own twist, which makes that"
        " command look faster by up to one publish.",
        start_note="Python imports, model load, the simulated robots, ROS discovery, the first"
        " photo decoded",
        cpu_note="The camera replay's reader thread (decoding each photo once, resizing every"
        " frame, as a real camera's reader converts its frames) runs inside the runtime and"
        " counts in its CPU.",
        accuracy_note="Accuracy is the manifest's held-out figure (for the finger counts: real"
        " test photos, a missed hand counted wrong); the int8 landmark network has no held-out"
        " figure of its own, its gate compares it with fp32 on the landmarks and the counts.",
        accuracy_words="Held-out accuracy (real test photos, a missed hand wrong; one figure,"
        " shown as both mean and worst)",
    ),
    "camera-mhi": PipelineText(
        unit="frame",
        end_to_end=("sample_to_publish", "frame arrival -> published"),
        source="the camera replay (`drivers.camera` backend `replay`, rendered gesture clips"
        " (`edge-render-gestures`) decoded with OpenCV and resized to the profile's size)"
        " looping `{replay}` at {rate:g} frames/s on the monotonic clock",
        goal_note="`frame arrival -> published` (`sample_to_publish`) is the whole frame: from"
        " the frame's capture stamp (the replay stamps each frame with its deadline, as a camera"
        " stamps its exposure) through waiting in the newest-frame slot, the grey + resize +"
        " motion-history update, the CNN on the frame a gesture ends and the decision, to the"
        " command handed to ROS 2; the motion-history issue asks for MHI update + CNN p99 <= 5"
        " ms per frame (`models/mhi/report.md` times that alone) within the camera's 33 ms.",
        spans_note="`window_ready` is frame capture -> taken from the newest-frame slot by the"
        " pipeline; `inference` is the MHI recogniser: the motion-history update on every frame"
        " and the CNN only on the frames a gesture ends, so this span is bimodal by design"
        " (its tail is the CNN's frames).",
        start_note="Python imports, model load, the simulated robots, ROS discovery, the first"
        " frame decoded",
        cpu_note="The camera replay's reader thread (decoding each rendered frame, resizing it,"
        " as a real camera's reader converts its frames) runs inside the runtime and counts in"
        " its CPU.",
        accuracy_note="Accuracy is the manifest's held-out figure: the clips of held-out renders"
        " (another seed) that gave exactly their one command; rendered clips, not people.",
        accuracy_words="Held-out accuracy (clips of held-out renders scored; one figure, shown"
        " as both mean and worst)",
    ),
}


def _goal(figure: str, value: float | None, unit: str, goal: float) -> dict[str, Any]:
    return {"figure": figure, "value": value, "unit": unit, "goal": goal,
            "met": value is not None and value <= goal}


def goals(runs: list[dict[str, Any]], recommended: str, stress: int,
          pipeline: str = "emg-window", models: dict[str, Any] | None = None
          ) -> list[dict[str, Any]]:
    """The issues' figures for the recommended run: value, goal and whether it is met (with
    ``models``, also the per-frame CPU figures of its variant, where it has them)."""
    r = next(x for x in runs if x["id"] == recommended)
    span, words = PIPELINES[pipeline].end_to_end
    p99 = r["latency_us"][span]["p99"]
    if PIPELINES[pipeline].unit == "frame":
        out = [_goal(f"{words} p99 (the whole frame)", p99, "us", GOAL_CAMERA_FRAME_P99_US)]
        per_frame = ((models or {}).get(r["model"]) or {}).get("cpu_per_frame_us") or {}
        for kind, what, goal in (
                ("tracking", "landmarks + classifier", GOAL_TRACKING_FRAME_P99_US),
                ("detection", "palm detection + landmarks + classifier",
                 GOAL_DETECTION_FRAME_P99_US)):
            if per_frame.get(kind, {}).get("count"):
                out.append(_goal(f"{kind} frame CPU p99 ({what}; {r['model']}, 1 thread,"
                                 " in-process)", per_frame[kind]["p99"], "us", goal))
    else:
        first = r["start_to_first_decision_us"]
        out = [
            _goal(f"{words} p99", p99, "us", GOAL_WINDOW_TO_PUBLISH_P99_US),
            _goal("runtime CPU (ROS publishing included)", r["cpu_pct_of_one_core"],
                  "% of one core", GOAL_RUNTIME_CPU_PCT),
            _goal("start to first decision", None if first is None else first / 1e6, "s",
                  GOAL_START_TO_FIRST_DECISION_S),
        ]
    if stress > 0:
        out.append(_goal(f"missed deadlines with --stress {stress}", r["missed_deadlines_pct"],
                         f"% of {PIPELINES[pipeline].unit}s", GOAL_MISSED_PCT_UNDER_STRESS))
    return out


def heaviest_ops(profile_json: list[dict[str, Any]], top: int = TOP_OPS) -> list[dict[str, Any]]:
    """The operators with the most kernel time in an ONNX Runtime profile (its JSON events)."""
    total: dict[str, list[float]] = {}
    for ev in profile_json:
        if ev.get("cat") != "Node" or not str(ev.get("name", "")).endswith("_kernel_time"):
            continue
        op = str(ev.get("args", {}).get("op_name", "?"))
        acc = total.setdefault(op, [0.0, 0])
        acc[0] += float(ev.get("dur", 0))
        acc[1] += 1
    whole = sum(v[0] for v in total.values()) or 1.0
    ranked = sorted(total.items(), key=lambda kv: -kv[1][0])[:top]
    return [{"op": op, "total_us": round(us, 1), "share_pct": round(100 * us / whole, 1),
             "calls": int(n)} for op, (us, n) in ranked]


# ---- writing --------------------------------------------------------------------------------


def write_report(out: Path, report: dict[str, Any], stage_ns: dict[str, list[dict[str, int]]]
                 ) -> list[Path]:
    """Write ``report.json``, the plots and ``report.md`` into ``out``; the paths written.

    ``stage_ns`` maps run ids to their decisions' stamps (for the CDF and histogram plots).
    """
    out.mkdir(parents=True, exist_ok=True)
    plots, note = write_plots(out, report, stage_ns)
    report["plots"] = [p.name for p in plots]
    if note:
        report.setdefault("notes", []).append(note)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    (out / "report.md").write_text(markdown(report), encoding="utf-8")
    return [out / "report.json", out / "report.md", *plots]


def write_plots(out: Path, report: dict[str, Any], stage_ns: dict[str, list[dict[str, int]]]
                ) -> tuple[list[Path], str | None]:
    """Latency CDF per stage, end-to-end histogram, deadline-miss and CPU timeline (PNG)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # the export extra is not installed
        return [], f"no plots: matplotlib is not installed ({exc}); install the export extra"
    import numpy as np

    paths = []
    text = PIPELINES[report["settings"].get("pipeline", "emg-window")]
    span, words = text.end_to_end
    best = report["recommended"]
    series = stage_series(stage_ns.get(best, []))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, values in series.items():
        if values:
            v = np.sort(np.asarray(values) / 1000.0)
            ax.plot(v, np.arange(1, len(v) + 1) / len(v), label=name)
    ax.set_xscale("log")
    ax.set_xlabel("latency (us, log)")
    ax.set_ylabel(f"fraction of {text.unit}s")
    ax.set_title(f"Latency CDF per stage: {best}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "latency_cdf.png", plt))

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for run in report["runs"]:
        values = stage_series(stage_ns.get(run["id"], []))[span]
        if values:
            ax.hist(np.asarray(values) / 1000.0, bins=60, histtype="step", label=run["id"])
    ax.set_xlabel(f"{words} (us)")
    ax.set_ylabel(f"{text.unit}s")
    ax.set_yscale("log")
    ax.set_title("End-to-end histogram, every setting")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "end_to_end_hist.png", plt))

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for run in report["runs"]:
        t = [p["t_s"] for p in run["cpu_timeline"]]
        top.plot(t, [p["runtime_pct"] for p in run["cpu_timeline"]], label=f"{run['id']} runtime")
        misses = run["missed_times_s"]
        bottom.plot(misses, [run["id"]] * len(misses), "x", label=run["id"])
    top.plot([p["t_s"] for p in report["runs"][0]["cpu_timeline"]],
             [p["simulators_pct"] for p in report["runs"][0]["cpu_timeline"]], "k--",
             label=f"{report['runs'][0]['id']} simulators")
    top.set_ylabel("% of one core")
    top.legend(fontsize=7, ncol=2)
    top.set_title("CPU each second, and missed deadlines (x), over the measured window")
    bottom.set_xlabel("seconds into the measured window")
    bottom.set_ylabel("missed")
    paths.append(_save(fig, out / "timeline.png", plt))
    return paths, None


def _save(fig: Any, path: Path, plt: Any) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _ms(us: float | None) -> str:
    return "-" if us is None else f"{us / 1000:.2f}"


def markdown(r: dict[str, Any]) -> str:
    """The readable report: set-up, goals, per-setting tables, CPU, models, recommendation."""
    m, s = r["machine"], r["settings"]
    best = next(x for x in r["runs"] if x["id"] == r["recommended"])
    text = PIPELINES[s.get("pipeline", "emg-window")]
    unit = text.unit
    stride = f" (stride {s['stride']})" if unit == "window" else ""
    lines = [
        f"# Latency profile: {r['profile']}", "",
        f"Generated by `{r['command']}` on {r['generated_utc']}.", "",
        "## Set-up", "",
        f"- CPU: {m['cpu']}; {m['cpus']} CPUs visible, the runtime and its simulators pinned to"
        f" cores {s['cores']} (`os.sched_setaffinity`, `edge-run --cores`).",
        f"- Python {m['python']}, onnxruntime {m['onnxruntime']}, numpy {m['numpy']}.",
        "- Each setting is a real `edge-run`: "
        + text.source.format(replay=s["replay"], rate=s["rate_hz"])
        + ", the pipeline, ROS 2 (rclpy, Fast DDS) to the simulated robots in their own"
        " processes, which stamp each command they receive on CLOCK_MONOTONIC. Stamps of every"
        f" decision come from `--events`. ROS domain {s.get('ros_domain_id', '0')}.",
        "- The settings run one after the other on the same replay (it loops), so"
        " load from other processes can differ between them; the CPU figures (time the kernel"
        " counted) move less with it than the latency tails do.",
        f"- Warm-up {s['warmup_s']:g} s after the first decision, then {s['duration_s']:g} s"
        f" measured per setting; a {unit} every {s['period_us'] / 1000:g} ms{stride}.",
        f"- Percentiles: {PERCENTILE_SOURCE}. p99.9 of n samples rests on n/1000 of them; with"
        f" {best['windows_in_window']} {unit}s per setting it is near the maximum, not a"
        " stable tail.",
        f"- Stress: {s['stress']} busy process(es) on the same cores."
        f" Quota: {s['quota']['reason']}. Scheduling of the runtime's threads: "
        + (f"SCHED_FIFO priority {s['realtime_priority']} (`device.realtime_priority`; the"
           " simulators and the stress stay normal)." if s.get("realtime_priority")
           else "normal (`device.realtime_priority = 0`)."),
        f"- Load average (1, 5, 15 min) before: {r['load_before']}, after: {r['load_after']}."
        + (" **The machine was shared with other work (load above the pinned cores), so every"
           " figure is pessimistic; re-measure on an idle device before acting on small"
           " differences.**" if r["load_before"][0] > len(s["cores"]) * LOAD_WARN else ""),
        "",
        "## Goals (recommended setting)", "",
        "| figure | value | goal | value / goal | met |", "|---|---:|---:|---:|---|",
        *[f"| {g['figure']} | {_fmt(g['value'])} {g['unit']} | <= {g['goal']:g} |"
          f" {_ratio(g['value'], g['goal'])} | {'yes' if g['met'] else '**no**'} |"
          for g in r["goals"]],
        "",
        text.goal_note,
        "",
        "## Latency per setting (ms)", "",
        "| setting | span | p50 | p90 | p95 | p99 | p99.9 | max | n |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for run in r["runs"]:
        for span, v in run["latency_us"].items():
            lines.append(f"| {run['id']} | {span} | {_ms(v['p50'])} | {_ms(v['p90'])} |"
                         f" {_ms(v['p95'])} | {_ms(v['p99'])} | {_ms(v['p999'])} |"
                         f" {_ms(v['max'])} | {v['count']} |")
    lines += [
        "",
        text.spans_note + " `window_to_receive` has one sample per command the robots"
        " received (decisions without a command publish nothing to a robot), so its tail rests"
        " on few values.",
        "",
        "## Deadlines, drops, CPU and memory per setting", "",
        f"| setting | missed (of {unit}s) | drops (whole run) | runtime CPU % of one core |"
        " simulators CPU % | RSS MB (peak) | simulators RSS MB | start -> first decision s"
        " | start -> first command received s |",
        "|---|---|---|---:|---:|---|---:|---:|---:|",
    ]
    for run in r["runs"]:
        d = run["queue_drops_whole_run"]
        lines.append(
            f"| {run['id']} | {run['missed_deadlines']} ({run['missed_deadlines_pct']:g} % of"
            f" {run['windows_in_window']}; late {run['late_windows']}, lost"
            f" {run['lost_windows']}) | {sum(d.values()) if d else '-'}, skipped"
            f" {run['skipped_windows_whole_run']} | {run['cpu_pct_of_one_core']:.1f} |"
            f" {run['simulators_cpu_pct_of_one_core_total']:.1f} | {run['rss_mb']:.0f}"
            f" ({run['peak_rss_mb']:.0f}) | {run['simulators_rss_mb']:.0f} |"
            f" {_s(run['start_to_first_decision_us'])} |"
            f" {_s(run['start_to_first_command_received_us'])} |")
    lines += [
        "",
        f"A deadline is missed when a {unit} is published more than one period after its"
        f" newest sample arrived (the next {unit} is due then), or lost: a gap of k periods"
        f" between two decided {unit}s counts k - 1 (queue drops, skipped {unit}s, lost"
        " samples or frames). Start is the moment `edge-profile` started `edge-run` ("
        + text.start_note + ").",
        "",
        f"### CPU per thread of the runtime ({best['id']})", "",
        "| thread | % of one core |", "|---|---:|",
        *[f"| {k} | {v:.1f} |" for k, v in best["cpu_pct_of_one_core_by_thread"].items()
          if v >= 0.05],
        f"| **runtime process** | **{best['cpu_pct_of_one_core']:.1f}** |",
        "", text.cpu_note + " A thread without a Python name carries the process's name"
        " (`python3`): native threads such as ONNX Runtime's intra-op pool (with 2 inference"
        " threads) and the DDS middleware's.", "",
        "Simulators (separate processes, not the runtime's cost on a device):", "",
        "| process | % of one core |", "|---|---:|",
        *[f"| {k} | {v:.1f} |" for k, v in best["simulators_cpu_pct_of_one_core"].items()],
        "",
        "## Models", "",
        "| variant | load ms | fit | accuracy % mean / worst | batch-1 predict p50 / p99 us"
        " (1 thread) | mean CPU us per predict | heaviest operators (share of kernel time) |",
        "|---|---:|---|---|---|---:|---|",
    ]
    for name, mod in r["models"].items():
        ops = ", ".join(f"{o['op']} {o['share_pct']:g} %" for o in mod["heaviest_ops"])
        acc = mod.get("accuracy_pct")
        worst = mod.get("accuracy_worst_pct")
        b = mod.get("predict_1_thread_us") or {}
        fit = "yes" if mod["fit"] else "no"
        gate = mod.get("gate")
        if gate:
            fit += (f" (gate: landmarks {_fmt(gate.get('mean_px'))} px of at most"
                    f" {_fmt(gate.get('max_mean_px'))}, loss {_fmt(gate.get('loss_points'))} of"
                    f" at most {_fmt(gate.get('max_loss_points'))} points)")
        lines.append(f"| {name} | {mod['load_time_us'] / 1000:.0f} | {fit}"
                     f" | {_fmt(acc)} / {_fmt(worst)} | {_fmt(b.get('p50'))} /"
                     f" {_fmt(b.get('p99'))} | {_fmt(b.get('cpu_mean'))} | {ops or '-'} |")
    by_kind = [(name, kind, v) for name, mod in r["models"].items()
               for kind, v in (mod.get("cpu_per_frame_us") or {}).items()]
    if by_kind:
        lines += [
            "", "CPU time of the calling thread per frame, by kind of frame (one inference"
            " thread, so ONNX Runtime runs in that thread; the same batch-1 runs; ms):", "",
            "| variant | frame | p50 | p90 | p99 | max | n |", "|---|---|---:|---:|---:|---:|---:|",
            *[f"| {name} | {kind} | {_ms(v['p50'])} | {_ms(v['p90'])} | {_ms(v['p99'])} |"
              f" {_ms(v['max'])} | {v['count']} |" for name, kind, v in by_kind],
        ]
    lines += [
        "",
        "Load is the recogniser's load from its manifest (hash checks, graph optimisation), the"
        " first load of those files in `edge-profile`'s process; the batch-1 figures time"
        " `predict` alone there (wall-clock percentiles, which other processes on the cores"
        " stretch, and the process's CPU time per predict, which they hardly change), and the"
        " operators come from ONNX Runtime's own profiler over"
        f" the same {unit}s. " + text.accuracy_note,
        "",
        "## Recommendation", "",
        f"**Run `{r['recommended']}`** (`variant = \"{best['model']}\"`, `intra_threads ="
        f" {best['threads']}`).", "",
        *[f"- {x}" for x in r["recommendation_reasons"]],
        "",
    ]
    if r.get("plots"):
        lines += ["## Plots", "", *[f"![{p}]({p})" for p in r["plots"]], ""]
    if r.get("notes"):
        lines += ["## Notes", "", *[f"- {n}" for n in r["notes"]], ""]
    return "\n".join(lines)


def _fmt(v: float | None) -> str:
    return "-" if v is None else (f"{v:.0f}" if abs(v) >= 100 else f"{v:.2f}")


def _ratio(value: float | None, goal: float) -> str:
    return "-" if value is None or not goal else f"{value / goal:.2f}"


def _s(us: float | None) -> str:
    return "-" if us is None else f"{us / 1e6:.1f}"
