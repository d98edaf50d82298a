"""Bag files through rosbags only: read ROS 2 (sqlite3, mcap) and ROS 1 bags, write all three.

Offline input of the pipeline (DESIGN.md §3 `loglio2 replay`, `loglio2 sim`): PointCloud2 and
Imu messages become light numpy records in bag time order; the writer produces the
recordings the simulator and `--record` emit. No rclpy here.
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional

import numpy as np

from loglio2_ros.io.pointcloud import PointCloudError, _rosbags_typestore, pointcloud2_to_scan, to_pointcloud2

log = logging.getLogger(__name__)

__all__ = ["BagError", "typestore", "open_bag", "BagReader", "BagWriter", "imu_message", "pointcloud_message"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"


class BagError(RuntimeError):
    """A bag that cannot be opened or read as asked (one-line message)."""


def typestore():
    """The shared ROS 2 Jazzy rosbags typestore (messages are built and serialised with it)."""
    return _rosbags_typestore()


@functools.lru_cache(maxsize=1)
def _ros1_typestore():
    """ROS 1 Noetic store (message definitions and md5 sums for ROS 1 connections), plus the
    tf2_msgs/TFMessage definition it lacks (same wire format as ROS 2's)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# ----------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------
def _resolve(path: Path) -> Path:
    """The path rosbags' AnyReader takes: a ROS 1 .bag file or a ROS 2 bag directory."""
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path
        files = sorted(p.name for p in path.iterdir())[:5]
        raise BagError(f"{path} is not a ROS 2 bag directory (no metadata.yaml; contains {files})")
    if path.suffix == ".bag":
        return path
    if path.suffix in (".mcap", ".db3"):
        if (path.parent / "metadata.yaml").is_file():
            return path.parent
        raise BagError(
            f"{path}: a single {path.suffix} file without metadata.yaml is not readable with rosbags; "
            "pass the bag directory"
        )
    raise BagError(f"{path} is not a bag (expected a ROS 2 bag directory or a ROS 1 .bag file)")


class BagReader:
    """Open bag (use `open_bag`). `.skipped` counts messages that could not be read."""

    def __init__(self, path: Any):
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        resolved = _resolve(self.path)
        self.skipped = 0
        self.is_ros1 = resolved.suffix == ".bag"
        try:
            self._reader = AnyReader([resolved], default_typestore=typestore())
            self._reader.open()
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001 - rosbags raises many types for bad files
            raise BagError(f"cannot open bag {self.path} (corrupt or not a bag): {_one_line(err)}") from None
        self._conns = {c.topic: c for c in self._reader.connections}

    # context manager -------------------------------------------------------------------
    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    # metadata --------------------------------------------------------------------------
    def topics(self) -> dict:
        """{topic: msgtype}"""
        return {t: c.msgtype for t, c in sorted(self._conns.items())}

    @property
    def start_s(self) -> float:
        return self._reader.start_time * 1e-9

    @property
    def duration_s(self) -> float:
        return self._reader.duration * 1e-9

    @property
    def message_count(self) -> int:
        return int(self._reader.message_count)

    def _describe_topics(self) -> str:
        return ", ".join(f"{t} ({m})" for t, m in self.topics().items()) or "none"

    def _connections(self, topics: Iterable[str], expected: Optional[dict] = None) -> list:
        conns = []
        for topic in topics:
            all_c = [c for c in self._reader.connections if c.topic == topic]
            if not all_c:
                raise BagError(f"topic {topic!r} not in bag {self.path.name}; topics found: {self._describe_topics()}")
            if expected and topic in expected and all_c[0].msgtype != expected[topic]:
                raise BagError(
                    f"topic {topic!r} has type {all_c[0].msgtype}, expected {expected[topic]}"
                    f"; topics found: {self._describe_topics()}"
                )
            conns.extend(all_c)
        return conns

    def _iter(self, conns: list) -> Iterator:
        """(connection, t_ns, raw) in time order; stops at a read error, counting the rest."""
        expected = sum(int(getattr(c, "msgcount", 0) or 0) for c in conns)
        seen = 0
        gen = self._reader.messages(connections=conns)
        while True:
            try:
                item = next(gen)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - truncated/corrupt storage
                lost = max(expected - seen, 1)
                self.skipped += lost
                log.warning("bag %s: read error after %d messages, %d unreadable: %s", self.path.name, seen, lost, _one_line(err))
                return
            seen += 1
            yield item

    def raw_messages(self, topics: Iterable[str]) -> Iterator[tuple]:
        """(topic, t_ns, cdr_bytes, msgtype) in bag time order; ROS 1 payloads converted to CDR."""
        ts = typestore()
        for conn, t_ns, raw in self._iter(self._connections(list(topics))):
            if self.is_ros1:
                try:
                    raw = ts.ros1_to_cdr(raw, conn.msgtype)  # on the ROS 2 store (drops Header.seq)
                except Exception as err:  # noqa: BLE001
                    self.skipped += 1
                    log.warning("bag %s: cannot convert %s message at %d ns: %s", self.path.name, conn.topic, t_ns, _one_line(err))
                    continue
            yield conn.topic, int(t_ns), bytes(raw), conn.msgtype

    def records(
        self, lidar_topic: str, imu_topic: str, time_offset: float = 0.0, lidar_type: Any = "auto"
    ) -> Iterator[tuple]:
        """("scan", Scan) and ("imu", (t, gyro(3,), acc(3,))) in bag time order.

        Imu t is its header stamp (s). Unreadable messages are skipped and counted in `.skipped`.
        """
        conns = self._connections([lidar_topic, imu_topic], {lidar_topic: POINTCLOUD2, imu_topic: IMU})
        deser = self._reader.deserialize
        for conn, t_ns, raw in self._iter(conns):
            try:
                msg = deser(raw, conn.msgtype)
                if conn.topic == lidar_topic:
                    rec = ("scan", pointcloud2_to_scan(msg, time_offset=time_offset, lidar_type=lidar_type))
                else:
                    st = msg.header.stamp
                    av, la = msg.angular_velocity, msg.linear_acceleration
                    rec = (
                        "imu",
                        (float(st.sec) + float(st.nanosec) * 1e-9, np.array([av.x, av.y, av.z]), np.array([la.x, la.y, la.z])),
                    )
            except PointCloudError as err:
                self.skipped += 1
                log.warning("bag %s: bad PointCloud2 at %d ns skipped: %s", self.path.name, t_ns, err)
                continue
            except Exception as err:  # noqa: BLE001 - corrupt payload
                self.skipped += 1
                log.warning("bag %s: unreadable %s message at %d ns skipped: %s", self.path.name, conn.topic, t_ns, _one_line(err))
                continue
            yield rec


def open_bag(path: Any) -> BagReader:
    """Open a ROS 2 bag directory (sqlite3 or mcap) or a ROS 1 .bag file; raises BagError."""
    return BagReader(path)


# ----------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------
class BagWriter:
    """Write a ROS 2 bag (storage "mcap" | "sqlite3", a directory) or a ROS 1 .bag ("ros1").

    Messages are rosbags objects of the ROS 2 Jazzy typestore (`typestore()`), or CDR bytes
    (`write_raw`); for ROS 1 the CDR is converted with `cdr_to_ros1` and the connection
    carries the ROS 1 (Noetic) definition and md5 sum.
    """

    def __init__(self, path: Any, storage: str = "mcap"):
        self.path = Path(path)
        self.storage = storage
        self._conns: dict = {}
        if self.path.exists():
            raise BagError(f"output bag already exists: {self.path}")
        try:
            if storage == "ros1":
                from rosbags.rosbag1 import Writer as Writer1

                self._writer = Writer1(self.path)
            elif storage in ("mcap", "sqlite3"):
                from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

                plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
            else:
                raise BagError(f"unknown storage {storage!r}; use mcap, sqlite3 or ros1")
            self._writer.open()
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001
            raise BagError(f"cannot create bag {self.path}: {_one_line(err)}") from None
        self.count = 0

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def close(self) -> None:
        if self._writer is not None:
            w, self._writer = self._writer, None
            w.close()

    def add_topic(self, topic: str, msgtype: str):
        if topic in self._conns:
            if self._conns[topic].msgtype != msgtype:
                raise BagError(f"topic {topic!r} already added with type {self._conns[topic].msgtype}")
            return self._conns[topic]
        if msgtype not in typestore().types:
            raise BagError(f"unknown message type {msgtype!r} for topic {topic!r}")
        if self.storage == "ros1":
            conn = self._writer.add_connection(topic, msgtype, typestore=_ros1_typestore())
        else:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
        self._conns[topic] = conn
        return conn

    def write_raw(self, topic: str, t_ns: int, cdr: Any) -> None:
        """Write pre-serialised little-endian CDR bytes on an added topic at bag time t_ns."""
        if topic not in self._conns:
            raise BagError(f"topic {topic!r} was not added (call add_topic first)")
        conn = self._conns[topic]
        data = typestore().cdr_to_ros1(cdr, conn.msgtype) if self.storage == "ros1" else cdr
        self._writer.write(conn, int(t_ns), bytes(data) if not isinstance(data, (bytes, memoryview)) else data)
        self.count += 1

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialise a rosbags message object (topic added on first use from its type)."""
        msgtype = getattr(msg, "__msgtype__", None)
        if msgtype is None:
            raise BagError(f"write({topic!r}) needs a rosbags message object, got {type(msg).__name__}")
        if topic not in self._conns:
            self.add_topic(topic, msgtype)
        elif self._conns[topic].msgtype != msgtype:
            raise BagError(f"topic {topic!r} has type {self._conns[topic].msgtype}, got a {msgtype}")
        self.write_raw(topic, t_ns, typestore().serialize_cdr(msg, msgtype))


# ----------------------------------------------------------------------------------------
# message helpers (rosbags objects)
# ----------------------------------------------------------------------------------------
def _header(stamp: Any, frame_id: str):
    from loglio2_ros.io.pointcloud import _stamp_to_sec_nsec

    ts = typestore()
    sec, nsec = _stamp_to_sec_nsec(stamp)
    return ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
    )


def imu_message(t: Any, gyro, acc, frame_id: str = "imu"):
    """rosbags sensor_msgs/Imu; orientation unknown (orientation_covariance[0] = -1)."""
    ts = typestore()
    V3 = ts.types["geometry_msgs/msg/Vector3"]
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    g = np.asarray(gyro, dtype=np.float64).reshape(3)
    a = np.asarray(acc, dtype=np.float64).reshape(3)
    ocov = np.zeros(9)
    ocov[0] = -1.0
    return ts.types[IMU](
        header=_header(t, frame_id),
        orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=ocov,
        angular_velocity=V3(x=float(g[0]), y=float(g[1]), z=float(g[2])),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
        linear_acceleration_covariance=np.zeros(9),
    )


def pointcloud_message(array: np.ndarray, stamp: Any, frame_id: str = "lidar"):
    """rosbags sensor_msgs/PointCloud2 from a structured array (`cloud_array`) or (N, 3) xyz."""
    return to_pointcloud2(array, stamp, frame_id, typestore().types[POINTCLOUD2])

