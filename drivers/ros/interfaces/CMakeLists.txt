cmake_minimum_required(VERSION 3.16)
# The gripper subset of control_msgs, built against the ROS 2 Jazzy PyPI wheels
# (drivers/ros/interfaces/build.py drives this; a colcon workspace can build it unchanged).
project(control_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(action_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/GripperCommand.msg"
  "action/GripperCommand.action"
  "action/ParallelGripperCommand.action"
  DEPENDENCIES action_msgs sensor_msgs
)

# The wheels' exported *__rosidl_generator_py targets name the wheel builder's Python and
# NumPy include folders (/opt/python/...), which do not exist here; CMake refuses an imported
# target with a missing include folder. Point every such folder at this interpreter's, found
# by rosidl_generator_py's own find_package(Python3 ... Development.Module NumPy). On a normal
# ROS install every folder exists and this changes nothing.
get_directory_property(_imported_targets IMPORTED_TARGETS)
foreach(_target IN LISTS _imported_targets)
  get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT _dirs)
    continue()
  endif()
  set(_fixed "")
  set(_changed FALSE)
  foreach(_dir IN LISTS _dirs)
    if(_dir MATCHES "\\$<" OR EXISTS "${_dir}")
      list(APPEND _fixed "${_dir}")
    elseif(_dir MATCHES "numpy")
      list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
      set(_changed TRUE)
    elseif(_dir MATCHES "python3")
      list(APPEND _fixed ${Python3_INCLUDE_DIRS})
      set(_changed TRUE)
    else()
      list(APPEND _fixed "${_dir}")
    endif()
  endforeach()
  if(_changed)
    list(REMOVE_DUPLICATES _fixed)
    message(STATUS "gesture-edge: ${_target} include folders -> ${_fixed}")
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
