"""loglio2_ros.ros"""
