"""The ROS 2 node `loglio2_odom` (`ros2 run loglio2_ros odom_node`): LOG-LIO2 (paper §VI) on live topics.

Callbacks only convert and buffer (PointCloud2 -> Scan, Imu -> (t, gyro, acc)); a worker thread owns the
`Pipeline` and publishes /Odometry, /path, /cloud_registered and /planes (numba kernels are nogil, so the
executor keeps receiving while a scan is processed). The scan queue is bounded (`publish.scan_queue_size`):
the oldest scan is dropped and counted.

Nothing a sensor sends can kill the node: every failure is caught, counted in `node.counters`, logged
(throttled), and the node keeps publishing.

Stopping: `stop()` asks the worker to finish the scan in progress (its results are still published) and joins
it once, bounded; a second call does not wait again. The worker is a daemon thread, so a process can exit
while it is still inside a long pipeline call (a cold numba cache makes the first scan take 20-40 s);
whatever it computes after `destroy_node()` is discarded (counted), never published on a destroyed node.

Parameters are the dotted names of `loglio2_ros.core.config` (defaults from code, `--params-file`, `-p`),
declared with their descriptions; they are read once at start (changing them needs a restart).
"""
from __future__ import annotations

import array
import collections
import dataclasses
import logging
import signal
import sys
import threading
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import ParameterDescriptor

from loglio2_ros.core.config import Config, ConfigError, param_specs, reference_key_unused, unknown_key_message
from loglio2_ros.ros import messages as conv

NODE_NAME = "loglio2_odom"
log = logging.getLogger(__name__)

CLOUD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
IMU_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=400, reliability=ReliabilityPolicy.BEST_EFFORT)
OUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
IMU_BUFFER_MAX = 100_000  # samples waiting for the worker (~8 min at 200 Hz); beyond that the oldest go
ERROR_LOG_PERIOD_S = 5.0
STOP_TIMEOUT_S = 1.5  # how long stop() waits for the scan in progress (main() uses MAIN_STOP_TIMEOUT_S)
MAIN_STOP_TIMEOUT_S = 0.5  # SIGINT/SIGTERM: join the worker this long (a scan takes ~25 ms); exit within 2 s
PUBLISH_WAIT_S = 0.5  # destroy_node() waits this long for a publication in progress
MARKER_COUNTERS = ("markers_added", "markers_deleted", "planes_skipped_invalid")  # PlaneMarkers.counters


# ---------------------------------------------------------------------------------------------- parameters
def _plain(value: Any) -> Any:
    """rclpy parameter values -> plain Python (arrays come back as array.array)."""
    if isinstance(value, (array.array, tuple, np.ndarray)):
        return list(value)
    return value


def declare_config(node: Node) -> Config:
    """Declare every config key (with its description) on `node`, read the values back, validate.

    Declared with dynamic typing, so `1` in a YAML for a float key is accepted (Config converts it);
    any remaining type problem becomes a ConfigError naming the key.
    """
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    values: Dict[str, Any] = {}
    for spec in param_specs():
        desc = ParameterDescriptor(
            description=f"{spec.doc} (default {spec.default!r}; read at start)", dynamic_typing=True)
        try:
            p = node.declare_parameter(spec.name, spec.default, desc)
        except InvalidParameterTypeException as e:  # not expected with dynamic typing; keep the message clear
            raise ConfigError(f"parameter {spec.name}: wrong type ({e}); expected {spec.type.__name__}") from None
        except ParameterException as e:
            raise ConfigError(f"parameter {spec.name}: {e}") from None
        values[spec.name] = _plain(p.value)
    known = {s.name for s in param_specs()} | {"use_sim_time", "qos_overrides"}
    overrides = getattr(node, "_parameter_overrides", {}) or {}  # rclpy keeps them privately; a typo check
    for name in overrides:
        if name not in known and not name.startswith("qos_overrides."):
            why = reference_key_unused(name)
            node.get_logger().warning(  # the offline tools refuse an unknown key; a node keeps running
                f"parameter '{name}' is not used by loglio2_ros: {why}" if why is not None
                else unknown_key_message(name, known, "the node's parameters") + ": ignored")
    return Config.from_flat(values, source="ROS parameters")


def config_parameters(cfg: Config, use_sim_time: Optional[bool] = None) -> List[Parameter]:
    """Parameter overrides that reproduce `cfg` (for in-process nodes: replay, tests)."""
    out = [Parameter(k, value=v) for k, v in cfg.flat().items()]
    if use_sim_time is not None:
        out.append(Parameter("use_sim_time", value=bool(use_sim_time)))
    return out


# ---------------------------------------------------------------------------------------------- logging bridge
class RosLogHandler(logging.Handler):
    """Forwards the library's Python logging (pipeline warnings) to the node's rcutils logger."""

    def __init__(self, ros_logger):
        super().__init__()
        self.ros_logger = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = f"[{record.name}] {record.getMessage()}"
            if record.levelno >= logging.ERROR:
                self.ros_logger.error(msg)
            elif record.levelno >= logging.WARNING:
                self.ros_logger.warning(msg)
            elif record.levelno >= logging.INFO:
                self.ros_logger.info(msg)
            else:
                self.ros_logger.debug(msg)
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            pass


def _strip(res):
    """A ScanResult without its point arrays (kept for the run summary; bounded memory)."""
    try:
        return dataclasses.replace(res, points_world=np.zeros((0, 3), np.float32),
                                   points_world_dense=np.zeros((0, 3), np.float32),
                                   intensity_world=np.zeros(0, np.float32),
                                   intensity_world_dense=np.zeros(0, np.float32))
    except TypeError:
        return res


# ---------------------------------------------------------------------------------------------- the node
class OdomNode(Node):
    """rclpy node `loglio2_odom`. See the module docstring.

    `keep_results=True` keeps every ScanResult (points stripped) in `self.results` for a run summary.
    Counters (`self.counters`): clouds_received, cloud_errors, scans_dropped_queue, imu_received, imu_errors,
    imu_dropped_buffer, processing_errors, publish_errors, scans_consumed, results_published, planes_published,
    results_discarded_stopped (computed after destroy_node began, not published), and the plane-marker counters
    markers_added, markers_deleted, planes_skipped_invalid (these four always present).
    """

    def __init__(self, *, context=None, cli_args: Optional[Sequence[str]] = None,
                 parameter_overrides: Optional[List[Parameter]] = None, keep_results: bool = False,
                 node_name: str = NODE_NAME):
        super().__init__(node_name, context=context, cli_args=list(cli_args) if cli_args else None,
                         parameter_overrides=parameter_overrides)
        try:
            self.config = declare_config(self)
        except BaseException:
            super().destroy_node()
            raise
        from loglio2_ros.core.odometry import Pipeline

        cfg = self.config
        self.pipeline = Pipeline(cfg)
        self.keep_results = keep_results
        self.results: List[Any] = []
        self.counters: Dict[str, int] = collections.Counter({"results_discarded_stopped": 0})
        self._lock = threading.Condition()
        self._scans: collections.deque = collections.deque()
        self._imu: collections.deque = collections.deque()
        self._flush_requested = False
        self._flush_done = threading.Event()
        self._stop = False
        self._stop_waited = False  # stop() joins once; later calls do not wait again
        self._pub_lock = threading.Lock()  # held while publishing; destroy_node takes it to end publishing
        self._destroyed = False
        self._resets_seen = 0
        self._last_planes_t = -np.inf
        self._consecutive_errors = 0

        pub = cfg.publish
        self.odom_frame, self.body_frame = pub.odom_frame, pub.body_frame
        from nav_msgs.msg import Odometry, Path
        from sensor_msgs.msg import Imu, PointCloud2
        from visualization_msgs.msg import MarkerArray

        self.pub_odom = self.create_publisher(Odometry, "/Odometry", OUT_QOS)
        self.pub_path = self.create_publisher(Path, "/path", OUT_QOS) if pub.path_en else None
        self.pub_cloud = self.create_publisher(PointCloud2, "/cloud_registered", OUT_QOS) \
            if pub.scan_publish_en else None
        self.pub_planes = self.create_publisher(MarkerArray, "/planes", OUT_QOS) if pub.pub_voxel_map else None
        from loglio2_ros.ros.markers import PlaneMarkers

        self.plane_markers = PlaneMarkers(max_layer=pub.publish_max_voxel_layer, frame_id=self.odom_frame)
        self._sync_marker_counters()
        self.path_msg = Path()
        self.path_msg.header.frame_id = self.odom_frame
        self.tf_broadcaster = None
        try:
            import tf2_ros  # not on PyPI: present only with an apt/colcon ROS install

            self.tf_broadcaster = tf2_ros.TransformBroadcaster(self)
        except ImportError:
            self.get_logger().info("tf2_ros is not importable: TF camera_init -> body is not broadcast "
                                   "(/Odometry carries the same pose)")

        self.sub_cloud = self.create_subscription(PointCloud2, cfg.common.lid_topic, self._on_cloud, CLOUD_QOS)
        self.sub_imu = self.create_subscription(Imu, cfg.common.imu_topic, self._on_imu, IMU_QOS)
        # daemon: the process may exit while the worker is inside a long pipeline call (see stop())
        self._worker = threading.Thread(target=self._run, name="loglio2_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"{node_name} ready: mode {cfg.odometry.mode}, LiDAR {cfg.common.lid_topic}, IMU {cfg.common.imu_topic}, "
            f"voxel {cfg.mapping.voxel_size} m, queue {pub.scan_queue_size} scans")

    # ------------------------------------------------------------------ callbacks: convert and buffer only
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] += n
            self._lock.notify_all()

    def _on_cloud(self, msg) -> None:
        self._count("clouds_received")
        try:
            from loglio2_ros.io.pointcloud import pointcloud2_to_scan

            scan = pointcloud2_to_scan(msg, time_offset=self.config.common.lidar_time_offset,
                                       lidar_type=self.config.preprocess.lidar_type, time_unit=self.config.time_unit)
        except Exception as e:  # noqa: BLE001 - bad input must never kill the node
            self._count("cloud_errors")
            self.get_logger().warning(f"PointCloud2 rejected ({type(e).__name__}: {e}); "
                                      f"{self.counters['cloud_errors']} so far",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)
            return
        with self._lock:
            if len(self._scans) >= self.config.publish.scan_queue_size:
                self._scans.popleft()
                self.counters["scans_dropped_queue"] += 1
                self.get_logger().warning(
                    f"worker behind: oldest scan dropped ({self.counters['scans_dropped_queue']} so far; "
                    f"publish.scan_queue_size = {self.config.publish.scan_queue_size})",
                    throttle_duration_sec=ERROR_LOG_PERIOD_S)
            self._scans.append(scan)
            self._lock.notify()

    def _on_imu(self, msg) -> None:
        try:
            sample = conv.imu_sample(msg)
        except Exception as e:  # noqa: BLE001
            self._count("imu_errors")
            self.get_logger().warning(f"Imu rejected ({type(e).__name__}: {e})",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)
            return
        with self._lock:
            if len(self._imu) >= IMU_BUFFER_MAX:
                self._imu.popleft()
                self.counters["imu_dropped_buffer"] += 1
            self._imu.append(sample)
            self.counters["imu_received"] += 1
            self._lock.notify()

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            with self._lock:
                while not (self._stop or self._scans or self._imu or self._flush_requested):
                    self._lock.wait(0.2)
                if self._stop:
                    return
                imu = list(self._imu)
                self._imu.clear()
                scan = self._scans.popleft() if self._scans else None
                flush = self._flush_requested and not self._scans and scan is None
            results = []
            for t, g, a in imu:
                try:
                    self.pipeline.add_imu(t, g, a)
                except Exception as e:  # noqa: BLE001
                    self._count("imu_errors")
                    self.get_logger().warning(f"IMU sample failed ({type(e).__name__}: {e})",
                                              throttle_duration_sec=ERROR_LOG_PERIOD_S)
            if imu:  # a waiting scan is processed as soon as the IMU covers its end
                results += self._guarded(self.pipeline.poll)
            if scan is not None:
                results += self._guarded(self.pipeline.add_scan, scan)
            if flush:
                results += self._guarded(self.pipeline.flush)
            self._publish_all(results)
            with self._lock:
                if scan is not None:
                    self.counters["scans_consumed"] += 1
                if flush:
                    self._flush_requested = False
                    self._flush_done.set()
                self._lock.notify_all()

    def _guarded(self, fn, *args) -> list:
        try:
            out = fn(*args)
            self._consecutive_errors = 0
            return list(out or [])
        except Exception as e:  # noqa: BLE001 - the pipeline's own guard covers numeric faults; this is the last line
            self._count("processing_errors")
            self._consecutive_errors += 1
            self.get_logger().error(f"scan processing failed ({type(e).__name__}: {e}); "
                                    f"{self.counters['processing_errors']} so far",
                                    throttle_duration_sec=ERROR_LOG_PERIOD_S)
            log.debug("processing failure", exc_info=True)
            if self._consecutive_errors >= 3:
                self._consecutive_errors = 0
                try:
                    self.pipeline.reset("three scans in a row failed")
                except Exception:  # noqa: BLE001
                    self._count("processing_errors")
            return []

    # ------------------------------------------------------------------ publishing
    def _publish_all(self, results: list) -> None:
        """Publish under `_pub_lock`; nothing once destroy_node() has begun (results counted as discarded)."""
        with self._pub_lock:
            if self._destroyed:
                if results:
                    self._count("results_discarded_stopped", len(results))
                return
            self._publish_all_locked(results)

    def _publish_all_locked(self, results: list) -> None:
        resets = int(self.pipeline.counters.get("resets", 0))
        if resets != self._resets_seen:  # filter and map were cleared: clear the path and the markers too
            self._resets_seen = resets
            self.path_msg.poses = []
            self._last_planes_t = -np.inf
            if self.pub_planes is not None:
                self._try(self.pub_planes.publish, self.plane_markers.clear(results[0].stamp if results else 0.0))
        for res in results:
            if self._destroyed:  # destroy_node gave up waiting for this publication (see PUBLISH_WAIT_S)
                self._count("results_discarded_stopped")
                continue
            self._try(self._publish_result, res)
        if results and self.pub_planes is not None and not self._destroyed:
            self._try(self._publish_planes, results[-1].stamp)

    def _try(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - e.g. publishing while the context shuts down
            self._count("publish_errors")
            self.get_logger().warning(f"publishing failed ({type(e).__name__}: {e})",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)

    def _publish_result(self, res) -> None:
        if self.keep_results:
            self.results.append(_strip(res))
        self.pub_odom.publish(conv.odometry_msg(res, self.odom_frame, self.body_frame))
        if self.pub_path is not None:
            self.path_msg.poses.append(conv.pose_stamped(res, self.odom_frame))
            self.path_msg.header.stamp = self.path_msg.poses[-1].header.stamp
            if self.pub_path.get_subscription_count():
                self.pub_path.publish(self.path_msg)
        if self.pub_cloud is not None and self.pub_cloud.get_subscription_count():
            msg = conv.result_cloud_msg(res, self.config.publish.dense_publish_en, self.odom_frame)
            if msg is not None:
                self.pub_cloud.publish(msg)
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(conv.transform_stamped(res, self.odom_frame, self.body_frame))
        self._count("results_published")

    def _publish_planes(self, t: float) -> None:
        if t - self._last_planes_t < 1.0 / self.config.publish.planes_rate:
            return
        if not self.pub_planes.get_subscription_count():
            return
        self._last_planes_t = t
        planes = self.pipeline.voxel_map.export_planes(changed_only=True)
        msg = self.plane_markers.build(planes, t)
        self._sync_marker_counters()
        if msg is not None:
            self.pub_planes.publish(msg)
            self._count("planes_published")

    # ------------------------------------------------------------------ control (thread-safe)
    def request_flush(self) -> threading.Event:
        """End of data: process what the pipeline still buffers. Returns an Event set when done."""
        with self._lock:
            self._flush_done.clear()
            self._flush_requested = True
            self._lock.notify_all()
        return self._flush_done

    def handled(self) -> int:
        """Clouds the node is done with: handed to the pipeline (processed or buffered by it), dropped from
        the queue, or rejected at conversion."""
        c = self.counters
        return c["scans_consumed"] + c["scans_dropped_queue"] + c["cloud_errors"]

    def wait_handled(self, n_scans: int, timeout: float) -> bool:
        """Block until `handled()` reaches `n_scans` (False on timeout)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self.handled() < n_scans:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop:
                    return False
                self._lock.wait(min(left, 0.1))
        return True

    def queued(self) -> int:
        with self._lock:
            return len(self._scans)

    def _sync_marker_counters(self) -> None:
        """The plane-marker counters (PlaneMarkers.counters) into the node's counters, under the same names."""
        with self._lock:
            for k in MARKER_COUNTERS:
                self.counters[k] = int(self.plane_markers.counters.get(k, 0))

    def summary_counters(self) -> Dict[str, int]:
        return {f"node_{k}": int(v) for k, v in sorted(self.counters.items())}

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> bool:
        """Stop the worker: it finishes the scan in progress (and publishes it) and leaves. The first call
        joins it for at most `timeout` s; later calls do not wait again. True when the worker has ended.

        A worker still busy after the join (a long pipeline call) is left behind: it is a daemon thread, so
        it does not keep the process alive, and what it computes after destroy_node() is not published."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
            first = not self._stop_waited
            self._stop_waited = True
        if first and self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout)
        if self._worker.is_alive():
            if first:
                self.get_logger().warning(f"worker still busy after {timeout:.1f} s (a long pipeline call); "
                                          "not waiting for it: what it computes after destroy_node is discarded")
            return False
        return True

    def destroy_node(self) -> None:
        self.stop()
        # no publication in progress or starting from here on (a worker still busy finds _destroyed set)
        locked = self._pub_lock.acquire(timeout=PUBLISH_WAIT_S)
        if not locked:
            self.get_logger().warning(f"a publication still runs after {PUBLISH_WAIT_S} s: destroying the node "
                                      "anyway (its remaining results are discarded and counted)")
        try:
            self._destroyed = True
        finally:
            if locked:
                self._pub_lock.release()
        super().destroy_node()


# ---------------------------------------------------------------------------------------------- executable
def main(argv: Optional[Sequence[str]] = None) -> int:
    """`ros2 run loglio2_ros odom_node [--ros-args ...]`. Exit 0 on SIGINT/SIGTERM, 2 on a bad parameter."""
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    args = list(sys.argv if argv is None else argv)
    if argv is not None and (not args or args[0].startswith("-")):
        args.insert(0, "odom_node")  # rcl expects the program name first
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] %(name)s: %(message)s")
    from loglio2_ros import prepare_process

    prepare_process()
    # Our own signal handling: rclpy's handler shuts the context down at once, under the feet of a worker that
    # may be publishing (a crash at exit). Here SIGINT/SIGTERM only end the spin; the finally block then stops
    # the worker, destroys the node and shuts the context down, in that order.
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()

    def _interrupt(signum, frame):
        stop.set()

    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    handler = None
    try:
        node = OdomNode()
    except ConfigError as e:
        logging.getLogger(NODE_NAME).error("invalid parameters: %s", e)
        rclpy.try_shutdown()
        for sig, h in previous.items():
            signal.signal(sig, h)
        return 2
    # route the library's logging through the node logger (one place, one format)
    handler = RosLogHandler(node.get_logger())
    pkg_log = logging.getLogger("loglio2_ros")
    pkg_log.addHandler(handler)
    pkg_log.propagate = False
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)  # short waits: a signal is seen within 0.1 s
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        logging.getLogger(NODE_NAME).info("shutting down")  # the context may be gone: no rosout
        pkg_log.removeHandler(handler)
        pkg_log.propagate = True
        node.stop(MAIN_STOP_TIMEOUT_S)  # once, bounded; destroy_node() does not wait again
        executor.shutdown(timeout_sec=0.5)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
