<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- The gripper subset of control_msgs (Jazzy), authored field for field as the robot's
       driver has it so that the type hashes match. Built against the ROS 2 wheels by
       drivers/ros/interfaces/build.py; not the full control_msgs package. -->
  <name>control_msgs</name>
  <version>5.3.0</version>
  <description>control_msgs gripper interfaces (GripperCommand, ParallelGripperCommand) for gesture-edge</description>
  <maintainer email="dev@gesture-edge.invalid">gesture-edge</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>action_msgs</depend>
  <depend>sensor_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
