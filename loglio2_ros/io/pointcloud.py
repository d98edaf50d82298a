"""sensor_msgs/PointCloud2 <-> numpy, zero-copy, and PointCloud2 -> canonical `Scan`.

Input side of the pipeline (paper Fig. 3, the LiDAR input): the driver's field
layout (Velodyne, Ouster, Hesai, Livox, plain xyz/xyzi) becomes xyz float64, intensity,
ring and per-point time offsets in seconds from the scan start, with the time unit detected
from the spread of the values (drivers disagree on the unit: s, ms, us or ns).

Works on rclpy and rosbags PointCloud2 objects alike (duck typed); rclpy is imported only by
`to_pointcloud2` when given an rclpy class.
"""
from __future__ import annotations

import array as _array
import functools
import logging
import math
from typing import Any, Optional

import numpy as np

from loglio2_ros.core.config import LIDAR_TYPE_CODES
from loglio2_ros.core.measurements import Scan

log = logging.getLogger(__name__)

__all__ = [
    "PointCloudError",
    "DATATYPES",
    "LAYOUTS",
    "pointcloud_dtype",
    "structured_view",
    "detect_time_unit",
    "pointcloud2_to_scan",
    "cloud_array",
    "to_pointcloud2",
]


class PointCloudError(ValueError):
    """A PointCloud2 message that cannot be read safely (bad fields, sizes or types)."""


# sensor_msgs/PointField datatype codes -> numpy base type (without byte order)
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_NP_TO_DATATYPE = {np.dtype(v).str[1:]: k for k, v in DATATYPES.items()}

# candidate field names, in order of preference, per lidar type
_TIME_FIELDS = {
    "velodyne": ("time",),
    "ouster": ("t",),
    "hesai": ("timestamp",),
    "livox": ("timestamp", "offset_time"),
    "generic": (),
}
_AUTO_TIME_FIELDS = ("time", "t", "timestamp", "offset_time", "time_offset", "time_stamp")
_RING_FIELDS = ("ring", "line", "channel")
_INTENSITY_FIELDS = ("intensity", "reflectivity", "i")

# seconds-per-unit decades and the (geometric-mean) spread thresholds between them:
# a 10 Hz sweep spans ~0.1 s = 1e2 ms = 1e5 us = 1e8 ns.
_UNITS = (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9))
_UNIT_THRESHOLDS = (10 ** 0.5, 10 ** 3.5, 10 ** 6.5)  # between s|ms, ms|us, us|ns


# ----------------------------------------------------------------------------------------
# PointCloud2 -> structured numpy view
# ----------------------------------------------------------------------------------------
def _field_tuple(f: Any) -> tuple:
    return str(f.name), int(f.offset), int(f.datatype), int(f.count)


def pointcloud_dtype(fields, point_step: int, is_bigendian: bool = False) -> np.dtype:
    """Structured dtype for PointField descriptions, itemsize = point_step (padding kept).

    `fields`: PointField-like objects (name, offset, datatype, count) or such tuples.
    Raises PointCloudError on unknown datatypes, duplicate names or fields past point_step.
    """
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    point_step = int(point_step)
    for f in fields:
        name, offset, datatype, count = f if isinstance(f, tuple) else _field_tuple(f)
        if datatype not in DATATYPES:
            raise PointCloudError(f"field {name!r} has unknown PointField datatype {datatype} (expected 1..8)")
        if name in names:
            raise PointCloudError(f"duplicate field {name!r} in PointCloud2")
        if offset < 0:
            raise PointCloudError(f"field {name!r} has negative offset {offset}")
        count = max(count, 1)  # some drivers write count=0 for scalars
        base = np.dtype(order + DATATYPES[datatype])
        size = base.itemsize * count
        if offset + size > point_step:
            raise PointCloudError(
                f"field {name!r} (offset {offset}, {size} bytes) does not fit in point_step {point_step}"
            )
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
    if point_step <= 0:
        raise PointCloudError(f"point_step must be positive, got {point_step}")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _byte_buffer(data: Any) -> np.ndarray:
    """uint8 numpy view of a message's `data` without copying where the type allows."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            data = data.view(np.uint8) if data.flags.c_contiguous else np.ascontiguousarray(data).view(np.uint8)
        return data.reshape(-1) if data.ndim != 1 else data
    if isinstance(data, (bytes, bytearray, memoryview, _array.array)):
        mv = memoryview(data)
        if mv.format != "B" or mv.ndim != 1:
            mv = mv.cast("B")
        return np.frombuffer(mv, dtype=np.uint8)
    # list / tuple of ints (rare): one copy
    return np.asarray(data, dtype=np.uint8).reshape(-1)


def _check_xyz(dtype: np.dtype) -> None:
    missing = [c for c in "xyz" if c not in (dtype.names or ())]
    if missing:
        have = ", ".join(dtype.names or ()) or "none"
        raise PointCloudError(f"PointCloud2 lacks field(s) {', '.join(missing)} (fields present: {have})")
    for c in "xyz":
        sub = dtype.fields[c][0]
        if sub.subdtype is not None or sub.kind != "f":
            raise PointCloudError(
                f"field {c!r} has type {sub.str[1:] if sub.subdtype is None else sub}; x/y/z must be float32 or float64 scalars"
            )


def structured_view(msg: Any, organised: bool = False) -> np.ndarray:
    """Zero-copy structured view of a PointCloud2's points.

    Honours fields (name, offset, datatype, count), point_step, row_step, is_bigendian and
    padding. Returns shape (height*width,) by default; with `organised=True` shape
    (height, width), a strided view over the rows. The flat view is zero-copy when the rows are
    dense (row_step == point_step*width, or height == 1); with padded rows and height > 1 it
    is one compacting copy. Never reads outside `data`.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height < 0 or width < 0:
        raise PointCloudError(f"negative cloud size {height}x{width}")
    dtype = pointcloud_dtype(msg.fields, point_step, bool(msg.is_bigendian))
    _check_xyz(dtype)
    buf = _byte_buffer(msg.data)
    n = height * width
    if n == 0:
        empty = np.empty(0, dtype=dtype)
        return empty.reshape(height, width) if organised else empty
    if row_step < point_step * width:
        raise PointCloudError(f"row_step {row_step} < point_step*width = {point_step}*{width}")
    if buf.size < row_step * height:
        raise PointCloudError(
            f"PointCloud2 data has {buf.size} bytes, row_step*height needs {row_step * height} (truncated?)"
        )
    if row_step == point_step * width or height == 1:
        flat = np.frombuffer(buf, dtype=dtype, count=n)
        return flat.reshape(height, width) if organised else flat
    grid = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, offset=0, strides=(row_step, point_step))
    return grid if organised else grid.reshape(-1)  # padded rows: one compacting copy


# ----------------------------------------------------------------------------------------
# time handling
# ----------------------------------------------------------------------------------------
def detect_time_unit(values: np.ndarray) -> tuple[float, str]:
    """(scale_to_seconds, unit) from the spread max-min of per-point time values.

    A sweep lasts ~0.1 s: spread ~0.1 -> 's', ~1e2 -> 'ms', ~1e5 -> 'us', ~1e8 -> 'ns'. The
    thresholds are the geometric means between those decades (10^0.5, 10^3.5, 10^6.5).
    Non-finite values are ignored; no finite values (or an empty array) gives (1.0, 's').
    """
    v = np.asarray(values)
    if v.size == 0:
        return 1.0, "s"
    if v.dtype.kind == "f":
        finite = np.isfinite(v)
        if not finite.all():
            v = v[finite]
            if v.size == 0:
                return 1.0, "s"
    spread = float(v.max()) - float(v.min())
    for (unit, scale), thr in zip(_UNITS, _UNIT_THRESHOLDS):
        if spread < thr:
            return scale, unit
    return 1e-9, "ns"


def _stamp_seconds(header: Any) -> float:
    st = header.stamp
    return float(st.sec) + float(st.nanosec) * 1e-9


def _pick(names: tuple, candidates: tuple) -> Optional[str]:
    for c in candidates:
        if c in names:
            return c
    return None


def _guess_type(names: tuple) -> str:
    if "line" in names and "tag" in names:
        return "livox"
    if "t" in names:
        return "ouster"
    if "timestamp" in names:
        return "hesai"
    if "time" in names:
        return "velodyne"
    return "generic"


def _time_offsets(raw: np.ndarray, header_s: float, forced_unit: Optional[str], absolute: Optional[bool] = None):
    """Per-point offsets (s) and the shift of the scan start relative to the header stamp.

    `absolute`: True when the field is documented as a clock stamp (Livox `timestamp`), None to judge it
    from the values. Returns (offsets f64, start_shift_s, unit, read): read holds `Scan` fields
    (time_field_unit, time_unit_detected, time_reference, time_invalid). Offsets are >= 0 when any is finite.
    """
    vals = raw.astype(np.float64)
    finite = np.isfinite(vals)
    if not finite.any():
        return None, 0.0, "none", {"time_invalid": int(vals.size)}
    fv = vals if finite.all() else vals[finite]
    vmin, vmax = float(fv.min()), float(fv.max())
    scale, unit = detect_time_unit(fv)
    read = {"time_field_unit": unit}
    if forced_unit is not None:
        if forced_unit != unit and fv.size >= 100 and vmax > vmin:  # a sweep's spread to judge it by
            read["time_unit_detected"] = unit  # what the spread says, against the forced unit
        scale = dict(_UNITS)[forced_unit]
        unit = read["time_field_unit"] = forced_unit
    spread = vmax - vmin
    # "absolute" = a stamp (epoch s/ns, ...) rather than an offset: much larger than the spread
    if absolute is None:
        absolute = vmin * scale > 1.0 and abs(vmin) > 1e3 * spread
    if absolute:
        t0 = vmin * scale
        offsets = (vals - vmin) * scale
        if abs(t0 - header_s) <= 1.0:
            offsets += t0 - header_s  # relative to the header stamp
            read["time_reference"] = "header"
        else:
            read["time_reference"] = "min"  # absolute clock disagrees with the header: trust the header
        unit_out = "absolute"
    else:
        offsets = vals * scale
        read["time_reference"] = "header"
        unit_out = unit
    shift = 0.0
    omin = float(np.min(offsets[finite])) if not finite.all() else float(offsets.min())
    if omin < 0.0:  # header stamped at the end (or middle) of the sweep: start at the first point
        shift = omin
        offsets -= omin
    if not finite.all():
        read["time_invalid"] = int((~finite).sum())
    return offsets, shift, unit_out, read


def pointcloud2_to_scan(
    msg: Any, time_offset: float = 0.0, lidar_type: Any = "auto", time_unit: str = "auto"
) -> Scan:
    """Canonical `Scan` from a PointCloud2 (rclpy or rosbags object).

    stamp = header stamp + time_offset, moved to the earliest point when the driver's times are
    negative (end-stamped clouds). `lidar_type`: auto | velodyne | ouster | hesai | livox |
    generic (or their codes `config.LIDAR_TYPE_CODES`: the reference's 1 livox, 2 velodyne, 3 ouster; 4 hesai,
    5 generic, 0 auto) selects which field
    is the time. `time_unit`: auto (detect from the spread) or s | ms | us | ns to force it.
    """
    view = structured_view(msg)
    names = view.dtype.names
    if isinstance(lidar_type, (int, np.integer)):
        if int(lidar_type) not in LIDAR_TYPE_CODES:
            raise PointCloudError(f"unknown lidar_type code {lidar_type}; known {LIDAR_TYPE_CODES}")
        lidar_type = LIDAR_TYPE_CODES[int(lidar_type)]
    lidar_type = str(lidar_type).lower()
    if lidar_type == "auto":
        lidar_type = _guess_type(names)
    elif lidar_type not in _TIME_FIELDS:
        raise PointCloudError(f"unknown lidar_type {lidar_type!r}; use auto, {', '.join(_TIME_FIELDS)}")
    if time_unit != "auto" and time_unit not in dict(_UNITS):
        raise PointCloudError(f"unknown time_unit {time_unit!r}; use auto, s, ms, us or ns")

    n = view.shape[0]
    pts = np.empty((n, 3), dtype=np.float64)
    pts[:, 0] = view["x"]
    pts[:, 1] = view["y"]
    pts[:, 2] = view["z"]

    def scalar(name):
        col = view[name]
        return col if col.ndim == 1 else col[:, 0]

    f = _pick(names, _INTENSITY_FIELDS)
    intensity = scalar(f).astype(np.float32) if f else None
    f = _pick(names, _RING_FIELDS)
    ring = scalar(f).astype(np.int16) if f else None

    header_s = _stamp_seconds(msg.header)
    stamp = header_s + float(time_offset)
    f = _pick(names, _TIME_FIELDS[lidar_type]) or _pick(names, _AUTO_TIME_FIELDS)
    read: dict = {"lidar_type": lidar_type, "fields": tuple(names)}  # how the cloud was read: `Scan` fields
    if f is None or n == 0:
        times, unit = (None, "none") if f is None else (np.zeros(0), "s")
    else:
        stamped = lidar_type == "livox" and f == "timestamp"  # livox_ros_driver2: absolute ns
        times, shift, unit, m = _time_offsets(scalar(f), header_s, None if time_unit == "auto" else time_unit,
                                              absolute=True if stamped else None)
        read.update(m)
        read["time_field"] = f
        stamp += shift
        read["start_shift"] = shift
    if "tag" in names:
        read["tag"] = scalar("tag").copy()
    log.debug("PointCloud2 %d pts, layout %s, time field %s unit %s", n, lidar_type, f, unit)
    return Scan(
        stamp=stamp,
        points=pts,
        intensity=intensity,
        ring=ring,
        time=times,
        time_unit=unit,
        frame_id=str(msg.header.frame_id),
        **read,
    )


# ----------------------------------------------------------------------------------------
# numpy -> driver layouts -> PointCloud2
# ----------------------------------------------------------------------------------------
def _dt(fields: list, itemsize: int) -> np.dtype:
    return np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [f[1] for f in fields],
            "offsets": [f[2] for f in fields],
            "itemsize": itemsize,
        }
    )


# exact driver point layouts (name, type, offset), point_step
LAYOUTS = {
    # velodyne_pointcloud PointcloudXYZIRT (PointCloud2Modifier, packed)
    "velodyne": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12),
                     ("ring", "<u2", 16), ("time", "<f4", 18)], 22),
    # ouster_ros::Point (EIGEN_ALIGN16, PCL_ADD_POINT4D padding)
    "ouster": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16),
                   ("t", "<u4", 20), ("reflectivity", "<u2", 24), ("ring", "<u2", 26),
                   ("ambient", "<u2", 28), ("range", "<u4", 32)], 48),
    # older ouster_ros (FAST-LIO's ouster_ros::Point): ring uint8
    "ouster_legacy": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16),
                          ("t", "<u4", 20), ("reflectivity", "<u2", 24), ("ring", "<u1", 26),
                          ("ambient", "<u2", 28), ("range", "<u4", 32)], 48),
    # Hesai PandarPointXYZIRT (timestamp = absolute seconds)
    "hesai": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16),
                  ("timestamp", "<f8", 24), ("ring", "<u2", 32)], 48),
    # livox_ros_driver2 LivoxPointXyzrtlt (packed; timestamp = absolute ns as float64)
    "livox": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12),
                  ("tag", "u1", 16), ("line", "u1", 17), ("timestamp", "<f8", 18)], 26),
}


def _stamp_to_sec_nsec(stamp: Any) -> tuple[int, int]:
    """float seconds, (sec, nanosec) tuple or a Time-like object -> (sec, nanosec)."""
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec), int(stamp.nanosec)
    if isinstance(stamp, tuple) and len(stamp) == 2:
        return int(stamp[0]), int(stamp[1])
    s = float(stamp)
    if not math.isfinite(s):
        raise ValueError(f"stamp must be finite, got {stamp!r}")
    ns = int(round(s * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def cloud_array(
    points: np.ndarray,
    intensity: Optional[np.ndarray] = None,
    ring: Optional[np.ndarray] = None,
    time: Optional[np.ndarray] = None,
    layout: str = "velodyne",
    stamp: Any = None,
) -> np.ndarray:
    """Structured array with the exact driver dtype of `layout`.

    layout: velodyne | ouster | ouster_legacy | hesai | livox | generic. `time` is given as
    offsets in s from the scan start; it is written as the driver does: velodyne float32 s,
    ouster uint32 ns, hesai float64 absolute s (= stamp + offset), livox float64 absolute ns.
    hesai and livox need `stamp` (scan start, float seconds or (sec, nanosec)). Missing
    intensity/ring/time are written as zeros, except in `generic`, which only holds the
    fields given (xyz [+ intensity f4] [+ ring u2] [+ time f4 s], packed).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    n = pts.shape[0]

    def col(v, name):
        if v is None:
            return None
        v = np.asarray(v)
        if v.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {v.shape}")
        return v

    intensity, ring, time = col(intensity, "intensity"), col(ring, "ring"), col(time, "time")
    layout = layout.lower()
    if layout == "generic":
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if intensity is not None:
            fields.append(("intensity", "<f4"))
        if ring is not None:
            fields.append(("ring", "<u2"))
        if time is not None:
            fields.append(("time", "<f4"))
        dtype = np.dtype(fields)  # packed
    elif layout in LAYOUTS:
        dtype = LAYOUTS[layout]
    else:
        raise ValueError(f"unknown layout {layout!r}; use {', '.join(list(LAYOUTS) + ['generic'])}")
    out = np.zeros(n, dtype=dtype)
    out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        out["intensity"] = intensity
    if ring is not None:
        out["line" if layout == "livox" else "ring"] = ring
    if layout in ("hesai", "livox"):
        if stamp is None:
            raise ValueError(f"layout {layout!r} stores absolute timestamps: pass stamp= (scan start)")
        sec, nsec = _stamp_to_sec_nsec(stamp)
        off = np.zeros(n) if time is None else np.asarray(time, dtype=np.float64)
        if layout == "hesai":
            out["timestamp"] = (sec + nsec * 1e-9) + off
        else:
            out["timestamp"] = float(sec * 1_000_000_000 + nsec) + off * 1e9
    elif time is not None:
        if layout in ("ouster", "ouster_legacy"):
            out["t"] = np.round(np.asarray(time, dtype=np.float64) * 1e9).astype(np.uint32)
        else:
            out["time"] = time
    return out


@functools.lru_cache(maxsize=1)
def _rosbags_typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _fields_from_dtype(dtype: np.dtype) -> tuple[list, bool]:
    """[(name, offset, datatype, count)], is_bigendian. Raises on mixed byte order."""
    fields, orders = [], set()
    for name in dtype.names:
        sub, offset = dtype.fields[name][:2]
        count = 1
        if sub.subdtype is not None:
            sub, shape = sub.subdtype
            count = int(np.prod(shape))
        key = sub.str[1:]
        if key not in _NP_TO_DATATYPE:
            raise ValueError(f"field {name!r} has dtype {sub} with no PointField datatype")
        if sub.byteorder in "<>":
            orders.add(sub.byteorder)
        elif sub.byteorder == "=":
            orders.add("<" if np.little_endian else ">")
        fields.append((name, int(offset), _NP_TO_DATATYPE[key], count))
    if len(orders) > 1:
        raise ValueError("structured array mixes byte orders; convert it to one byte order first")
    return fields, orders == {">"}


def to_pointcloud2(array: np.ndarray, stamp: Any, frame_id: str, msg_cls: Any, is_dense: bool = False) -> Any:
    """PointCloud2 message from a structured array (1-D, or 2-D (height, width) organised) or
    an (N, 3) xyz array (written as float32).

    `msg_cls`: rclpy `sensor_msgs.msg.PointCloud2` or the rosbags typestore class; header,
    time and field classes are taken from the same family. `stamp`: float seconds,
    (sec, nanosec) or a Time-like object. Padding and the array's byte order are preserved.
    """
    arr = np.asarray(array)
    if arr.dtype.names is None:
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"plain arrays must be (N, 3) xyz, got {arr.shape}")
        arr = cloud_array(arr, layout="generic")
    if arr.ndim == 1:
        height, width = 1, arr.shape[0]
    elif arr.ndim == 2:
        height, width = arr.shape
    else:
        raise ValueError(f"structured array must be 1-D or 2-D (height, width), got {arr.ndim}-D")
    fields, bigendian = _fields_from_dtype(arr.dtype)
    arr = np.ascontiguousarray(arr)
    raw = arr.reshape(-1).view(np.uint8) if arr.size else np.zeros(0, np.uint8)
    sec, nsec = _stamp_to_sec_nsec(stamp)
    point_step = arr.dtype.itemsize

    if hasattr(msg_cls, "__msgtype__") or "rosbags" in getattr(msg_cls, "__module__", ""):
        ts = _rosbags_typestore()
        Time = ts.types["builtin_interfaces/msg/Time"]
        Header = ts.types["std_msgs/msg/Header"]
        Field = ts.types["sensor_msgs/msg/PointField"]
        pf = [Field(name=nm, offset=o, datatype=d, count=c) for nm, o, d, c in fields]
        return msg_cls(
            header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id),
            height=height, width=width, fields=pf, is_bigendian=bigendian,
            point_step=point_step, row_step=point_step * width,
            data=np.array(raw, dtype=np.uint8, copy=True), is_dense=bool(is_dense),
        )
    # rclpy family
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointField
    from std_msgs.msg import Header

    msg = msg_cls()
    msg.header = Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=nm, offset=o, datatype=d, count=c) for nm, o, d, c in fields]
    msg.is_bigendian = bigendian
    msg.point_step = point_step
    msg.row_step = point_step * width
    data = _array.array("B")
    data.frombytes(memoryview(raw))
    msg.data = data
    msg.is_dense = bool(is_dense)
    return msg
