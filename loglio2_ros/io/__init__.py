"""loglio2_ros.io"""
