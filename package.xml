<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>loglio2_ros</name>
  <version>0.1.0</version>
  <description>LOG-LIO2 LiDAR-inertial odometry for ROS 2 in Python: point uncertainty model, LUFA plane covariance, adaptive voxel map, iterated error-state Kalman filter.</description>
  <maintainer email="loglio2@example.com">loglio2_ros developers</maintainer>
  <license>GPL-2.0-only</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- numba and rosbags are not rosdep keys on every distro: setup.py installs them with pip -->
  <exec_depend condition="$ROS_VERSION == 2">tf2_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
