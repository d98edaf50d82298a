"""The two inputs of the pipeline, as plain arrays: a LiDAR scan and a batch of IMU samples.

Produced by `loglio2_ros.io.pointcloud` (from PointCloud2), by `loglio2_ros.sim` and by tests;
consumed by the pipeline (`core.sensor_sync`, `core.estimator`). No ROS types here.
"""
from dataclasses import dataclass
from typing import Optional, Tuple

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
    How the cloud was read (set by `io.pointcloud.pointcloud2_to_scan`; defaults for clouds made as arrays):
    lidar_type:         driver layout the fields were read as (velodyne, ouster, hesai, livox, generic).
    fields:             the cloud's field names.
    time_field:         name of the per-point time field, None without one.
    time_field_unit:    unit the time field's values were read in ('s' ... 'ns'; 'none' without a time field).
    time_unit_detected: the unit the values' spread indicates when a forced unit contradicts it, else None.
    time_reference:     'header' (offsets from the header stamp) or 'min' (an absolute clock disagreeing with the
                        header: offsets from the earliest point).
    time_invalid:       points whose time value was not finite.
    start_shift:        seconds added to the header stamp to reach the earliest point (<= 0; end-stamped clouds).
    tag:                (N,) uint8 Livox tag field, or None.
    """

    stamp: float
    points: np.ndarray
    intensity: Optional[np.ndarray] = None
    ring: Optional[np.ndarray] = None
    time: Optional[np.ndarray] = None
    time_unit: str = "none"
    frame_id: str = "lidar"
    lidar_type: str = "generic"
    fields: Tuple[str, ...] = ()
    time_field: Optional[str] = None
    time_field_unit: str = "none"
    time_unit_detected: Optional[str] = None
    time_reference: str = "header"
    time_invalid: int = 0
    start_shift: float = 0.0
    tag: Optional[np.ndarray] = None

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
