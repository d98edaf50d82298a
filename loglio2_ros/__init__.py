"""loglio2_ros: LOG-LIO2 LiDAR-inertial odometry (Huang et al., arXiv 2405.01316) in Python for ROS 2."""
import os as _os

__version__ = "0.1.0"

# numba's parallel kernels (Ring FALS, association, covariances, plane refits) run on the OpenMP pool; libgomp's
# default spin-waiting makes two threads slower than one on a shared 2-core machine. Set before numba starts the
# pool; an explicit OMP_WAIT_POLICY in the environment wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
