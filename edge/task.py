"""The fetch-and-deliver task (issue 18 section 3): a gesture names an object, the UR3 fetches it
and puts it in the hand that asked.

Stages, as the paper's five (``Stage``): ``idle`` -> ``recognised`` (a gesture of the profile's
table, which names the object) -> ``wait`` (the same gesture held for ``dwell_s``; a gap longer
than ``max_gap_s`` cancels) -> ``grasp`` (above the object's pick position, straight down,
close the gripper, straight up) -> ``deliver`` (above the hand's position in the base frame,
straight down to ``hand_clearance_m`` above it, open the gripper, straight up) -> ``home``
(back to the home pose) -> ``idle``.

Every motion is a path of small steps (``TaskPlanner``): Cartesian straight lines of the tool
centre point (TCP) with the home pose's orientation (the tool points down, so every approach is
from above), or joint-space interpolation to the home pose. Each step is a ``JointTarget``
through the same IK and joint limits as a Cartesian gesture step (``edge.kinematics.
pose_target``, inside the node's own step limit and position margin), and each moves the TCP at
most ``step_m``: the node gives a step at least its minimum duration and moves along a cubic
with zero end velocities, whose peak is ``CUBIC_PEAK_FACTOR`` times its mean, so the TCP's
peak speed stays below ``max_speed_m_s`` (0.5 m/s, the paper's bound) with a margin.

Reliability: the whole path of a delivery (grasp and the hand's delivery point) is planned when
the gesture is confirmed, before anything moves; a target out of reach or outside a limit is a
``refused`` event and nothing moves. The delivery is planned again, from where the arm is, with
the hand's newest position when the deliver stage starts. Once moving, a step the node does not
send as asked (refused or clamped), a step not reached in ``move_timeout_s``, a gripper that
does not answer in ``grip_timeout_s`` or a hand not seen for ``hand_wait_s`` aborts: a ``Stop``
(the arm holds where it is, the gripper is left as it is, so an object held stays held) and the
``aborted`` stage, which only ``reset`` leaves. No move is ever replaced by another one.

Pure logic with the clock passed in (``t_ns``, monotonic nanoseconds): no I/O, no threads, no
ROS; ``app.task.TaskRunner`` carries it over the ROS node. Not thread-safe: one owner calls it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.commands import Command, GripperCommand, JointTarget, Stop, command_to_dict
from edge.config import build
from edge.config import require as _require
from edge.errors import ConfigError, SafetyError
from edge.kinematics import CUBIC_PEAK_FACTOR, StepLimits, forward, pose_target

Joints = tuple[float, float, float, float, float, float]
NS_PER_S = 1_000_000_000

#: The paper's bound on the end effector's speed while it works next to a person (m/s).
MAX_TCP_SPEED_M_S = 0.5
#: The step length leaves this fraction of the speed bound unused: the TCP's speed within a
#: step varies with the arm's Jacobian, which the cubic's peak factor does not see.
SPEED_MARGIN = 0.8
#: The TCP's path within one joint-space step is measured on this many sub-chords.
ARC_SAMPLES = 8
#: The home pose's tool axis may lean this far from straight down (the approach is vertical).
MAX_TOOL_TILT_DEG = 5.0

#: The paper's table (closed fist -> bowl, index finger -> banana, waving -> can, beckoning ->
#: cup), spelled with this project's labels; the profile's [task.objects] is what is used.
PAPER_OBJECTS = {"fist": "bowl", "pointing": "banana", "waving": "can", "beckoning": "cup"}


class Stage(str, enum.Enum):
    """A stage of the task. A ``str`` enum, so ``stage == "grasp"`` also holds."""

    IDLE = "idle"
    RECOGNISED = "recognised"
    WAIT = "wait"
    GRASP = "grasp"
    DELIVER = "deliver"
    HOME = "home"
    ABORTED = "aborted"


@dataclass(frozen=True)
class TaskObject:
    """An object the task fetches: its name and the TCP position it is grasped at (base, m)."""

    name: str
    pick: tuple[float, ...]

    def __post_init__(self) -> None:
        _require("name", bool(self.name), self.name, "a non-empty object name")
        _require("pick", len(self.pick) == 3, list(self.pick),
                 "[x, y, z] in metres, the TCP position in the robot base frame")


@dataclass(frozen=True)
class TaskSettings:
    """The profile's ``[task]`` table; every default says why."""

    #: gesture label -> object; any label of any recogniser (static or dynamic gestures).
    objects: dict[str, TaskObject]
    #: The home pose (degrees, UR3 joint order); its tool orientation is every target's.
    home_deg: tuple[float, ...]
    #: The gesture must be held this long before the arm moves: a gesture passing by (or one
    #: misread frame) must not send the arm across the cell.
    dwell_s: float = 1.0
    #: A gesture not seen for longer than this during the dwell cancels it (a few frames of a
    #: lost hand are tolerated, a change of mind is not).
    max_gap_s: float = 0.4
    # Where the tool goes (m): approach_m above the pick position and above the delivery
    # point first, so the last approach_m is a straight vertical descent (the paper's approach
    # from above); the TCP stops hand_clearance_m above the hand's centre (the object goes into
    # the hand, the gripper never touches it); tool_length_m is the flange to the TCP along the
    # tool axis (a Robotiq 2F-85's fingertips are about 0.15 m out).
    approach_m: float = 0.10
    hand_clearance_m: float = 0.08
    tool_length_m: float = 0.15
    #: End-effector speed bound (m/s); the paper's 0.5 m/s at most.
    max_speed_m_s: float = MAX_TCP_SPEED_M_S
    # Timeouts that abort (the arm stopped, the node held it; a Robotiq closes in under 1 s;
    # a hand position older than hand_max_age_s is not where the hand is, and the deliver
    # stage waits hand_wait_s for a fresh one).
    move_timeout_s: float = 5.0
    grip_timeout_s: float = 3.0
    hand_max_age_s: float = 0.5
    hand_wait_s: float = 5.0
    # A step is reached when every joint is within this of its target (the simulated and the
    # real controller settle to well under a milliradian).
    settle_rad: float = 0.002
    #: Labels that abort the task at any stage (a stop gesture).
    abort_labels: tuple[str, ...] = ()
    # Where the hand is (edge-run): the camera calibration edge-calibrate-camera wrote
    # (relative to the profile's folder) and the user's palm width (index to little finger
    # base; the distance to the hand is proportional to it, edge.handpose).
    calibration: str = "camera-calibration.json"
    palm_width_m: float = 0.08

    def __post_init__(self) -> None:
        _require("task.objects", bool(self.objects), self.objects,
                 "a table of gesture label -> { name = ..., pick = [x, y, z] }")
        _require("task.home_deg", len(self.home_deg) == 6, list(self.home_deg),
                 "six joint angles in degrees (UR3 joint order)")
        _require("task.dwell_s", 0.0 <= self.dwell_s <= 10.0, self.dwell_s, "0 .. 10 s")
        _require("task.max_gap_s", 0.0 < self.max_gap_s <= 5.0, self.max_gap_s, "0 .. 5 s")
        _require("task.approach_m", 0.02 <= self.approach_m <= 0.3, self.approach_m,
                 "0.02 .. 0.3 m")
        _require("task.hand_clearance_m", 0.03 <= self.hand_clearance_m <= 0.3,
                 self.hand_clearance_m, "0.03 .. 0.3 m (never on the hand)")
        _require("task.tool_length_m", 0.0 <= self.tool_length_m <= 0.3, self.tool_length_m,
                 "0 .. 0.3 m")
        # Never faster than the paper's bound near a person, whatever a profile says.
        _require("task.max_speed_m_s", 0.01 <= self.max_speed_m_s <= MAX_TCP_SPEED_M_S,
                 self.max_speed_m_s, f"0.01 .. {MAX_TCP_SPEED_M_S} m/s")
        for name in ("move_timeout_s", "grip_timeout_s", "hand_max_age_s", "hand_wait_s"):
            value = getattr(self, name)
            _require(f"task.{name}", 0.0 < value <= 60.0, value, "0 .. 60 s")
        _require("task.palm_width_m", 0.04 <= self.palm_width_m <= 0.15, self.palm_width_m,
                 "0.04 .. 0.15 m (an adult's is about 0.07 .. 0.09 m)")
        _require("task.settle_rad", 1e-4 <= self.settle_rad <= 0.05, self.settle_rad,
                 "0.0001 .. 0.05 rad")
        clash = sorted(set(self.abort_labels) & set(self.objects))
        _require("task.abort_labels", not clash, list(self.abort_labels),
                 f"labels that name no object (these do: {clash})")
        home = forward(self.home)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, -float(home[2, 2])))))
        if tilt > MAX_TOOL_TILT_DEG:
            raise ConfigError(
                f"task.home_deg = {list(self.home_deg)} points the tool {tilt:.1f} deg away"
                f" from straight down (at most {MAX_TOOL_TILT_DEG:g} deg): every approach is"
                " vertical with the home pose's orientation; choose a home with the tool down,"
                " e.g. [0, -90, 90, -90, -90, 0]")

    @property
    def home(self) -> Joints:
        return tuple(math.radians(v) for v in self.home_deg)  # type: ignore[return-value]


def task_settings_from_dict(table: Any) -> TaskSettings:
    """Build ``[task]``; ``ConfigError`` naming the field (``task.objects.<label>.pick``)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"[task] must be a table, got {table!r}")
    rest = dict(table)
    raw = rest.pop("objects", None)
    if not isinstance(raw, Mapping) or not raw:
        raise ConfigError(f"task.objects = {raw!r} is not allowed; allowed: a table of gesture"
                          ' label -> { name = "bowl", pick = [x, y, z] } (metres, base frame)')
    objects = {}
    for label, entry in raw.items():
        try:
            objects[str(label)] = build(f"task.objects.{label}", TaskObject, entry)
        except ConfigError as exc:
            text = str(exc)
            if not text.startswith("task."):  # TaskObject's own checks name the bare field
                text = f"task.objects.{label}.{text}"
            raise ConfigError(text) from None
    # The objects are built: edge.config keeps a dict field's values as they are.
    settings: TaskSettings = build("task", TaskSettings, {**rest, "objects": objects})
    return settings


# ---- paths ---------------------------------------------------------------------------------


class TaskPlanner:
    """Paths of small, speed-bounded steps through the IK and the joint limits.

    ``step_limits`` are the Cartesian steps' (``ArmConfig.step_limits()`` tightened to the
    node's with ``StepLimits.within``); ``min_step_duration_s`` is the shortest trajectory the
    node sends (``ArmLimits.min_duration_s``). Each step moves the TCP at most ``step_m``.
    """

    def __init__(self, settings: TaskSettings, step_limits: StepLimits,
                 min_step_duration_s: float) -> None:
        if not min_step_duration_s > 0:
            raise ConfigError(f"min_step_duration_s = {min_step_duration_s!r}: need > 0 s")
        self.settings = settings
        self.limits = step_limits
        #: A step of this length done in the node's shortest time peaks at SPEED_MARGIN times
        #: the speed bound.
        self.step_m = (SPEED_MARGIN * settings.max_speed_m_s * min_step_duration_s
                       / CUBIC_PEAK_FACTOR)
        self.min_step_duration_s = min_step_duration_s
        # The home pose's orientation (tool down, checked on load) for every target.
        self.rotation = forward(settings.home)[:3, :3].copy()
        self._tool = settings.tool_length_m * self.rotation[:, 2]

    def tcp(self, q: Sequence[float]) -> np.ndarray:
        """The TCP position (base frame, m) at joints ``q``."""
        t = forward(tuple(q))
        return t[:3, 3] + self.settings.tool_length_m * t[:3, 2]

    def _flange_pose(self, tcp: np.ndarray) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = np.asarray(tcp, dtype=np.float64) - self._tool
        return pose

    def line(self, start: Joints, to: Sequence[float], what: str) -> list[Joints]:
        """Joint waypoints moving the TCP on a straight line from where it is at ``start`` to
        ``to`` (base frame, m), with the home orientation, ``step_m`` at most per step.

        Raises ``SafetyError`` ("<what> refused: ...") at the first step outside a limit.
        """
        a, b = self.tcp(start), np.asarray(to, dtype=np.float64)
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / self.step_m))
        q, out = start, []
        for k in range(1, n + 1):
            point = a + (b - a) * (k / n)
            label = f"{what} (TCP {np.round(point, 3).tolist()} m)"
            q = pose_target(q, self._flange_pose(point), self.limits, what=label).positions
            out.append(q)
        return out

    def joint_path(self, start: Joints, goal: Joints) -> list[Joints]:
        """Joint waypoints from ``start`` to ``goal`` by linear joint interpolation, each step
        within the joint step limit and moving the TCP at most ``step_m`` along its arc."""
        s, g = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        n = max(1, math.ceil(float(np.abs(g - s).max()) / self.limits.max_joint_delta_rad))
        while self._longest_arc(s, g, n) > self.step_m:
            n = math.ceil(n * self._longest_arc(s, g, n) / self.step_m) + 1
        return [tuple(float(v) for v in s + (g - s) * (k / n)) for k in range(1, n + 1)]  # type: ignore[misc]

    def _longest_arc(self, s: np.ndarray, g: np.ndarray, n: int) -> float:
        ts = np.linspace(0.0, 1.0, n * ARC_SAMPLES + 1)
        points = np.array([self.tcp(s + (g - s) * t) for t in ts])
        chords = np.linalg.norm(np.diff(points, axis=0), axis=1).reshape(n, ARC_SAMPLES)
        return float(chords.sum(axis=1).max())

    def grasp(self, start: Joints, pick: Sequence[float]) -> tuple[list[Joints], list[Joints],
                                                                   list[Joints]]:
        """(to above the pick position and down, ..., back up): the three legs of a grasp from
        ``start``, the first including the way home if ``start`` is elsewhere."""
        home = self.settings.home
        lead = self.joint_path(start, home) if _far(start, home, 1e-6) else []
        above = np.asarray(pick, dtype=np.float64) + [0.0, 0.0, self.settings.approach_m]
        q = lead[-1] if lead else start
        over = self.line(q, above, "above the object")
        down = self.line(over[-1], pick, "down to the object")
        up = self.line(down[-1], above, "up from the object")
        return lead + over, down, up

    def delivery(self, start: Joints, hand: Sequence[float]) -> tuple[list[Joints],
                                                                      list[Joints]]:
        """(to above the hand and down to the clearance, back up): the legs of a delivery."""
        s = self.settings
        release = np.asarray(hand, dtype=np.float64) + [0.0, 0.0, s.hand_clearance_m]
        above = release + [0.0, 0.0, s.approach_m]
        over = self.line(start, above, "above the hand")
        down = self.line(over[-1], release, "down to the hand")
        return over + down, self.line(down[-1], above, "up from the hand")

    def home_path(self, start: Joints) -> list[Joints]:
        """Back to the home pose: the TCP's straight line to home's, then the joints onto it."""
        home = self.settings.home
        path = self.line(start, self.tcp(home), "home")
        return path + (self.joint_path(path[-1], home) if _far(path[-1], home, 1e-6) else [])

    def peak_speed_m_s(self, start: Joints, path: Sequence[Joints]) -> float:
        """The bound this planner keeps: the largest step's TCP arc at the node's shortest step
        duration, times the cubic's peak factor (m/s)."""
        longest, q = 0.0, np.asarray(start, dtype=np.float64)
        for p in path:
            nxt = np.asarray(p, dtype=np.float64)
            longest = max(longest, self._longest_arc(q, nxt, 1))
            q = nxt
        return CUBIC_PEAK_FACTOR * longest / self.min_step_duration_s


def _far(a: Sequence[float], b: Sequence[float], tol: float) -> bool:
    return max(abs(x - y) for x, y in zip(a, b, strict=True)) > tol


# ---- the state machine ---------------------------------------------------------------------


@dataclass(frozen=True)
class TaskEvent:
    """Something the task did or refused, for the events topic and the log."""

    t_ns: int
    stage: Stage
    kind: str  # "stage", "refused", "aborted", "cancelled", "waiting", "done", "gripper"
    detail: str
    data: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"type": "task", "t_ns": self.t_ns, "stage": self.stage.value, "kind": self.kind,
                "detail": self.detail, **self.data}


@dataclass(frozen=True)
class GripperFeedback:
    """The node's record of its newest gripper goal: when it went out, and its result."""

    t_sent_ns: int
    done: bool
    detail: str = ""
    failed: bool = False  # the goal was not accepted: the gripper did not move


@dataclass(frozen=True)
class TaskTick:
    """What one ``tick`` asks for: at most one command to send now, and the events."""

    command: Command | None
    events: tuple[TaskEvent, ...]


@dataclass
class _Step:
    kind: str  # "move", "grip", "enter", "deliver" (plan the delivery now)
    value: Any = None
    sent_ns: int | None = None


@dataclass
class _Delivery:
    object: TaskObject
    label: str
    t_recognised_ns: int
    t_released_ns: int | None = None


class FetchTask:
    """The five stages over a ``TaskPlanner``; see the module docstring.

    ``observe`` gives it the recogniser's label and the hand's position (base frame, or None
    when no hand is seen) as they come; ``tick`` (at the caller's rate, 20-100 Hz) takes the
    arm's joints and the gripper's feedback and returns the command to send, which the caller
    sends and answers with ``outcome``.
    """

    def __init__(self, settings: TaskSettings, planner: TaskPlanner) -> None:
        self.settings = settings
        self.planner = planner
        self.stage = Stage.IDLE
        self._events: list[TaskEvent] = []
        self._steps: list[_Step] = []
        self._label: str | None = None
        self._t_started_ns = 0
        self._t_seen_ns = 0
        self._blocked: str | None = None  # refused: not again until it goes away
        self._hand: tuple[np.ndarray, int] | None = None
        self._waiting_for_hand_ns: int | None = None
        self._delivery: _Delivery | None = None
        self._pending: Command | None = None
        self._open = GripperCommand(0.0)
        self.deliveries: list[dict[str, Any]] = []

    # ---- inputs
    def observe(self, label: str | None, hand: Sequence[float] | None, t_ns: int) -> None:
        """One recogniser result: its label (None or a rest label: no gesture) and the hand's
        position in the base frame (m) if one is seen."""
        if hand is not None:
            self._hand = (np.asarray(hand, dtype=np.float64).reshape(3), t_ns)
        if label is not None and label in self.settings.abort_labels and self.stage not in (
                Stage.IDLE, Stage.ABORTED):
            self._abort(t_ns, f"abort gesture {label!r}")
            return
        mapped = label if label in self.settings.objects else None
        if mapped != self._blocked:
            self._blocked = None
        if mapped is None or mapped == self._blocked:
            return
        if self.stage == Stage.IDLE or (self.stage == Stage.WAIT and mapped != self._label):
            self._recognise(mapped, t_ns)
        elif self.stage == Stage.WAIT:
            self._t_seen_ns = t_ns

    def outcome(self, status: str, detail: str, t_ns: int) -> None:
        """What the node did with the command ``tick`` returned: anything but "sent" aborts
        (a refused step did not move, a clamped one went elsewhere: neither is the path)."""
        command, self._pending = self._pending, None
        if status != "sent" and not isinstance(command, Stop):
            self._abort(t_ns, f"{command_to_dict(command)} {status} by the node: {detail}")

    def take_events(self) -> list[TaskEvent]:
        """The events since the last ``tick`` (an ``outcome`` may add one)."""
        events, self._events = self._events, []
        return events

    def reset(self, t_ns: int) -> None:
        """Leave ``aborted`` for ``idle`` (an operator has made the cell safe)."""
        if self.stage == Stage.ABORTED:
            self._enter(Stage.IDLE, t_ns, "reset")

    @property
    def busy(self) -> bool:
        """Whether the arm is being moved (the caller keeps the node's watchdog fed)."""
        return self.stage in (Stage.GRASP, Stage.DELIVER, Stage.HOME)

    # ---- the clock
    def tick(self, t_ns: int, joints: Sequence[float] | None,
             gripper: GripperFeedback | None = None) -> TaskTick:
        """Advance to ``t_ns`` with the arm at ``joints`` (None: not known yet)."""
        command: Command | None = None
        if self._pending is not None:
            pass  # the caller has not answered the last command yet
        elif self.stage == Stage.WAIT:
            self._tick_wait(t_ns, joints)
        elif self.busy:
            command = self._tick_steps(t_ns, joints, gripper)
        if command is None and self._pending is None and self._steps and (
                self._steps[0].kind == "stop"):
            self._steps = []
            command = Stop()  # an abort: the arm holds where it is
        events, self._events = tuple(self._events), []
        self._pending = command
        return TaskTick(command, events)

    # ---- stages
    def _enter(self, stage: Stage, t_ns: int, detail: str, **data: Any) -> None:
        self.stage = stage
        self._events.append(TaskEvent(t_ns, stage, "stage", detail, data))

    def _recognise(self, label: str, t_ns: int) -> None:
        obj = self.settings.objects[label]
        self._label, self._t_started_ns, self._t_seen_ns = label, t_ns, t_ns
        self._waiting_for_hand_ns = None
        self._enter(Stage.RECOGNISED, t_ns, f"{label!r} -> {obj.name}", gesture=label,
                    object=obj.name)
        self._enter(Stage.WAIT, t_ns, f"hold {label!r} for {self.settings.dwell_s:g} s",
                    gesture=label, object=obj.name)

    def _fresh_hand(self, t_ns: int) -> np.ndarray | None:
        if self._hand is None:
            return None
        hand, seen = self._hand
        return hand if t_ns - seen <= self.settings.hand_max_age_s * NS_PER_S else None

    def _tick_wait(self, t_ns: int, joints: Sequence[float] | None) -> None:
        s = self.settings
        assert self._label is not None
        if t_ns - self._t_seen_ns > s.max_gap_s * NS_PER_S:
            self._events.append(TaskEvent(t_ns, Stage.IDLE, "cancelled",
                                          f"{self._label!r} not held for {s.dwell_s:g} s",
                                          {"gesture": self._label}))
            self.stage = Stage.IDLE
            return
        if self._t_seen_ns - self._t_started_ns < s.dwell_s * NS_PER_S:
            return  # held for the whole dwell: seen at its end, no gap on the way
        hand = self._fresh_hand(t_ns)
        if hand is None or joints is None:
            if self._waiting_for_hand_ns is None:
                self._waiting_for_hand_ns = t_ns
                what = "the hand's position" if hand is None else "the arm's joint states"
                self._events.append(TaskEvent(t_ns, Stage.WAIT, "waiting",
                                              f"confirmed, waiting for {what}"))
            return
        self._plan(t_ns, tuple(joints), hand)  # type: ignore[arg-type]

    def _plan(self, t_ns: int, joints: Joints, hand: np.ndarray) -> None:
        label = self._label
        assert label is not None
        obj = self.settings.objects[label]
        try:
            to_pick, down, up = self.planner.grasp(joints, obj.pick)
            # Checked now, from above the object, so an unreachable hand moves nothing.
            self.planner.delivery(up[-1], hand)
        except SafetyError as exc:
            self._blocked = label
            self.stage = Stage.IDLE
            self._events.append(TaskEvent(
                t_ns, Stage.IDLE, "refused", str(exc),
                {"gesture": label, "object": obj.name, "pick": list(obj.pick),
                 "hand": np.round(hand, 4).tolist()}))
            return
        self._delivery = _Delivery(obj, label, self._t_started_ns)
        self._steps = [
            *(_Step("move", q) for q in to_pick + down), _Step("grip", GripperCommand(1.0)),
            *(_Step("move", q) for q in up), _Step("deliver"),
        ]
        self._enter(Stage.GRASP, t_ns, f"fetching the {obj.name} from {list(obj.pick)}",
                    gesture=label, object=obj.name, steps=len(to_pick) + len(down) + len(up),
                    step_m=round(self.planner.step_m, 4))

    def _tick_steps(self, t_ns: int, joints: Sequence[float] | None,
                    gripper: GripperFeedback | None) -> Command | None:
        s = self.settings
        while self._steps:
            step = self._steps[0]
            if step.sent_ns is None and step.kind in ("move", "grip"):
                step.sent_ns = t_ns
                return JointTarget(step.value) if step.kind == "move" else step.value
            if step.kind == "move":
                if joints is not None and not _far(joints, step.value, s.settle_rad):
                    self._steps.pop(0)
                    continue
                self._check_timeout(step, t_ns, s.move_timeout_s,
                                    f"step to {_rounded(step.value)} (arm at"
                                    f" {_rounded(joints)}) not reached")
                return None
            if step.kind == "grip":
                answered = (gripper is not None and gripper.done
                            and gripper.t_sent_ns >= step.sent_ns)
                if answered and gripper is not None and gripper.failed:
                    self._abort(t_ns, f"gripper goal {step.value.position:g}: {gripper.detail}")
                    return None
                if answered and gripper is not None:
                    self._events.append(TaskEvent(t_ns, self.stage, "gripper", gripper.detail,
                                                  {"position": step.value.position}))
                    self._steps.pop(0)
                    if step.value.position == 0.0 and self._delivery is not None:
                        self._delivery.t_released_ns = t_ns
                    continue
                self._check_timeout(step, t_ns, s.grip_timeout_s,
                                    f"gripper goal {step.value.position:g} without a result")
                return None
            if step.kind == "deliver":
                if not self._start_delivery(t_ns, joints):
                    return None
                continue
            if step.kind == "enter":
                self._steps.pop(0)
                self._enter(step.value, t_ns, "returning home")
                continue
            if step.kind == "done":
                self._steps.pop(0)
                self._finish(t_ns)
                return None
        return None

    def _check_timeout(self, step: _Step, t_ns: int, limit_s: float, what: str) -> None:
        assert step.sent_ns is not None
        if t_ns - step.sent_ns > limit_s * NS_PER_S:
            self._abort(t_ns, f"{what} in {limit_s:g} s")

    def _start_delivery(self, t_ns: int, joints: Sequence[float] | None) -> bool:
        """Plan the delivery with the newest hand position; False while waiting for one."""
        s = self.settings
        hand = self._fresh_hand(t_ns)
        if hand is None or joints is None:
            if self._waiting_for_hand_ns is None:
                self._waiting_for_hand_ns = t_ns
                self._events.append(TaskEvent(t_ns, self.stage, "waiting",
                                              "holding the object, waiting for the hand"))
            elif t_ns - self._waiting_for_hand_ns > s.hand_wait_s * NS_PER_S:
                self._abort(t_ns, f"no hand seen for {s.hand_wait_s:g} s to deliver to")
            return False
        self._waiting_for_hand_ns = None
        assert self._delivery is not None
        try:
            there, back = self.planner.delivery(tuple(joints), hand)  # type: ignore[arg-type]
            home = self.planner.home_path(back[-1])
        except SafetyError as exc:
            self._abort(t_ns, f"delivery refused: {exc}", hand=np.round(hand, 4).tolist())
            return False
        self._steps = [
            *(_Step("move", q) for q in there), _Step("grip", self._open),
            *(_Step("move", q) for q in back), _Step("enter", Stage.HOME),
            *(_Step("move", q) for q in home), _Step("done"),
        ]
        self._enter(Stage.DELIVER, t_ns, f"delivering the {self._delivery.object.name} to the"
                    f" hand at {np.round(hand, 3).tolist()}", hand=np.round(hand, 4).tolist(),
                    steps=len(there) + len(back))
        return True

    def _finish(self, t_ns: int) -> None:
        d = self._delivery
        assert d is not None
        released = d.t_released_ns if d.t_released_ns is not None else t_ns
        record = {"gesture": d.label, "object": d.object.name,
                  "delivery_s": round((released - d.t_recognised_ns) / NS_PER_S, 3),
                  "cycle_s": round((t_ns - d.t_recognised_ns) / NS_PER_S, 3)}
        self.deliveries.append(record)
        self._delivery = None
        self._events.append(TaskEvent(t_ns, Stage.IDLE, "done",
                                      f"delivered the {d.object.name}", record))
        self.stage = Stage.IDLE

    def _abort(self, t_ns: int, reason: str, **data: Any) -> None:
        self._steps = [_Step("stop")]
        self._delivery = None
        self.stage = Stage.ABORTED
        self._events.append(TaskEvent(t_ns, Stage.ABORTED, "aborted", reason, data))


def _rounded(q: Sequence[float] | None) -> list[float] | None:
    return None if q is None else [round(float(v), 4) for v in q]
