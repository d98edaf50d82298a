"""rclpy-side conversions at the edge of the node (paper §VI output: pose, path, registered scan).

A `ScanResult` of `loglio2_ros.core.odometry` becomes nav_msgs/Odometry, a PoseStamped for nav_msgs/Path,
geometry_msgs/TransformStamped and a PointCloud2; sensor_msgs/Imu becomes (t, gyro, acc). PointCloud2
parsing lives in `loglio2_ros.io.pointcloud.pointcloud2_to_scan`. TF for bags is built with the rosbags
typestore (tf2_msgs is not importable from the pip wheels).
"""
from __future__ import annotations

import math
import struct
from typing import Any, Tuple

import numpy as np


def split_stamp(t: float) -> Tuple[int, int]:
    """Float seconds -> (sec, nanosec) with nanosec in [0, 1e9)."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"stamp is not finite: {t}")
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def stamp_msg(t: float):
    from builtin_interfaces.msg import Time

    sec, nsec = split_stamp(t)
    return Time(sec=sec, nanosec=nsec)


def stamp_seconds(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def stamp_ns(t: float) -> int:
    sec, nsec = split_stamp(t)
    return sec * 1_000_000_000 + nsec


def cdr_header_stamp(raw: bytes, offset: int = 0) -> float:
    """Header stamp (s) of a CDR message that starts with std_msgs/Header (offset 0) or whose first
    element of a leading sequence does (offset 4, e.g. MarkerArray). Little and big endian."""
    if len(raw) < 12 + offset:
        raise ValueError("CDR buffer too short for a header")
    fmt = "<iI" if raw[1] & 1 else ">iI"  # encapsulation id 0x0001 CDR_LE, 0x0000 CDR_BE
    sec, nsec = struct.unpack_from(fmt, raw, 4 + offset)
    return sec + 1e-9 * nsec


def imu_sample(msg) -> Tuple[float, np.ndarray, np.ndarray]:
    """sensor_msgs/Imu -> (t s, gyro (3,) rad/s, acc (3,)); values are not checked (the pipeline does)."""
    w, a = msg.angular_velocity, msg.linear_acceleration
    return (stamp_seconds(msg.header.stamp), np.array([w.x, w.y, w.z], dtype=float),
            np.array([a.x, a.y, a.z], dtype=float))


def _fill_pose(pose, res) -> None:
    p, q = np.asarray(res.p, dtype=float), np.asarray(res.quat, dtype=float)
    pose.position.x, pose.position.y, pose.position.z = float(p[0]), float(p[1]), float(p[2])
    pose.orientation.x, pose.orientation.y = float(q[0]), float(q[1])
    pose.orientation.z, pose.orientation.w = float(q[2]), float(q[3])


def pose_covariance_world(cov6, R) -> np.ndarray:
    """The filter's pose covariance over [p, theta] -> nav_msgs' pose covariance in the odom frame.

    The filter perturbs the rotation on the right, R Exp(dtheta) (dtheta in the body frame; core/ieskf.py),
    and the position additively in the world. R Exp(dtheta) = Exp(R dtheta) R, so the rotation error about
    the fixed odom axes is R dtheta and, with T = diag(I, R): C = T P T^T, i.e. the position block unchanged,
    the rotation block R P_tt R^T, the cross blocks P_pt R^T and R P_tp. Returned (6, 6), symmetrised."""
    cov = np.asarray(cov6, dtype=float).reshape(6, 6)
    R = np.asarray(R, dtype=float).reshape(3, 3)
    T = np.eye(6)
    T[3:6, 3:6] = R
    C = T @ (0.5 * (cov + cov.T)) @ T.T
    return np.ascontiguousarray(0.5 * (C + C.T))


def odometry_msg(res, frame_id: str = "camera_init", child_frame_id: str = "body"):
    """nav_msgs/Odometry of the IMU (body) pose at the scan end.

    Pose covariance in ROS order [x y z rx ry rz] (the reference LOG-LIO2 code fills [rot, pos] instead), expressed
    in `frame_id` as nav_msgs specifies: see `pose_covariance_world`.
    The twist is expressed in the child frame, as nav_msgs specifies: linear = R^T v, angular = omega.
    """
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.stamp = stamp_msg(res.stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    _fill_pose(msg.pose.pose, res)
    R = np.asarray(res.R, dtype=float).reshape(3, 3)
    msg.pose.covariance = pose_covariance_world(res.cov6, R).reshape(36)
    v_body = R.T @ np.asarray(res.v, dtype=float)
    w = np.asarray(res.omega, dtype=float).reshape(3)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z = float(v_body[0]), float(v_body[1]), float(v_body[2])
    ang.x, ang.y, ang.z = float(w[0]), float(w[1]), float(w[2])
    return msg


def pose_stamped(res, frame_id: str = "camera_init"):
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.stamp = stamp_msg(res.stamp)
    msg.header.frame_id = frame_id
    _fill_pose(msg.pose, res)
    return msg


def transform_stamped(res, frame_id: str = "camera_init", child_frame_id: str = "body"):
    """geometry_msgs/TransformStamped camera_init -> body (for tf2_ros when it is importable)."""
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    msg.header.stamp = stamp_msg(res.stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    p, q = np.asarray(res.p, dtype=float), np.asarray(res.quat, dtype=float)
    tr = msg.transform
    tr.translation.x, tr.translation.y, tr.translation.z = float(p[0]), float(p[1]), float(p[2])
    tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = (float(x) for x in q)
    return msg


def cloud_msg(points: np.ndarray, t: float, frame_id: str = "camera_init", intensity=None):
    """PointCloud2 of registered points via io.pointcloud.to_pointcloud2: fields x, y, z (float32) and, when
    `intensity` (N,) is given, a float32 `intensity` (RViz colours by it; FAST-LIO2 / LOG-LIO2 publish it too),
    16 bytes a point."""
    from sensor_msgs.msg import PointCloud2

    from loglio2_ros.io.pointcloud import cloud_array, to_pointcloud2

    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if intensity is None:
        return to_pointcloud2(pts, split_stamp(t), frame_id, PointCloud2, is_dense=True)
    arr = cloud_array(pts, intensity=np.asarray(intensity).reshape(-1), layout="generic")  # x y z intensity, f4
    return to_pointcloud2(arr, split_stamp(t), frame_id, PointCloud2, is_dense=True)


def result_cloud_msg(res, dense: bool, frame_id: str = "camera_init", to_body: bool = False):
    """cloud_registered of a ScanResult: the dense or the downsampled registered cloud with its intensity
    (x, y, z only when the result carries no intensity aligned with the points). None when it has no point.
    `to_body`: the same points in the body frame at the scan end, R^T (x - p) (cloud_registered_body)."""
    pts = res.points_world_dense if dense else res.points_world
    if pts is None or len(pts) == 0:
        return None
    if to_body:
        R = np.asarray(res.R, dtype=float).reshape(3, 3)
        pts = ((np.asarray(pts, dtype=float) - np.asarray(res.p, dtype=float).reshape(1, 3)) @ R).astype(np.float32)
    inten = getattr(res, "intensity_world_dense" if dense else "intensity_world", None)
    if inten is not None and len(inten) != len(pts):
        inten = None
    return cloud_msg(pts, res.stamp, frame_id, intensity=inten)


def tf_message(t: float, p, quat, frame_id: str = "camera_init", child_frame_id: str = "body"):
    """rosbags tf2_msgs/msg/TFMessage (one transform) for BagWriter.write."""
    from loglio2_ros.io.bags import typestore

    ts = typestore()
    T = ts.types
    sec, nsec = split_stamp(t)
    p = np.asarray(p, dtype=float)
    q = np.asarray(quat, dtype=float)
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame_id),
        child_frame_id=child_frame_id,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                       w=float(q[3]))))
    return T["tf2_msgs/msg/TFMessage"](transforms=[tf])


def odometry_to_tum_row(msg) -> Tuple[float, np.ndarray, np.ndarray]:
    """nav_msgs/Odometry -> (t, xyz (3,), quat (4,) xyzw)."""
    pp, qq = msg.pose.pose.position, msg.pose.pose.orientation
    return (stamp_seconds(msg.header.stamp), np.array([pp.x, pp.y, pp.z]), np.array([qq.x, qq.y, qq.z, qq.w]))
