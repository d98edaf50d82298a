"""loglio2_ros: LOG-LIO2 LiDAR-inertial odometry (Huang et al., arXiv 2405.01316) in Python for ROS 2."""
import os as _os

__version__ = "0.1.0"


def prepare_process() -> None:
    """Process set-up for the entry points that run the pipeline (the CLI's commands, the node's `main`); importing
    the package changes nothing.

    - OMP_WAIT_POLICY=PASSIVE unless the environment sets it: numba's parallel kernels run on libgomp's pool,
      whose default spin-waiting makes two threads slower than one on a shared core; set before the pool starts.
    - `warmup.start_background_warmup()`: with a cold numba cache, a helper process compiles kernels meanwhile.
    """
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from loglio2_ros.warmup import start_background_warmup

    start_background_warmup()
