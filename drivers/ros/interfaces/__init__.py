"""The control_msgs gripper interfaces (definitions, cmake package, build into the venv)."""
