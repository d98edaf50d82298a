"""`ros2 launch loglio2_ros odom.launch.py`: the odometry node `loglio2_odom`, optionally RViz and a bag.

Arguments:
  params_file  ROS 2 params file (default: the package's config/velodyne32.yaml)
  use_sim_time true when the clock comes from a bag (`ros2 bag play --clock`) or a simulator (default false)
  namespace    namespace of the node and RViz: its topics (Odometry, path, ...) are relative (default: none)
  rviz         start RViz2 with rviz_config (default true)
  rviz_config  RViz2 view (default: the package's config/loglio2.rviz)
  bag          a bag to play with `ros2 bag play --clock` (default: none; set use_sim_time:=true with it)

Needs an apt/colcon ROS 2 install (launch, launch_ros, rviz2 and ros2bag are not on PyPI).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = "loglio2_ros"
NODE_NAME = "loglio2_odom"  # the name the params files' sections use (loglio2_ros.ros.odom_node.NODE_NAME)


def generate_launch_description():
    share = get_package_share_directory(PACKAGE)
    params_file = LaunchConfiguration("params_file")
    use_sim_time = LaunchConfiguration("use_sim_time")
    namespace = LaunchConfiguration("namespace")
    rviz = LaunchConfiguration("rviz")
    rviz_config = LaunchConfiguration("rviz_config")
    bag = LaunchConfiguration("bag")
    sim_time = {"use_sim_time": ParameterValue(use_sim_time, value_type=bool)}
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "velodyne32.yaml"),
                              description="ROS 2 params file of the node"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock (bags, simulators)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node and RViz"),
        DeclareLaunchArgument("rviz", default_value="true", description="start RViz2"),
        DeclareLaunchArgument("rviz_config", default_value=os.path.join(share, "config", "loglio2.rviz"),
                              description="RViz2 view"),
        DeclareLaunchArgument("bag", default_value="", description="bag to play (ros2 bag play --clock)"),
        Node(package=PACKAGE, executable="odom_node", name=NODE_NAME, namespace=namespace, output="screen",
             parameters=[params_file, sim_time]),
        Node(package="rviz2", executable="rviz2", namespace=namespace, arguments=["-d", rviz_config],
             parameters=[sim_time], condition=IfCondition(rviz), output="log"),
        ExecuteProcess(cmd=["ros2", "bag", "play", bag, "--clock"], output="screen",
                       condition=IfCondition(PythonExpression(["'", bag, "' != ''"]))),
    ])
