"""Default topic and action names: those of the robots' vendor drivers (see docs/ros.md).

Pure constants, no rclpy: the node's config and the device profiles both default to these,
and every one of them can be renamed in a profile's ``[topics]`` table.
"""

from __future__ import annotations

# ur_robot_driver
TRAJECTORY = "/scaled_joint_trajectory_controller/joint_trajectory"
JOINT_STATES = "/joint_states"
PROGRAM_RUNNING = "/io_and_status_controller/robot_program_running"
# ros2_robotiq_gripper
GRIPPER_ACTION = "/robotiq_gripper_controller/gripper_cmd"
# ros2_control diff_drive_controller (TwistStamped); Nav2 / TurtleBot-style bases use /cmd_vel
BASE_CMD_STAMPED = "/diff_drive_controller/cmd_vel"
BASE_CMD_PLAIN = "/cmd_vel"
ODOM = "/diff_drive_controller/odom"
# this package's own outputs
EVENTS = "/gesture_edge/events"
DIAGNOSTICS = "/diagnostics"
