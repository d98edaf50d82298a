"""Replay a recording into the real ROS 2 node (`loglio2 replay BAG` without `--offline`), paper §VI end to end.

In one process: an `OdomNode` and a driver node that publishes the bag's raw CDR with rclpy publishers and
collects /Odometry (and, with `--record`, /path, /planes, /cloud_registered, /Laser_map and TF) from the topics;
`--save-map` writes the node's accumulated map as a PCD at the end.

Flow control without `--rate`: the IMU up to a scan's end is published (and received by the node) before
the scan, and the next scan goes out only once the node has handled the previous one, so no scan is lost.
With `--rate R` the bag is paced by its own time at R x real time, `/clock` is published and the node runs
on `use_sim_time`; scans the node could not keep up with are dropped by its bounded queue, counted and reported.
The summary JSON is the offline runner's (`loglio2_ros.offline.build_summary`).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
RECORD_TOPICS = {
    "/Odometry": "nav_msgs/msg/Odometry",
    "/path": "nav_msgs/msg/Path",
    "/planes": "visualization_msgs/msg/MarkerArray",
    "/cloud_registered": "sensor_msgs/msg/PointCloud2",
    "/Laser_map": "sensor_msgs/msg/PointCloud2",
    "/tf": "tf2_msgs/msg/TFMessage",
}
HANDLE_TIMEOUT_S = 120.0  # a scan the node has not handled after this long (first-scan JIT included) is reported
IMU_AHEAD_MAX = 200  # IMU samples published but not yet received before the driver waits (node depth is 400)


class ReplayError(RuntimeError):
    """The replay could not run (a bad --rate, discovery failed, the node did not come up); one-line message."""


class NodeReplay:
    """An in-process OdomNode + driver/collector node on a private Context. Use as a context manager.

    `play(messages)` takes `BagReader.raw_messages(...)` tuples; afterwards `odometry` holds the received
    (t, xyz, quat) rows, `node` the OdomNode (its pipeline, results and counters) and `stats` the replay counts.
    """

    def __init__(self, cfg, rate: Optional[float] = None, record: Optional[str] = None,
                 domain_id: Optional[int] = None, node_name: str = "loglio2_odom"):
        self.cfg = cfg
        self.rate = rate
        self.record = record
        self.domain_id = domain_id
        self.node_name = node_name
        self.odometry: List[Tuple[float, np.ndarray, np.ndarray]] = []
        self.odometry_rx: List[float] = []  # time.monotonic() at which each /Odometry arrived
        self.scan_publish: List[Tuple[float, float]] = []  # (header stamp s, time.monotonic() at publish)
        self.stats: Dict[str, int] = {"scans_published": 0, "imu_published": 0, "clock_published": 0,
                                      "scans_not_handled": 0, "imu_not_received": 0, "record_errors": 0}
        self._writer = None
        self._spin_stop = threading.Event()
        self._spin_thread = None
        self.ctx = None
        self.node = None
        self.driver = None
        self.executor = None
        self._last_stamp_ns = 0

    # ------------------------------------------------------------------ setup / teardown
    def __enter__(self) -> "NodeReplay":
        self.start()
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def start(self) -> None:
        import rclpy
        from nav_msgs.msg import Odometry, Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Imu, PointCloud2
        from visualization_msgs.msg import MarkerArray

        from loglio2_ros.ros.odom_node import OdomNode, config_parameters

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = OdomNode(context=self.ctx, node_name=self.node_name, keep_results=True,
                                 parameter_overrides=config_parameters(self.cfg, use_sim_time=self.rate is not None))
            self.driver = rclpy.create_node("loglio2_replay", context=self.ctx)
            out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
            in_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
            self.pub_cloud = self.driver.create_publisher(PointCloud2, self.cfg.common.lid_topic, out_qos)
            self.pub_imu = self.driver.create_publisher(
                Imu, self.cfg.common.imu_topic,
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE))
            self.pub_clock = self.driver.create_publisher(Clock, "/clock", out_qos) if self.rate else None
            self.driver.create_subscription(Odometry, "/Odometry", self._on_odom, in_qos, raw=True)
            if self.record:
                from loglio2_ros.io.bags import BagWriter

                self._writer = BagWriter(self.record, storage="sqlite3" if self.record.endswith(".db3") else "mcap")
                for topic, typ in RECORD_TOPICS.items():
                    self._writer.add_topic(topic, typ)
                self.driver.create_subscription(PathMsg, "/path", lambda raw: self._rec("/path", raw), in_qos,
                                                raw=True)
                self.driver.create_subscription(MarkerArray, "/planes", lambda raw: self._rec("/planes", raw, 4),
                                                in_qos, raw=True)
                self.driver.create_subscription(PointCloud2, "/cloud_registered",
                                                lambda raw: self._rec("/cloud_registered", raw), in_qos, raw=True)
                self.driver.create_subscription(PointCloud2, "/Laser_map",
                                                lambda raw: self._rec("/Laser_map", raw), in_qos, raw=True)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.node)
            self.executor.add_node(self.driver)
            self._spin_thread = threading.Thread(target=self._spin, name="loglio2_replay_spin", daemon=False)
            self._spin_thread.start()
            self._wait_matched()
        except BaseException:
            self.close()
            raise

    def _spin(self) -> None:
        while not self._spin_stop.is_set() and self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as e:  # noqa: BLE001 - shutdown races
                if self._spin_stop.is_set() or not self.ctx.ok():
                    return
                log.warning("executor: %s", e)

    def _wait_matched(self, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        need = [(self.pub_cloud, "LiDAR"), (self.pub_imu, "IMU"), (self.node.pub_odom, "/Odometry")]
        if self.record:
            need += [(p, n) for p, n in ((self.node.pub_path, "/path"), (self.node.pub_planes, "/planes"),
                                         (self.node.pub_cloud, "/cloud_registered")) if p is not None]
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p, _ in need):
                return
            time.sleep(0.02)
        missing = [n for p, n in need if p.get_subscription_count() == 0]
        raise ReplayError(f"ROS discovery did not match {', '.join(missing)} within {timeout:.0f} s "
                          "(try FASTDDS_BUILTIN_TRANSPORTS=UDPv4 or another ROS_DOMAIN_ID)")

    def close(self) -> None:
        import rclpy

        if self.node is not None:
            self.node.stop()
        if self.executor is not None:
            self._spin_stop.set()
            self.executor.shutdown(timeout_sec=1.0)
        if self._spin_thread is not None:
            self._spin_thread.join(5.0)
            self._spin_thread = None
        for n in (self.node, self.driver):
            if n is not None:
                try:
                    n.destroy_node()
                except Exception as e:  # noqa: BLE001
                    log.debug("destroy_node: %s", e)
        self.driver = None
        if self.ctx is not None:
            rclpy.try_shutdown(context=self.ctx)
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # ------------------------------------------------------------------ collection (executor thread)
    def _on_odom(self, raw: bytes) -> None:
        from nav_msgs.msg import Odometry
        from rclpy.serialization import deserialize_message

        from loglio2_ros.ros.messages import odometry_to_tum_row, stamp_ns, tf_message

        t_rx = time.monotonic()
        msg = deserialize_message(bytes(raw), Odometry)
        t, xyz, q = odometry_to_tum_row(msg)
        self.odometry.append((t, xyz, q))
        self.odometry_rx.append(t_rx)
        if self._writer is not None:
            try:
                t_ns = stamp_ns(t)
                self._last_stamp_ns = t_ns
                self._writer.write_raw("/Odometry", t_ns, raw)
                self._writer.write("/tf", t_ns, tf_message(t, xyz, q, msg.header.frame_id, msg.child_frame_id))
            except Exception as e:  # noqa: BLE001
                self.stats["record_errors"] += 1
                log.warning("recording /Odometry failed: %s", e)

    def _rec(self, topic: str, raw: bytes, header_offset: int = 0) -> None:
        from loglio2_ros.ros.messages import cdr_header_stamp, stamp_ns

        try:
            try:
                t_ns = stamp_ns(cdr_header_stamp(raw, header_offset))
            except ValueError:  # e.g. an empty MarkerArray: no header to read
                t_ns = self._last_stamp_ns
            self._writer.write_raw(topic, t_ns, raw)
        except Exception as e:  # noqa: BLE001
            self.stats["record_errors"] += 1
            log.warning("recording %s failed: %s", topic, e)

    # ------------------------------------------------------------------ driving
    def _wait_imu_received(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.node.counters["imu_received"] < self.stats["imu_published"]:
            if time.monotonic() > deadline:
                lost = self.stats["imu_published"] - self.node.counters["imu_received"]
                self.stats["imu_not_received"] = max(self.stats["imu_not_received"], lost)
                return
            time.sleep(0.0005)

    def _publish_imu(self, raw: bytes) -> None:
        self.pub_imu.publish(raw)
        self.stats["imu_published"] += 1
        if self.rate is None and self.stats["imu_published"] - self.node.counters["imu_received"] > IMU_AHEAD_MAX:
            self._wait_imu_received(5.0)

    def _publish_scan(self, raw: bytes) -> None:
        from loglio2_ros.ros.messages import cdr_header_stamp

        if self.rate is None:
            self._wait_imu_received(5.0)
        try:
            stamp = cdr_header_stamp(raw)
        except ValueError:
            stamp = math.nan
        self.scan_publish.append((stamp, time.monotonic()))
        self.pub_cloud.publish(raw)
        self.stats["scans_published"] += 1
        if self.rate is None and not self.node.wait_handled(self.stats["scans_published"], HANDLE_TIMEOUT_S):
            self.stats["scans_not_handled"] += 1
            log.warning("scan %d not handled by the node within %.0f s", self.stats["scans_published"],
                        HANDLE_TIMEOUT_S)

    def _publish_clock(self, t_ns: int) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        self.pub_clock.publish(Clock(clock=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)))
        self.stats["clock_published"] += 1

    def play(self, messages, progress=None) -> float:
        """Publish (topic, t_ns, cdr, msgtype) tuples; returns the wall time. `progress(t_ns)` is optional."""
        from loglio2_ros.ros.messages import cdr_header_stamp

        lid, imu = self.cfg.common.lid_topic, self.cfg.common.imu_topic
        span = 1.0 / self.cfg.preprocess.scan_rate + self.cfg.common.lidar_time_offset
        pending: Optional[Tuple[bytes, float]] = None  # a scan waiting for the IMU up to its end
        t0_bag = None
        wall0 = time.perf_counter()
        for topic, t_ns, raw, _typ in messages:
            if self.rate is not None:  # paced by bag time, /clock first
                if t0_bag is None:
                    t0_bag = t_ns
                delay = wall0 + (t_ns - t0_bag) * 1e-9 / self.rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                self._publish_clock(t_ns)
                (self._publish_imu if topic == imu else self._publish_scan)(raw)
            elif topic == imu:
                self._publish_imu(raw)
                if pending is not None:
                    try:
                        t_imu = cdr_header_stamp(raw)
                    except ValueError:
                        t_imu = math.inf
                    if t_imu >= pending[1]:
                        self._publish_scan(pending[0])
                        pending = None
            elif topic == lid:
                if pending is not None:  # the IMU never reached the previous scan's end: send it anyway
                    self._publish_scan(pending[0])
                try:
                    end = cdr_header_stamp(raw) + span
                except ValueError:
                    end = -math.inf  # unreadable header: let the node reject it
                pending = (raw, end)
            if progress is not None:
                progress(t_ns)
        if pending is not None:
            self._publish_scan(pending[0])
        self._finish()
        return time.perf_counter() - wall0

    def _finish(self, timeout: float = HANDLE_TIMEOUT_S) -> None:
        node = self.node
        if self.rate is not None:  # let the transport deliver what was sent, then drain the queue
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and node.counters["clouds_received"] < self.stats["scans_published"]:
                time.sleep(0.01)
            node.wait_handled(node.counters["clouds_received"], timeout)
        if not node.request_flush().wait(timeout):
            log.warning("the node did not finish flushing within %.0f s", timeout)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and len(self.odometry) < node.counters["results_published"]:
            time.sleep(0.01)
        time.sleep(0.05)  # the last /path, /planes, /cloud_registered messages

    def latencies(self) -> np.ndarray:
        """Seconds from a cloud's publication to the /Odometry of that scan (matched by stamp: the odometry
        of a scan is stamped at its end, after the header stamp of its own cloud and before the next)."""
        if not self.scan_publish or not self.odometry:
            return np.zeros(0)
        st = np.array([s for s, _ in self.scan_publish])
        tp = np.array([t for _, t in self.scan_publish])
        out = []
        for (t_odo, _, _), t_rx in zip(self.odometry, self.odometry_rx):
            i = int(np.searchsorted(st, t_odo - 1e-6, side="right")) - 1  # the latest scan that started before
            if 0 <= i < len(st):
                out.append(t_rx - tp[i])
        return np.asarray(out)

    def drop_counts(self) -> Dict[str, int]:
        """Scans that were published but not turned into a pipeline input, by cause."""
        c = self.node.counters
        return {
            "scans_published": self.stats["scans_published"],
            "scans_lost_transport": max(self.stats["scans_published"] - c["clouds_received"], 0),
            "scans_dropped_queue": int(c["scans_dropped_queue"]),
            "scans_rejected": int(c["cloud_errors"]),
            "odometry_received": len(self.odometry),
            "odometry_published": int(c["results_published"]),
        }


def run_node_replay(args) -> int:
    """`loglio2 replay BAG` (no --offline): the recording through the real node; same outputs as offline."""
    from loglio2_ros.io.bags import BagError, open_bag
    from loglio2_ros.io.trajectory import write_tum
    from loglio2_ros.offline import config_from_args, finish_run

    rate = getattr(args, "rate", None)
    if rate is not None and not (math.isfinite(rate) and rate > 0):  # before any work: a one-line CLI error
        raise ReplayError(f"--rate must be a finite number > 0 (x real time), got {rate:g}; "
                          "leave it out to replay as fast as the node keeps up, without drops")
    cfg = config_from_args(args)
    if not Path(args.bag).exists():
        raise BagError(f"no such bag: {args.bag}")
    record = getattr(args, "record", None)
    if record and Path(record).exists():
        raise BagError(f"output bag already exists: {record}")
    lid, imu = cfg.common.lid_topic, cfg.common.imu_topic
    with open_bag(args.bag) as reader:
        topics = reader.topics()
        for topic, typ in ((lid, POINTCLOUD2), (imu, IMU)):
            if topic not in topics:
                raise BagError(f"topic {topic!r} not in bag {Path(args.bag).name}; topics found: "
                               + ", ".join(f"{t} ({m})" for t, m in topics.items()))
            if topics[topic] != typ:
                raise BagError(f"topic {topic!r} has type {topics[topic]}, expected {typ}")
        duration, start_ns = reader.duration_s, int(round(reader.start_s * 1e9))
        bar = None
        if not getattr(args, "no_progress", False):
            from tqdm import tqdm

            bar = tqdm(total=round(duration, 1), unit="s", desc="replay (node)", leave=False,
                       bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")

        def progress(t_ns: int) -> None:
            v = round(min(max((t_ns - start_ns) * 1e-9, 0.0), duration), 1)
            if v - bar.n >= 0.1:
                bar.n = v
                bar.refresh()

        with NodeReplay(cfg, rate=rate, record=record, domain_id=getattr(args, "domain_id", None)) as rp:
            wall = rp.play(reader.raw_messages([lid, imu]), progress if bar is not None else None)
            if bar is not None:
                bar.close()
            skipped = int(getattr(reader, "skipped", 0))
            node = rp.node
            node.stop()
            if getattr(args, "save_map", None):
                print("map: %d points written to %s" % node.save_map(args.save_map)[::-1])
            drops = rp.drop_counts()
            extra = {"runner": "node", "rate": rate, "replay": {**drops, **rp.stats}, "node_counters":
                     {k: int(v) for k, v in sorted(node.counters.items())}}
            if skipped:
                node.pipeline.counters["bag_messages_skipped"] += skipped
            odometry = list(rp.odometry)
    lost = drops["scans_lost_transport"] + drops["scans_dropped_queue"]
    if lost:
        log.warning("%d of %d scans were dropped (%d in transport, %d by the node's queue)%s", lost,
                    drops["scans_published"], drops["scans_lost_transport"], drops["scans_dropped_queue"],
                    f" at --rate {rate}" if rate else "")
    if getattr(args, "out_tum", None):  # the trajectory as received on /Odometry
        if odometry:
            t = np.array([o[0] for o in odometry])
            order = np.argsort(t, kind="stable")
            write_tum(args.out_tum, t[order], np.array([o[1] for o in odometry])[order],
                      np.array([o[2] for o in odometry])[order])
        else:
            write_tum(args.out_tum, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))

    class _Args:  # finish_run writes JSON / plot / summary; the TUM came from /Odometry above
        pass

    a = _Args()
    a.bag, a.gt, a.json, a.plot, a.out_tum = args.bag, getattr(args, "gt", None), getattr(args, "json", None), \
        getattr(args, "plot", None), None
    rc = finish_run(a, node.pipeline, node.results, wall, duration, extra=extra)
    if record:
        print(f"recorded the node's outputs to {record}")
    return rc
