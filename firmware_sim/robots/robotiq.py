"""Simulated Robotiq 2F-85 behind ros2_robotiq_gripper's action server.

Modelled on the gripper's own register interface (shared/reference/ros-interfaces.md): the
action goal becomes rPR (0 open .. 255 closed) with rSP / rFR; the finger position gPO moves
toward it at the speed rSP gives (20..150 mm/s over an 85 mm stroke) and stays in the
mechanical range seen in practice (3..230); gOBJ says moving / contact / at position, gCU the
motor current. Feedback and result carry position (rad), effort, stalled and reached_goal.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.context import Context
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import JointState

from firmware_sim.robots.common import ViolationLog

STROKE_MM = 85.0  # 2F-85
GPO_MIN, GPO_MAX = 3, 230  # finger positions reached in practice (fully open, fully closed)
# gOBJ values
OBJ_MOVING, OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING, OBJ_AT_POSITION = 0, 1, 2, 3


@dataclass(frozen=True)
class RobotiqSimConfig:
    action: str = "/robotiq_gripper_controller/gripper_cmd"
    interface: str = "gripper_command"  # or "parallel_gripper_command"
    joint_name: str = "robotiq_85_left_knuckle_joint"
    closed_position_rad: float = 0.7929  # knuckle angle at rPR 255 (2F-85)
    speed: int = 255  # rSP used for every goal (the action has no speed field)
    # An object between the fingers at this rPR-scale position makes closing stall there
    # (contact); None: nothing to grip.
    object_at: int | None = None
    rate_hz: float = 100.0


@dataclass
class Registers:
    """The robot-to-gripper and gripper-to-robot bytes of the Modbus RTU interface."""

    rACT: int = 1  # noqa: N815 - register names as in the manual
    rGTO: int = 0  # noqa: N815
    rPR: int = 0  # noqa: N815
    rSP: int = 255  # noqa: N815
    rFR: int = 150  # noqa: N815
    gSTA: int = 3  # noqa: N815 - activated
    gOBJ: int = OBJ_AT_POSITION  # noqa: N815
    gPO: float = GPO_MIN  # noqa: N815
    gCU: int = 0  # noqa: N815
    gFLT: int = 0  # noqa: N815

    def status_bytes(self) -> bytes:
        """Gripper-to-robot bytes 0..5 as the gripper sends them."""
        byte0 = (self.rACT & 1) | (self.rGTO << 3) | (self.gSTA << 4) | (self.gOBJ << 6)
        return bytes([byte0, 0, self.gFLT, self.rPR, int(round(self.gPO)), self.gCU])


class RobotiqSim:
    """The simulated gripper; the action's execute coroutine waits on a Future the physics
    timer completes, so one SingleThreadedExecutor serves it without blocking."""

    def __init__(self, context: Context, config: RobotiqSimConfig | None = None) -> None:
        self.config = cfg = config or RobotiqSimConfig()
        self.node = Node("robotiq_sim", context=context)
        self.reg = Registers(rSP=cfg.speed)
        self.violations = ViolationLog(self.node, "robotiq")
        # Bounded: about 3 hours of commands at one a second; a long session keeps the newest.
        self.receipts_ns: deque[int] = deque(maxlen=10_000)
        self.counts = {"goals": 0, "succeeded": 0, "aborted": 0, "canceled": 0}
        self.history: list[dict[str, Any]] = []
        self._done: Future | None = None
        self._active_goal: Any = None
        if cfg.interface == "gripper_command":
            from control_msgs.action import GripperCommand as Action
        else:
            from control_msgs.action import ParallelGripperCommand as Action
        self._action_type = Action
        self._server = ActionServer(
            self.node,
            Action,
            cfg.action,
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            cancel_callback=lambda _handle: CancelResponse.ACCEPT,
        )
        self._t_last = time.monotonic()
        self.node.create_timer(1.0 / cfg.rate_hz, self._tick)

    # ------------------------------------------------------------------ registers
    def position_rad(self) -> float:
        return self.reg.gPO / 255.0 * self.config.closed_position_rad

    def _counts_per_s(self) -> float:
        speed_mm_s = 20.0 + (150.0 - 20.0) * self.reg.rSP / 255.0
        return 255.0 * speed_mm_s / STROKE_MM

    def _tick(self) -> None:
        t = time.monotonic()
        dt = t - self._t_last
        self._t_last = t
        reg = self.reg
        if not reg.rGTO:
            return
        target = float(min(max(reg.rPR, GPO_MIN), GPO_MAX))
        limit = self.config.object_at
        closing = target > reg.gPO
        if limit is not None and closing and target > limit:
            target = float(max(limit, reg.gPO))
        step = self._counts_per_s() * dt
        if abs(target - reg.gPO) <= step:
            reg.gPO = target
            if limit is not None and closing and target == float(limit) and reg.rPR > limit:
                reg.gOBJ = OBJ_CONTACT_CLOSING
                reg.gCU = int(10 + reg.rFR / 255 * 50)
            else:
                reg.gOBJ = OBJ_AT_POSITION
                reg.gCU = 0
            reg.rGTO = 0
        else:
            reg.gPO += step if target > reg.gPO else -step
            reg.gOBJ = OBJ_MOVING
            reg.gCU = 10  # about 100 mA while moving
        if self._active_goal is not None and self._active_goal.is_cancel_requested:
            reg.rGTO = 0  # stop the finger where it is
            if self._done is not None and not self._done.done():
                self._done.set_result("canceled")
            return
        if self._active_goal is not None:
            self._active_goal.publish_feedback(self._feedback())
        if reg.gOBJ != OBJ_MOVING and self._done is not None and not self._done.done():
            self._done.set_result("finished")

    def _state_msg(self) -> JointState:
        return JointState(
            name=[self.config.joint_name],
            position=[self.position_rad()],
            effort=[self.reg.gCU * 0.01],
        )

    def _feedback(self) -> Any:
        fb = self._action_type.Feedback()
        if self.config.interface == "gripper_command":
            fb.position = self.position_rad()
            fb.effort = self.reg.gCU * 0.01  # motor current, A (gCU counts 10 mA)
            fb.stalled = self.reg.gOBJ in (OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING)
            fb.reached_goal = self.reg.gOBJ == OBJ_AT_POSITION
        else:
            fb.state = self._state_msg()
        return fb

    # ------------------------------------------------------------------ action
    def _goal_position(self, goal: Any) -> float:
        if self.config.interface == "gripper_command":
            return float(goal.command.position)
        if len(goal.command.position) != 1:
            return float("nan")
        return float(goal.command.position[0])

    def _on_goal(self, goal: Any) -> GoalResponse:
        # Receipt stamp on CLOCK_MONOTONIC (shared by every process), for edge-profile.
        self.receipts_ns.append(time.monotonic_ns())
        position = self._goal_position(goal)
        closed = self.config.closed_position_rad
        if not (0.0 <= position <= closed + 1e-9):
            self.violations.record("gripper_position", position=position, allowed=[0.0, closed])
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    async def _execute(self, goal_handle: Any) -> Any:
        self.counts["goals"] += 1
        if self._done is not None and not self._done.done():
            self._done.set_result("preempted")  # a new goal replaces the running one
        position = self._goal_position(goal_handle.request)
        reg = self.reg
        reg.rPR = int(round(position / self.config.closed_position_rad * 255))
        reg.rGTO = 1
        reg.gOBJ = OBJ_MOVING
        done = Future()
        self._done = done
        self._active_goal = goal_handle
        t0 = time.monotonic()
        why = await done
        if self._active_goal is goal_handle:
            self._active_goal = None
        result = self._action_type.Result()
        stalled = reg.gOBJ in (OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING)
        reached = reg.gOBJ == OBJ_AT_POSITION
        if self.config.interface == "gripper_command":
            result.position = self.position_rad()
            result.effort = reg.gCU * 0.01
        else:
            result.state = self._state_msg()
        result.stalled = stalled
        result.reached_goal = reached and why == "finished"
        self.history.append(
            {
                "goal_rad": round(position, 4),
                "rPR": reg.rPR,
                "gPO": round(reg.gPO, 1),
                "position_rad": round(self.position_rad(), 4),
                "reached_goal": bool(result.reached_goal),
                "stalled": stalled,
                "seconds": round(time.monotonic() - t0, 3),
                "end": why,
            }
        )
        if why == "finished":
            goal_handle.succeed()
            self.counts["succeeded"] += 1
        elif why == "canceled":
            goal_handle.canceled()
            self.counts["canceled"] += 1
        else:
            goal_handle.abort()
            self.counts["aborted"] += 1
        return result

    def stats(self) -> dict[str, Any]:
        return {
            **self.counts,
            "position_rad": round(self.position_rad(), 4),
            "gPO": round(self.reg.gPO, 1),
            "status_bytes": self.reg.status_bytes().hex(),
            "history": self.history,
            "violations": self.violations.items,
            "receipts_ns": list(self.receipts_ns),
        }
