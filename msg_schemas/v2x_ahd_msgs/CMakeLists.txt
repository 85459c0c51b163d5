cmake_minimum_required(VERSION 3.16)
project(v2x_ahd_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  msg/BevGrid.msg
  msg/AgentInfo.msg
  msg/AgentList.msg
  msg/CooperativeFeature.msg
  DEPENDENCIES std_msgs geometry_msgs
)

include("${CMAKE_CURRENT_LIST_DIR}/../cmake/v2x_rosidl_fixes.cmake")
v2x_fix_wheel_python_includes()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
