"""ROS messages <-> numpy. Importable without a running ROS graph (works on rosbags messages too)."""
