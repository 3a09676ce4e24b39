"""The ``mhi10`` gesture map: the motion-history paper's ten arm gestures to UR3 + gripper
commands, and the gesture names in model output order. Pure data (no numpy, no OpenCV), so
``edge.mapping`` can register it as a preset.

The person faces the robot (the camera sits with the robot), so directions are mirrored: the
person's "outward" (away from their body, towards the robot) is the robot's -x, "inward" +x;
the person's left is the robot's right, -y (REP-103: +y is the robot's left); up and down are
+z and -z for both.
"""

from __future__ import annotations

import math

from edge.commands import CartesianStep, Command, GripperCommand, JointTarget, Stop

#: The paper's ten gestures, then the invalid movements it rejects (model output order).
MHI10_GESTURES: tuple[str, ...] = ("start", "stop", "up", "down", "left", "right", "inward",
                                   "outward", "open", "close")
MHI_NONE = "none"
MHI10_LABELS: tuple[str, ...] = (*MHI10_GESTURES, MHI_NONE)
#: The paper's end-effector step: large enough to see, small enough that one wrong command
#: cannot reach far (edge.mapping.MAX_STEP_M bounds any profile's step).
MHI_STEP_M = 0.05
#: The home pose ``start`` sends the arm to (UR3 joint order): the UR driver's default home,
#: elbow bent, away from every joint limit. A profile's own vector replaces it.
MHI_HOME_RAD: tuple[float, float, float, float, float, float] = (
    0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)

MHI10_MAP: dict[str, Command | None] = {
    "start": JointTarget(MHI_HOME_RAD),
    "stop": Stop(),
    "up": CartesianStep("z", +MHI_STEP_M),
    "down": CartesianStep("z", -MHI_STEP_M),
    "left": CartesianStep("y", -MHI_STEP_M),  # the person's left is the robot's right
    "right": CartesianStep("y", +MHI_STEP_M),
    "inward": CartesianStep("x", +MHI_STEP_M),  # towards the person, who faces the robot
    "outward": CartesianStep("x", -MHI_STEP_M),
    "open": GripperCommand(0.0),
    "close": GripperCommand(1.0),
    MHI_NONE: None,
}
