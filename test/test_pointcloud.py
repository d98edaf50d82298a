"""PointCloud2 <-> numpy: driver layouts, byte order, padding, organised clouds, time units, errors.

Reference messages are packed point by point with `struct` (an independent slow form), not
with the module's own dtype builder.
"""
import math
import struct
from types import SimpleNamespace as NS

import numpy as np
import pytest

from loglio2_ros.io import pointcloud as pc
from loglio2_ros.io.pointcloud import PointCloudError

FMT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
STAMP = (1_700_000_000, 250_000_000)
STAMP_S = STAMP[0] + STAMP[1] * 1e-9


def ts():
    return pc._rosbags_typestore()


def packed_msg(columns, fields, point_step, height=1, row_pad=0, big=False, stamp=STAMP, data_kind="bytes"):
    """Build a PointCloud2-like object by packing every value with struct.

    columns: {name: array of shape (n,) or (n, count)}; fields: [(name, offset, datatype, count)].
    """
    n = len(next(iter(columns.values())))
    assert n % height == 0
    width = n // height
    row_step = point_step * width + row_pad
    buf = bytearray(b"\xee" * (row_step * height))  # garbage in the padding
    order = ">" if big else "<"
    for k in range(n):
        r, c = divmod(k, width)
        base = r * row_step + c * point_step
        for name, off, dt, cnt in fields:
            vals = np.atleast_1d(columns[name][k])
            for e in range(cnt):
                struct.pack_into(order + FMT[dt], buf, base + off + e * struct.calcsize(FMT[dt]), vals[e].item())
    import array

    data = {
        "bytes": lambda: bytes(buf),
        "numpy": lambda: np.frombuffer(bytes(buf), np.uint8),  # rosbags
        "array": lambda: array.array("B", bytes(buf)),  # rclpy
        "list": lambda: list(buf),
    }[data_kind]()
    return NS(
        header=NS(stamp=NS(sec=stamp[0], nanosec=stamp[1]), frame_id="lidar"),
        height=height, width=width,
        fields=[NS(name=f[0], offset=f[1], datatype=f[2], count=f[3]) for f in fields],
        is_bigendian=big, point_step=point_step, row_step=row_step, data=data, is_dense=False,
    )


def random_cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * 20
    t = np.sort(rng.uniform(0, 0.1, n))
    t[0], t[-1] = 0.0, 0.1
    return pts, rng.uniform(0, 255, n).astype(np.float32), rng.integers(0, 64, n), t


# ----------------------------------------------------------------------------------------
# driver layouts through real rosbags messages (serialised and deserialised)
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "layout, unit, t_tol",
    [
        ("velodyne", "s", 1e-8),
        ("ouster", "ns", 1e-9),
        ("ouster_legacy", "ns", 1e-9),
        ("hesai", "absolute", 5e-7),  # float64 epoch seconds: 2.4e-7 s resolution
        ("livox", "absolute", 5e-7),  # float64 epoch ns: 256 ns resolution
        ("generic", "s", 1e-8),
    ],
)
def test_layout_round_trip_rosbags(layout, unit, t_tol):
    pts, inten, ring, t = random_cloud(3000)
    arr = pc.cloud_array(pts, inten, ring, t, layout=layout, stamp=STAMP)
    cls = ts().types["sensor_msgs/msg/PointCloud2"]
    msg = pc.to_pointcloud2(arr, STAMP, "lidar", cls)
    raw = ts().serialize_cdr(msg, cls.__msgtype__)
    back = ts().deserialize_cdr(raw, cls.__msgtype__)
    assert back.point_step == arr.dtype.itemsize
    scan = pc.pointcloud2_to_scan(back, time_offset=0.5)
    assert scan.points.dtype == np.float64 and scan.points.shape == (3000, 3)
    np.testing.assert_array_equal(scan.points, pts.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(scan.intensity, inten)
    np.testing.assert_array_equal(scan.ring, ring.astype(np.int16))
    assert scan.ring.dtype == np.int16 and scan.time.dtype == np.float64
    assert scan.time_unit == unit
    np.testing.assert_allclose(scan.time, t, atol=t_tol)
    assert scan.stamp == pytest.approx(STAMP_S + 0.5, abs=1e-6)
    assert scan.frame_id == "lidar"
    if layout == "livox":
        assert scan.tag.dtype == np.uint8


def test_driver_dtypes_are_exact():
    d = pc.LAYOUTS
    assert d["velodyne"].itemsize == 22 and d["velodyne"].fields["time"][1] == 18
    assert d["ouster"].itemsize == 48 and d["ouster"].fields["t"][0] == np.dtype("<u4")
    assert d["ouster_legacy"].fields["ring"][0] == np.dtype("u1")
    assert d["hesai"].fields["timestamp"] == (np.dtype("<f8"), 24)
    assert d["livox"].itemsize == 26 and d["livox"].fields["timestamp"] == (np.dtype("<f8"), 18)
    assert d["livox"].fields["line"] == (np.dtype("u1"), 17)
    with pytest.raises(ValueError, match="stamp"):
        pc.cloud_array(np.zeros((2, 3)), time=np.zeros(2), layout="livox")


def test_rclpy_round_trip():
    try:
        from sensor_msgs.msg import PointCloud2
    except Exception as err:  # optional dependency
        print(f"rclpy message classes unavailable: {err!r}")
        pytest.skip(f"rclpy/sensor_msgs cannot import: {err}")
    pts, inten, ring, t = random_cloud(2000, seed=3)
    arr = pc.cloud_array(pts, inten, ring, t, layout="ouster")
    msg = pc.to_pointcloud2(arr, STAMP, "os_lidar", PointCloud2)
    assert isinstance(msg, PointCloud2)
    from rclpy.serialization import deserialize_message, serialize_message

    back = deserialize_message(serialize_message(msg), PointCloud2)
    scan = pc.pointcloud2_to_scan(back)
    np.testing.assert_array_equal(scan.points, pts.astype(np.float32))
    np.testing.assert_allclose(scan.time, t, atol=1e-9)
    assert scan.time_unit == "ns" and scan.frame_id == "os_lidar"
    assert scan.stamp == pytest.approx(STAMP_S, abs=1e-9)


# ----------------------------------------------------------------------------------------
# hand-packed messages: byte order, padding, count > 1, organised clouds, data containers
# ----------------------------------------------------------------------------------------
FIELDS_PADDED = [  # gaps between fields, a count=3 field, point_step with tail padding
    ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1),
    ("normal", 16, 7, 3),
    ("intensity", 28, 2, 1),  # uint8 intensity
    ("ring", 30, 4, 1),
    ("time", 32, 8, 1),  # float64 seconds
]


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("data_kind", ["bytes", "numpy", "array", "list"])
def test_packed_padded_bigendian(big, data_kind):
    n = 60
    pts, _, ring, t = random_cloud(n, seed=5)
    rng = np.random.default_rng(9)
    normal = rng.normal(size=(n, 3)).astype(np.float32)
    inten = rng.integers(0, 255, n)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "normal": normal, "intensity": inten, "ring": ring, "time": t}
    msg = packed_msg(cols, FIELDS_PADDED, point_step=48, big=big, data_kind=data_kind)
    view = pc.structured_view(msg)
    np.testing.assert_array_equal(view["normal"], normal)
    np.testing.assert_array_equal(view["ring"], ring)
    scan = pc.pointcloud2_to_scan(msg)
    np.testing.assert_array_equal(scan.points, pts.astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, inten.astype(np.float32))
    np.testing.assert_array_equal(scan.time, t)
    assert scan.time_unit == "s"


def test_zero_copy_dense():
    pts, inten, ring, t = random_cloud(1000)
    arr = pc.cloud_array(pts, inten, ring, t)
    msg = pc.to_pointcloud2(arr, 1.0, "l", ts().types["sensor_msgs/msg/PointCloud2"])
    view = pc.structured_view(msg)
    assert np.shares_memory(view, msg.data)


@pytest.mark.parametrize("row_pad", [0, 12])
def test_organised_cloud_with_padded_rows(row_pad):
    h, w = 4, 25
    n = h * w
    pts, inten, ring, t = random_cloud(n, seed=7)
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("t", 16, 6, 1), ("ring", 20, 2, 1)]
    t_ns = np.round(t * 1e9).astype(np.uint32)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "intensity": inten, "t": t_ns, "ring": ring}
    msg = packed_msg(cols, fields, point_step=24, height=h, row_pad=row_pad)
    grid = pc.structured_view(msg, organised=True)
    assert grid.shape == (h, w)
    np.testing.assert_array_equal(grid["x"][2], pts[2 * w:3 * w, 0].astype(np.float32))
    scan = pc.pointcloud2_to_scan(msg)
    np.testing.assert_array_equal(scan.points, pts.astype(np.float32))
    np.testing.assert_array_equal(scan.ring, ring)
    assert scan.time_unit == "ns" and scan.lidar_type == "ouster"
    np.testing.assert_allclose(scan.time, t_ns * 1e-9, atol=1e-12)


def test_to_pointcloud2_bigendian_and_organised():
    pts, inten, ring, t = random_cloud(40)
    arr = pc.cloud_array(pts, inten, ring, t)
    big = arr.astype(arr.dtype.newbyteorder(">")).reshape(4, 10)
    msg = pc.to_pointcloud2(big, 2.5, "l", ts().types["sensor_msgs/msg/PointCloud2"])
    assert msg.is_bigendian and msg.height == 4 and msg.width == 10
    assert msg.row_step == 10 * 22 and msg.data.size == 40 * 22
    # the bytes are big-endian: check one float independently
    assert struct.unpack_from(">f", bytes(msg.data), 22 * 3 + 4)[0] == np.float32(pts[3, 1])
    scan = pc.pointcloud2_to_scan(msg)
    np.testing.assert_array_equal(scan.points, pts.astype(np.float32))
    np.testing.assert_allclose(scan.time, t, atol=1e-8)


def test_plain_xyz_and_xyzi_have_no_time():
    pts = np.random.default_rng(2).normal(size=(50, 3))
    cls = ts().types["sensor_msgs/msg/PointCloud2"]
    s = pc.pointcloud2_to_scan(pc.to_pointcloud2(pts, 3.0, "l", cls))
    assert s.time is None and s.time_unit == "none" and s.intensity is None and s.ring is None
    np.testing.assert_array_equal(s.points, pts.astype(np.float32))
    s = pc.pointcloud2_to_scan(pc.to_pointcloud2(pc.cloud_array(pts, intensity=np.arange(50.0), layout="generic"), 3.0, "l", cls))
    assert s.time is None and s.time_unit == "none" and s.stamp == 3.0
    np.testing.assert_array_equal(s.intensity, np.arange(50, dtype=np.float32))


def test_nan_points_pass_through():
    pts, inten, ring, t = random_cloud(100)
    pts[[3, 50]] = np.nan
    pts[7, 2] = np.inf
    msg = pc.to_pointcloud2(pc.cloud_array(pts, inten, ring, t), 0.0, "l", ts().types["sensor_msgs/msg/PointCloud2"])
    s = pc.pointcloud2_to_scan(msg)
    assert len(s) == 100 and np.isnan(s.points[3]).all() and np.isinf(s.points[7, 2])


# ----------------------------------------------------------------------------------------
# time units
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("sweep", [0.05, 0.1, 0.2])
@pytest.mark.parametrize("unit, per_s", [("s", 1.0), ("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_detect_time_unit(sweep, unit, per_s):
    v = np.linspace(0.0, sweep, 1000) * per_s
    v[5] = np.nan
    scale, got = pc.detect_time_unit(v)
    assert got == unit and scale == pytest.approx(1.0 / per_s)


@pytest.mark.parametrize("unit, per_s", [("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_scan_offsets_in_every_unit(unit, per_s):
    pts, _, _, t = random_cloud(500)
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("time", 16, 8, 1)]
    msg = packed_msg({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "time": t * per_s}, fields, 24)
    s = pc.pointcloud2_to_scan(msg)
    assert s.time_unit == unit
    np.testing.assert_allclose(s.time, t, atol=1e-12)
    assert s.time_unit_detected is None
    # forcing a unit overrides detection; time_unit_detected says what the spread looked like
    s2 = pc.pointcloud2_to_scan(msg, time_unit="s")
    np.testing.assert_allclose(s2.time, t * per_s)
    assert s2.time_unit == "s" and s2.time_unit_detected == unit
    s3 = pc.pointcloud2_to_scan(msg, time_unit=unit)  # forced to what it is: no disagreement
    np.testing.assert_allclose(s3.time, t, atol=1e-12)
    assert s3.time_unit_detected is None
    # values that say nothing about their unit (all equal; or a handful of points) contradict no forced unit
    for n_pts, tt in ((500, np.zeros(500)), (20, t[:20] * per_s)):
        m = packed_msg({"x": pts[:n_pts, 0], "y": pts[:n_pts, 1], "z": pts[:n_pts, 2], "time": tt}, fields, 24)
        assert pc.pointcloud2_to_scan(m, time_unit="ns" if unit != "ns" else "s").time_unit_detected is None


def _time_msg(values, stamp=STAMP, dt=8):
    n = len(values)
    pts = np.zeros((n, 3))
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("timestamp", 12, dt, 1)]
    return packed_msg({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "timestamp": values}, fields, 20, stamp=stamp)


def test_absolute_stamps_relative_to_header():
    t = np.linspace(0, 0.1, 200)
    # epoch seconds starting 30 ms after the header stamp
    s = pc.pointcloud2_to_scan(_time_msg(STAMP_S + 0.03 + t))
    assert s.time_unit == "absolute" and s.time_reference == "header"
    assert s.stamp == pytest.approx(STAMP_S, abs=1e-9)
    np.testing.assert_allclose(s.time, 0.03 + t, atol=5e-7)
    # epoch nanoseconds (Livox)
    s = pc.pointcloud2_to_scan(_time_msg((STAMP_S + 0.03 + t) * 1e9))
    assert s.time_unit == "absolute" and s.time_field_unit == "ns"
    np.testing.assert_allclose(s.time, 0.03 + t, atol=1e-6)
    # header at the end of the sweep: the scan starts at the first point
    s = pc.pointcloud2_to_scan(_time_msg(STAMP_S - 0.1 + t))
    assert s.stamp == pytest.approx(STAMP_S - 0.1, abs=1e-6)
    np.testing.assert_allclose(s.time, t, atol=5e-7)


def test_absolute_stamps_far_from_header_use_minimum():
    t = np.linspace(0, 0.1, 200)
    s = pc.pointcloud2_to_scan(_time_msg((STAMP_S + 50.0 + t) * 1e9))
    assert s.time_reference == "min"
    assert s.stamp == pytest.approx(STAMP_S, abs=1e-9)
    np.testing.assert_allclose(s.time, t, atol=1e-6)


def test_negative_relative_times_shift_the_start():
    t = np.linspace(-0.1, 0.0, 100)  # Velodyne-style: header stamped at the last point
    pts = np.zeros((100, 3))
    msg = packed_msg({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "time": t.astype(np.float32)},
                     [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("time", 12, 7, 1)], 16)
    s = pc.pointcloud2_to_scan(msg)
    assert s.time_unit == "s"
    assert s.stamp == pytest.approx(STAMP_S - 0.1, abs=1e-7)
    np.testing.assert_allclose(s.time, t + 0.1, atol=1e-7)
    assert s.time.min() == 0.0


# ----------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------
def _basic(n=10, **over):
    pts = np.ones((n, 3))
    msg = packed_msg({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 12)
    for k, v in over.items():
        setattr(msg, k, v)
    return msg


def test_error_point_step_too_small():
    with pytest.raises(PointCloudError, match="does not fit in point_step 10"):
        pc.structured_view(_basic(point_step=10))


def test_error_truncated_data():
    msg = _basic()
    msg.data = msg.data[:-1]
    with pytest.raises(PointCloudError, match="119 bytes.*needs 120"):
        pc.structured_view(msg)


def test_error_row_step_too_small():
    with pytest.raises(PointCloudError, match="row_step 100 < point_step"):
        pc.structured_view(_basic(row_step=100))


def test_error_missing_xyz():
    msg = _basic()
    msg.fields = msg.fields[:2]
    with pytest.raises(PointCloudError, match="lacks field.*z.*fields present: x, y"):
        pc.pointcloud2_to_scan(msg)


def test_error_unknown_datatype_and_wrong_xyz_type():
    msg = _basic()
    msg.fields[1] = NS(name="y", offset=4, datatype=9, count=1)
    with pytest.raises(PointCloudError, match="'y' has unknown PointField datatype 9"):
        pc.structured_view(msg)
    msg = _basic()
    msg.fields[0] = NS(name="x", offset=0, datatype=2, count=1)
    with pytest.raises(PointCloudError, match="'x' has type u1"):
        pc.structured_view(msg)


def test_empty_cloud():
    msg = _basic(width=0, row_step=0)
    msg.data = b""
    s = pc.pointcloud2_to_scan(msg)
    assert len(s) == 0 and s.points.shape == (0, 3)


def test_rosbags_path_needs_no_rclpy(monkeypatch):
    import sys

    for mod in ("rclpy", "sensor_msgs", "sensor_msgs.msg", "std_msgs", "std_msgs.msg", "builtin_interfaces", "builtin_interfaces.msg"):
        monkeypatch.setitem(sys.modules, mod, None)  # any import of these now raises ImportError
    pts, inten, ring, t = random_cloud(100)
    msg = pc.to_pointcloud2(pc.cloud_array(pts, inten, ring, t, layout="ouster"), 1.0, "l", ts().types["sensor_msgs/msg/PointCloud2"])
    s = pc.pointcloud2_to_scan(msg)
    np.testing.assert_allclose(s.time, t, atol=1e-9)
    with pytest.raises(ImportError):
        import sensor_msgs.msg  # noqa: F401  (the block is effective)


def test_real_ouster_os1_128_bytes():
    """One real Ouster OS-1-128 cloud (test/data, CDR bytes as recorded: 128 x 1024 organised, point_step 48,
    x y z float32, t uint32 ns, ring uint16, range uint32 mm; invalid returns are zeros but for ring) against
    values unpacked with struct, point by point, at every 97th point."""
    import lzma
    from pathlib import Path

    raw = lzma.decompress((Path(__file__).parent / "data" / "ouster_os1_128_scan.cdr.xz").read_bytes())
    msg = ts().deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (128, 1024, 48, 48 * 1024)
    scan = pc.pointcloud2_to_scan(msg)
    assert scan.points.shape == (131072, 3) and scan.time_unit == "ns" and scan.lidar_type == "ouster"
    data = bytes(msg.data)
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    for i in range(0, 131072, 97):
        x, y, z = struct.unpack_from("<3f", data, 48 * i)
        t_ns, = struct.unpack_from("<I", data, 48 * i + 20)
        ring, = struct.unpack_from("<H", data, 48 * i + 26)
        rng_mm, = struct.unpack_from("<I", data, 48 * i + 32)
        np.testing.assert_array_equal(scan.points[i], np.array([x, y, z], np.float32))
        assert scan.ring[i] == ring == i // 1024  # rows are the beams
        if rng_mm == 0:  # an invalid return: zeros
            assert (x, y, z, t_ns) == (0.0, 0.0, 0.0, 0)
        else:
            assert abs(math.sqrt(x * x + y * y + z * z) - rng_mm * 1e-3) < 0.0025  # range to the lens, not the origin (measured 1.1 mm)
            assert scan.stamp + scan.time[i] == pytest.approx(stamp + t_ns * 1e-9, abs=1e-6)
    zero = ~np.any(scan.points != 0.0, axis=1)
    assert 0.15 < zero.mean() < 0.22  # this scan: 18 % invalid returns
    assert 0.099 < scan.time.max() - scan.time[~zero].min() < 0.1  # one 10 Hz sweep
