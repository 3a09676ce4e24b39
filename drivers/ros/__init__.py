"""ROS 2 side of gesture-edge: the rclpy node, QoS constants, limits, control_msgs build."""
