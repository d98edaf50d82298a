"""Node side of the Livox driver's CustomMsg: find out what the LiDAR topic carries, subscribe to CustomMsg
when the driver's Python package is importable (raw bytes, decoded without one object per point), else say
once, clearly, what to do instead.

The conversion is `io.livox` (the same as offline), so a CustomMsg and the driver's PointCloud2 of the same
sweep give the same scan in the node and in `loglio2 replay --offline`.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Optional

from loglio2_ros.core.measurements import Scan
from loglio2_ros.io.livox import CUSTOM_MSG_TYPES, custom_to_scan, decode_custom

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def custom_bytes_to_scan(data: Any, time_offset: float = 0.0) -> Scan:
    """Scan from the serialised CustomMsg bytes of a raw subscription (ROS 2 CDR)."""
    return custom_to_scan(decode_custom(data), time_offset=time_offset)


def custom_msg_class(msgtype: str) -> Optional[type]:
    """The rclpy message class of `pkg/msg/Name`, or None when its package is not importable."""
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        return None


class LivoxTopicWatch:
    """Looks at the LiDAR topic's type until a publisher appears (call `check` from a timer).

    A CustomMsg topic (livox_ros_driver2, or livox_ros_driver through a bridge) is subscribed to with
    `raw=True` when the driver's message package imports; `callback` then receives the bytes (convert with
    `custom_bytes_to_scan`). Otherwise one error names the topic's type and the two ways out (the node's
    no-data warning then stays quiet about the topic). A PointCloud2 topic needs nothing (the node's own
    subscription reads it); any other type is left to the node's no-data warning, which names the publishers
    with their types. `state`: "waiting" | "pointcloud2" | "custom" | "unavailable" | "wrong_type";
    `msgtype`: the type the node reads the topic as.
    """

    def __init__(self, node: Any, topic: str, callback: Callable[[Any], None], qos: Any):
        self.node, self.topic, self.callback, self.qos = node, topic, callback, qos
        self.state = "waiting"
        self.subscription = None
        self.msgtype = POINTCLOUD2

    def check(self) -> str:
        if self.state != "waiting":
            return self.state
        types = dict(self.node.get_topic_names_and_types()).get(self.topic)
        if not types:
            return self.state
        log = self.node.get_logger()
        custom = [t for t in types if t in CUSTOM_MSG_TYPES]
        if custom:
            cls = custom_msg_class(custom[0])
            if cls is None:
                self.state = "unavailable"
                log.error(f"{self.topic} is published as {custom[0]}, but its Python package "
                          f"{custom[0].split('/')[0]} is not importable here (source the workspace that built the "
                          f"Livox driver), so no scans arrive; or set xfer_format: 0 in the driver's config to "
                          f"publish {POINTCLOUD2} (x y z intensity tag line timestamp) on it")
                return self.state
            self.subscription = self.node.create_subscription(cls, self.topic, self.callback, self.qos, raw=True)
            self.state, self.msgtype = "custom", custom[0]
            log.info(f"{self.topic}: subscribed to {custom[0]}")
        elif POINTCLOUD2 in types:
            self.state = "pointcloud2"
        else:
            self.state = "wrong_type"
        return self.state
