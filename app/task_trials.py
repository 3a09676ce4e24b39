"""``python -m app.task_trials``: the fetch-and-deliver task's time per delivery and success,
on the simulated UR3 and Robotiq, with gestures recognised from real held-out hand photos.

    python -m app.task_trials --profile profiles/dev-camera-task.toml --data ../shared/data
                              [--per-class 6] [--seconds 2.0] [--report FILE.md] [--json FILE]

One trial per photo of ``DATA/hand-photos`` (one hand each; ``--per-class`` photos of each
finger count 0, 1 and 5, evenly spread over the sorted file names): the photo is shown as a
15 fps camera would for ``--seconds`` (each frame converted as the camera replay converts it,
through the profile's recogniser and decision layer in this process, the tracker reset per
photo), then an open palm is held out. The accepted gestures go to the profile's task over
the ROS node at the camera's rate (``app.task.GestureFeed``), with the hand at a fixed
position in the base frame (``HAND_M``: these photos come from no calibrated camera, so their
hand positions would mean nothing to the arm). The simulated robots run in their own
processes, the gripper closing on an object.

A photo of a closed fist (0 fingers) must deliver the object ``closed_fist`` names, one of
an index finger (1) that of ``pointing``, an open palm (5) nothing. A trial ends at the
task's ``done``, ``aborted`` or ``refused`` event, or when the task is idle after the photo
with nothing under way. Prints one line per trial and the summary; ``--report`` writes it as
Markdown. The recogniser never saw these photos (models/hand-shape was trained on the
hand-landmarks set). Blocks for about 10 s per trial on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from app.profile import Profile, load_profile
from app.run import load_model
from app.task import GestureFeed, TaskRunner, fetch_task, simulated_cell
from drivers.camera.backends import RawFrame
from drivers.camera.camera import convert
from drivers.camera.config import ColorOrder
from edge.decision import DecisionLayer
from edge.errors import DatasetError, GestureEdgeError
from edge.task import TaskEvent

#: Where the receiving hand is held (base frame, m): beside the table, within the UR3's reach.
HAND_M = (-0.30, -0.15, 0.05)
FPS = 15.0
#: The photos' finger counts and the task gesture each one shows (None: no object).
GESTURE_OF_FINGERS = {0: "closed_fist", 1: "pointing", 5: None}
#: A trial that has not ended after this long has failed (a delivery takes about 7 s here).
TRIAL_DEADLINE_S = 40.0
EXIT_OK, EXIT_USER, EXIT_RUNTIME = 0, 2, 1


@dataclass
class Trial:
    photo: str
    fingers: int
    expected: str | None  # the object's name
    labels: list[str | None]
    delivered: str | None = None
    outcome: str = ""
    detail: str = ""
    delivery_s: float | None = None
    cycle_s: float | None = None
    #: From the task's decision to fetch (its grasp event) to the UR3 receiving the first step.
    to_first_step_ms: float | None = None
    t_grasp_ns: int | None = None

    @property
    def success(self) -> bool:
        return self.delivered == self.expected and self.outcome in ("done", "nothing")


def pick_photos(root: Path, per_class: int) -> list[tuple[str, int]]:
    """``per_class`` one-hand photos of each finger count of GESTURE_OF_FINGERS, evenly spread
    over the file names (the sessions differ in person, hand and background)."""
    import csv

    labels = root / "labels.csv"
    if not labels.is_file():
        raise DatasetError(f"{labels} not found: --data must hold hand-photos/labels.csv")
    rows: dict[str, list[int]] = {}
    with labels.open(newline="") as f:
        for r in csv.DictReader(f):
            rows.setdefault(r["filename"], []).append(int(r["fingers"]))
    out = []
    for fingers in GESTURE_OF_FINGERS:
        names = sorted(n for n, hands in rows.items() if hands == [fingers])
        if len(names) < per_class:
            raise DatasetError(f"{labels}: {len(names)} one-hand photos of {fingers} fingers,"
                               f" fewer than --per-class {per_class}")
        step = len(names) / per_class
        out += [(names[int(i * step)], fingers) for i in range(per_class)]
    return out


def recognised_labels(profile: Profile, model: Any, image_bgr: np.ndarray,
                      frames: int) -> list[str | None]:
    """The accepted gesture of each of ``frames`` frames of one photo, as edge-run decides it."""
    sensor = profile.sensor
    layer = DecisionLayer(profile.decision_config(model.labels))
    tracker = getattr(model.classifier, "tracker", None)
    if tracker is not None:
        tracker.reset()  # a new photo: the hand is found afresh, as after a cut
    out: list[str | None] = []
    for k in range(frames):
        t_ns = int(k * 1e9 / FPS)
        frame = convert(RawFrame(image_bgr, ColorOrder.BGR, index=k, t_ns=t_ns, label=None),
                        (sensor.width, sensor.height), ColorOrder(sensor.color))
        verdict = layer.update(t_ns, model.classifier.predict(frame))
        out.append(verdict.accepted)
    return out


def run_trials(profile: Profile, trials: list[Trial], print_line: Any,
               stats: Path) -> list[int]:
    """Play every trial to the task on the simulated robots; fills in each trial's outcome
    and returns the task logic's tick durations (ns). ``stats``: the robots' record."""
    assert profile.task is not None
    events: list[TaskEvent] = []
    with simulated_cell(profile, stats, ["--gripper-object-at", "150"]) as node:
        task = fetch_task(profile, node.config.arm_limits)
        with TaskRunner(task, node, on_event=events.append) as runner, \
                GestureFeed(runner, FPS) as feed:
            for trial in trials:
                start = len(events)
                feed.play(trial.labels, HAND_M, then="open_palm")
                deadline = time.monotonic() + TRIAL_DEADLINE_S
                end: TaskEvent | None = None
                while end is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                    new = events[start:]
                    end = next((e for e in new if e.kind in ("done", "aborted", "refused")),
                               None)
                    if (end is None and feed.wait_played(0.0) and task.stage == "idle"
                            and not any(e.kind == "stage" and e.stage == "grasp" for e in new)):
                        # Nothing under way after the photo: give the dwell its time, once.
                        time.sleep(profile.task.dwell_s + profile.task.max_gap_s)
                        if task.stage == "idle" and len(events) == len(new) + start:
                            break
                new = events[start:]
                if end is None:
                    end = next((e for e in new if e.kind in ("done", "aborted", "refused")),
                               None)
                if end is None:
                    trial.outcome = "nothing" if task.stage == "idle" else "timeout"
                    trial.detail = "; ".join(f"{e.kind}: {e.detail}" for e in new) or "-"
                else:
                    trial.outcome, trial.detail = end.kind, end.detail
                    grasp = next((e for e in new if e.kind == "stage" and e.stage == "grasp"),
                                 None)
                    trial.t_grasp_ns = None if grasp is None else grasp.t_ns
                    if end.kind == "done":
                        trial.delivered = str(end.data["object"])
                        trial.delivery_s = float(end.data["delivery_s"])
                        trial.cycle_s = float(end.data["cycle_s"])
                if trial.outcome in ("aborted", "timeout"):
                    runner.reset()
                feed.show(None, HAND_M)
                print_line(trial)
            if runner.failure is not None:
                raise runner.failure
    # The simulated UR3 stamps each trajectory it receives on CLOCK_MONOTONIC, which the
    # task's events share.
    receipts = sorted(json.loads(stats.read_text())["ur3"]["receipts_ns"])
    for trial in trials:
        if trial.t_grasp_ns is not None:
            first = next((r for r in receipts if r >= trial.t_grasp_ns), None)
            if first is not None:
                trial.to_first_step_ms = round((first - trial.t_grasp_ns) / 1e6, 2)
    return list(runner.tick_ns)


def _line(trial: Trial) -> str:
    took = "" if trial.delivery_s is None else f" {trial.delivery_s:.2f} s / {trial.cycle_s:.2f} s"
    return (f"{'ok  ' if trial.success else 'FAIL'} {trial.photo} ({trial.fingers} fingers,"
            f" wants {trial.expected or 'nothing'}): {trial.outcome}"
            f" {trial.delivered or ''}{took}  [{trial.detail}]")


def summary(trials: list[Trial], tick_ns: list[int] | None = None) -> dict[str, Any]:
    times = [t.delivery_s for t in trials if t.delivery_s is not None]
    cycles = [t.cycle_s for t in trials if t.cycle_s is not None]
    by_class: dict[str, Any] = {}
    for fingers, gesture in GESTURE_OF_FINGERS.items():
        mine = [t for t in trials if t.fingers == fingers]
        by_class[gesture or "open_palm (no object)"] = {
            "trials": len(mine), "success": sum(t.success for t in mine)}
    tasks = [t for t in trials if t.expected is not None]
    return {
        "trials": len(trials), "success": sum(t.success for t in trials),
        "delivery_trials": len(tasks), "delivered_right": sum(t.success for t in tasks),
        "wrong_object": sum(t.delivered not in (None, t.expected) for t in trials),
        "by_class": by_class,
        "delivery_s": _spread(times), "cycle_s": _spread(cycles),
        "to_first_step_ms": _spread([t.to_first_step_ms for t in trials
                                     if t.to_first_step_ms is not None]),
        "tick_us": None if not tick_ns else {
            "n": len(tick_ns), "median": round(statistics.median(tick_ns) / 1e3, 1),
            "p99": round(float(np.percentile(tick_ns, 99)) / 1e3, 1),
            "max": round(max(tick_ns) / 1e3, 1)},
    }


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"n": len(values), "median": round(statistics.median(values), 3),
            "min": round(min(values), 3), "max": round(max(values), 3)}


def report_markdown(profile: Profile, trials: list[Trial], figures: dict[str, Any],
                    argv: list[str], seconds: float, load: tuple[Any, Any]) -> str:
    s = profile.task
    assert s is not None
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    d, c = figures["delivery_s"], figures["cycle_s"]
    lines = [
        f"# Fetch-and-deliver task: {profile.device.name}", "",
        f"Measured by `python -m app.task_trials {' '.join(argv)}` on {when}.", "",
        "## Set-up", "",
        "- The simulated UR3 and Robotiq 2F-85 (`edge-sim-robots`, one process each, real rclpy"
        " and Fast DDS), the gripper closing on an object; the task (`edge.task` over"
        " `app.task.TaskRunner` and the ROS node) with the profile's `[task]`: dwell"
        f" {s.dwell_s:g} s, approach {s.approach_m:g} m from above, tool speed at most"
        f" {s.max_speed_m_s:g} m/s.",
        f"- Gestures: real one-hand photos of `hand-photos` (0 fingers: closed fist, 1: index"
        f" finger, 5: open palm), each shown as a {FPS:g} fps camera for {seconds:g} s,"
        f" through `{profile.model.manifest}` ({profile.model.variant}) and the profile's"
        " decision layer in-process; the recogniser never saw these photos. The accepted"
        " gesture reaches the task at the camera's rate, then an open palm is held out.",
        f"- The receiving hand is at a fixed position {list(HAND_M)} m in the base frame: the"
        " photos come from no calibrated camera, so no hand position is measured here; the"
        " hand-pose chain (edge.handpose + the camera calibration) is not part of these"
        " figures.",
        f"- {os.cpu_count()} CPUs visible, shared with other work; load average (1, 5, 15 min)"
        f" before: {load[0]}, after: {load[1]}.", "",
        "## Results", "",
        f"- Trials: {figures['trials']}, successful {figures['success']}"
        f" ({100 * figures['success'] / max(1, figures['trials']):.1f} %); deliveries asked"
        f" {figures['delivery_trials']}, right object delivered {figures['delivered_right']};"
        f" wrong object delivered {figures['wrong_object']}.",
    ]
    for name, row in figures["by_class"].items():
        lines.append(f"- {name}: {row['success']} of {row['trials']}")
    if d is not None and c is not None:
        lines += [
            f"- Time per delivery (gesture first accepted -> gripper open above the hand):"
            f" median {d['median']:.2f} s (min {d['min']:.2f}, max {d['max']:.2f}, n {d['n']});"
            f" back home: median {c['median']:.2f} s.",
        ]
    first, tick = figures["to_first_step_ms"], figures["tick_us"]
    if first is not None and tick is not None:
        lines += [
            f"- From the task's decision to fetch (the gesture held {s.dwell_s:g} s, the whole"
            " delivery planned) to the simulated UR3 receiving the first step: median"
            f" {first['median']:.1f} ms (max {first['max']:.1f}, n {first['n']}). The task's"
            f" logic per 50 Hz tick: median {tick['median']:.1f} us, p99 {tick['p99']:.1f} us,"
            f" max {tick['max'] / 1e3:.1f} ms (the ticks that plan a grasp and its delivery;"
            f" n {tick['n']}), on this machine's x86 core; no Pi 4 was at hand to measure"
            " rpi4-camera-task there.",
        ]
    lines += [
        "- The paper: 17.6-19.4 s per delivery and 94.6-98.1 % success over three lighting"
        " conditions, with a real arm, people and objects; here one lighting (the photos'),"
        " simulated robots and a fixed hand, so the figures say what the runtime and the"
        " motion take, not what a cell would.", "",
        "## Trials", "",
        "| photo | fingers | wants | outcome | delivered | delivery s | cycle s |"
        " to first step ms |",
        "|---|---:|---|---|---|---:|---:|---:|",
    ]
    for t in trials:
        lines.append(f"| {t.photo} | {t.fingers} | {t.expected or '-'} | {t.outcome} |"
                     f" {t.delivered or '-'} | {'' if t.delivery_s is None else t.delivery_s} |"
                     f" {'' if t.cycle_s is None else t.cycle_s} |"
                     f" {'' if t.to_first_step_ms is None else t.to_first_step_ms} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.task_trials",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--profile", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True, help="holds hand-photos/")
    ap.add_argument("--per-class", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=2.0, help="each photo shown this long")
    ap.add_argument("--report", type=Path, help="write the Markdown report here")
    ap.add_argument("--json", type=Path, help="write the trials and figures here")
    args = ap.parse_args(argv)
    load_before = [round(v, 2) for v in os.getloadavg()]
    try:
        profile = load_profile(args.profile)
        if profile.task is None:
            print(f"task_trials: {args.profile} has no [task] table", file=sys.stderr)
            return EXIT_USER
        model = load_model(profile)
        root = args.data / "hand-photos"
        trials = []
        objects = profile.task.objects
        for name, fingers in pick_photos(root, args.per_class):
            image = cv2.imread(str(root / "images" / name), cv2.IMREAD_COLOR)
            if image is None:
                raise DatasetError(f"{root / 'images' / name} cannot be read as an image")
            gesture = GESTURE_OF_FINGERS[fingers]
            trials.append(Trial(name, fingers, objects[gesture].name if gesture else None,
                                recognised_labels(profile, model, image,
                                                  round(args.seconds * FPS))))
        with tempfile.TemporaryDirectory(prefix="task-trials-") as tmp:
            tick_ns = run_trials(profile, trials, lambda t: print(_line(t), flush=True),
                                 Path(tmp) / "robots.json")
    except GestureEdgeError as exc:
        print(f"task_trials: {exc}", file=sys.stderr)
        return EXIT_USER if isinstance(exc, DatasetError | ValueError) else EXIT_RUNTIME
    figures = summary(trials, tick_ns)
    print(json.dumps(figures, indent=1))
    if args.report is not None:
        shown = [a if not a.startswith("/") else str(Path(a).name) for a in (argv or sys.argv[1:])]
        args.report.write_text(report_markdown(
            profile, trials, figures, shown, args.seconds,
            (load_before, [round(v, 2) for v in os.getloadavg()])))
    if args.json is not None:
        args.json.write_text(json.dumps({"figures": figures, "trials": [
            {k: v for k, v in dataclasses.asdict(t).items() if k != "labels"} for t in trials]},
            indent=1))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
