<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>v2x_ahd_ros</name>
  <version>0.1.0</version>
  <description>
    Cooperative LiDAR perception for ROS 2 Jazzy (V2X-AHD): per-agent BEV feature encoder,
    multi-agent fusion and 3D detection nodes, mcap bag tools, a procedural multi-agent V2X
    LiDAR scene generator, training and evaluation.
  </description>
  <maintainer email="dev@v2x-ahd.invalid">v2x_ahd_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Interfaces of msg_schemas/ (built in the same colcon workspace, or by make venv). -->
  <depend>v2x_ahd_msgs</depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>vision_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-shapely</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- No rosdep keys: installed from PyPI with the pins of constraints.txt. -->
  <!-- torch==2.13.0, rosbags, mcap, mcap-ros2-support, tensorboard -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
