"""``edge-run``: sensor -> recogniser -> decisions -> robots, as a device profile says.

    edge-run --profile profiles/NAME.toml [--source sim|ble] [--replay SCRIPT] [--loop]
             [--duration S] [--events FILE.jsonl] [--data ROOT] [--no-robots] [--quiet]
             [--cores 0,1] [--realtime PRIORITY] [--view [PORT]] [--record FILE.mcap]
             [--startup-trace FILE.json]

The sensor is any kind in the sensor registry (``[sensor] kind``): the Myo armband (``myo``,
with ``--source``) or a camera (``camera``, ``drivers.camera``: picamera2, V4L2 or a replay of
images; ``--replay`` replaces its script, ``--data`` the script's root, and the run ends when a
non-looping replay ends). The model is any kind in the model-kind registry that sensor feeds.

It prints one line per decision (time, gesture, confidence, command, latency) and a summary at
the end (counts, drops, latency percentiles, where start-up went: ``app.startup``). ``--events``
writes one JSON object per decision; ``--startup-trace`` the start-up phases' stamps.
A profile with a ``[sentences]`` section spells sign sentences from the decisions
(``edge.sentences``): one line and one record (``"type": "sentence"``) per sentence, also on
the events topic; only the stop gestures and the sentences' own actions command the robots.
With ``--source sim`` it starts the simulated armband (``firmware_sim.myo``, HCI over TCP on a
free loopback port) and, when the profile's ``robots.simulate`` is true, the simulated robots
(``edge-sim-robots``), both as subprocesses, and ends by itself when the replay script ends.

``--view [PORT]`` serves a live view (Rerun's web viewer, ``app.view``; the ``view`` extra) on
PORT (default 9090) and prints the page's address.
``--record FILE.mcap`` writes the run as a rosbag2-compatible MCAP file (``app.recording``,
docs/recording.md): the raw EMG with its arrival stamps or the camera's frames (JPEG), the
decisions and every message the ROS node published; ``edge-replay FILE.mcap`` runs it again
and compares the decisions.

``--cores 0,1`` pins the runtime (and the simulators it starts, which inherit it) to those cores
with ``os.sched_setaffinity`` before the model loads, the way ``edge-profile --cores`` measures.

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
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import IO, Any

import numpy as np

from app.affinity import parse_cores, pin_to_cores, use_realtime
from app.doctor import Needs, NotReadyError, failures, preflight
from app.launch import (
    ROBOTS_READY_TIMEOUT_S,
    Subprocess,
    describe_sim_robots,
    prepare_script,
    sim_myo_argv,
    sim_robots_argv,
)
from app.profile import Profile, check_model_fits_sensor, load_profile
from app.report import Reporter
from app.signals import Interrupted, signals_raise
from app.startup import StartupTrace
from app.task import HandLocator, TaskRunner, TaskSink, fetch_task
from app.view import DEFAULT_PORT as DEFAULT_VIEW_PORT
from app.view import LiveView, RerunLogger, ViewSink, start_view, stop_view
from drivers.ros import distro as ros_distro
from drivers.ros.config import node_config
from drivers.ros.discovery import discovery_profile_env
from drivers.ros.supervisor import CommandOutcome
from edge.acquisition import Acquisition, LatestFrames, RingWindows
from edge.commands import CartesianStep, Command
from edge.decision import Decision, DecisionLayer
from edge.errors import (
    ConfigError,
    DatasetError,
    DeviceError,
    GestureEdgeError,
    ModelError,
    SafetyError,
)
from edge.frames import LatestFrame
from edge.kinematics import StepLimits, cartesian_step_target
from edge.pipeline import NullSink, Pipeline
from edge.ringbuffer import SampleRing
from edge.sensor import Sensor, SensorState, sensor_factory
from edge.sentences import SentenceEvent, SentenceLayer, SentenceSink, Speaker

# How long the simulator may take to print READY (it imports bumble and opens a socket).
SIM_READY_TIMEOUT_S = 20.0
# After the replay ends, the windows still in flight get this long to reach the robots.
END_TAIL_S = 0.5
EXIT_USER, EXIT_RUNTIME, EXIT_SIGNAL = 2, 1, 130
# The armband driver's counters that go into the sensor diagnostics status.
SENSOR_DIAGNOSTICS = ("samples", "lost_notifications", "malformed", "reconnects", "stalls",
                      "disconnect_gap_samples", "battery")
# A frame sensor's (the camera's) counters for the same status and the summary.
FRAME_DIAGNOSTICS = ("state", "frames", "lost", "overwritten", "stale_refused", "stalls",
                     "disconnects", "ended")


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


class BesideSinks:
    """A ``CommandSink`` that hands each decision to ``primary`` (the ROS sink), then to every
    sink beside it (``--record``), whatever the primary did; a refusal still propagates.
    The sinks beside must only queue: they run on the transmission thread."""

    def __init__(self, primary: Any, beside: list[Any]) -> None:
        self.primary = primary
        self.beside = beside

    def send(self, decision: Decision) -> None:
        try:
            self.primary.send(decision)
        finally:
            for sink in self.beside:
                sink.send(decision)


def sentence_sink(inner: Any, layer: SentenceLayer, profile: Profile, reporter: Reporter,
                  node: Any) -> SentenceSink:
    """Wrap the command sink in the profile's sentence layer (``[sentences]``, issue 14).

    Sentences are printed, written to ``--events`` and, with robots, published on the events
    topic; a sentence that ``sentences.actions`` maps goes to ``inner`` as one more decision.
    """
    def on_event(event: SentenceEvent) -> None:
        reporter.on_sentence(event)
        if node is not None:
            node.report_event(event.to_json())

    settings = profile.sentences
    assert settings is not None
    # A mapper of its own, with every action: the pipeline's belongs to the decision thread
    # (its drive ramp has state) and may hold the stops only; this one runs in the sink's.
    return SentenceSink(_ReportActions(inner, reporter), layer, on_event=on_event,
                        command_for=profile.mapper().command,
                        speaker=Speaker.find() if settings.speak else None)


class _ReportActions:
    """Sends on; a sentence's own action decision (reason "sentence") is also reported like
    the pipeline's decisions (decision line, ``--events`` record, summary counts)."""

    def __init__(self, inner: Any, reporter: Reporter) -> None:
        self.inner = inner
        self.reporter = reporter

    def send(self, decision: Decision) -> None:
        if decision.reason != "sentence":
            self.inner.send(decision)
            return
        try:
            self.inner.send(decision)
        except SafetyError as exc:
            self.reporter.on_refused(decision, exc)
            raise
        finally:
            self.reporter.on_decision(decision)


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
        from edge.inference import load_recogniser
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
    clf = load_recogniser(path, variant=m.variant, threads=m.intra_threads,
                          spinning=m.spinning, force=m.force)
    labels = tuple(clf.classes)
    window = int(clf.window)
    sensor = profile.sensor
    check_model_fits_sensor(profile, clf.manifest)  # kind, mode and rate, before shapes
    if clf.manifest.model_kind.acquisition == "frame":
        # One black frame of the camera's size: it must run and find no hand.
        shape: tuple[int, ...] = (sensor.height, sensor.width, 3)
        probe = np.zeros(shape, dtype=np.uint8)
    else:
        channels = int(sensor.channels)
        if clf.channels != channels:
            raise ModelError(f"{path}: the model takes {clf.channels} channels; the profile's"
                             f" sensor (kind {sensor.kind}) gives {channels}")
        shape = (window, channels)
        probe = np.zeros(shape, dtype=sensor.dtype)
    try:
        p = np.asarray(clf.predict(probe))
    except GestureEdgeError:
        raise
    except Exception as exc:  # onnxruntime raises its own types for a bad graph or shape
        raise ModelError(f"{path} ({m.variant}): the model cannot take a {shape} input:"
                         f" {exc}") from None
    reset = getattr(clf, "reset", None)
    if callable(reset):
        reset()  # a stateful recogniser (the MHI) must not remember the probe
    if m.adaptation != "none":
        clf = adapting(clf, path, m.adaptation, m.adaptation_s)
    if m.orientation == "auto":
        clf = oriented(clf, path)
    if p.shape != (len(labels),):
        raise ModelError(
            f"{path} ({m.variant}): the model outputs shape {p.shape} but the manifest names"
            f" {len(labels)} classes {list(labels)}; re-export the model"
        )
    return ModelInfo(clf, labels, window, f"{path.parent.name}/{m.variant}")


def oriented(clf: Any, path: Path) -> Any:
    """``clf`` behind the armband-orientation detector (``model.orientation = "auto"``);
    ``ConfigError`` for a model that is not EMG or whose manifest has no template."""
    from edge.orientation import OrientedRecogniser, PatternDetector, template_of

    kind = clf.manifest.model_kind.name
    if kind != "emg":
        raise ConfigError(f"model.orientation = \"auto\" is for armband (EMG) models; {path} is"
                          f" a {kind!r} model: remove model.orientation or set it to"
                          f" \"as-worn\"")
    template = template_of(clf.manifest.raw, str(path))
    if template is None:
        raise ConfigError(f"model.orientation = \"auto\": {path} has no orientation template;"
                          f" add it with `python -m export.orientation_sweep --model"
                          f" {path.parent} --data DATA --fit-template` or re-export the model")
    if template.channels != clf.channels:
        raise ConfigError(f"{path}: the orientation template has {template.channels} channels,"
                          f" the model {clf.channels}; re-export the model")
    return OrientedRecogniser(clf, PatternDetector(template))


def adapting(clf: Any, path: Path, method: str, seconds: float) -> Any:
    """``clf`` with its normalisation re-estimated on the wearer's first ``seconds``
    (``model.adaptation``; ``"model"``: the method the manifest records); ``ConfigError``
    for a model that is not EMG, or ``"model"`` with no recorded choice."""
    from edge.adaptation import AdaptedRecogniser, NormalisationAdapter, resolve_method
    from edge.orientation import template_of

    kind = clf.manifest.model_kind.name
    if kind != "emg":
        raise ConfigError(f"model.adaptation = {method!r} is for armband (EMG) models; {path} "
                          f"is a {kind!r} model: remove model.adaptation or set it to \"none\"")
    method = resolve_method(clf.manifest.raw, method, f"{path}: model.adaptation")
    return AdaptedRecogniser(clf, NormalisationAdapter(
        clf.preprocessing, method, seconds, template=template_of(clf.manifest.raw, str(path))))


# ---- main ----------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="edge-run",
        description="Recognise gestures from a Myo armband or a camera and drive the robots a"
                    " device profile names.",
    )
    ap.add_argument("--profile", required=True, type=Path, help="profiles/NAME.toml")
    ap.add_argument("--source", choices=("sim", "ble"), help="override sensor.source (myo)")
    ap.add_argument("--replay", type=Path,
                    help="override sensor.replay (armband simulator or camera replay script)")
    ap.add_argument("--loop", action="store_true",
                    help="replay the script again from its start when it ends (camera replay:"
                         " sensor.loop; simulated armband: its --loop)")
    ap.add_argument("--duration", type=float, help="stop after S seconds of streaming")
    ap.add_argument("--events", type=Path, help="write one JSON object per decision here")
    ap.add_argument("--data", type=Path,
                    help="root of the shared data (replaces the replay script's root)")
    ap.add_argument("--no-robots", action="store_true",
                    help="do not start or talk to robots (decisions are only printed)")
    ap.add_argument("--quiet", action="store_true", help="print only decisions with a command")
    ap.add_argument("--cores", type=parse_cores, help="pin to these CPU cores, e.g. 0,1")
    ap.add_argument("--realtime", type=int, metavar="PRIORITY",
                    help="run the runtime's threads under SCHED_FIFO at PRIORITY (1..99; 0:"
                         " normal), instead of the profile's device.realtime_priority")
    ap.add_argument("--view", nargs="?", const=DEFAULT_VIEW_PORT, type=int, metavar="PORT",
                    help="serve a live view in the browser (Rerun) on PORT (default"
                         f" {DEFAULT_VIEW_PORT})")
    ap.add_argument("--record", type=Path, metavar="FILE.mcap",
                    help="record the sensor stream, decisions and ROS messages to this MCAP"
                         " file (docs/recording.md; needs the record extra)")
    ap.add_argument("--startup-trace", type=Path,
                    help="at the first decision, write where start-up went here (JSON)")
    # For edge-profile: run another variant / thread count than the profile's (VARIANT:THREADS);
    # forced, so an unfit int8 is measured too (the profiler's recommendation skips it).
    ap.add_argument("--model-override", help=argparse.SUPPRESS)
    # For tests: the robots' stats file, and faults for the armband simulator.
    ap.add_argument("--sim-robot-stats", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--sim-myo-arg", action="append", default=[], help=argparse.SUPPRESS)
    # For tests: connect to an armband simulator already serving HCI here (tcp-client:H:P).
    ap.add_argument("--sim-hci", help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``edge-run``; returns the exit status (see the module docstring)."""
    args = _parser().parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"edge-run: --duration {args.duration} must be a positive number of seconds",
              file=sys.stderr)
        return EXIT_USER
    try:
        with signals_raise():
            return _run(args)
    except Interrupted as exc:
        print(f"edge-run: stopped by {exc}", file=sys.stderr)
        return EXIT_SIGNAL
    except (ConfigError, ModelError, DatasetError, NotReadyError) as exc:
        print(f"edge-run: {exc}", file=sys.stderr)
        return EXIT_USER
    except GestureEdgeError as exc:
        print(f"edge-run: {exc}", file=sys.stderr)
        return EXIT_RUNTIME


def _run(args: argparse.Namespace) -> int:
    trace = StartupTrace()
    trace.mark("imports")  # interpreter start and this module's imports
    if args.cores:
        pin_to_cores(args.cores)  # first: ORT's and DDS's threads inherit the affinity
    profile = load_profile(args.profile)
    if args.realtime is not None:
        profile = dataclasses.replace(profile, device=dataclasses.replace(
            profile.device, realtime_priority=args.realtime))
    if args.model_override:
        variant, _, threads = args.model_override.partition(":")
        profile = dataclasses.replace(profile, model=dataclasses.replace(
            profile.model, variant=variant, intra_threads=int(threads or 1), force=True))
    sensor_cfg = profile.sensor
    # The Myo is built with its BLE transport (a simulated armband for source sim) into a
    # sample ring; every other kind from its section alone, into its latest-frame slot.
    armband = sensor_cfg.kind == "myo"
    if not armband:
        if args.source is not None or args.sim_hci or args.sim_myo_arg:
            raise ConfigError(f"--source, --sim-hci and --sim-myo-arg are for sensor kind 'myo';"
                              f" {profile.path.name} has sensor.kind = {sensor_cfg.kind!r}")
        if args.replay is not None:
            if not hasattr(sensor_cfg, "with_replay"):
                raise ConfigError(f"--replay: sensor kind {sensor_cfg.kind!r} does not replay")
            sensor_cfg = sensor_cfg.with_replay(args.replay.resolve())
            profile = dataclasses.replace(profile, sensor=sensor_cfg)
        if args.loop:
            if not hasattr(sensor_cfg, "loop"):
                raise ConfigError(f"--loop: sensor kind {sensor_cfg.kind!r} does not replay")
            sensor_cfg = dataclasses.replace(sensor_cfg, loop=True)
            profile = dataclasses.replace(profile, sensor=sensor_cfg)
    source = args.source or getattr(sensor_cfg, "source", None)
    # What the run needs of this machine (ROS 2, control_msgs, BLE, ...) is checked here, in
    # this process, before any helper starts: a missing piece is one line, not a child's
    # traceback (the helpers run this same interpreter and environment).
    needs = Needs.of(profile, source, args.no_robots)
    missing = failures(preflight(profile, needs))
    if missing:
        raise NotReadyError(missing, profile.path)
    distro = ros_distro.detect().name if needs.robots else None
    if args.record is not None:
        _check_record(args.record)  # before any helper starts, like the profile and model
    trace.mark("preflight")
    model = load_model(profile)
    trace.mark("model")
    decision_cfg = profile.decision_config(model.labels)
    check_decision = getattr(model.classifier, "check_decision", None)
    if callable(check_decision):
        check_decision(decision_cfg)  # a recogniser that decides itself (the MHI's) refuses
    # The fetch-and-deliver task (issue 18): its hand locator fails now on a missing
    # calibration or a model that finds no hand, before any helper starts.
    locate_hand = _task_hand_locator(profile, model, args.no_robots)
    task_runner: TaskRunner | None = None
    # While spelling, a sign's own command never leaves the pipeline (a stop does).
    mapper = profile.mapper(stops_only=profile.signs_only)
    # Built before anything starts, so a bad codebook or confusion file fails first.
    sentences = profile.sentence_layer(model.labels)
    sentence_out: SentenceSink | None = None
    ring = (SampleRing(int(profile.pipeline.ring_s * sensor_cfg.rate_hz), sensor_cfg.channels,
                       sensor_cfg.dtype) if armband else None)
    helpers: list[Subprocess] = []
    driver: Sensor | None = None
    node: Any = None
    pipeline: Pipeline | None = None
    events: IO[str] | None = None
    recorder: Any = None
    robot_stats: Path | None = None
    view: Any = None
    discovery = ""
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
            if use_robots:
                # Before any participant exists (the simulators inherit the environment).
                discovery = st.enter_context(discovery_profile_env(Path(tmpdir)))
            transport_args: dict[str, Any] = {}
            backend = "bleak"
            if not armband:
                if use_robots and profile.robots.simulate:
                    robot_stats = args.sim_robot_stats or Path(tmpdir) / "robots.json"
                    robots_sim = _start_sim_robots(profile, robot_stats)
                    helpers.append(robots_sim)
            elif source == "sim" and args.sim_hci:
                # An armband simulator already running (tests with several armbands in range).
                transport_args = {"hci": args.sim_hci}
                backend = "bumble"
            elif source == "sim":
                replay = args.replay or profile.replay_path
                if replay is None:
                    raise ConfigError("--source sim needs a replay script: set sensor.replay in"
                                      f" {profile.path.name} or pass --replay SCRIPT")
                script = prepare_script(Path(replay).resolve(), args.data,
                                        sensor_cfg.data_subdir, Path(tmpdir))
                sim = Subprocess("edge-sim-myo", sim_myo_argv(
                    sensor_cfg, script, [*args.sim_myo_arg, *(["--loop"] if args.loop else [])]))
                helpers.append(sim)
                if use_robots and profile.robots.simulate:
                    # Simulated robots stay on this machine unless the caller said otherwise
                    # (the variable's name differs between Humble and later distros).
                    for key, value in ros_distro.localhost_discovery_env(distro).items():
                        os.environ.setdefault(key, value)
                    robot_stats = args.sim_robot_stats or Path(tmpdir) / "robots.json"
                    robots_sim = _start_sim_robots(profile, robot_stats)
                    helpers.append(robots_sim)

            sink: Any
            if use_robots:
                try:
                    from drivers.ros.node import EdgeRosNode
                except ImportError as exc:
                    raise DeviceError(f"the ROS 2 node cannot load ({exc}); install the ros"
                                      " extra or run with --no-robots") from None
                # Started while the simulators start, so rclpy's start overlaps theirs: with
                # the discovery profile's short announcements the node finds the robots
                # whenever they come up (profiles/reports/dev-2core-startup.md).
                node = EdgeRosNode(node_config(profile.robots, profile.topics))
                node.start()
                trace.mark("ros_node_started")
            if sim is not None:
                served = sim.wait_line("READY", SIM_READY_TIMEOUT_S)
                trace.mark("armband_sim_ready")
                transport_args = {"hci": served.replace("tcp-server:", "tcp-client:", 1)}
                backend = "bumble"
            if not use_robots:
                sink = NullSink()
            else:
                if robots_sim is not None:
                    robots_sim.wait_line("READY", ROBOTS_READY_TIMEOUT_S)
                    trace.mark("robots_sim_ready")
                node.wait_for_robots(timeout_s=ROBOTS_READY_TIMEOUT_S)
                trace.mark("robots_discovered")
                sink = RosSink(node, profile.arm.step_limits())
                if locate_hand is not None:
                    # The task moves the arm; the gestures (and the hand) only feed it.
                    task_runner = TaskRunner(fetch_task(profile, node.config.arm_limits), node)
                    sink = TaskSink(task_runner, sink, locate_hand)

            acquisition: Acquisition
            if ring is not None:
                from drivers.myo.transport import make_transport

                # The armband is picked by its address or name, real or simulated alike.
                transport_args.update(address=sensor_cfg.address or None,
                                      name=sensor_cfg.name or None)
                driver = sensor_factory(sensor_cfg.kind)(
                    sensor_cfg, transport=make_transport(backend, **transport_args), ring=ring)
                acquisition = RingWindows(
                    ring, window=model.window, stride=profile.pipeline.stride,
                    reset_after_ns=sensor_cfg.silence_reset_ms * 1_000_000)
            else:
                driver, acquisition = _frame_sensor(profile, args.data)
            if args.record is not None:
                recorder = _open_recording(args, profile, model, ring, acquisition, sys.argv)
                if node is not None:
                    node.publish_listeners.append(recorder.on_published)
            t0 = time.monotonic_ns()
            reporter = Reporter(sys.stdout, events, args.quiet, t0)
            if node is not None:
                driver.add_state_listener(lambda old, new: node.set_sensor_link(new))
            driver.add_state_listener(reporter.on_sensor_state)
            detector = getattr(model.classifier, "detector", None)
            if detector is not None:  # model.orientation = "auto"
                detector.on_change = reporter.on_orientation
            adapter = getattr(model.classifier, "adapter", None)
            if adapter is not None:  # model.adaptation
                adapter.on_adapted = reporter.on_adaptation
            if detector is not None or adapter is not None:
                driver.add_state_listener(partial(_recheck_wearer, model.classifier))
            if args.view is not None:
                view = _start_view(args.view, profile, model, ring, driver, node, t0)
                sink = ViewSink(sink, view[0])
            if sentences is not None:
                sink = sentence_out = sentence_sink(sink, sentences, profile, reporter, node)
            if recorder is not None:
                sink = BesideSinks(sink, [recorder])
            on_decision = _first_decision_traced(reporter, trace, args.startup_trace)
            if task_runner is not None:
                task_runner.on_event = reporter.on_task
                task_runner.start()
            pipeline = Pipeline(
                acquisition, model.classifier, DecisionLayer(decision_cfg), mapper, sink,
                queue_depth=profile.pipeline.queue_depth, threads=profile.pipeline.threads,
                join_timeout_s=profile.pipeline.join_timeout_s,
                on_decision=on_decision, on_refused=reporter.on_refused,
            )
            if profile.device.realtime_priority:
                # After the simulators started (they keep normal scheduling), before the
                # pipeline's and the sensor's threads (they inherit it).
                moved = use_realtime(profile.device.realtime_priority)
                print(f"scheduling: SCHED_FIFO priority {profile.device.realtime_priority} for"
                      f" the runtime's {moved} threads and those it starts", flush=True)
            pipeline.start()
            try:
                driver.start(timeout_s=sensor_cfg.connect_timeout_s)
            except GestureEdgeError:
                driver_stopped = True  # a failed start has stopped the driver already
                raise
            trace.mark("sensor_streaming")
            try:
                status = _supervise(args, pipeline, driver, node, sim, model.description,
                                    reporter, distro)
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
            extra: dict[str, Any] = {}
            steps: list[tuple[str, Any]] = []
            if driver is not None and not driver_stopped:
                steps.append((f"{sensor_cfg.kind} sensor stop", driver.stop))
            if pipeline is not None:
                steps.append(("pipeline stop", lambda: alive.extend(pipeline.stop(drain=True))))
            if sentence_out is not None:
                # A sentence still open is reported (never acted on: the run is stopping);
                # not while a pipeline thread that did not stop may still be using the layer.
                steps.append(("sentence finish", lambda: None if alive else sentence_out.finish(
                    time.monotonic_ns(), act=False)))
            if view is not None:
                steps.append(("view stop", lambda: None if stop_view(*view)
                              else alive.append("edge-view")))
            if task_runner is not None:
                steps.append(("task runner stop", task_runner.close))
            if node is not None:
                steps.append(("ROS node close", node.close))
            if recorder is not None:
                # After the node: its last stop messages go into the file too.
                steps.append(("recording close", lambda: _close_recording(
                    recorder, pipeline, driver, extra)))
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
        extra["model"] = model.description
        extra["start-up"] = trace.describe("first_decision")
        run_summary = getattr(model.classifier, "run_summary", None)
        if callable(run_summary):  # a recogniser that says what ran (the fusion's members)
            extra["recogniser"] = run_summary()
        if driver is not None and armband:
            s = driver.stats()
            extra["sensor"] = (f"{s.get('samples', 0)} samples, lost notifications "
                               f"{s.get('lost_notifications', 0)}, reconnects "
                               f"{s.get('reconnects', 0)}, state {s.get('state')}, address"
                               f" {s.get('address')}")
        elif driver is not None:
            s = driver.stats()
            extra["sensor"] = ", ".join(f"{k} {s.get(k)}" for k in FRAME_DIAGNOSTICS)
        if node is not None:
            extra["ros"] = ros_distro.describe()
            extra["ros discovery"] = discovery
            extra["robots"] = node.counts()
        if robot_stats is not None:
            extra["simulated robots"] = describe_sim_robots(robot_stats)
        if view is not None:
            extra["view"] = view[0].describe()
        if alive:
            extra["threads not stopped"] = alive
        if "recording" in extra:
            extra["recording"] = extra.pop("recording")  # last, after what it recorded
        sys.stdout.write(reporter.summary(pipeline.stats.as_dict(), extra))
        sys.stdout.flush()
    return status


def _task_hand_locator(profile: Profile, model: ModelInfo,
                       no_robots: bool) -> HandLocator | None:
    """The hand locator of a profile with a ``[task]`` (None without one); ``ConfigError``
    when the task cannot run: no arm and gripper, ``--no-robots``, no camera calibration, or
    a model that finds no hand."""
    task = profile.task
    if task is None:
        return None
    targets = profile.robots.targets
    if no_robots or "ur3" not in targets or "gripper" not in targets:
        raise ConfigError(
            f"{profile.path.name}: [task] fetches objects with the UR3 and its gripper; it needs"
            f" robots.targets with 'ur3' and 'gripper' (has {list(targets)})"
            + (" and cannot run with --no-robots" if no_robots else ""))
    size = (getattr(profile.sensor, "width", 0), getattr(profile.sensor, "height", 0))
    if profile.sensor.kind != "camera" or not all(size):
        raise ConfigError(f"{profile.path.name}: [task] finds the hand in camera frames; the"
                          f" sensor is {profile.sensor.kind!r}")
    return HandLocator(model.classifier, profile.resolve(task.calibration), size,
                       task.palm_width_m)


def _start_view(port: int, profile: Profile, model: ModelInfo, ring: SampleRing | None,
                driver: Sensor, node: Any, t0_ns: int) -> tuple[LiveView, RerunLogger]:
    """The live view (``app.view``) of this run: the ring or the camera's slot, the model,
    and the node's joints."""
    return start_view(port, labels=model.labels, window=model.window,
                      rate_hz=float(getattr(profile.sensor, "rate_hz", 0.0)), ring=ring,
                      frames=None if ring is not None else getattr(driver, "slot", None),
                      recogniser=model.classifier, node=node, t0_ns=t0_ns)


def _check_record(path: Path) -> None:
    """``ConfigError`` when ``--record`` cannot write ``path`` or the record extra is missing."""
    try:
        import mcap  # noqa: F401
        import mcap_ros2  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"--record needs the mcap packages ({exc}); install the record"
                          " extra: pip install '.[record]'") from None
    folder = path.resolve().parent
    if path.is_dir() or not folder.is_dir() or not os.access(folder, os.W_OK):
        raise ConfigError(f"--record {path}: cannot write a file there (a folder, or its folder"
                          f" {folder} is missing or read-only); give a writable FILE.mcap")


def _open_recording(args: argparse.Namespace, profile: Profile, model: ModelInfo,
                    ring: SampleRing | None, acquisition: Acquisition, argv: list[str]) -> Any:
    """The ``--record`` recorder of the sensor's ring or frame slot, its file open and its
    writer thread running."""
    from app.recording import McapRecorder, run_metadata

    slot = acquisition.slot if isinstance(acquisition, LatestFrames) else None
    recorder = McapRecorder(args.record, run_metadata(
        profile, model=model.description, window=model.window, labels=model.labels,
        argv=argv), ring=ring, slot=slot, frame_id=str(profile.sensor.kind),
        # A camera section's color is a str enum ("rgb" | "bgr"); the Myo has none.
        rgb=getattr(profile.sensor, "color", "rgb") == "rgb")
    recorder.start()
    return recorder


def _close_recording(recorder: Any, pipeline: Pipeline | None, driver: Sensor | None,
                     extra: dict[str, Any]) -> None:
    """Close the ``--record`` file with the run's counters; its line goes into the summary."""
    if pipeline is not None:
        recorder.final_stats["pipeline"] = json.dumps(pipeline.stats.as_dict())
    if driver is not None:
        recorder.final_stats["sensor"] = json.dumps(driver.stats(), default=str)
    stats = recorder.close()
    extra["recording"] = stats.line()


def _first_decision_traced(reporter: Reporter, trace: StartupTrace, out: Path | None) -> Any:
    """``reporter.on_decision``, and at the first decision: mark it in ``trace`` and, with
    ``--startup-trace``, write the trace there (the transmission thread calls it)."""
    first = True

    def on_decision(decision: Decision) -> None:
        nonlocal first
        if first:
            first = False
            trace.mark("first_decision")
            if out is not None:
                trace.write(out)
        reporter.on_decision(decision)

    return on_decision


def _start_sim_robots(profile: Profile, stats: Path) -> Subprocess:
    """``edge-sim-robots`` for the profile's targets, writing its records to ``stats``."""
    # Simulated robots stay on this machine unless the caller said otherwise.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return Subprocess("edge-sim-robots", sim_robots_argv(profile, stats))


def _frame_sensor(profile: Profile, data_root: Path | None) -> tuple[Sensor, LatestFrames]:
    """The profile's frame sensor (the camera: ``drivers.camera``) from the sensor registry,
    and the acquisition that reads its latest-frame slot. Builds only; nothing is opened."""
    cfg = profile.sensor
    kwargs: dict[str, Any] = {}
    if cfg.kind == "camera":
        # A relative replay resolves against the profile; --data replaces the script's root.
        kwargs = {"base_dir": profile.path.parent, "data_root": data_root}
    sensor = sensor_factory(cfg.kind)(cfg, **kwargs)
    slot = getattr(sensor, "slot", None)
    if not isinstance(slot, LatestFrame):
        raise ConfigError(f"sensor kind {cfg.kind!r} has no latest-frame slot; edge-run reads"
                          " frame sensors through one (edge.frames.LatestFrame)")
    return sensor, LatestFrames(slot, max_age_ms=cfg.max_age_ms,
                                reset_after_ns=cfg.silence_reset_ms * 1_000_000)


def _shutdown(steps: list[tuple[str, Any]]) -> None:
    """Run every step; a failing step is reported on stderr and does not skip the others."""
    for what, step in steps:
        try:
            step()
        except Exception as exc:  # reported, and shutdown goes on: the robots must stop
            print(f"edge-run: warning: {what} failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr)


def _recheck_wearer(recogniser: Any, old: SensorState, new: SensorState) -> None:
    """The armband link is back (it may have been taken off and put on another way, or by
    someone else): the orientation detector and the adaptation start over at their next
    window."""
    if new == SensorState.STREAMING and old in (SensorState.CONNECTING,
                                                SensorState.DISCONNECTED):
        for name in ("reset_orientation", "reset_adaptation"):
            reset = getattr(recogniser, name, None)
            if callable(reset):
                reset()   # the detector's is a no-op before the first active window


def orientation_status(pipeline: Pipeline) -> dict[str, Any]:
    """The armband orientation detector's state for the diagnostics (none without one)."""
    detector = getattr(pipeline.recogniser, "detector", None)
    if detector is None:
        return {}
    d = detector.diagnostics()
    return {"orientation": d["orientation"]["label"], "orientation_decided": d["decided"],
            "orientation_settled": d["settled"], "orientation_active_windows":
            d["active_windows"], "orientation_changes": d["changes"],
            "orientation_resets": d["resets"]}


def adaptation_status(pipeline: Pipeline) -> dict[str, Any]:
    """The unlabelled adaptation's state for the diagnostics (none without one)."""
    adapter = getattr(pipeline.recogniser, "adapter", None)
    if adapter is None:
        return {}
    d = adapter.diagnostics()
    return {"adaptation": d["method"], "adaptation_done": d["adapted"],
            "adaptation_collected_s": d["collected_s"], "adaptation_restarts": d["resets"]}


def _supervise(args: argparse.Namespace, pipeline: Pipeline, driver: Sensor, node: Any,
               sim: Subprocess | None, model: str, reporter: Reporter,
               distro: str | None = None) -> int:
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
        elif sim is None and ended_at is None and getattr(driver, "ended", False):
            ended_at = now  # a non-looping camera replay (or video file) played its last frame
        if ended_at is not None and now - ended_at >= END_TAIL_S:
            return 0
        if node is not None and now - last_diag >= 1.0:
            last_diag = now
            stats = pipeline.stats
            link = driver.stats()
            keys = SENSOR_DIAGNOSTICS if "samples" in link else FRAME_DIAGNOSTICS
            node.publish_diagnostics(
                sensor_link=driver.state,
                drops={k: q.dropped for k, q in pipeline.queues.items()},
                latency_ms=reporter.recent_latency_ms(), model=model,
                extra={"decisions": stats.decisions, "commands": stats.commands,
                       "ros_distro": distro or "unknown", **orientation_status(pipeline),
                       **adaptation_status(pipeline)},
                sensor={k: link.get(k) for k in keys},
            )
        time.sleep(0.05)


if __name__ == "__main__":
    sys.exit(main())
