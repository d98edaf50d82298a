"""loglio2_ros.sim: synthetic LiDAR-inertial recordings (scenes, LiDAR models, IMU, ground truth).

`generate(scene, seed, duration, lidar=..., **variations) -> Recording` in memory;
`write_recording(rec, out_dir)` writes a bag, groundtruth.tum, params.yaml (what a user knows of the
sensors) and truth.yaml (the generator's noise model); `run_cli(args)` is `loglio2 sim`.
LiDAR layouts: `LIDAR_MODELS` (name -> LidarModel), extended with `register_lidar(model)`.
"""
from .lidar import MODELS as LIDAR_MODELS, LidarModel, LidarNoise, register as register_lidar
from .imu import ImuNoise
from .recording import Recording, generate, params_yaml, run_cli, write_recording
from .scenes import SCENES

__all__ = ["generate", "write_recording", "run_cli", "Recording", "params_yaml", "SCENES", "LIDAR_MODELS",
           "LidarModel", "LidarNoise", "ImuNoise", "register_lidar"]
