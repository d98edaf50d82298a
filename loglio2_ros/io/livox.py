"""Livox CustomMsg (livox_ros_driver2 ROS 2, livox_ros_driver ROS 1) <-> numpy and -> canonical `Scan`.

Input side of the pipeline for the Livox driver's default output: a CustomMsg carries a
`timebase` (ns) and per point `offset_time` (ns from the timebase), x y z, reflectivity, tag and line. The
message definitions are the driver's published .msg text, registered into the rosbags typestores, so bags
read and write without the driver installed. The scan it becomes is the one the driver's PointCloud2
(`xfer_format: 0`, absolute ns `timestamp`) of the same sweep gives, value for value.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from loglio2_ros.core.measurements import Scan
from loglio2_ros.io.pointcloud import PointCloudError, _time_offsets

__all__ = ["CUSTOM_MSG_TYPES", "register_types", "is_custom_msg", "decode_custom", "encode_custom_cdr", "CustomCloud",
           "custom_to_scan"]

# livox_ros_driver2/msg/CustomPoint.msg and CustomMsg.msg (identical in livox_ros_driver for ROS 1)
CUSTOM_POINT_MSG = """\
# Livox costom pointcloud format.
uint32 offset_time      # offset time relative to the base time
float32 x               # X axis, unit:m
float32 y               # Y axis, unit:m
float32 z               # Z axis, unit:m
uint8 reflectivity      # reflectivity, 0~255
uint8 tag               # livox tag
uint8 line              # laser number in lidar
"""
CUSTOM_MSG = """\
# Livox publish pointcloud msg format.
std_msgs/Header header    # ROS standard message header
uint64 timebase           # The time of first point
uint32 point_num          # Total number of pointclouds
uint8  lidar_id           # Lidar device id number
uint8[3]  rsvd            # Reserved use
{pkg}/CustomPoint[] points    # Pointcloud data
"""
PACKAGES = ("livox_ros_driver2", "livox_ros_driver")
CUSTOM_MSG_TYPES = tuple(f"{p}/msg/CustomMsg" for p in PACKAGES)


def register_types(ts: Any) -> Any:
    """Register the CustomMsg / CustomPoint definitions of both driver packages into a rosbags typestore
    (idempotent); returns `ts`."""
    if CUSTOM_MSG_TYPES[0] in ts.types:
        return ts
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for pkg in PACKAGES:
        types.update(get_types_from_msg(CUSTOM_POINT_MSG, f"{pkg}/msg/CustomPoint"))
        types.update(get_types_from_msg(CUSTOM_MSG.format(pkg=pkg), f"{pkg}/msg/CustomMsg"))
    ts.register(types)
    return ts


def is_custom_msg(msgtype: str) -> bool:
    return msgtype in CUSTOM_MSG_TYPES


# one CustomPoint: packed in ROS 1, 4-byte aligned elements in ROS 2 CDR (19 bytes + 1 of padding)
_POINT_FIELDS = {"names": ["offset_time", "x", "y", "z", "reflectivity", "tag", "line"],
                 "formats": ["<u4", "<f4", "<f4", "<f4", "u1", "u1", "u1"], "offsets": [0, 4, 8, 12, 16, 17, 18]}
_POINT_CDR = np.dtype(dict(_POINT_FIELDS, itemsize=20))
_POINT_ROS1 = np.dtype(dict(_POINT_FIELDS, itemsize=19))


class CustomCloud:
    """A CustomMsg decoded straight from its bytes: header stamp, frame id, timebase, point_num and the points
    as a structured array (offset_time x y z reflectivity tag line), without one object per point."""

    def __init__(self, sec: int, nanosec: int, frame_id: str, timebase: int, point_num: int, points: np.ndarray):
        self.stamp_s = float(sec) + float(nanosec) * 1e-9
        self.frame_id, self.timebase, self.point_num, self.points = frame_id, int(timebase), int(point_num), points


def _u32(buf: memoryview, pos: int) -> int:
    if pos + 4 > len(buf):
        raise PointCloudError("CustomMsg truncated")
    return int.from_bytes(buf[pos:pos + 4], "little")


def decode_custom(data: Any, ros1: bool = False) -> CustomCloud:
    """Decode CustomMsg bytes: ROS 2 CDR (with its 4-byte encapsulation header, little endian) or ROS 1.

    Raises PointCloudError on a big-endian payload, a truncated message or point_num != the points."""
    buf = memoryview(bytes(data) if not isinstance(data, (bytes, bytearray, memoryview)) else data).cast("B")
    if ros1:
        base, pos = 0, 4  # seq
    else:
        if len(buf) < 4 or buf[1] != 1:
            raise PointCloudError("CustomMsg is not little-endian CDR")
        base, pos = 4, 4
    sec, nsec = _u32(buf, pos), _u32(buf, pos + 4)
    n_frame = _u32(buf, pos + 8)
    pos += 12
    frame = bytes(buf[pos:pos + n_frame]).split(b"\0", 1)[0].decode(errors="replace")
    pos += n_frame
    if not ros1:
        pos = base + ((pos - base + 7) & ~7)  # uint64 alignment
    if pos + 8 > len(buf):
        raise PointCloudError("CustomMsg truncated")
    timebase = int.from_bytes(buf[pos:pos + 8], "little")
    point_num = _u32(buf, pos + 8)
    count = _u32(buf, pos + 16)  # after lidar_id and rsvd[3]
    pos += 20
    dt = _POINT_ROS1 if ros1 else _POINT_CDR
    need = count * dt.itemsize - (0 if ros1 or count == 0 else 1)  # no padding after the last CDR element
    if pos + need > len(buf):
        raise PointCloudError(f"CustomMsg truncated: {count} points need {need} bytes, {len(buf) - pos} left")
    raw = bytes(buf[pos:pos + need]) + (b"" if ros1 or count == 0 else b"\0")
    pts = np.frombuffer(raw, dtype=dt, count=count)
    if sec > 0x7FFFFFFF:
        sec -= 1 << 32
    if point_num != count:
        raise PointCloudError(f"CustomMsg point_num {point_num} but {count} points")
    return CustomCloud(sec, nsec, frame, timebase, point_num, pts)


def encode_custom_cdr(timebase_ns: int, offset_ns, points, reflectivity, tag, line, frame_id: str) -> bytes:
    """ROS 2 CDR bytes of a CustomMsg (header stamp = timebase), as rosbags / rclpy serialise it."""
    n = len(offset_ns)
    off = np.asarray(offset_ns, dtype=np.int64)
    if n and (off.min() < 0 or off.max() > 0xFFFFFFFF):
        raise ValueError("offset_time must be in [0, 2^32) ns from the timebase")
    arr = np.zeros(n, dtype=_POINT_CDR)
    arr["offset_time"] = off
    p = np.asarray(points, dtype=np.float64).reshape(n, 3)
    arr["x"], arr["y"], arr["z"] = p[:, 0], p[:, 1], p[:, 2]
    arr["reflectivity"] = np.clip(np.round(np.asarray(reflectivity, dtype=np.float64)), 0, 255)
    arr["tag"] = np.asarray(tag, dtype=np.uint8)
    arr["line"] = np.asarray(line).astype(np.uint8)
    sec, nsec = divmod(int(timebase_ns), 1_000_000_000)
    name = frame_id.encode() + b"\0"
    head = b"\x00\x01\x00\x00" + int(sec).to_bytes(4, "little", signed=True) + int(nsec).to_bytes(4, "little")
    head += len(name).to_bytes(4, "little") + name
    head += b"\0" * (-(len(head) - 4) % 8)
    head += int(timebase_ns).to_bytes(8, "little") + n.to_bytes(4, "little") + b"\0" * 4 + n.to_bytes(4, "little")
    body = arr.tobytes()
    return head + (body[:-1] if n else body)


def custom_to_scan(msg: "CustomCloud", time_offset: float = 0.0) -> Scan:
    """Canonical `Scan` from a decoded CustomMsg (`decode_custom` of its bag or subscription bytes).

    Point times are timebase + offset_time in ns, taken through the same absolute-time path as the
    driver's PointCloud2 `timestamp` field (`pointcloud._time_offsets`), so both formats of a sweep give
    the same offsets; ring = line, intensity = reflectivity, tag = the driver's tags (filtered in
    pre-processing).
    """
    rec, header_s, frame, timebase = msg.points, msg.stamp_s, msg.frame_id, msg.timebase
    n = rec.shape[0]
    points = np.empty((n, 3))
    points[:, 0], points[:, 1], points[:, 2] = rec["x"], rec["y"], rec["z"]
    stamp = header_s + float(time_offset)
    read: dict = {"lidar_type": "livox", "fields": tuple(_POINT_FIELDS["names"]), "tag": rec["tag"].copy()}
    times, unit = None, "none"
    if n:
        absolute = (timebase + rec["offset_time"].astype(np.int64)).astype(np.float64)
        times, shift, unit, m = _time_offsets(absolute, header_s, "ns", absolute=True)
        read.update(m)
        read["time_field"] = "offset_time"
        stamp += shift
        read["start_shift"] = shift
    return Scan(stamp=stamp, points=points, intensity=rec["reflectivity"].astype(np.float32),
                ring=rec["line"].astype(np.int16), time=times, time_unit=unit, frame_id=frame, **read)
