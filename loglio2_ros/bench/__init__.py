"""loglio2_ros.bench"""
