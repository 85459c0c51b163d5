# Bundled copy of upstream tf2_msgs (ROS 2 Jazzy geometry2): only TFMessage (for /tf), with
# .msg text identical to upstream, so its type hash matches a real tf2_msgs install.
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

include("${CMAKE_CURRENT_LIST_DIR}/../cmake/v2x_rosidl_fixes.cmake")
v2x_provided_elsewhere(tf2_msgs _existing)
if(_existing AND NOT V2X_FORCE_BUNDLED)
  message(STATUS "tf2_msgs is already provided by ${_existing}: bundled copy not built")
  return()
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  msg/TFMessage.msg
  DEPENDENCIES geometry_msgs
)
v2x_fix_wheel_python_includes()
v2x_install_vendored_marker()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
