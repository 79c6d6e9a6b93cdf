<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>byenc_ros</name>
  <version>0.1.0</version>
  <description>BYE (Build Your Encoder) object association for ROS 2: instance mapping from RGB-D/mask/pose, per-scene point cloud encoders, memory-bank voting and Hungarian assignment, live nodes.</description>
  <maintainer email="byenc-maintainers@example.com">byenc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- what byenc_ros/ imports (the live nodes, the offline tools) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-open3d</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-jsonschema</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <!-- compressed images (byenc_ros/compressed.py: jpeg / png) -->
  <exec_depend>python3-pil</exec_depend>

  <!-- the simulator (byenc_ros/sim, `simulate`; setup.py extra "sim") is optional: only the tests need it -->
  <test_depend>python3-pybullet-pip</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-mcap-ros2-support-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
