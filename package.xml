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

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
