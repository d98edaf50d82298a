"""The two inputs of the pipeline, as plain arrays: a LiDAR scan and a batch of IMU samples.

Produced by `loglio2_ros.io.pointcloud` (from PointCloud2), by `loglio2_ros.sim` and by tests;
consumed by `loglio2_ros.core.odometry`. No ROS types here.
"""
from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class Scan:
    """One LiDAR sweep in the LiDAR frame.

    stamp:      scan start time, seconds (header stamp + common.lidar_time_offset).
    points:     (N, 3) float64, metres, LiDAR frame. May contain NaN/inf (preprocess drops and counts them).
    intensity:  (N,) float32.
    ring:       (N,) int16 laser row (0 = lowest beam) or None when the cloud has no ring field.
    time:       (N,) float64 per-point offset from `stamp`, seconds, or None when the cloud has no time field.
    time_unit:  what the driver's time field was detected as ('s', 'ms', 'us', 'ns', 'absolute', 'none').
    frame_id:   header frame id, informational.
    """

    stamp: float
    points: np.ndarray
    intensity: Optional[np.ndarray] = None
    ring: Optional[np.ndarray] = None
    time: Optional[np.ndarray] = None
    time_unit: str = "none"
    frame_id: str = "lidar"
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class ImuSamples:
    """IMU samples in the IMU (body) frame, ascending in time.

    t:     (M,) float64 seconds.
    gyro:  (M, 3) float64 rad/s.
    acc:   (M, 3) float64, m/s^2 or g (the scale is found at static initialisation).
    """

    t: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> "ImuSamples":
        return ImuSamples(np.empty(0), np.empty((0, 3)), np.empty((0, 3)))
