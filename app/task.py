"""The fetch-and-deliver task (``edge.task``) carried over the ROS node.

``TaskRunner`` ticks a ``FetchTask`` at ``TICK_HZ`` in a thread of its own (``task-runner``):
each tick it reads the UR3's joints and the gripper's last goal from the node
(``drivers.ros.node.EdgeRosNode``: ``joint_positions``, ``gripper_status``), sends the command
the task asks for through ``publish`` (so every step goes through the node's supervisor, its
limits and its refusals, as a gesture's command does) and answers the task with the outcome,
and publishes every task event as JSON (``"type": "task"``) on the events topic. While the arm
works, each tick is the node's heartbeat: the task, not a gesture stream, is then what decides
the arm's motion, and a runner that stops ticking lets the node's watchdog hold the arm.

Observations (the recogniser's label, the hand's position in the base frame) come in through
``observe`` from any thread; ``TaskSink`` is the pipeline's sink that hands them on.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.launch import ROBOTS_READY_TIMEOUT_S, Subprocess, sim_robots_argv
from drivers.ros.config import node_config
from edge.decision import Decision
from edge.errors import ConfigError, DeviceError
from edge.handpose import hand_pose
from edge.task import FetchTask, GripperFeedback, TaskEvent, TaskPlanner, TaskSettings

#: The task's tick rate: a step of the node's shortest 0.1 s is seen arriving within 20 ms,
#: and the node's /joint_states reader holds the newest of the UR3's 125 Hz samples.
TICK_HZ = 50.0


def task_planner(settings: TaskSettings, step_limits: Any, arm_limits: Any) -> TaskPlanner:
    """The planner for a profile's ``[task]``: its ``[arm]`` step limits tightened to the node's
    (``ArmLimits``: step limit, position margin) and the node's shortest step duration."""
    limits = step_limits.within(arm_limits.max_step_rad, arm_limits.position_margin_rad)
    return TaskPlanner(settings, limits, arm_limits.min_duration_s)


def fetch_task(profile: Any, arm_limits: Any) -> FetchTask:
    """The profile's task; ``ConfigError`` when it has no ``[task]`` table."""
    if profile.task is None:
        raise ConfigError(f"profile {profile.path.name} has no [task] table; see"
                          " profiles/dev-camera-task.toml")
    return FetchTask(profile.task, task_planner(profile.task, profile.arm.step_limits(),
                                                arm_limits))


def gripper_feedback(status: Mapping[str, Any]) -> GripperFeedback | None:
    """The task's view of ``EdgeRosNode.gripper_status()``: None before the first goal; done
    when the goal has a result or was not accepted. Failed when not accepted, or when it ended
    neither at its position nor stalled on an object (the driver aborted or cancelled it)."""
    if "t_sent_ns" not in status:
        return None
    result = status.get("result")
    if status.get("accepted") is False:
        return GripperFeedback(int(status["t_sent_ns"]), True, "goal rejected", failed=True)
    if result is None:
        return GripperFeedback(int(status["t_sent_ns"]), False)
    detail = (f"at {result['position']:.3f} rad, reached_goal {result['reached_goal']},"
              f" stalled {result['stalled']}")
    failed = not (result["reached_goal"] or result["stalled"])
    return GripperFeedback(int(status["t_sent_ns"]), True, detail, failed=failed)


@contextlib.contextmanager
def simulated_cell(profile: Any, stats: Path | None,
                   sim_args: Sequence[str] = ()) -> Iterator[Any]:
    """The profile's simulated robots (``edge-sim-robots``, one process each, ``sim_args``
    added) and a started ``EdgeRosNode`` that has heard from every one of them.

    Blocks until then, at most ``ROBOTS_READY_TIMEOUT_S`` twice (``DeviceTimeoutError``). On
    exit the node closes (stopping the robots), then the simulators (up to 10 s each way),
    which write ``stats`` as they end.
    """
    from drivers.ros.node import EdgeRosNode

    robots = Subprocess("edge-sim-robots", [*sim_robots_argv(profile, stats), *sim_args])
    node = EdgeRosNode(node_config(profile.robots, profile.topics))
    try:
        node.start()
        robots.wait_line("READY", ROBOTS_READY_TIMEOUT_S)
        node.wait_for_robots(timeout_s=ROBOTS_READY_TIMEOUT_S)
        yield node
    finally:
        node.close()
        robots.close(timeout_s=10.0)


class TaskRunner:
    """Ticks ``task`` over ``node`` (an ``EdgeRosNode`` or anything with its ``publish``,
    ``joint_positions``, ``gripper_status``, ``heartbeat``, ``report_event`` and ``stop``).

    ``start`` starts the thread; ``close`` stops it (a bounded join, ``join_timeout_s``).
    ``on_event`` is called with each event (from the runner's thread; it must not block).
    A failure inside a tick stops the robots and the runner and is kept in ``failure``.
    """

    def __init__(self, task: FetchTask, node: Any, *, rate_hz: float = TICK_HZ,
                 clock: Callable[[], int] = time.monotonic_ns,
                 on_event: Callable[[TaskEvent], None] | None = None,
                 join_timeout_s: float = 2.0) -> None:
        self.task = task
        self.node = node
        self.period_s = 1.0 / rate_hz
        self.clock = clock
        self.on_event = on_event
        self.join_timeout_s = join_timeout_s
        self.failure: BaseException | None = None
        self._lock = threading.Lock()  # the task is not thread-safe: observe vs tick
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        #: How long each tick's task logic took (ns; planning a delivery is the longest), the
        #: newest ones; read them after ``close``.
        self.tick_ns: deque[int] = deque(maxlen=100_000)

    def __enter__(self) -> TaskRunner:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def observe(self, label: str | None, hand: Sequence[float] | None,
                t_ns: int | None = None) -> None:
        """One recogniser result (any thread; never blocks longer than a tick)."""
        with self._lock:
            self.task.observe(label, hand, self.clock() if t_ns is None else t_ns)

    def reset(self) -> None:
        with self._lock:
            self.task.reset(self.clock())

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="task-runner", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(self.join_timeout_s)
            if self._thread.is_alive():
                raise DeviceError(f"the task runner did not stop within {self.join_timeout_s} s")

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._done.is_set():
            try:
                self.tick_once()
            except Exception as exc:  # a bug must not leave the arm moving unattended
                self.failure = exc
                self.node.stop(f"task runner failed: {type(exc).__name__}: {exc}")
                return
            next_t += self.period_s
            self._done.wait(max(0.0, next_t - time.monotonic()))

    def tick_once(self) -> None:
        """One tick: the task's command to the node, its outcome back, its events out."""
        joints = self.node.joint_positions
        gripper = gripper_feedback(self.node.gripper_status())
        with self._lock:
            now = self.clock()
            t0 = time.perf_counter_ns()
            tick = self.task.tick(now, joints, gripper)
            self.tick_ns.append(time.perf_counter_ns() - t0)
            if tick.command is not None:
                outcome = self.node.publish(tick.command)
                self.task.outcome(outcome.status, outcome.detail, self.clock())
            elif self.task.busy:
                self.node.heartbeat()
            events = [*tick.events, *self.task.take_events()]
        for event in events:
            self.node.report_event(event.to_json())
            if self.on_event is not None:
                self.on_event(event)


class HandLocator:
    """The hand's position in the robot base frame from a hand recogniser's newest hand.

    ``recogniser.last_hand`` is the hand of the newest frame (``edge.hand_models`` keeps the
    pair (frame, hand), ``edge.image_models`` the hand alone; None: no hand in view). Its
    landmarks are undistorted with the calibration's distortion, then ``edge.handpose.
    hand_pose`` (palm width, the calibration's intrinsics scaled to ``frame_size``) through the
    calibration's camera-to-base transform. Never blocks (about 0.1 ms).
    """

    def __init__(self, recogniser: Any, calibration: Path, frame_size: tuple[int, int],
                 palm_width_m: float) -> None:
        if not hasattr(recogniser, "last_hand"):
            raise ConfigError(
                f"the task needs the hand's position, and the model's recogniser"
                f" ({type(recogniser).__name__}) finds no hand; use a hand-landmark model"
                " (models/hand-shape)")
        # OpenCV (and edge.handeye, which needs it) only for a task: an EMG run never loads it.
        from edge.handeye import load_calibration

        intrinsics, self.dist, self.base_T_camera = load_calibration(calibration)
        self.intrinsics = intrinsics.scaled(*frame_size)
        self.recogniser = recogniser
        self.palm_width_m = palm_width_m

    def __call__(self, decision: Decision | None = None) -> np.ndarray | None:
        found = self.recogniser.last_hand
        hand = found[1] if isinstance(found, tuple) else found
        if hand is None:
            return None
        import cv2

        landmarks = np.array(hand.landmarks, dtype=np.float64)
        k = self.intrinsics.matrix
        landmarks[:, :2] = cv2.undistortPoints(
            landmarks[:, None, :2], k, self.dist, P=k).reshape(-1, 2)
        try:
            pose = hand_pose(landmarks, self.intrinsics, handedness=hand.handedness,
                             palm_width_m=self.palm_width_m, base_from_camera=self.base_T_camera)
        except ValueError:  # a palm seen edge-on or too small to measure: no position
            return None
        return np.asarray(pose.position)


class TaskSink:
    """The pipeline's sink for a task: each decision's accepted gesture (``Decision.accepted``:
    voted over the decision window and above the threshold, not one frame's best class), with
    the hand's position ``hand_of(decision)`` gives (base frame, m; None when no hand is
    seen), to the runner; the decision itself on to ``inner`` (which reports it and keeps the
    node's watchdog fed)."""

    def __init__(self, runner: TaskRunner, inner: Any,
                 hand_of: Callable[[Decision], Sequence[float] | None]) -> None:
        self.runner = runner
        self.inner = inner
        self.hand_of = hand_of

    def send(self, decision: Decision) -> None:
        self.runner.observe(decision.accepted, self.hand_of(decision), decision.t_ns)
        self.inner.send(decision)


class GestureFeed:
    """Reports gestures and a hand position to a ``TaskRunner`` at ``fps``, as a recogniser
    of a camera at that rate would, from a thread of its own (``gesture-feed``).

    ``show(label, hand)`` reports that pair on every frame from now on; ``play(labels, hand,
    then)`` reports one label of ``labels`` a frame, then ``then`` (a label) from the end on.
    For the trials command and the tests: the runner cannot tell it from ``TaskSink``.
    """

    def __init__(self, runner: TaskRunner, fps: float = 30.0) -> None:
        self.runner = runner
        self.period_s = 1.0 / fps
        self._lock = threading.Lock()
        self._script: list[str | None] = []
        self._label: str | None = None
        self._hand: Sequence[float] | None = None
        self._done = threading.Event()
        self._played = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gesture-feed", daemon=True)

    def __enter__(self) -> GestureFeed:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(2.0)

    def show(self, label: str | None, hand: Sequence[float] | None) -> None:
        with self._lock:
            self._script, self._label, self._hand = [], label, hand

    def play(self, labels: Sequence[str | None], hand: Sequence[float] | None,
             then: str | None = None) -> None:
        with self._lock:
            self._script, self._label, self._hand = list(labels), then, hand
            self._played.clear()

    def wait_played(self, timeout_s: float) -> bool:
        """Block until the last ``play``'s labels are all out (at most ``timeout_s``)."""
        return self._played.wait(timeout_s)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._done.is_set():
            with self._lock:
                label = self._script.pop(0) if self._script else self._label
                if not self._script:
                    self._played.set()
                hand = self._hand
            self.runner.observe(label, hand)
            next_t += self.period_s
            self._done.wait(max(0.0, next_t - time.monotonic()))
