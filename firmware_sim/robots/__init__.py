"""Simulated UR3, Robotiq 2F gripper and diff-drive base on real ROS 2 topics."""
