"""ROS-free core of loglio2_ros: numpy/numba modules that take arrays and return arrays."""
