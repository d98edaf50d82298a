"""The ROS 2 node `loglio2_odom` (`ros2 run loglio2_ros odom_node`): LOG-LIO2 (paper §VI) on live topics.

Callbacks only convert and buffer (PointCloud2 or Livox CustomMsg -> Scan, Imu -> (t, gyro, acc)); a worker
thread owns the `Pipeline` and publishes, on topics relative to the node's namespace (FAST-LIO's names):
`Odometry`, `path`, `cloud_registered`, `cloud_registered_body`, `planes`, `Laser_map`; TF odom -> base
(`ros/frames.py`; the `odom_tf` topics without tf2_ros); `/diagnostics`; the `map_save` service
(std_srvs/Trigger). The numba kernels are nogil, so the executor keeps receiving while a scan is processed.
The scan queue is bounded (`publish.scan_queue_size`): the oldest scan is dropped and counted.

Nothing a sensor sends can kill the node: every failure is caught, counted in `node.counters`, logged
(throttled), and the node keeps publishing. A subscribed topic silent for `publish.no_data_timeout` s is
warned about with the publishers the graph shows on it. A LiDAR topic that carries a Livox CustomMsg is
subscribed to raw (`ros/livox.py`, checked every second until a publisher shows the type), or, when the
driver's package is not importable, named once in an error that replaces the no-data warning.

Stopping: `stop()` asks the worker to finish the scan in progress (its results are still published) and joins
it once, bounded; a second call does not wait again. The worker is a daemon thread, so a process can exit
while it is still inside a long pipeline call (a cold numba cache makes the first scan take 20-40 s);
whatever it computes after `destroy_node()` is discarded (counted), never published on a destroyed node.

Parameters are the dotted names of `loglio2_ros.core.config` (defaults from code, `--params-file`, `-p`),
declared with their descriptions. Those of RUNTIME_KEYS can be changed with `ros2 param set`; a change of any
other is refused with the reason (it shapes the filter, the map or the subscriptions: restart the node).
`qos_overrides./<topic>.<publisher|subscription>.<policy>` apply to every topic of the node.
"""
from __future__ import annotations

import array
import collections
import copy
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from loglio2_ros.core.config import (REFERENCE_ALIASES, Config, ConfigError, param_specs, params_sections,
                                     read_yaml, reference_key_unused, resolve_aliases, section_applies,
                                     unknown_key_message)
from loglio2_ros.ros import diagnostics as diag
from loglio2_ros.ros import frames
from loglio2_ros.ros import messages as conv
from loglio2_ros.ros.livox import LivoxTopicWatch, custom_bytes_to_scan
from loglio2_ros.io.pcd import write_pcd
from loglio2_ros.ros.markers import marker_id as mk_id

NODE_NAME = "loglio2_odom"
log = logging.getLogger(__name__)

CLOUD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
IMU_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=400, reliability=ReliabilityPolicy.BEST_EFFORT)
OUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)  # Laser_map: a late joiner gets the last
STATIC_TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
# parameters read at each use (publishing, saving): `ros2 param set` changes them; every other is refused
RUNTIME_KEYS = ("publish.planes_rate", "publish.map_rate", "publish.planes_full_period", "publish.tf",
                "publish.invert_tf", "publish.dense_publish_en", "publish.no_data_timeout",
                "pcd_save.pcd_save_en", "pcd_save.map_file_path")
IMU_BUFFER_MAX = 100_000  # samples waiting for the worker (~8 min at 200 Hz); beyond that the oldest go
ERROR_LOG_PERIOD_S = 5.0
STOP_TIMEOUT_S = 1.5  # how long stop() waits for the scan in progress (main() uses MAIN_STOP_TIMEOUT_S)
MAIN_STOP_TIMEOUT_S = 0.5  # SIGINT/SIGTERM: join the worker this long (many scan periods); exit within 2 s
PUBLISH_WAIT_S = 0.5  # destroy_node() waits this long for a publication in progress
MARKER_COUNTERS = ("markers_added", "markers_deleted", "planes_skipped_invalid")  # PlaneMarkers.counters


# ---------------------------------------------------------------------------------------------- parameters
def _plain(value: Any) -> Any:
    """rclpy parameter values -> plain Python (arrays come back as array.array)."""
    if isinstance(value, (array.array, tuple, np.ndarray)):
        return list(value)
    return value


def params_files(args: Optional[Sequence[str]]) -> List[str]:
    """The `--params-file` paths of ROS arguments (inside `--ros-args ... [--]`)."""
    out, inside, args = [], False, list(args or [])
    for i, a in enumerate(args):
        if a == "--ros-args":
            inside = True
        elif a == "--":
            inside = False
        elif inside and a == "--params-file" and i + 1 < len(args):
            out.append(args[i + 1])
    return out


def check_params_files(args: Optional[Sequence[str]]) -> None:
    """Refuse, with one ConfigError line, a params file rcl would fail on with a traceback: missing, not YAML,
    or a ROS 1 layout (groups at the top level, which the offline tools do read)."""
    for path in params_files(args):
        doc = read_yaml(path)
        if params_sections(doc) is None:
            raise ConfigError(
                f"{path} has no '<node>: ros__parameters:' section (a ROS 1 layout?): the node needs the groups "
                f"under '/**:' and 'ros__parameters:' (the offline tools read it as it is: loglio2 replay "
                f"--params {path})")


def section_warnings(args: Optional[Sequence[str]], node_fqn: str) -> List[str]:
    """A warning per params file none of whose sections applies to this node (its parameters are not applied)."""
    out = []
    for path in params_files(args):
        sections = params_sections(read_yaml(path)) or {}
        if not any(section_applies(k, node_fqn) for k in sections):
            out.append(f"params file {path} has no section for this node ('{node_fqn}') nor '/**': found "
                       + ", ".join(f"'{k}'" for k in sections) + "; none of its parameters is applied")
    return out


def declare_config(node: Node) -> Config:
    """Declare every config key (with its description) on `node`, read the values back, validate.

    Declared with dynamic typing, so `1` in a YAML for a float key is accepted (Config converts it);
    any remaining type problem becomes a ConfigError naming the key. The reference systems' names of our keys
    (REFERENCE_ALIASES) are read as ours; other unknown names are warned about with the reason.
    """
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    values: Dict[str, Any] = {}
    for spec in param_specs():
        when = "changeable at run time" if spec.name in RUNTIME_KEYS else "read at start"
        desc = ParameterDescriptor(description=f"{spec.doc} (default {spec.default!r}; {when})",
                                   dynamic_typing=True)
        try:
            p = node.declare_parameter(spec.name, spec.default, desc)
        except InvalidParameterTypeException as e:  # not expected with dynamic typing; keep the message clear
            raise ConfigError(f"parameter {spec.name}: wrong type ({e}); expected {spec.type.__name__}") from None
        except ParameterException as e:
            raise ConfigError(f"parameter {spec.name}: {e}") from None
        values[spec.name] = _plain(p.value)
    known = {s.name for s in param_specs()} | {"use_sim_time"}
    overrides = getattr(node, "_parameter_overrides", {}) or {}  # rclpy keeps them privately; a typo check
    given = {n: _plain(p.value) for n, p in overrides.items() if n in known or n in REFERENCE_ALIASES}
    aliased = {k: v for k, v in resolve_aliases(given, "the ROS parameters").items() if k not in given}
    for key, value in aliased.items():
        values[key] = value
        node.get_logger().info(f"parameter '{key}' set from its reference name "
                               f"'{next(a for a, k in REFERENCE_ALIASES.items() if k == key and a in given)}'")
    for name in overrides:
        if name in known or name in REFERENCE_ALIASES or name.startswith("qos_overrides."):
            continue
        why = reference_key_unused(name)
        node.get_logger().warning(  # the offline tools refuse an unknown key; a node keeps running
            f"parameter '{name}' is not used by loglio2_ros: {why}" if why is not None
            else unknown_key_message(name, known, "the node's parameters") + ": ignored")
    cfg = Config.from_flat(values, source="ROS parameters")
    if aliased:
        node.set_parameters([Parameter(k, value=v) for k, v in aliased.items()])
    return cfg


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
                 node_name: str = NODE_NAME, global_args: Optional[Sequence[str]] = None):
        check_params_files(cli_args)  # before rcl parses them: one line, not a traceback
        super().__init__(node_name, context=context, cli_args=list(cli_args) if cli_args else None,
                         parameter_overrides=parameter_overrides)
        try:
            for w in section_warnings(list(cli_args or []) + list(global_args or []),
                                      self.get_fully_qualified_name()):
                self.get_logger().warning(w)
            self.config = declare_config(self)
            self._setup_frames()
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
        self._resets_reported = 0
        self._last_planes_t = -np.inf
        self._last_full_planes_t = -np.inf
        self._planes_subs = 0
        self._last_map_t = -np.inf
        self._last_status: Optional[str] = None
        self._last_degenerate = False
        self._consecutive_errors = 0
        self._create_outputs()
        from sensor_msgs.msg import Imu, PointCloud2

        qos_opts = QoSOverridingOptions.with_default_policies()
        self.sub_cloud = self.create_subscription(PointCloud2, cfg.common.lid_topic, self._on_cloud, copy.copy(CLOUD_QOS),
                                                  qos_overriding_options=qos_opts)
        self.sub_imu = self.create_subscription(Imu, cfg.common.imu_topic, self._on_imu, copy.copy(IMU_QOS),
                                                qos_overriding_options=qos_opts)
        # a Livox CustomMsg on the LiDAR topic: subscribed to raw once a publisher shows its type
        self.livox_watch = LivoxTopicWatch(self, self.sub_cloud.topic_name, self._on_cloud, copy.copy(CLOUD_QOS))
        self._livox_timer = self.create_timer(1.0, self._on_livox_timer)
        self._check_qos_overrides()
        self.watchdog = diag.Watchdog((self.sub_cloud.topic_name, self.sub_imu.topic_name), time.monotonic())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(1.0 / cfg.publish.diagnostics_rate, self._on_diagnostics_timer)
        # daemon: the process may exit while the worker is inside a long pipeline call (see stop())
        self._worker = threading.Thread(target=self._run, name="loglio2_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"{self.get_fully_qualified_name()} ready: mode {cfg.odometry.mode}, LiDAR {self.sub_cloud.topic_name}, "
            f"IMU {self.sub_imu.topic_name}, voxel {cfg.mapping.voxel_size} m, queue {cfg.publish.scan_queue_size} "
            f"scans, pose of '{self.base_frame}' in '{self.odom_frame}'")

    def _setup_frames(self) -> None:
        """Frame ids and the base extrinsic (parameter, or TF when publish.base_extrinsic_from_tf)."""
        pub = self.config.publish
        self.odom_frame, self.body_frame = pub.odom_frame, pub.body_frame
        self.base_frame = pub.base_frame or pub.body_frame
        self.lidar_frame = pub.lidar_frame  # "" until the first cloud names it
        self._cloud_frame_checked = False
        self.tf_buffer = None
        self.base_extrinsic: Optional[tuple] = None
        if self.base_frame != self.body_frame and pub.base_extrinsic_from_tf:
            try:
                import tf2_ros
            except ImportError:
                raise ConfigError("publish.base_extrinsic_from_tf needs tf2_ros, which does not import here "
                                  "(ROS 2 from pip): give publish.base_extrinsic_T/R instead") from None
            self.tf_buffer = tf2_ros.Buffer()
            self._tf_listener = tf2_ros.TransformListener(self.tf_buffer, self)
        elif self.base_frame != self.body_frame:
            R = np.asarray(pub.base_extrinsic_R, dtype=float).reshape(3, 3)
            self.base_extrinsic = (R, np.asarray(pub.base_extrinsic_T, dtype=float))

    def _create_outputs(self) -> None:
        cfg, pub = self.config, self.config.publish
        from nav_msgs.msg import Odometry, Path
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger
        from visualization_msgs.msg import MarkerArray
        from diagnostic_msgs.msg import DiagnosticArray

        from loglio2_ros.ros.map_output import MapCloud, ScanChunks
        from loglio2_ros.ros.markers import PlaneMarkers

        qos_opts = QoSOverridingOptions.with_default_policies()

        def publisher(cls, topic, qos, enabled=True):  # a copy: rclpy writes the overrides into the profile
            return self.create_publisher(cls, topic, copy.copy(qos), qos_overriding_options=qos_opts) \
                if enabled else None

        self.pub_odom = publisher(Odometry, "Odometry", OUT_QOS)
        self.pub_path = publisher(Path, "path", OUT_QOS, pub.path_en)
        self.pub_cloud = publisher(PointCloud2, "cloud_registered", OUT_QOS, pub.scan_publish_en)
        self.pub_cloud_body = publisher(PointCloud2, "cloud_registered_body", OUT_QOS,
                                        pub.scan_publish_en and pub.scan_bodyframe_pub_en)
        self.pub_planes = publisher(MarkerArray, "planes", OUT_QOS, pub.pub_voxel_map)
        self.pub_map = publisher(PointCloud2, "Laser_map", LATCHED_QOS, pub.map_en)
        self.pub_diag = publisher(DiagnosticArray, "/diagnostics", OUT_QOS)
        self.plane_markers = PlaneMarkers(max_layer=pub.publish_max_voxel_layer, frame_id=self.odom_frame)
        self._sync_marker_counters()
        self.path_msg = Path()
        self.path_msg.header.frame_id = self.odom_frame
        self.map_cloud = MapCloud(pub.map_voxel_size)
        self.scan_chunks = ScanChunks()
        self._chunks_written = 0
        self.srv_map_save = self.create_service(Trigger, "map_save", self._on_map_save)
        self.tf_out = frames.TfOut(self, OUT_QOS, STATIC_TF_QOS)
        if self.tf_out.kind == "topic" and pub.tf:
            self.get_logger().info(
                "tf2_ros is not importable (ROS 2 from pip): the odometry transform goes to the topic "
                f"'{self.tf_out.pub.topic_name}' (geometry_msgs/TransformStamped) and body -> lidar to "
                f"'{self.tf_out.pub_static.topic_name}' instead of /tf and /tf_static; Odometry carries the pose")
        if self.lidar_frame:
            self._send_lidar_static()

    def _check_qos_overrides(self) -> None:
        """An override rclpy did not declare names no topic of this node: warned, not silently ignored."""
        for name in getattr(self, "_parameter_overrides", {}) or {}:
            if name.startswith("qos_overrides.") and not self.has_parameter(name):
                self.get_logger().warning(
                    f"parameter '{name}' matches no topic and policy of this node: ignored (the form is "
                    "qos_overrides./<topic>.<publisher|subscription>.<reliability|durability|history|depth>, "
                    "topics: " + ", ".join(sorted({e.topic_name for e in (*self.publishers, *self.subscriptions)}))
                    + ")")

    def _send_lidar_static(self) -> None:
        pub = self.config.publish
        if not pub.tf or not self.lidar_frame or self.lidar_frame == self.body_frame:
            return
        R, t = self.config.extrinsic
        self._try(self.tf_out.send_static, frames.transform(self.get_clock().now().nanoseconds * 1e-9,
                                                            self.body_frame, self.lidar_frame, R, t))

    # ------------------------------------------------------------------ parameters at run time
    def _on_set_parameters(self, params) -> SetParametersResult:
        """`ros2 param set`: RUNTIME_KEYS are validated and applied; any other key of ours is refused."""
        ours = {s.name for s in param_specs()}
        change = {p.name: _plain(p.value) for p in params if p.name in ours}
        refused = sorted(set(change) - set(RUNTIME_KEYS))
        if refused:
            return SetParametersResult(successful=False, reason=(
                f"{', '.join(refused)} is read at start (it shapes the filter, the map or the subscriptions): "
                f"restart the node with the new value; changeable at run time: {', '.join(RUNTIME_KEYS)}"))
        if not change:
            return SetParametersResult(successful=True)
        try:
            new = self.config.replace(**change)
        except ConfigError as e:
            return SetParametersResult(successful=False, reason=str(e))
        self.config = new
        self.get_logger().info("parameters changed: " + ", ".join(f"{k} = {v!r}" for k, v in change.items()))
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks: convert and buffer only
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] += n
            self._lock.notify_all()

    def _on_livox_timer(self) -> None:
        if not self._destroyed and self.livox_watch.check() != "waiting":
            self._livox_timer.cancel()

    def _on_cloud(self, msg) -> None:
        """A PointCloud2, or the serialised bytes of a Livox CustomMsg (LivoxTopicWatch's raw subscription)."""
        self._count("clouds_received")
        self.watchdog.seen(self.sub_cloud.topic_name, time.monotonic())
        raw = isinstance(msg, (bytes, bytearray, memoryview))
        if not raw and not self._cloud_frame_checked:
            self._check_cloud_frame(msg.header.frame_id)
        try:
            if raw:
                scan = custom_bytes_to_scan(msg, time_offset=self.config.common.lidar_time_offset)
            else:
                from loglio2_ros.io.pointcloud import pointcloud2_to_scan

                scan = pointcloud2_to_scan(msg, time_offset=self.config.common.lidar_time_offset,
                                           lidar_type=self.config.preprocess.lidar_type,
                                           time_unit=self.config.time_unit)
        except Exception as e:  # noqa: BLE001 - bad input must never kill the node
            self._count("cloud_errors")
            self.get_logger().warning(f"{'CustomMsg' if raw else 'PointCloud2'} rejected ({type(e).__name__}: {e}); "
                                      f"{self.counters['cloud_errors']} so far",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)
            return
        if raw and not self._cloud_frame_checked:
            self._check_cloud_frame(scan.frame_id)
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

    def _check_cloud_frame(self, frame_id: str) -> None:
        """Once: the clouds' frame_id against publish.lidar_frame (or adopt it and send body -> lidar)."""
        self._cloud_frame_checked = True
        if not self.lidar_frame:
            self.lidar_frame = frame_id
            self._send_lidar_static()
        elif frame_id != self.lidar_frame:
            self._count("cloud_frame_mismatch")
            self.get_logger().warning(
                f"clouds on {self.sub_cloud.topic_name} are in frame '{frame_id}', not publish.lidar_frame "
                f"'{self.lidar_frame}': mapping.extrinsic_* is taken as body -> '{self.lidar_frame}' "
                "(warned once; set publish.lidar_frame to the clouds' frame)")

    def _on_imu(self, msg) -> None:
        self.watchdog.seen(self.sub_imu.topic_name, time.monotonic())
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
        if resets != self._resets_seen:  # filter and map were cleared: clear the path, markers and map too
            self._resets_seen = resets
            self.path_msg.poses = []
            self._last_planes_t = -np.inf
            self.map_cloud.clear()
            if self.pub_planes is not None:
                self._try(self.pub_planes.publish, self.plane_markers.clear(results[0].stamp if results else 0.0))
        for res in results:
            if self._destroyed:  # destroy_node gave up waiting for this publication (see PUBLISH_WAIT_S)
                self._count("results_discarded_stopped")
                continue
            self._last_status, self._last_degenerate = res.status, bool(res.degenerate)
            self._try(self._publish_result, res)
            self._try(self._accumulate_map, res)
        if results and not self._destroyed:
            if self.pub_planes is not None:
                self._try(self._publish_planes, results[-1].stamp)
            if self.pub_map is not None:
                self._try(self._publish_map, results[-1].stamp)

    def _try(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - e.g. publishing while the context shuts down
            self._count("publish_errors")
            self.get_logger().warning(f"publishing failed ({type(e).__name__}: {e})",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)

    def _base_pose(self, res):
        """The pose to publish: the IMU's, or the base frame's (frames.base_result); None while the base
        extrinsic is still awaited from TF (counted)."""
        if self.base_frame == self.body_frame:
            return res
        if self.base_extrinsic is None and self.tf_buffer is not None:
            self.base_extrinsic = frames.lookup_base_extrinsic(self.tf_buffer, self.base_frame, self.body_frame)
        if self.base_extrinsic is None:
            self._count("results_waiting_base_tf")
            self.get_logger().warning(f"no TF {self.base_frame} <- {self.body_frame} yet: odometry not published",
                                      throttle_duration_sec=ERROR_LOG_PERIOD_S)
            return None
        return frames.base_result(res, *self.base_extrinsic)

    def _publish_result(self, res) -> None:
        if self.keep_results:
            self.results.append(_strip(res))
        pub = self.config.publish
        pose = self._base_pose(res)
        if pose is not None:
            self.pub_odom.publish(conv.odometry_msg(pose, self.odom_frame, self.base_frame))
            if pub.tf:
                self.tf_out.send(frames.odom_transform(pose, self.odom_frame, self.base_frame, pub.invert_tf))
            if self.pub_path is not None:
                self.path_msg.poses.append(conv.pose_stamped(pose, self.odom_frame))
                self.path_msg.header.stamp = self.path_msg.poses[-1].header.stamp
                if self.pub_path.get_subscription_count():
                    self.pub_path.publish(self.path_msg)
        if self.pub_cloud is not None and self.pub_cloud.get_subscription_count():
            msg = conv.result_cloud_msg(res, pub.dense_publish_en, self.odom_frame)
            if msg is not None:
                self.pub_cloud.publish(msg)
        if self.pub_cloud_body is not None and self.pub_cloud_body.get_subscription_count():
            msg = conv.result_cloud_msg(res, pub.dense_publish_en, self.body_frame, to_body=True)
            if msg is not None:
                self.pub_cloud_body.publish(msg)
        self._count("results_published")

    def _accumulate_map(self, res) -> None:
        """The registered points into the map cloud and the pcd_save.interval chunk."""
        pts, inten = self.map_cloud.add_result(res)
        interval = self.config.pcd_save.interval
        if len(pts) and self.config.pcd_save.pcd_save_en and interval > 0:
            self.scan_chunks.add(pts, inten)
            if self.scan_chunks.scans >= interval:
                self._chunks_written += 1
                path = Path(self.config.pcd_save.map_file_path)
                p, i = self.scan_chunks.take()
                write_pcd(path.with_name(f"{path.stem}_{self._chunks_written}{path.suffix or '.pcd'}"), p, i,
                          self.odom_frame)
                self._count("pcd_files_written")

    def _publish_map(self, t: float) -> None:
        if t - self._last_map_t < 1.0 / self.config.publish.map_rate:
            return
        self._last_map_t = t
        pts, inten = self.map_cloud.arrays()
        if len(pts):
            self.pub_map.publish(conv.cloud_msg(pts, t, self.odom_frame, intensity=inten))
            self._count("maps_published")

    def _publish_planes(self, t: float) -> None:
        if t - self._last_planes_t < 1.0 / self.config.publish.planes_rate:
            return
        subs = self.pub_planes.get_subscription_count()
        new_subscriber, self._planes_subs = subs > self._planes_subs, subs
        if not subs:
            return
        self._last_planes_t = t
        full = new_subscriber or t - self._last_full_planes_t >= self.config.publish.planes_full_period
        planes = self.pipeline.voxel_map.export_planes(changed_only=not full)
        if full:  # the whole map: also delete what is shown but no longer in it
            self._last_full_planes_t = t
            current = {mk_id(i) for i in np.asarray(planes["id"]).reshape(-1)}
            stale = [i for i in self.plane_markers.shown if i not in current]
            planes = dict(planes, removed=np.concatenate([np.asarray(planes["removed"]).reshape(-1),
                                                          np.asarray(stale, dtype=np.int64)]))
        msg = self.plane_markers.build(planes, t)
        self._sync_marker_counters()
        if msg is not None:
            self.pub_planes.publish(msg)
            self._count("planes_published")
            if full:
                self._count("planes_full_published")

    # ------------------------------------------------------------------ map_save, diagnostics, watchdog
    def save_map(self, path: Optional[str] = None) -> Tuple[Path, int]:
        """Write the accumulated map (odom frame) as a binary PCD; returns (path, points)."""
        return self.map_cloud.save(path or self.config.pcd_save.map_file_path, self.odom_frame)

    def _on_map_save(self, request, response):
        try:
            path, n = self.save_map()
            response.success, response.message = True, f"wrote {n} points to {path.resolve()}"
            self.get_logger().info(response.message)
        except Exception as e:  # noqa: BLE001 - a bad path must not kill the node
            response.success, response.message = False, f"map not saved: {type(e).__name__}: {e}"
            self.get_logger().error(response.message)
        return response

    def diagnostics_msg(self):
        """The DiagnosticArray of now (ros/diagnostics.py)."""
        with self._lock:
            node_counters = dict(self.counters)
        pipe = dict.copy(self.pipeline.counters)  # a C-level copy: safe against the worker adding keys
        resets = int(pipe.get("resets", 0))
        state = diag.odometry_state(node_counters.get("imu_received", 0), node_counters.get("clouds_received", 0),
                                    self.pipeline.state is not None, resets, self._resets_reported,
                                    self._last_status, self._last_degenerate)
        self._resets_reported = resets
        silent = self.watchdog.silent(time.monotonic(), self.config.publish.no_data_timeout)
        values = ([(f"node_{k}", v) for k, v in sorted(node_counters.items())]
                  + [(f"pipeline_{k}", v) for k, v in sorted(pipe.items())]
                  + diag.timing_values(self.pipeline.timings))
        return diag.diagnostic_array(self.get_clock().now().to_msg(), f"{self.get_name()}: odometry",
                                     self.sub_cloud.topic_name, state, silent, values)

    def _on_diagnostics_timer(self) -> None:
        if self._destroyed:
            return
        now = time.monotonic()
        for topic in self.watchdog.to_warn(now, self.config.publish.no_data_timeout):
            expected = "sensor_msgs/msg/Imu"
            if topic == self.sub_cloud.topic_name:
                if self.livox_watch.check() == "unavailable":
                    continue  # LivoxTopicWatch named the CustomMsg type and the ways out, once
                expected = self.livox_watch.msgtype
            self._count("no_data_warnings")
            self.get_logger().warning(
                f"no message on {topic} ({expected}, best effort) for {self.config.publish.no_data_timeout:.1f} s; "
                f"publishers seen: {diag.describe_publishers(self.get_publishers_info_by_topic(topic))}")
        self._try(lambda: self.pub_diag.publish(self.diagnostics_msg()))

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
            first = not self._destroyed
            self._destroyed = True
        finally:
            if locked:
                self._pub_lock.release()
        if first and self.config.pcd_save.pcd_save_en:
            try:
                path, n = self.save_map()
                log.info("pcd_save: wrote %d points to %s", n, path)
            except Exception as e:  # noqa: BLE001 - shutting down: report, do not raise
                log.error("pcd_save: map not written (%s: %s)", type(e).__name__, e)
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
    node = None
    handler = None
    try:
        check_params_files(args)  # rcl would end a ROS 1 layout file in a traceback
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = OdomNode(global_args=args)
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


def run(argv: Optional[Sequence[str]] = None) -> None:
    """Process entry point (the `odom_node` executable): `main`, the exit handlers, then the process ends without
    Python's module teardown (about a second with rclpy and numba loaded), so a stop stays within its bound."""
    import atexit

    rc = main(argv)
    atexit._run_exitfuncs()  # the warm-up helper is stopped there
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    run()
