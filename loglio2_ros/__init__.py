"""loglio2_ros: LOG-LIO2 LiDAR-inertial odometry (Huang et al., arXiv 2405.01316) in Python for ROS 2."""
__version__ = "0.1.0"
