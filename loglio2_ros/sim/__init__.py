"""loglio2_ros.sim: synthetic LiDAR-inertial recordings (scenes, LiDAR models, IMU, ground truth).

`generate(scene, seed, duration, lidar=...) -> Recording` in memory; `write_recording(rec, out_dir)`
writes a bag, groundtruth.tum and params.yaml; `run_cli(args)` is `loglio2 sim`.
"""
from .lidar import MODELS as LIDAR_MODELS, LidarModel, LidarNoise
from .imu import ImuNoise
from .recording import Recording, generate, params_yaml, run_cli, write_recording
from .scenes import SCENES

__all__ = ["generate", "write_recording", "run_cli", "Recording", "params_yaml", "SCENES", "LIDAR_MODELS",
           "LidarModel", "LidarNoise", "ImuNoise"]
