"""The node on a robot, in-process (no launch_testing): the base frame and TF, parameters (missing section,
run-time changes, QoS overrides, ROS 1 layout), /diagnostics, the no-data warning, map output (map_save PCD,
Laser_map and planes for late joiners, cloud_registered_body) and namespaced topics."""
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from loglio2_ros.core import so3  # noqa: E402
from loglio2_ros.core.config import Config, ConfigError  # noqa: E402
from conftest import capture_node_warnings  # noqa: E402


# ------------------------------------------------------------------------------------------------ helpers
class Spinner:
    """Spins an executor with the given nodes in a (non-daemon) thread; stop() joins it."""

    def __init__(self, ctx, *nodes):
        from rclpy.executors import SingleThreadedExecutor

        self.ex = SingleThreadedExecutor(context=ctx)
        for n in nodes:
            self.ex.add_node(n)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin)
        self.thread.start()

    def _spin(self):
        while not self._stop.is_set():
            try:
                self.ex.spin_once(timeout_sec=0.02)
            except Exception:  # noqa: BLE001 - shutdown races
                return

    def stop(self):
        self._stop.set()
        self.ex.shutdown(timeout_sec=1.0)
        self.thread.join(5.0)


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False




def fake_result(rng, t=1.0, n=200):
    from loglio2_ros.core.odometry import ScanResult

    R = so3.exp(rng.normal(size=3))
    A = rng.normal(size=(6, 6)) * 0.01
    pts = rng.normal(size=(n, 3)).astype(np.float32) * 5
    return ScanResult(stamp=t, R=R, p=rng.normal(size=3), v=rng.normal(size=3), quat=so3.quat_from_matrix(R),
                      cov6=A @ A.T + 1e-4 * np.eye(6), omega=rng.normal(size=3), points_world=pts,
                      points_world_dense=pts, intensity_world=np.arange(n, dtype=np.float32),
                      intensity_world_dense=np.arange(n, dtype=np.float32))


def se3(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def tf_matrix(tr):
    q = tr.transform.rotation
    t = tr.transform.translation
    return se3(so3.matrix_from_quat(np.array([q.x, q.y, q.z, q.w])), [t.x, t.y, t.z])


def pose_matrix(pose):
    q, t = pose.orientation, pose.position
    return se3(so3.matrix_from_quat(np.array([q.x, q.y, q.z, q.w])), [t.x, t.y, t.z])


BASE_R = so3.exp(np.array([0.1, -0.4, 1.2]))
BASE_T = np.array([0.3, -0.2, 0.5])  # the IMU in base_link


def base_overrides(**more):
    from rclpy.parameter import Parameter

    vals = {"publish.base_frame": "base_link", "publish.base_extrinsic_R": [float(x) for x in BASE_R.reshape(-1)],
            "publish.base_extrinsic_T": [float(x) for x in BASE_T], **more}
    return [Parameter(k, value=v) for k, v in vals.items()]


# ------------------------------------------------------------------------------------------------ frames
def test_base_pose_is_the_imu_pose_conjugated_by_the_extrinsic():
    from loglio2_ros.ros.frames import base_result

    rng = np.random.default_rng(4)
    res = fake_result(rng)
    A = se3(BASE_R, BASE_T)
    b = base_result(res, BASE_R, BASE_T)
    expect = A @ se3(res.R, res.p) @ np.linalg.inv(A)
    assert np.max(np.abs(se3(b.R, b.p) - expect)) < 1e-9
    assert np.max(np.abs(so3.matrix_from_quat(b.quat) - expect[:3, :3])) < 1e-9
    # velocities by finite differences of the conjugated motion (IMU: p + v dt, R Exp(omega dt))
    dt = 1e-6
    T2 = A @ se3(res.R @ so3.exp(res.omega * dt), res.p + res.v * dt) @ np.linalg.inv(A)
    assert np.allclose((T2[:3, 3] - expect[:3, 3]) / dt, b.v, atol=1e-4)
    assert np.allclose(so3.log(expect[:3, :3].T @ T2[:3, :3]) / dt, b.omega, atol=1e-4)


def test_base_pose_covariance_monte_carlo():
    """The odom-frame covariance of the base pose against sampled IMU poses pushed through the conjugation."""
    from loglio2_ros.ros.frames import base_result
    from loglio2_ros.ros.messages import pose_covariance_world

    rng = np.random.default_rng(5)
    res = fake_result(rng)
    C = pose_covariance_world(res.cov6, res.R)  # world-frame [dp, dtheta] of the IMU
    b = base_result(res, BASE_R, BASE_T)
    A = se3(BASE_R, BASE_T)
    Tb = se3(b.R, b.p)
    L = np.linalg.cholesky(C)
    errs = []
    for d in (L @ rng.normal(size=(6, 20000))).T:
        Ti = se3(so3.exp(d[3:]) @ res.R, res.p + d[:3])
        Tb2 = A @ Ti @ np.linalg.inv(A)
        errs.append(np.concatenate([Tb2[:3, 3] - Tb[:3, 3], so3.log(Tb2[:3, :3] @ Tb[:3, :3].T)]))
    emp = np.cov(np.array(errs).T)
    model = pose_covariance_world(b.cov6, b.R)
    assert np.linalg.norm(emp - model) / np.linalg.norm(model) < 0.02  # measured 0.010


def _odometry_and_tf(ctx, monkeypatch, overrides, ns=None):
    """One fake result through a node: (node's Odometry msg, odom_tf msgs, odom_tf_static msgs, result)."""
    from geometry_msgs.msg import TransformStamped
    from nav_msgs.msg import Odometry

    from loglio2_ros.ros.odom_node import LATCHED_QOS, OUT_QOS, STATIC_TF_QOS, OdomNode

    args = ["--ros-args", "-r", f"__ns:={ns}"] if ns else None
    node = OdomNode(context=ctx, parameter_overrides=overrides, cli_args=args)
    probe = rclpy.create_node("probe", context=ctx)
    got = {"odom": [], "tf": [], "static": []}
    prefix = (ns or "") + "/"
    probe.create_subscription(Odometry, prefix + "Odometry", got["odom"].append, OUT_QOS)
    probe.create_subscription(TransformStamped, prefix + "odom_tf", got["tf"].append, OUT_QOS)
    probe.create_subscription(TransformStamped, prefix + "odom_tf_static", got["static"].append, STATIC_TF_QOS)
    sp = Spinner(ctx, node, probe)
    try:
        assert wait_for(lambda: node.pub_odom.get_subscription_count() > 0)
        node._check_cloud_frame("velodyne")  # as the first cloud would
        res = fake_result(np.random.default_rng(6))
        node._publish_all([res])
        wait_for(lambda: got["odom"] and (got["tf"] or not node.config.publish.tf), 5.0)
        time.sleep(0.3)
        got["names"] = {p.topic_name for p in (node.pub_odom, node.pub_path, node.pub_cloud, node.pub_planes,
                                               node.pub_map, node.pub_cloud_body)}
        got["service"] = node.resolve_service_name(node.srv_map_save.srv_name)
        got["fqn"] = node.get_fully_qualified_name()
        return node, got, res
    finally:
        sp.stop()
        probe.destroy_node()
        node.destroy_node()


def test_odometry_and_tf_carry_the_base_frame_pose(ros_context, monkeypatch):
    ctx, _ = ros_context
    node, got, res = _odometry_and_tf(ctx, monkeypatch, base_overrides())
    expect = se3(BASE_R, BASE_T) @ se3(res.R, res.p) @ np.linalg.inv(se3(BASE_R, BASE_T))
    odo = got["odom"][-1]
    assert odo.header.frame_id == "camera_init" and odo.child_frame_id == "base_link"
    assert np.max(np.abs(pose_matrix(odo.pose.pose) - expect)) < 1e-9
    tf = got["tf"][-1]
    assert (tf.header.frame_id, tf.child_frame_id) == ("camera_init", "base_link")
    assert np.max(np.abs(tf_matrix(tf) - expect)) < 1e-9
    st = got["static"][-1]  # body -> lidar from mapping.extrinsic_*, the lidar frame taken from the cloud
    R_li, t_li = Config().extrinsic
    assert (st.header.frame_id, st.child_frame_id) == ("body", "velodyne")
    assert np.max(np.abs(tf_matrix(st) - se3(R_li, t_li))) < 1e-9


@pytest.mark.parametrize("tf_on,invert", [(True, True), (False, False)])
def test_tf_switches(ros_context, monkeypatch, tf_on, invert):
    from rclpy.parameter import Parameter

    ctx, _ = ros_context
    node, got, res = _odometry_and_tf(ctx, monkeypatch, [Parameter("publish.tf", value=tf_on),
                                                         Parameter("publish.invert_tf", value=invert)])
    assert len(got["odom"]) == 1 and got["odom"][0].child_frame_id == "body"
    if not tf_on:
        assert got["tf"] == [] and got["static"] == []
        return
    tf = got["tf"][-1]
    assert (tf.header.frame_id, tf.child_frame_id) == ("body", "camera_init")
    assert np.max(np.abs(tf_matrix(tf) - np.linalg.inv(se3(res.R, res.p)))) < 1e-9


def test_topics_follow_the_namespace(ros_context, monkeypatch):
    ctx, _ = ros_context
    node, got, _ = _odometry_and_tf(ctx, monkeypatch, None, ns="/robot1")
    assert len(got["odom"]) == 1
    assert got["names"] == {"/robot1/Odometry", "/robot1/path", "/robot1/cloud_registered", "/robot1/planes",
                     "/robot1/Laser_map", "/robot1/cloud_registered_body"}
    assert got["service"] == "/robot1/map_save" and got["fqn"] == "/robot1/loglio2_odom"


def test_cloud_frame_mismatch_warned_once(ros_context, monkeypatch):
    from rclpy.parameter import Parameter

    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    warnings = capture_node_warnings(monkeypatch)
    node = OdomNode(context=ctx, parameter_overrides=[Parameter("publish.lidar_frame", value="os_sensor")])
    try:
        from sensor_msgs.msg import PointCloud2

        for _ in range(3):
            msg = PointCloud2()
            msg.header.frame_id = "velodyne"
            node._on_cloud(msg)  # undecodable too: rejected and counted, the node goes on
        mism = [w for w in warnings if "not publish.lidar_frame" in w]
        assert len(mism) == 1 and "'velodyne'" in mism[0] and "'os_sensor'" in mism[0]
        assert node.counters["cloud_frame_mismatch"] == 1 and node.counters["cloud_errors"] == 3
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------------------ parameters
def test_params_file_without_a_section_for_the_node_is_warned(ros_context, monkeypatch, tmp_path):
    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    warnings = capture_node_warnings(monkeypatch)
    p = tmp_path / "p.yaml"
    p.write_text("odom_node:\n  ros__parameters:\n    mapping:\n      voxel_size: 0.5\n"
                 "laser_mapping:\n  ros__parameters:\n    max_iteration: 4\n")
    node = OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(p)])
    try:
        assert node.config.mapping.voxel_size == Config().mapping.voxel_size
    finally:
        node.destroy_node()
    hits = [w for w in warnings if "no section for this node" in w]
    assert len(hits) == 1 and "'/loglio2_odom'" in hits[0] and "'odom_node', 'laser_mapping'" in hits[0]
    # a section that does apply: no warning
    warnings.clear()
    p.write_text("/**/loglio2_odom:\n  ros__parameters:\n    mapping:\n      voxel_size: 0.5\n")
    node = OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(p)])
    try:
        assert node.config.mapping.voxel_size == 0.5
    finally:
        node.destroy_node()
    assert not [w for w in warnings if "no section" in w]


def test_ros1_layout_file_is_refused_in_one_line(ros_context, tmp_path, caplog):
    from loglio2_ros.ros.odom_node import OdomNode, main

    ctx, _ = ros_context
    p = tmp_path / "ros1.yaml"
    p.write_text("common:\n    lid_topic: /points\nmapping:\n    voxel_size: 0.5\n")
    with pytest.raises(ConfigError, match="ros__parameters") as e:
        OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(p)])
    assert "\n" not in str(e.value)
    assert Config.from_yaml(p).mapping.voxel_size == 0.5  # the offline tools read it
    caplog.clear()
    assert main(["--ros-args", "--params-file", str(p)]) == 2
    errs = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errs) == 1 and "ros__parameters" in errs[0].getMessage() and errs[0].exc_info is None


def test_run_time_parameter_changes_applied_or_refused(ros_context):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    node = OdomNode(context=ctx)
    client_node = rclpy.create_node("param_client", context=ctx)
    sp = Spinner(ctx, node, client_node)
    try:
        cli = client_node.create_client(SetParameters, "/loglio2_odom/set_parameters")
        assert cli.wait_for_service(timeout_sec=10.0)

        def ros2_param_set(name, value):  # what `ros2 param set` sends
            req = SetParameters.Request()
            req.parameters = [Parameter(name, value=value).to_parameter_msg()]
            fut = cli.call_async(req)
            assert wait_for(fut.done, 10.0)
            return fut.result().results[0]

        r = ros2_param_set("mapping.voxel_size", 0.5)
        assert not r.successful and "read at start" in r.reason and "restart" in r.reason
        assert node.get_parameter("mapping.voxel_size").value == 1.6 and node.config.mapping.voxel_size == 1.6
        assert node.pipeline.voxel_map.voxel_size == 1.6
        r = ros2_param_set("publish.planes_rate", 4.0)
        assert r.successful and node.config.publish.planes_rate == 4.0
        assert node.get_parameter("publish.planes_rate").value == 4.0
        r = ros2_param_set("publish.planes_rate", -1.0)
        assert not r.successful and "must be > 0" in r.reason and node.config.publish.planes_rate == 4.0
        r = ros2_param_set("qos_overrides./Odometry.publisher.depth", 5)
        assert not r.successful  # read-only (rclpy): QoS is fixed once the topic exists
    finally:
        sp.stop()
        client_node.destroy_node()
        node.destroy_node()


def test_qos_overrides_applied_and_unknown_ones_warned(ros_context, monkeypatch):
    from rclpy.qos import ReliabilityPolicy

    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    warnings = capture_node_warnings(monkeypatch)
    node = OdomNode(context=ctx, cli_args=[
        "--ros-args", "-p", "qos_overrides./Odometry.publisher.reliability:=best_effort",
        "-p", "qos_overrides./handsfree/imu.subscription.depth:=50",
        "-p", "qos_overrides./Odometri.publisher.depth:=3"])
    try:
        assert node.pub_odom.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert node.sub_imu.qos_profile.depth == 50
        assert node.pub_path.qos_profile.reliability == ReliabilityPolicy.RELIABLE  # untouched
    finally:
        node.destroy_node()
    bad = [w for w in warnings if "qos_overrides./Odometri" in w]
    assert len(bad) == 1 and "matches no topic" in bad[0] and "/Odometry" in bad[0]


# ------------------------------------------------------------------------------------------------ silence
def test_no_data_warning_names_topic_and_publishers(ros_context, monkeypatch):
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from loglio2_ros.ros.odom_node import OdomNode

    ctx, domain = ros_context
    warnings = capture_node_warnings(monkeypatch)
    node = OdomNode(context=ctx, parameter_overrides=[Parameter("common.lid_topic", value="/livox/lidar"),
                                                      Parameter("publish.no_data_timeout", value=0.6),
                                                      Parameter("publish.diagnostics_rate", value=5.0)])
    other = rclpy.Context()  # another participant: one participant cannot have two types on a topic
    rclpy.init(context=other, domain_id=domain)
    livox = rclpy.create_node("livox_driver", context=other)
    livox.create_publisher(String, "/livox/lidar", 10)  # a wrong type, as a Livox CustomMsg topic is
    sp = Spinner(ctx, node)
    try:
        assert wait_for(lambda: len([w for w in warnings if "no message on" in w]) >= 2, 10.0)
        time.sleep(0.5)  # warned once per silence, not at every timer tick
        msgs = [w for w in warnings if "no message on" in w]
        lid = [w for w in msgs if "/livox/lidar" in w]
        imu = [w for w in msgs if "/handsfree/imu" in w]
        assert len(lid) == 1 and len(imu) == 1
        assert "sensor_msgs/msg/PointCloud2" in lid[0] and "/livox_driver (std_msgs/msg/String" in lid[0]
        assert "publishers seen: none" in imu[0]
        d = node.diagnostics_msg().status[0]
        assert d.level == DiagnosticStatus.WARN and "no data on /livox/lidar, /handsfree/imu" in d.message
    finally:
        sp.stop()
        livox.destroy_node()
        rclpy.try_shutdown(context=other)
        node.destroy_node()


# ------------------------------------------------------------------------------------------------ on data
def _records(rec):
    from loglio2_ros.io.bags import open_bag

    cfg = Config.from_yaml(rec["params"])
    with open_bag(rec["bag"]) as reader:
        return cfg, list(reader.records(cfg.common.lid_topic, cfg.common.imu_topic))


def read_pcd(path):
    """Independent PCD reader (header lines, then binary float32 records)."""
    data = open(path, "rb").read()
    header, comments, off = {}, [], 0
    while True:
        end = data.index(b"\n", off)
        line = data[off:end].decode("ascii")
        off = end + 1
        if line.startswith("#"):
            comments.append(line)
            continue
        k, v = line.split(" ", 1)
        header[k] = v
        if k == "DATA":
            break
    n = int(header["POINTS"])
    names = header["FIELDS"].split()
    assert header["TYPE"].split() == ["F"] * len(names) and header["SIZE"].split() == ["4"] * len(names)
    arr = np.frombuffer(data[off:], dtype="<f4").reshape(n, len(names))
    return header, comments, dict(zip(names, arr.T))


@pytest.mark.timeout(300)
def test_map_outputs_diagnostics_and_late_joiners(ros_context, sim_recording, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import Marker, MarkerArray

    from loglio2_ros.io.pointcloud import structured_view
    from loglio2_ros.ros.odom_node import LATCHED_QOS, OUT_QOS, OdomNode, config_parameters

    ctx, _ = ros_context
    cfg, records = _records(sim_recording)
    cfg = cfg.replace(**{"pcd_save.map_file_path": str(tmp_path / "maps" / "scans.pcd"),
                         "publish.planes_rate": 100.0, "publish.map_rate": 100.0})
    node = OdomNode(context=ctx, parameter_overrides=config_parameters(cfg))
    probe = rclpy.create_node("probe", context=ctx)
    got = {"planes_early": [], "planes_late": [], "map_late": [], "body": [], "diag": []}
    probe.create_subscription(MarkerArray, "/planes", got["planes_early"].append, OUT_QOS)
    probe.create_subscription(PointCloud2, "/cloud_registered_body", got["body"].append, OUT_QOS)
    probe.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, OUT_QOS)
    sp = Spinner(ctx, node, probe)
    try:
        assert wait_for(lambda: node.pub_planes.get_subscription_count() > 0
                        and node.pub_cloud_body.get_subscription_count() > 0)
        half = len(records) // 2

        def feed(recs):  # the worker is idle (nothing subscribed delivers): drive the pipeline from here
            for kind, x in recs:
                out = node.pipeline.add_imu(*x) if kind == "imu" else node.pipeline.add_scan(x)
                if kind == "imu":
                    out = node.pipeline.poll()
                node._count("imu_received" if kind == "imu" else "clouds_received")
                if out:
                    node._publish_all(list(out))
        feed(records[:half])
        assert wait_for(lambda: len(got["planes_early"]) > 0)
        # late joiners: the whole plane map with the next scan, and the last Laser_map at once
        probe.create_subscription(MarkerArray, "/planes", got["planes_late"].append, OUT_QOS)
        probe.create_subscription(PointCloud2, "/Laser_map", got["map_late"].append, LATCHED_QOS)
        assert wait_for(lambda: node.pub_planes.get_subscription_count() == 2)
        assert wait_for(lambda: len(got["map_late"]) > 0)
        shown_before = len(node.plane_markers.shown)
        feed(records[half:half + 40])
        assert wait_for(lambda: len(got["planes_late"]) > 0)
        first_late = got["planes_late"][0]
        adds = {m.id for m in first_late.markers if m.action == Marker.ADD}
        assert len(adds) >= shown_before > 600  # the whole map, not the changes since the last message
        assert node.counters["planes_full_published"] >= 1
        # Laser_map: the accumulated map in the odom frame, transient-local
        lm = got["map_late"][-1]
        assert lm.header.frame_id == "camera_init" and lm.width > 1000
        # cloud_registered_body: the registered scan brought back into the body frame
        assert wait_for(lambda: len(got["body"]) > 0)
        assert got["body"][-1].header.frame_id == "body"
        xyz = structured_view(got["body"][-1])
        r = np.sqrt(xyz["x"].astype(float) ** 2 + xyz["y"] ** 2 + xyz["z"] ** 2)
        assert np.median(r) < 60.0  # body frame: ranges of the sensor, not world coordinates

        # map_save: a PCD that reads back with the map's point count and frame
        cli = probe.create_client(Trigger, "/map_save")
        assert cli.wait_for_service(timeout_sec=10.0)
        fut = cli.call_async(Trigger.Request())
        assert wait_for(fut.done, 20.0) and fut.result().success, fut.result()
        n_map = len(node.map_cloud)
        header, comments, fields = read_pcd(tmp_path / "maps" / "scans.pcd")
        assert f"{n_map} points" in fut.result().message and int(header["WIDTH"]) == n_map > 1000
        assert "# frame_id camera_init" in comments and header["DATA"] == "binary"
        pts, inten = node.map_cloud.arrays()
        assert np.array_equal(fields["x"], pts[:, 0]) and np.array_equal(fields["intensity"], inten)
        leaf = cfg.publish.map_voxel_size
        keys = np.floor(np.stack([fields["x"], fields["y"], fields["z"]], 1) / leaf)
        assert np.unique(keys, axis=0).shape[0] == n_map  # one point per map voxel

        # /diagnostics: the state, counters and per-stage timing
        n0 = len(got["diag"])
        assert wait_for(lambda: len(got["diag"]) > n0, 5.0)
        st = got["diag"][-1].status[0]
        kv = {v.key: v.value for v in st.values}
        assert st.name == "loglio2_odom: odometry" and kv["state"] in ("tracking", "degenerate")
        assert st.message.startswith(kv["state"])
        assert int(kv["node_results_published"]) == node.counters["results_published"] > 20
        assert int(kv["pipeline_scans"]) == node.pipeline.counters["scans"]
        assert 0 < float(kv["time_ieskf_mean_ms"]) <= float(kv["time_ieskf_max_ms"]) < 5000
        assert {"time_total_mean_ms", "time_preprocess_mean_ms", "time_map_update_mean_ms"} <= set(kv)
        node.pipeline.reset("test")
        node._publish_all([])
        assert node.diagnostics_msg().status[0].values[0].value == "reset"
        assert node.diagnostics_msg().status[0].values[0].value == "initialising"  # reported once
    finally:
        sp.stop()
        probe.destroy_node()
        node.destroy_node()


def test_diagnostics_before_data_and_pcd_save_at_shutdown(ros_context, tmp_path):
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter

    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    path = tmp_path / "end.pcd"
    node = OdomNode(context=ctx, parameter_overrides=[Parameter("pcd_save.pcd_save_en", value=True),
                                                      Parameter("pcd_save.map_file_path", value=str(path))])
    try:
        st = node.diagnostics_msg().status[0]
        assert st.values[0].value == "waiting for IMU" and st.level == DiagnosticStatus.WARN
        node.map_cloud.add(np.array([[0.05, 0.05, 0.05], [0.06, 0.06, 0.06], [5.0, 0.0, 1.0]]))
    finally:
        node.destroy_node()
    header, _, fields = read_pcd(path)
    assert int(header["POINTS"]) == 2 and np.allclose(fields["x"], [0.05, 5.0])


def test_offline_replay_saves_the_map(sim_recording, tmp_path, capsys):
    from loglio2_ros.cli import main

    out = tmp_path / "offline_map.pcd"
    assert main(["replay", sim_recording["bag"], "--offline", "--params", sim_recording["params"],
                 "--save-map", str(out), "--no-progress"]) == 0
    header, comments, f = read_pcd(out)
    n = int(header["POINTS"])
    assert f"map: {n} points written to {out}" in capsys.readouterr().out and n > 1000
    assert "# frame_id camera_init" in comments
    xyz = np.stack([f["x"], f["y"], f["z"]], 1)
    assert np.isfinite(xyz).all() and np.unique(np.floor(xyz.astype(np.float64) / 0.2), axis=0).shape[0] == n  # the map's voxel keys
