"""Bag files through rosbags only: read ROS 2 (sqlite3, mcap) and ROS 1 bags, write all three.

Offline input of the pipeline (`loglio2 replay`, `loglio2 sim`): PointCloud2 and
Imu messages become light numpy records in bag time order; the writer produces the
recordings the simulator and `--record` emit. No rclpy here.
"""
from __future__ import annotations

import functools
import logging
import os
import struct
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional

import numpy as np

from loglio2_ros.io import livox
from loglio2_ros.io.pointcloud import PointCloudError, _rosbags_typestore, pointcloud2_to_scan, to_pointcloud2

log = logging.getLogger(__name__)

__all__ = ["BagError", "typestore", "open_bag", "BagReader", "BagWriter", "imu_message", "pointcloud_message"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
SKIP_LOG_MAX = 10  # per reader: unreadable messages logged one by one, the rest only counted


class BagError(RuntimeError):
    """A bag that cannot be opened or read as asked (one-line message)."""


def typestore():
    """The shared ROS 2 Jazzy rosbags typestore (messages are built and serialised with it), with the
    Livox CustomMsg definitions."""
    return livox.register_types(_rosbags_typestore())


@functools.lru_cache(maxsize=1)
def _ros1_typestore():
    """ROS 1 Noetic store (message definitions and md5 sums for ROS 1 connections), plus the
    tf2_msgs/TFMessage definition it lacks (same wire format as ROS 2's)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return livox.register_types(ts)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# ----------------------------------------------------------------------------------------
# recovery: scan truncated / unindexed files record by record (slow path, file order)
# ----------------------------------------------------------------------------------------
_MCAP_MAGIC = b"\x89MCAP0\r\n"


class _Scan:
    """State of one recovery scan: `truncated` is set when a record was cut off."""

    def __init__(self):
        self.truncated = False
        self.unreadable = 0


def _decompress(data: bytes, compression: str, scan: _Scan) -> Optional[bytes]:
    if compression in ("", "none"):
        return data
    try:
        if compression == "bz2":
            import bz2

            return bz2.decompress(data)
        if compression == "zstd":
            from rosbags.rosbag2.storage_mcap import zstd  # whichever zstd rosbags uses

            return zstd.decompress(data)
        if compression == "lz4":
            import lz4.frame  # optional

            return lz4.frame.decompress(data)
    except Exception as err:  # noqa: BLE001
        log.warning("cannot decompress a %s chunk while recovering: %s", compression, _one_line(err))
    scan.unreadable += 1
    return None


def _mcap_string(buf: bytes, pos: int) -> tuple:
    (n,) = struct.unpack_from("<I", buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise struct.error("string past record end")
    return buf[pos + 4:end].decode(), end


def _mcap_records(buf: bytes, schemas: dict, channels: dict, scan: _Scan) -> Iterator[tuple]:
    """Messages (topic, msgtype, t_ns, data) from a run of MCAP records inside a chunk."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            scan.truncated = True
            return
        op = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        body = buf[pos + 9:pos + 9 + length]
        if len(body) < length:
            scan.truncated = True
            return
        pos += 9 + length
        yield from _mcap_record(op, body, schemas, channels, scan)


def _mcap_record(op: int, body: bytes, schemas: dict, channels: dict, scan: _Scan) -> Iterator[tuple]:
    try:
        if op == 0x03:  # Schema: id, name, encoding, data
            (sid,) = struct.unpack_from("<H", body, 0)
            schemas[sid] = _mcap_string(body, 2)[0]
        elif op == 0x04:  # Channel: id, schema_id, topic, message_encoding, metadata
            cid, sid = struct.unpack_from("<HH", body, 0)
            channels[cid] = (_mcap_string(body, 4)[0], schemas.get(sid, ""))
        elif op == 0x05:  # Message: channel_id, sequence, log_time, publish_time, data
            cid, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
            if cid not in channels:
                scan.unreadable += 1
                return
            topic, msgtype = channels[cid]
            yield topic, msgtype, log_time, body[22:]
    except (struct.error, UnicodeDecodeError):
        scan.unreadable += 1


def _scan_mcap(path: Path, scan: _Scan) -> Iterator[tuple]:
    schemas: dict = {}
    channels: dict = {}
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != _MCAP_MAGIC:
            raise BagError(f"{path} is not an MCAP file (bad magic)")
        while True:
            head = f.read(9)
            if not head:
                return
            if len(head) < 9:
                scan.truncated = True
                return
            op = head[0]
            (length,) = struct.unpack_from("<Q", head, 1)
            if length > size - f.tell() and op != 0x06:  # only a (cut) chunk may run past the end: else damage
                scan.truncated = True
                return
            if op in (0x02, 0x0F):  # Footer, DataEnd: the summary section follows
                return
            if op not in (0x03, 0x04, 0x05, 0x06):
                f.seek(length, 1)
                continue
            body = f.read(length)
            if op != 0x06:
                if len(body) < length:
                    scan.truncated = True
                    return
                yield from _mcap_record(op, body, schemas, channels, scan)
                continue
            # Chunk: start, end, uncompressed_size, crc, compression, records
            try:
                comp, p = _mcap_string(body, 28)
                (rlen,) = struct.unpack_from("<Q", body, p)
            except struct.error:
                scan.truncated = True
                return
            records = body[p + 8:p + 8 + rlen]
            if len(records) < rlen:  # cut inside the chunk: parse what is there if uncompressed
                scan.truncated = True
                if comp == "":
                    yield from _mcap_records(records, schemas, channels, scan)
                return
            data = _decompress(records, comp, scan)
            if data is not None:
                yield from _mcap_records(data, schemas, channels, scan)


def _ros1_header(buf: bytes) -> dict:
    out, pos = {}, 0
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        field = buf[pos + 4:pos + 4 + n]
        pos += 4 + n
        name, _, value = field.partition(b"=")
        out[name.decode(errors="replace")] = value
    return out


def _ros1_msgtype(name: str) -> str:
    pkg, _, msg = name.partition("/")
    return f"{pkg}/msg/{msg}" if "/msg/" not in name else name


def _ros1_records(read, conns: dict, scan: _Scan, in_chunk: bool) -> Iterator[tuple]:
    """Messages (topic, msgtype, t_ns, ros1_data) from ROS 1 records; `read(n)` returns bytes."""
    while True:
        raw = read(4)
        if not raw:
            return
        if len(raw) < 4:
            scan.truncated = True
            return
        (hlen,) = struct.unpack("<I", raw)
        header = read(hlen)
        raw = read(4)
        if len(header) < hlen or len(raw) < 4:
            scan.truncated = True
            return
        (dlen,) = struct.unpack("<I", raw)
        hdr = _ros1_header(header)
        op = hdr.get("op", b"\x00")[0]
        data = read(dlen)
        partial = len(data) < dlen
        if op == 0x05 and not in_chunk:  # Chunk
            comp = hdr.get("compression", b"none").decode()
            if partial:
                scan.truncated = True
                if comp == "none":
                    yield from _ros1_records(_reader(data), conns, scan, True)
                return
            payload = _decompress(data, comp, scan)
            if payload is not None:
                yield from _ros1_records(_reader(payload), conns, scan, True)
            continue
        if partial:
            if op not in (0x04, 0x06, 0x07):  # a cut index/connection record loses no message
                scan.truncated = True
            return
        try:
            if op == 0x07:  # Connection
                (cid,) = struct.unpack("<I", hdr["conn"])
                conns[cid] = (hdr["topic"].decode(), _ros1_msgtype(_ros1_header(data)["type"].decode()))
            elif op == 0x02:  # Message data
                (cid,) = struct.unpack("<I", hdr["conn"])
                sec, nsec = struct.unpack("<II", hdr["time"])
                if cid not in conns:
                    scan.unreadable += 1
                    continue
                topic, msgtype = conns[cid]
                yield topic, msgtype, sec * 1_000_000_000 + nsec, data
        except (KeyError, struct.error, UnicodeDecodeError):
            scan.unreadable += 1


def _reader(buf: bytes):
    pos = [0]

    def read(n: int) -> bytes:
        out = buf[pos[0]:pos[0] + n]
        pos[0] += len(out)
        return out

    return read


def _scan_ros1(path: Path, scan: _Scan) -> Iterator[tuple]:
    with open(path, "rb") as f:
        if f.readline() != b"#ROSBAG V2.0\n":
            raise BagError(f"{path} is not a ROS 1 bag (bad version line)")
        yield from _ros1_records(f.read, {}, scan, False)


def _scan_sqlite(path: Path, scan: _Scan) -> Iterator[tuple]:
    """Rows of a truncated .db3: pad a copy to its page count, then read row by row."""
    import shutil
    import sqlite3
    import tempfile

    with open(path, "rb") as f:
        head = f.read(100)
    if not head.startswith(b"SQLite format 3\x00"):
        raise BagError(f"{path} is not an SQLite database")
    (page_size,) = struct.unpack_from(">H", head, 16)
    page_size = 65536 if page_size == 1 else page_size
    (pages,) = struct.unpack_from(">I", head, 28)
    with tempfile.TemporaryDirectory(prefix="loglio2_recover_") as tmp:
        copy = Path(tmp) / "bag.db3"
        shutil.copyfile(path, copy)
        size = copy.stat().st_size
        if size < page_size * pages:
            with open(copy, "ab") as f:
                f.truncate(page_size * pages)
        conn = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)
        try:
            try:
                topics = {i: (n, t) for i, n, t in conn.execute("SELECT id, name, type FROM topics")}
            except sqlite3.DatabaseError as err:
                raise BagError(f"{path}: topics table unreadable: {_one_line(err)}") from None
            rows = []
            try:
                for row in conn.execute("SELECT id, topic_id, timestamp FROM messages ORDER BY timestamp"):
                    rows.append(row)
            except sqlite3.DatabaseError:
                rows = []
                try:
                    for row in conn.execute("SELECT id, topic_id, timestamp FROM messages"):
                        rows.append(row)
                except sqlite3.DatabaseError:
                    scan.truncated = True
            good = [r for r in rows if None not in r]
            scan.unreadable += len(rows) - len(good)
            good.sort(key=lambda r: r[2])
            for mid, tid, t_ns in good:
                try:
                    (data,) = conn.execute("SELECT data FROM messages WHERE id=?", (mid,)).fetchone()
                except (sqlite3.DatabaseError, TypeError):
                    scan.unreadable += 1
                    continue
                if tid not in topics or not isinstance(data, (bytes, memoryview)) or len(data) < 4:
                    scan.unreadable += 1
                    continue
                yield topics[tid][0], topics[tid][1], int(t_ns), data
        finally:
            conn.close()


# ----------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------
def _resolve(path: Path) -> tuple:
    """(kind, path): ("any", p) for rosbags' AnyReader (ROS 1 .bag or ROS 2 directory), or
    ("scan", [files]) for storage files that have no metadata.yaml (crashed recording)."""
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "any", path
        files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        if files:
            return "scan", files
        names = sorted(p.name for p in path.iterdir())[:5]
        raise BagError(f"{path} is not a bag directory (no metadata.yaml, no .mcap/.db3; contains {names})")
    if path.suffix == ".bag":
        return "any", path
    if path.suffix in (".mcap", ".db3"):
        if (path.parent / "metadata.yaml").is_file():
            return "any", path.parent
        return "scan", [path]
    raise BagError(f"{path} is not a bag (expected a ROS 2 bag directory, .mcap, .db3 or a ROS 1 .bag)")


def _storage_files(path: Path) -> tuple:
    """Storage files and {topic: message_count} of a ROS 2 bag directory, from metadata.yaml if readable."""
    counts: dict = {}
    files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    try:
        import yaml

        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        listed = [path / Path(x).name for x in info.get("relative_file_paths", [])]
        files = [p for p in listed if p.exists()] or files
        for t in info.get("topics_with_message_count", []):
            counts[t["topic_metadata"]["name"]] = int(t["message_count"])
    except Exception as err:  # noqa: BLE001 - damaged metadata: scan the files alone
        log.debug("metadata.yaml of %s unusable: %s", path, _one_line(err))
    return files, counts


class BagReader:
    """Open bag (use `open_bag`). `.skipped` counts messages that could not be read.

    A bag rosbags cannot open (truncated file, missing index or metadata.yaml) is read by
    scanning its records in file order (`.recovered` is True); readable messages before the
    damage are yielded and the rest counted in `.skipped`.
    """

    def __init__(self, path: Any):
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        kind, target = _resolve(self.path)
        self.skipped = 0
        self._skip_logged = 0
        self.recovered = False
        self._reader = None
        self._expected: dict = {}
        self.is_ros1 = kind == "any" and target.suffix == ".bag"
        if kind == "any":
            try:
                reader = AnyReader([target], default_typestore=typestore())
                reader.open()
                self._reader = reader
            except Exception as err:  # noqa: BLE001 - rosbags raises many types for bad files
                reason = _one_line(err)
                if self.is_ros1:
                    files = [target]
                else:
                    files, self._expected = _storage_files(target)
                if not files:
                    raise BagError(f"cannot open bag {self.path}: {reason}") from None
                self._start_scan(files, f"rosbags cannot open it ({reason})")
        else:
            self._start_scan(target, "no metadata.yaml")
        if self._reader is not None:
            self._conns: dict = {}
            for c in self._reader.connections:
                self._conns.setdefault(c.topic, c.msgtype)

    # recovery --------------------------------------------------------------------------
    def _start_scan(self, files: list, why: str) -> None:
        self._files = list(files)
        self.recovered = True
        if any(f.suffix == ".bag" for f in self._files):
            self.is_ros1 = True
        topics: dict = {}
        counts: dict = {}
        t_min, t_max, n = None, None, 0
        scan = _Scan()
        try:
            for topic, msgtype, t_ns, _ in self._scan_all(scan):
                topics.setdefault(topic, msgtype)
                counts[topic] = counts.get(topic, 0) + 1
                t_min = t_ns if t_min is None else min(t_min, t_ns)
                t_max = t_ns if t_max is None else max(t_max, t_ns)
                n += 1
        except BagError as err:
            raise BagError(f"cannot open bag {self.path}: {why}; {err}") from None
        if n == 0:
            raise BagError(f"cannot open bag {self.path} (corrupt, no readable messages): {why}")
        self._conns = topics
        self._counts = counts
        self._t_range = (t_min, t_max)
        lost = sum(max(self._expected.get(t, 0) - counts.get(t, 0), 0) for t in self._expected)
        log.warning(
            "bag %s is damaged or unindexed (%s): read by scanning, %d messages readable%s",
            self.path.name, why, n, f", {lost} missing" if lost else (", tail truncated" if scan.truncated else ""),
        )

    def _scan_all(self, scan: _Scan) -> Iterator[tuple]:
        for f in self._files:
            if f.suffix == ".mcap":
                yield from _scan_mcap(f, scan)
            elif f.suffix == ".db3":
                yield from _scan_sqlite(f, scan)
            else:
                yield from _scan_ros1(f, scan)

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
        return dict(sorted(self._conns.items()))

    @property
    def start_s(self) -> float:
        if self.recovered:
            return self._t_range[0] * 1e-9
        return self._reader.start_time * 1e-9

    @property
    def duration_s(self) -> float:
        if self.recovered:
            return (self._t_range[1] - self._t_range[0]) * 1e-9
        return self._reader.duration * 1e-9

    @property
    def message_count(self) -> int:
        if self.recovered:
            return int(sum(self._counts.values()))
        return int(self._reader.message_count)

    def _describe_topics(self) -> str:
        return ", ".join(f"{t} ({m})" for t, m in self.topics().items()) or "none"

    def _check_topics(self, topics: Iterable[str], expected: Optional[dict] = None) -> list:
        topics = list(topics)
        for topic in topics:
            if topic not in self._conns:
                raise BagError(f"topic {topic!r} not in bag {self.path.name}; topics found: {self._describe_topics()}")
            if expected and topic in expected and self._conns[topic] != expected[topic]:
                raise BagError(
                    f"topic {topic!r} has type {self._conns[topic]}, expected {expected[topic]}"
                    f"; topics found: {self._describe_topics()}"
                )
        return topics

    def _iter(self, topics: list) -> Iterator[tuple]:
        """(topic, msgtype, t_ns, raw, raw_is_ros1) in bag order; read errors end the stream, counted."""
        wanted = set(topics)
        if self.recovered:
            scan = _Scan()
            got: dict = {}
            for topic, msgtype, t_ns, raw in self._scan_all(scan):
                if topic in wanted:
                    got[topic] = got.get(topic, 0) + 1
                    yield topic, msgtype, t_ns, raw, self.is_ros1
            damaged = int(scan.truncated) + scan.unreadable
            if self._expected:  # metadata.yaml knows how many there were
                lost = max(sum(max(self._expected.get(t, 0) - got.get(t, 0), 0) for t in wanted), damaged if got else 0)
            else:
                lost = damaged
            if lost:
                self.skipped += lost
                log.warning("bag %s: %d unreadable message(s) on %s", self.path.name, lost, ", ".join(sorted(wanted)))
            return
        conns = [c for c in self._reader.connections if c.topic in wanted]
        expected = sum(int(getattr(c, "msgcount", 0) or 0) for c in conns)
        seen = 0
        gen = self._reader.messages(connections=conns)
        while True:
            try:
                conn, t_ns, raw = next(gen)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - corrupt storage
                lost = max(expected - seen, 1)
                self.skipped += lost
                log.warning("bag %s: read error after %d messages, %d unreadable: %s", self.path.name, seen, lost, _one_line(err))
                return
            seen += 1
            yield conn.topic, conn.msgtype, t_ns, raw, self.is_ros1

    def raw_messages(self, topics: Iterable[str]) -> Iterator[tuple]:
        """(topic, t_ns, cdr_bytes, msgtype) in bag order; ROS 1 payloads converted to CDR."""
        ts = typestore()
        for topic, msgtype, t_ns, raw, ros1 in self._iter(self._check_topics(topics)):
            if ros1:
                try:
                    raw = ts.ros1_to_cdr(raw, msgtype)  # on the ROS 2 store (drops Header.seq)
                except Exception as err:  # noqa: BLE001
                    self._skip("cannot convert %s message at %d ns: %s", topic, t_ns, _one_line(err))
                    continue
            yield topic, int(t_ns), bytes(raw), msgtype

    def _skip(self, fmt: str, *args) -> None:
        """Count one skipped message; log the first SKIP_LOG_MAX of them (a damaged bag would flood the log)."""
        self.skipped += 1
        if self._skip_logged < SKIP_LOG_MAX:
            self._skip_logged += 1
            log.warning("bag %s: " + fmt, self.path.name, *args)
            if self._skip_logged == SKIP_LOG_MAX:
                log.warning("bag %s: further skipped messages are counted (bag_messages_skipped), not logged",
                            self.path.name)

    def _deserialize(self, raw: Any, msgtype: str, ros1: bool) -> Any:
        if not self.recovered:
            return self._reader.deserialize(raw, msgtype)
        ts = typestore()
        if ros1:
            raw = ts.ros1_to_cdr(raw, msgtype)
        return ts.deserialize_cdr(raw, msgtype)

    def records(
        self, lidar_topic: str, imu_topic: str, time_offset: float = 0.0, lidar_type: Any = "auto",
        time_unit: str = "auto"
    ) -> Iterator[tuple]:
        """("scan", Scan) and ("imu", (t, gyro(3,), acc(3,))) in bag time order.

        Imu t is its header stamp (s). Unreadable messages are skipped and counted in `.skipped`.
        """
        if lidar_topic == imu_topic:  # one dict key per topic below would hide one of the two type checks
            self._check_topics([lidar_topic])
            wrong = IMU if self._conns[lidar_topic] != IMU else POINTCLOUD2
            raise BagError(f"topic {lidar_topic!r} has type {self._conns[lidar_topic]}, expected {wrong}: it is given "
                           f"as both the LiDAR ({POINTCLOUD2}) and the IMU ({IMU}) topic; "
                           f"topics found: {self._describe_topics()}")
        in_bag = self._conns.get(lidar_topic, "")
        lidar_msg = in_bag if livox.is_custom_msg(in_bag) else POINTCLOUD2  # or a Livox CustomMsg
        topics = self._check_topics([lidar_topic, imu_topic], {lidar_topic: lidar_msg, imu_topic: IMU})
        for topic, msgtype, t_ns, raw, ros1 in self._iter(topics):
            try:
                if topic == lidar_topic and lidar_msg != POINTCLOUD2:  # decoded from its bytes: no object per point
                    rec = ("scan", livox.custom_to_scan(livox.decode_custom(raw, ros1), time_offset=time_offset))
                    yield rec
                    continue
                msg = self._deserialize(raw, msgtype, ros1)
                if topic == lidar_topic:
                    rec = ("scan", pointcloud2_to_scan(msg, time_offset=time_offset, lidar_type=lidar_type,
                                                           time_unit=time_unit))
                else:
                    st = msg.header.stamp
                    av, la = msg.angular_velocity, msg.linear_acceleration
                    rec = (
                        "imu",
                        (float(st.sec) + float(st.nanosec) * 1e-9, np.array([av.x, av.y, av.z]), np.array([la.x, la.y, la.z])),
                    )
            except PointCloudError as err:
                self._skip("bad %s at %d ns skipped: %s", lidar_msg.rsplit("/", 1)[-1], t_ns, err)
                continue
            except Exception as err:  # noqa: BLE001 - corrupt payload
                self._skip("unreadable %s message at %d ns skipped: %s", topic, t_ns, _one_line(err))
                continue
            yield rec


def open_bag(path: Any) -> BagReader:
    """Open a ROS 2 bag directory (sqlite3 or mcap) or a ROS 1 .bag file; raises BagError."""
    try:
        return BagReader(path)
    except (OSError, MemoryError, ValueError, struct.error) as e:  # damage the recovery scan could not parse
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise BagError(f"cannot open bag {path}: corrupt ({type(e).__name__}: {first})") from None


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

