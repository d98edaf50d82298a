"""Frames of the node's outputs: the base-frame pose, TF (or its topic form without tf2_ros) and body -> lidar.

The filter estimates the IMU (body) pose T_odom_imu. With `publish.base_frame` and the IMU pose in the base
frame A = T_base_imu (`publish.base_extrinsic_T/R`, or TF), the published pose is the base's, in an odom frame
that is the base frame at the start (as kiss-icp and rko_lio do):

    T_odom_base = A T_odom_imu A^-1

so with the base origin r = -R_a^T t_a in the IMU frame: R_b = R_a R R_a^T, p_b = R_a (p + R r) + t_a,
the base velocity R_a (v + R (omega x r)), its body angular velocity R_a omega, and the odom-frame pose
covariance J C J^T with J = diag(R_a, R_a) [[I, -[R r]x], [0, I]] (C over the world-frame [dp, dtheta]).

TF: `tf2_ros` is not on PyPI. When it does not import, the same TransformStamped messages are published on
the node's topics `odom_tf` (the odometry transform, each scan) and `odom_tf_static` (body -> lidar,
transient-local), which a pip user can read or relay; /Odometry carries the pose as well.
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import Optional, Tuple

import numpy as np

from loglio2_ros.core import so3


def base_result(res, R_a: np.ndarray, t_a: np.ndarray):
    """A ScanResult-like namespace (stamp, R, p, quat, v, omega, cov6) of the base frame; see the module doc.
    `cov6` keeps the ScanResult convention (rotation perturbed on the right, in body axes)."""
    from loglio2_ros.ros.messages import pose_covariance_world

    R_a = np.asarray(R_a, dtype=float).reshape(3, 3)
    t_a = np.asarray(t_a, dtype=float).reshape(3)
    R = np.asarray(res.R, dtype=float).reshape(3, 3)
    p = np.asarray(res.p, dtype=float).reshape(3)
    r = -R_a.T @ t_a
    Rr = R @ r
    R_b = R_a @ R @ R_a.T
    p_b = R_a @ (p + Rr) + t_a
    w = np.asarray(res.omega, dtype=float).reshape(3)
    v_b = R_a @ (np.asarray(res.v, dtype=float).reshape(3) + R @ np.cross(w, r))
    C = pose_covariance_world(res.cov6, R)
    J = np.zeros((6, 6))
    J[:3, :3] = R_a
    J[:3, 3:] = -R_a @ so3.skew(Rr)
    J[3:, 3:] = R_a
    C_b = J @ C @ J.T
    T_b = np.eye(6)
    T_b[3:, 3:] = R_b
    cov6_b = T_b.T @ C_b @ T_b  # back to the body-axes convention: pose_covariance_world inverts this
    return SimpleNamespace(stamp=res.stamp, R=R_b, p=p_b, quat=so3.quat_from_matrix(np.ascontiguousarray(R_b)),
                           v=v_b, omega=R_a @ w, cov6=0.5 * (cov6_b + cov6_b.T))


def transform(t: float, frame_id: str, child_frame_id: str, R: np.ndarray, p: np.ndarray):
    """geometry_msgs/TransformStamped frame_id -> child_frame_id of the child pose (R, p) in frame_id."""
    from geometry_msgs.msg import TransformStamped

    from loglio2_ros.ros.messages import stamp_msg

    msg = TransformStamped()
    msg.header.stamp = stamp_msg(t)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    q = so3.quat_from_matrix(np.ascontiguousarray(np.asarray(R, dtype=float).reshape(3, 3)))
    p = np.asarray(p, dtype=float).reshape(3)
    tr = msg.transform
    tr.translation.x, tr.translation.y, tr.translation.z = float(p[0]), float(p[1]), float(p[2])
    tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = (float(x) for x in q)
    return msg


def odom_transform(pose, odom_frame: str, base_frame: str, invert: bool):
    """The odometry TF of a pose (R, p, stamp): odom -> base, or base -> odom (the inverse) with `invert`."""
    R = np.asarray(pose.R, dtype=float).reshape(3, 3)
    p = np.asarray(pose.p, dtype=float).reshape(3)
    if invert:
        return transform(pose.stamp, base_frame, odom_frame, R.T, -R.T @ p)
    return transform(pose.stamp, odom_frame, base_frame, R, p)


class TfOut:
    """Sends transforms with tf2_ros when it imports, else as TransformStamped on `odom_tf` / `odom_tf_static`."""

    def __init__(self, node, qos_dynamic, qos_static):
        self.broadcaster = self.static_broadcaster = None
        self.pub = self.pub_static = None
        try:
            import tf2_ros  # not on PyPI: present with an apt/colcon ROS install

            self.broadcaster = tf2_ros.TransformBroadcaster(node)
            self.static_broadcaster = tf2_ros.StaticTransformBroadcaster(node)
            self.kind = "tf2_ros"
        except ImportError:
            from geometry_msgs.msg import TransformStamped

            self.pub = node.create_publisher(TransformStamped, "odom_tf", qos_dynamic)
            self.pub_static = node.create_publisher(TransformStamped, "odom_tf_static", qos_static)
            self.kind = "topic"

    def send(self, msg) -> None:
        if self.broadcaster is not None:
            self.broadcaster.sendTransform(msg)
        else:
            self.pub.publish(msg)

    def send_static(self, msg) -> None:
        if self.static_broadcaster is not None:
            self.static_broadcaster.sendTransform(msg)
        else:
            self.pub_static.publish(msg)


def lookup_base_extrinsic(buffer, base_frame: str, body_frame: str) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(R_a, t_a) = T_base_imu from a tf2_ros Buffer, or None while TF does not have it yet."""
    from rclpy.time import Time

    try:
        tf = buffer.lookup_transform(base_frame, body_frame, Time())
    except Exception:  # noqa: BLE001 - tf2 raises LookupException / ExtrapolationException / ... until it has it
        return None
    q = tf.transform.rotation
    t = tf.transform.translation
    R = so3.matrix_from_quat(np.array([q.x, q.y, q.z, q.w], dtype=float))
    return R, np.array([t.x, t.y, t.z], dtype=float)
