<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>seurat_ros</name>
  <version>0.1.0</version>
  <description>
    Seurat (CVPR 2025, "From Moving Points to Depth") for ROS 2: turns 2D point tracks from a
    monocular camera into temporally smooth depth ratios and metric 3D tracks, online.
  </description>
  <maintainer email="maintainers@seurat-ros.invalid">seurat_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- the node -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <!-- launch/lifter.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Python libraries with rosdep keys; torch, rosbags, mcap and safetensors come from pip
       (requirements.txt; README, "Building in a ROS 2 workspace") -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
