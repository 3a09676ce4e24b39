"""``edge-run``: armband -> recogniser -> decisions -> robots, as a device profile says.

    edge-run --profile profiles/NAME.toml [--source sim|ble] [--replay SCRIPT] [--duration S]
             [--events FILE.jsonl] [--data ROOT] [--no-robots] [--quiet]

It prints one line per decision (time, gesture, confidence, command, latency) and a summary at
the end (counts, drops, latency percentiles). ``--events`` writes one JSON object per decision.
With ``--source sim`` it starts the simulated armband (``firmware_sim.myo``, HCI over TCP on a
free loopback port) and, when the profile's ``robots.simulate`` is true, the simulated robots
(``edge-sim-robots``), both as subprocesses, and ends by itself when the replay script ends.

Errors (profile, model, data, sensor, robots) are reported on stderr in one clear message and
a non-zero exit status: 2 for what the user must fix before starting (profile, model, data),
1 for what went wrong while running, 130 after SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import IO, Any

import numpy as np

from edge.commands import CartesianStep, Command
from edge.config import Profile, load_profile, read_toml
from edge.decision import Decision, DecisionLayer
from edge.errors import (
    ConfigError,
    DatasetError,
    DeviceError,
    DeviceTimeoutError,
    GestureEdgeError,
    ModelError,
    SafetyError,
)
from edge.kinematics import StepLimits, cartesian_step_target
from edge.pipeline import NullSink, Pipeline
from edge.ringbuffer import SampleRing

EMG_RATE_HZ = 200  # raw and filtered EMG; smoothed (FV) is 50 Hz
FV_RATE_HZ = 50
CHANNELS = 8
# How long the simulator may take to print READY (it imports bumble and opens a socket).
SIM_READY_TIMEOUT_S = 20.0
# edge-sim-robots starts one process per robot, each importing rclpy (1-3 s on 2 cores).
ROBOTS_READY_TIMEOUT_S = 40.0
# After the replay ends, the windows still in flight get this long to reach the robots.
END_TAIL_S = 0.5
EXIT_USER, EXIT_RUNTIME, EXIT_SIGNAL = 2, 1, 130
# The armband driver's counters that go into the sensor diagnostics status.
SENSOR_DIAGNOSTICS = ("samples", "lost_notifications", "malformed", "reconnects", "stalls",
                      "disconnect_gap_samples", "battery")
# Latencies kept for the summary: the newest 100 000 decisions (about 40 minutes).
LATENCY_KEEP = 100_000


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived; the run stops cleanly."""


# ---- sinks ---------------------------------------------------------------------------------


class RosSink:
    """``CommandSink`` over ``drivers.ros.node.EdgeRosNode``.

    Resolves ``CartesianStep`` into a ``JointTarget`` from the latest ``/joint_states`` with
    ``edge.kinematics`` (the node accepts joint commands only), publishes the command, and
    reports every decision on the events topic. A refused command raises ``SafetyError`` so the
    pipeline counts it. ``send`` does not block (the node's publish is asynchronous).
    """

    def __init__(self, node: Any, step_limits: StepLimits) -> None:
        self.node = node
        # The node clamps each joint of a target to its own step limit and position margin; a
        # clamped Cartesian target would land elsewhere, so the IK keeps inside them (issue 10).
        arm = node.config.arm_limits
        self.step_limits = step_limits.within(arm.max_step_rad, arm.position_margin_rad)

    def send(self, decision: Decision) -> None:
        command: Command | None = decision.command
        outcome = None
        try:
            if isinstance(command, CartesianStep):
                joints = self.node.joint_positions
                try:
                    if joints is None:
                        raise SafetyError(f"{command} refused: no /joint_states received yet")
                    command = cartesian_step_target(joints, command, self.step_limits)
                except SafetyError as exc:
                    from drivers.ros.node import CommandOutcome

                    # The refusal and its reason go into the events like the node's own.
                    outcome = CommandOutcome(command, "refused", str(exc), time.monotonic_ns())
                    raise
            if command is not None:
                outcome = self.node.publish(command)
        finally:
            self.node.report_decision(
                gesture=decision.gesture, confidence=decision.confidence, command=command,
                outcome=outcome, t_ns=decision.t_ns,
                latency_ms={k: v / 1e6 for k, v in decision.latencies_ns().items()},
            )
        if outcome is not None and outcome.status == "refused":
            raise SafetyError(outcome.detail)


# ---- output --------------------------------------------------------------------------------


def command_json(command: Command | None) -> dict[str, Any] | None:
    """A JSON-ready form of a command: ``{"type": name, **fields}``, or None."""
    if command is None:
        return None
    return {"type": type(command).__name__, **dataclasses.asdict(command)}


def decision_json(decision: Decision, refused: str | None = None) -> dict[str, Any]:
    """One ``--events`` record: t_ns, gesture, confidence, command, reason, stage latencies."""
    return {
        "t_ns": decision.t_ns,
        "gesture": decision.gesture,
        "confidence": round(float(decision.confidence), 4),
        "command": command_json(decision.command),
        "reason": decision.reason,
        "refused": refused,
        "latency_ms": {k: round(v / 1e6, 3) for k, v in decision.latencies_ns().items()},
        "stage_ns": dict(decision.stage_ns),
    }


def format_command(command: Command | None) -> str:
    if command is None:
        return "-"
    fields = ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in dataclasses.asdict(command).items()
    )
    return f"{type(command).__name__}({fields})"


class Reporter:
    """Prints decision lines, writes the events file, and keeps what the summary needs.

    Called from the pipeline's transmission thread; the lock keeps lines whole.
    """

    def __init__(self, out: IO[str], events: IO[str] | None, quiet: bool, t0_ns: int) -> None:
        self.out = out
        self.events = events
        self.quiet = quiet
        self.t0_ns = t0_ns
        self.lock = threading.Lock()
        # Bounded: a day-long BLE session must not grow memory; percentiles cover the newest.
        self.latencies_ns: dict[str, deque[int]] = {}
        self.gestures: Counter[str] = Counter()
        self.commands: Counter[str] = Counter()
        self.refused: dict[int, str] = {}

    def on_sensor_state(self, old: str, new: str) -> None:
        """A line for every change of the armband link (the driver's thread)."""
        now = time.monotonic_ns()
        with self.lock:
            self.out.write(f"{(now - self.t0_ns) / 1e9:8.3f} s  sensor link {old} -> {new}"
                           f" (t_ns {now})\n")

    def on_refused(self, decision: Decision, error: SafetyError) -> None:
        with self.lock:
            self.refused[id(decision)] = str(error)

    def on_decision(self, decision: Decision) -> None:
        lat = decision.latencies_ns()
        with self.lock:
            refused = self.refused.pop(id(decision), None)
            for k, v in lat.items():
                self.latencies_ns.setdefault(k, deque(maxlen=LATENCY_KEEP)).append(v)
            self.gestures[decision.gesture or "-"] += 1
            if decision.command is not None:
                self.commands[type(decision.command).__name__ + (" (refused)" if refused
                                                                 else "")] += 1
            if not self.quiet or decision.command is not None:
                t = (decision.t_ns - self.t0_ns) / 1e9
                note = f"  REFUSED: {refused}" if refused else ""
                self.out.write(
                    f"{t:8.3f} s  {decision.gesture or '-':<17} {decision.confidence:5.2f}  "
                    f"{format_command(decision.command):<48} {lat.get('total', 0) / 1e6:6.2f} ms"
                    f"{note}\n"
                )
            if self.events is not None:
                self.events.write(json.dumps(decision_json(decision, refused)) + "\n")

    def recent_latency_ms(self, n: int = 200) -> dict[str, float]:
        """p50/p99 of sample-to-sent over the last ``n`` decisions, for diagnostics."""
        with self.lock:
            values = list(self.latencies_ns.get("total", ()))[-n:]
        if not values:
            return {}
        p50, p99 = np.percentile(np.asarray(values) / 1e6, [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}

    def summary(self, stats: dict[str, Any], extra: dict[str, Any]) -> str:
        lines = ["", "summary"]
        n = int(stats.get("decisions", 0))
        lines.append(
            f"  windows {stats.get('windows', 0)}  decisions {n}  commands "
            f"{stats.get('commands', 0)}  refused {stats.get('refused', 0)}"
        )
        lines.append(
            "  dropped " + ", ".join(f"{k} {v}" for k, v in stats.get("dropped", {}).items())
            + f"; skipped windows {stats.get('skipped_windows', 0)}"
            + f"; windows with lost samples {stats.get('gap_windows', 0)}"
            + f"; decision resets after silence {stats.get('decision_resets', 0)}"
        )
        if self.gestures:
            lines.append("  gestures " + ", ".join(f"{g} {c}" for g, c in
                                                    self.gestures.most_common()))
        if self.commands:
            lines.append("  commands " + ", ".join(f"{g} {c}" for g, c in
                                                    self.commands.most_common()))
        for key in ["total", *[k for k in self.latencies_ns if k != "total"]]:
            values = self.latencies_ns.get(key)
            if values:
                p50, p90, p99 = np.percentile(np.asarray(values) / 1e6, [50, 90, 99])
                label = "sample->sent" if key == "total" else key
                lines.append(f"  latency {label:<24} p50 {p50:7.2f} ms  p90 {p90:7.2f} ms"
                             f"  p99 {p99:7.2f} ms  max {max(values) / 1e6:7.2f} ms")
        for k, v in extra.items():
            lines.append(f"  {k} {v}")
        return "\n".join(lines) + "\n"


# ---- model, data, sensor, robots ---------------------------------------------------------


@dataclasses.dataclass
class ModelInfo:
    classifier: Any
    labels: tuple[str, ...]
    window: int
    description: str


def load_model(profile: Profile) -> ModelInfo:
    """Load and check the profile's model; ``ModelError``/``ConfigError`` with the reason.

    Runs one prediction on a zero window so a model that loads but cannot take the window
    fails here, before any sensor or robot starts.
    """
    try:
        from edge.inference import Classifier
    except ImportError as exc:
        raise ModelError(f"edge.inference is not available ({exc}); the package is incomplete")\
            from None
    m = profile.model
    path = profile.manifest_path
    if not path.is_file():
        raise ModelError(
            f"model manifest {path} not found (profile {profile.path.name}, model.manifest);"
            " run `make export` or point model.manifest at a manifest.json"
        )
    clf = Classifier.from_manifest(path, variant=m.variant, threads=m.intra_threads,
                                   spinning=m.spinning, force=m.force)
    labels = tuple(clf.classes)
    window = int(clf.window)
    if clf.channels != CHANNELS:
        raise ModelError(f"{path}: the model takes {clf.channels} channels; the Myo has"
                         f" {CHANNELS}")
    probe = np.zeros((window, CHANNELS), dtype=np.int16)
    try:
        p = np.asarray(clf.predict(probe))
    except GestureEdgeError:
        raise
    except Exception as exc:  # onnxruntime raises its own types for a bad graph or shape
        raise ModelError(f"{path} ({m.variant}): the model cannot take a ({window}, {CHANNELS})"
                         f" window: {exc}") from None
    if p.shape != (len(labels),):
        raise ModelError(
            f"{path} ({m.variant}): the model outputs shape {p.shape} but the manifest names"
            f" {len(labels)} classes {list(labels)}; re-export the model"
        )
    return ModelInfo(clf, labels, window, f"{path.parent.name}/{m.variant}")


def prepare_script(script: Path, data_root: Path | None, subdir: str, tmp: Path) -> Path:
    """Check a replay script's recordings exist; with ``data_root`` rewrite its root.

    Returns the script to hand to the simulator. Raises ``DatasetError`` naming a missing file
    and ``ConfigError`` for a script that is not the simulator's format.
    """
    table = read_toml(script, "replay script")
    segments = table.get("segment")
    if not isinstance(segments, list) or not segments:
        raise ConfigError(f"replay script {script} has no [[segment]] tables")
    if data_root is not None:
        root = (data_root / subdir).resolve()
    else:
        root = (script.parent / str(table.get("root", "."))).resolve()
    if not root.is_dir():
        raise DatasetError(
            f"recordings folder {root} not found (replay {script.name}"
            + (f", --data {data_root}" if data_root is not None else "")
            + "); pass --data with the folder that holds myo-armband-dataset"
        )
    for i, seg in enumerate(segments):
        f = root / str(seg.get("file", ""))
        if not f.is_file():
            raise DatasetError(f"replay {script.name} segment {i + 1}: recording {f} not found")
    if data_root is None:
        return script
    lines = [f"root = {json.dumps(str(root))}", ""]
    for seg in segments:
        lines.append("[[segment]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in seg.items()]
        lines.append("")
    out = tmp / script.name
    out.write_text("\n".join(lines), encoding="utf-8")
    return out


def _death_signal_hook() -> Any:
    """A pre-exec hook that SIGTERMs the child if edge-run dies, even by SIGKILL (Linux).

    Without it a crashed edge-run leaves simulated robots running, answering the next run's
    goals as a second action server. libc is loaded here, in the parent: importing in the
    forked child of a threaded process could deadlock on the import lock.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    pr_set_pdeathsig = 1
    sigterm = int(signal.SIGTERM)

    def hook() -> None:
        prctl(pr_set_pdeathsig, sigterm)

    return hook


class Subprocess:
    """A helper process whose stdout lines are read by a thread; terminated on ``close``."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.stderr_tail: list[str] = []
        try:
            self.proc = subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                start_new_session=True,  # a Ctrl-C at the terminal reaches edge-run only
                preexec_fn=_death_signal_hook(),
            )
        except OSError as exc:
            raise DeviceError(f"cannot start {name} ({' '.join(argv)}): {exc}") from None
        threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True,
                         name=f"{name}-stdout").start()
        threading.Thread(target=self._read, args=(self.proc.stderr, False), daemon=True,
                         name=f"{name}-stderr").start()

    def _read(self, stream: IO[str] | None, is_stdout: bool) -> None:
        assert stream is not None
        for line in stream:
            if is_stdout:
                self.lines.put(line.rstrip("\n"))
            else:
                self.stderr_tail = [*self.stderr_tail[-19:], line.rstrip("\n")]
        if is_stdout:
            self.lines.put(None)

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        """Block until a stdout line starting with ``prefix`` (at most ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeoutError(f"{self.name} did not print {prefix} within"
                                         f" {timeout_s:g} s{self._tail()}")
            try:
                line = self.lines.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            if line is None:
                time.sleep(0.1)  # let the stderr reader finish for the message
                raise DeviceError(f"{self.name} exited (status {self.proc.poll()}) before"
                                  f" {prefix}{self._tail()}")
            if line.startswith(prefix):
                return line[len(prefix):].strip()

    def poll_line(self, prefix: str) -> str | None:
        """A waiting stdout line starting with ``prefix``, if any; never blocks."""
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return None
            if line is None:
                return None
            if line.startswith(prefix):
                return line[len(prefix):].strip()

    def stderr_text(self) -> str:
        """The end of the helper's stderr, formatted for an error message ("" if empty)."""
        return self._tail()

    def _tail(self) -> str:
        return ("; its stderr ends:\n  " + "\n  ".join(self.stderr_tail[-5:])
                if self.stderr_tail else "")

    def close(self, timeout_s: float = 3.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout_s``; blocks at most about 2 x ``timeout_s``."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)


def _ros_node_config(profile: Profile) -> Any:
    from drivers.ros.limits import GripperLimits
    from drivers.ros.node import RosNodeConfig

    r, t = profile.robots, profile.topics
    return RosNodeConfig(
        arm="ur3" in r.targets,
        gripper="gripper" in r.targets,
        base="base" in r.targets,
        trajectory_topic=t.trajectory,
        joint_states_topic=t.joint_states,
        program_running_topic=t.program_running,
        gripper_action=t.gripper_action,
        gripper_interface=("gripper_command" if r.gripper_interface == "GripperCommand"
                           else "parallel_gripper_command"),
        base_twist="stamped" if r.base_topic_type == "TwistStamped" else "plain",
        base_topic=t.base_cmd,
        events_topic=t.events,
        diagnostics_topic=t.diagnostics,
        motion_timeout_s=r.watchdog_ms / 1000.0,
        gripper_limits=GripperLimits(closed_position_rad=r.gripper_closed_rad),
    )


def describe_sim_robots(stats: Path) -> str:
    """One line on where the simulated robots ended, from ``edge-sim-robots --stats``."""
    try:
        data = json.loads(stats.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return f"no final state ({stats}: {exc})"
    parts = []
    ur3 = data.get("ur3") or {}
    if "positions" in ur3:
        q = ur3["positions"]
        parts.append("UR3 joints " + ", ".join(f"{math.degrees(v):.1f}" for v in q) + " deg")
    grip = data.get("robotiq") or {}
    if "position_rad" in grip:
        goals = [h.get("goal_rad") for h in grip.get("history", [])]
        parts.append(f"gripper at {grip['position_rad']:.3f} rad after {len(goals)} goal(s)")
    base = data.get("base") or {}
    if "pose" in base:
        parts.append(f"base pose {base['pose']} distance {base.get('distance')} m")
    parts.append(f"limit violations {data.get('violations')}")
    return "; ".join(parts)


def sim_robots_argv(profile: Profile, stats: Path | None) -> list[str]:
    """Command line of ``edge-sim-robots`` for the profile's robots, interfaces and topics."""
    r, t = profile.robots, profile.topics
    names = {"ur3": "ur3", "gripper": "robotiq", "base": "base"}
    argv = [
        sys.executable, "-m", "firmware_sim.robots",
        "--robots", ",".join(names[n] for n in r.targets),
        "--trajectory-topic", t.trajectory, "--joint-states-topic", t.joint_states,
        "--program-running-topic", t.program_running,
        "--gripper-action", t.gripper_action,
        "--gripper-interface", ("gripper_command" if r.gripper_interface == "GripperCommand"
                                else "parallel_gripper_command"),
        "--base-twist", "stamped" if r.base_topic_type == "TwistStamped" else "plain",
        "--base-topic", t.base_cmd, "--odom-topic", t.odom,
    ]
    if stats is not None:
        argv += ["--stats", str(stats)]
    return argv


# ---- main ----------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="edge-run",
        description="Recognise Myo EMG gestures and drive the robots a device profile names.",
    )
    ap.add_argument("--profile", required=True, type=Path, help="profiles/NAME.toml")
    ap.add_argument("--source", choices=("sim", "ble"), help="override sensor.source")
    ap.add_argument("--replay", type=Path, help="override sensor.replay (simulator script)")
    ap.add_argument("--duration", type=float, help="stop after S seconds of streaming")
    ap.add_argument("--events", type=Path, help="write one JSON object per decision here")
    ap.add_argument("--data", type=Path,
                    help="root of the shared data (replaces the replay script's root)")
    ap.add_argument("--no-robots", action="store_true",
                    help="do not start or talk to robots (decisions are only printed)")
    ap.add_argument("--quiet", action="store_true", help="print only decisions with a command")
    # For tests: the robots' stats file, and faults for the armband simulator.
    ap.add_argument("--sim-robot-stats", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--sim-myo-arg", action="append", default=[], help=argparse.SUPPRESS)
    return ap


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    def handler(signum: int, frame: FrameType | None) -> None:
        raise Interrupted(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-run``; returns the exit status (see the module docstring)."""
    args = _parser().parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"edge-run: --duration {args.duration} must be a positive number of seconds",
              file=sys.stderr)
        return EXIT_USER
    try:
        with _signals_raise():
            return _run(args)
    except Interrupted as exc:
        print(f"edge-run: stopped by {exc}", file=sys.stderr)
        return EXIT_SIGNAL
    except (ConfigError, ModelError, DatasetError) as exc:
        print(f"edge-run: {exc}", file=sys.stderr)
        return EXIT_USER
    except GestureEdgeError as exc:
        print(f"edge-run: {exc}", file=sys.stderr)
        return EXIT_RUNTIME


def _run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    source = args.source or profile.sensor.source
    model = load_model(profile)
    decision_cfg = profile.decision_config(model.labels)
    mapper = profile.mapper()
    rate = FV_RATE_HZ if profile.sensor.mode == "smoothed" else EMG_RATE_HZ
    ring = SampleRing(int(profile.pipeline.ring_s * rate), CHANNELS,
                      np.uint16 if profile.sensor.mode == "smoothed" else np.int16)
    helpers: list[Subprocess] = []
    driver: Any = None
    node: Any = None
    pipeline: Pipeline | None = None
    events: IO[str] | None = None
    robot_stats: Path | None = None
    driver_stopped = False
    status = 0
    with tempfile.TemporaryDirectory(prefix="edge-run-") as tmpdir, contextlib.ExitStack() as st:
        try:
            if args.events is not None:
                try:
                    events = st.enter_context(open(args.events, "w", encoding="utf-8"))
                except OSError as exc:
                    raise ConfigError(f"--events {args.events}: {exc.strerror}") from None
            sim: Subprocess | None = None
            robots_sim: Subprocess | None = None
            use_robots = not args.no_robots and bool(profile.robots.targets)
            if source == "sim":
                replay = args.replay or profile.replay_path
                if replay is None:
                    raise ConfigError("--source sim needs a replay script: set sensor.replay in"
                                      f" {profile.path.name} or pass --replay SCRIPT")
                script = prepare_script(Path(replay).resolve(), args.data,
                                        profile.sensor.data_subdir, Path(tmpdir))
                sim = Subprocess("edge-sim-myo", [
                    sys.executable, "-m", "firmware_sim.myo", "--replay", str(script),
                    # No --exit-at-end: edge-run stops the driver while the link is still up
                    # (a clean disconnect), then ends the simulator.
                    "--hci", "tcp-server:127.0.0.1:0", *args.sim_myo_arg,
                ])
                helpers.append(sim)
                if use_robots and profile.robots.simulate:
                    # Simulated robots stay on this machine unless the caller said otherwise.
                    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
                    robot_stats = args.sim_robot_stats or Path(tmpdir) / "robots.json"
                    robots_sim = Subprocess("edge-sim-robots",
                                            sim_robots_argv(profile, robot_stats))
                    helpers.append(robots_sim)
                served = sim.wait_line("READY", SIM_READY_TIMEOUT_S)
                transport_args: dict[str, Any] = {"hci": served.replace("tcp-server:",
                                                                        "tcp-client:", 1)}
                backend = "bumble"
            else:
                transport_args = {"address": profile.sensor.address or None,
                                  "name": profile.sensor.name or None}
                backend = "bleak"

            sink: Any
            if not use_robots:
                sink = NullSink()
            else:
                if robots_sim is not None:
                    robots_sim.wait_line("READY", ROBOTS_READY_TIMEOUT_S)
                try:
                    from drivers.ros.node import EdgeRosNode
                except ImportError as exc:
                    raise DeviceError(f"the ROS 2 node cannot load ({exc}); install the ros"
                                      " extra or run with --no-robots") from None
                node = EdgeRosNode(_ros_node_config(profile))
                node.start()
                node.wait_for_robots(timeout_s=ROBOTS_READY_TIMEOUT_S)
                sink = RosSink(node, profile.arm.step_limits())

            from drivers.myo.driver import MyoDriver
            from drivers.myo.transport import make_transport

            driver = MyoDriver(
                make_transport(backend, **transport_args), emg_mode=profile.sensor.mode,
                emg_ring=ring, connect_timeout_s=profile.sensor.connect_timeout_s,
                stall_timeout_s=profile.sensor.stall_ms / 1000.0,
                reconnect=True,
            )
            t0 = time.monotonic_ns()
            reporter = Reporter(sys.stdout, events, args.quiet, t0)
            if node is not None:
                driver.add_state_listener(lambda old, new: node.set_sensor_link(new))
            driver.add_state_listener(reporter.on_sensor_state)
            pipeline = Pipeline(
                ring, model.classifier, DecisionLayer(decision_cfg), mapper, sink,
                window=model.window, stride=profile.pipeline.stride,
                queue_depth=profile.pipeline.queue_depth,
                join_timeout_s=profile.pipeline.join_timeout_s,
                on_decision=reporter.on_decision, on_refused=reporter.on_refused,
            )
            pipeline.start()
            try:
                driver.start(timeout_s=profile.sensor.connect_timeout_s)
            except GestureEdgeError:
                driver_stopped = True  # a failed start has stopped the driver already
                raise
            try:
                status = _supervise(args, pipeline, driver, node, sim, model.description,
                                    reporter)
            except Interrupted as exc:  # stop cleanly and still print the summary
                print(f"edge-run: stopped by {exc}", file=sys.stderr)
                status = EXIT_SIGNAL
                if node is not None:
                    # The robots stop first, acknowledged, before the sensor link and the
                    # pipeline wind down (a BLE disconnect can take seconds).
                    node.stop(f"edge-run stopped by {exc}", wait_s=0.3)
        finally:
            # Sensor first (the node hears "disconnected" and stops the robots), then the
            # pipeline drains, then the node closes (stopping the robots once more), then the
            # simulators. Every step runs even when an earlier one failed.
            alive: list[str] = []
            steps: list[tuple[str, Any]] = []
            if driver is not None and not driver_stopped:
                steps.append(("armband driver stop", driver.stop))
            if pipeline is not None:
                steps.append(("pipeline stop", lambda: alive.extend(pipeline.stop(drain=True))))
            if node is not None:
                steps.append(("ROS node close", node.close))
            for h in reversed(helpers):
                # The robots' launcher stops its children in order and writes its stats.
                steps.append((f"{h.name} stop", lambda h=h: h.close(
                    timeout_s=10.0 if h.name == "edge-sim-robots" else 3.0)))
            _shutdown(steps)
        if pipeline is not None and pipeline.failure is not None:
            failure = pipeline.failure
            if isinstance(failure, GestureEdgeError):
                raise failure
            raise ModelError(f"the pipeline failed: {type(failure).__name__}: {failure}")
        extra: dict[str, Any] = {"model": model.description}
        if driver is not None:
            s = driver.stats()
            extra["sensor"] = (f"{s.get('samples', 0)} samples, lost notifications "
                               f"{s.get('lost_notifications', 0)}, reconnects "
                               f"{s.get('reconnects', 0)}, state {s.get('state')}")
        if node is not None:
            extra["robots"] = node.counts()
        if robot_stats is not None:
            extra["simulated robots"] = describe_sim_robots(robot_stats)
        if alive:
            extra["threads not stopped"] = alive
        sys.stdout.write(reporter.summary(pipeline.stats.as_dict(), extra))
        sys.stdout.flush()
    return status


def _shutdown(steps: list[tuple[str, Any]]) -> None:
    """Run every step; a failing step is reported on stderr and does not skip the others."""
    for what, step in steps:
        try:
            step()
        except Exception as exc:  # reported, and shutdown goes on: the robots must stop
            print(f"edge-run: warning: {what} failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr)


def _supervise(args: argparse.Namespace, pipeline: Pipeline, driver: Any, node: Any,
               sim: Subprocess | None, model: str, reporter: Reporter) -> int:
    """Wait for the end: duration, end of replay, simulator exit or a failure. Polls at 20 Hz."""
    start = time.monotonic()
    ended_at: float | None = None
    last_diag = start
    while True:
        now = time.monotonic()
        if pipeline.failure is not None:
            return EXIT_RUNTIME
        if args.duration is not None and now - start >= args.duration:
            return 0
        if sim is not None and ended_at is None:
            if sim.poll_line("STREAM-END") is not None:
                ended_at = now
            elif sim.proc.poll() is not None:
                raise DeviceError(f"the armband simulator exited (status {sim.proc.poll()})"
                                  f" before its replay ended{sim.stderr_text()}")
        if ended_at is not None and now - ended_at >= END_TAIL_S:
            return 0
        if node is not None and now - last_diag >= 1.0:
            last_diag = now
            stats = pipeline.stats
            link = driver.stats()
            node.publish_diagnostics(
                sensor_link=driver.state,
                drops={k: q.dropped for k, q in pipeline.queues.items()},
                latency_ms=reporter.recent_latency_ms(), model=model,
                extra={"decisions": stats.decisions, "commands": stats.commands},
                sensor={k: link.get(k) for k in SENSOR_DIAGNOSTICS},
            )
        time.sleep(0.05)


if __name__ == "__main__":
    sys.exit(main())
