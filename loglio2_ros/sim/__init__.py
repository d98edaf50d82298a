"""loglio2_ros.sim"""
