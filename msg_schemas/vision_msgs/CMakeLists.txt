# Bundled copy of upstream vision_msgs (ROS 2 Jazzy, 4.1.x): only the 3D detection messages,
# with .msg text identical to upstream, so type hashes match a real vision_msgs install.
cmake_minimum_required(VERSION 3.16)
project(vision_msgs)

include("${CMAKE_CURRENT_LIST_DIR}/../cmake/v2x_rosidl_fixes.cmake")
v2x_provided_elsewhere(vision_msgs _existing)
if(_existing AND NOT V2X_FORCE_BUNDLED)
  message(STATUS "vision_msgs is already provided by ${_existing}: bundled copy not built")
  return()
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  msg/ObjectHypothesis.msg
  msg/ObjectHypothesisWithPose.msg
  msg/BoundingBox3D.msg
  msg/Detection3D.msg
  msg/Detection3DArray.msg
  DEPENDENCIES std_msgs geometry_msgs
)
v2x_fix_wheel_python_includes()
v2x_install_vendored_marker()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
