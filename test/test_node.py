"""The ROS 2 node and the replay into it, in-process (no launch files): accuracy on a simulated recording,
node == offline, parameters reaching the pipeline, bad input never killing the node, paced replay with
/clock and counted drops; plus the marker and message conversions against closed forms."""
import argparse
import collections
import math
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from conftest import capture_node_warnings, next_domain_id  # noqa: E402

from loglio2_ros.core import so3  # noqa: E402
from loglio2_ros.core.config import Config, ConfigError  # noqa: E402
from loglio2_ros.ros import markers as mk  # noqa: E402
from loglio2_ros.ros import messages as conv  # noqa: E402

ATE_BOUND_M = 0.0065  # measured 0.0032 m on this 5 s street recording (node and offline alike)


# ------------------------------------------------------------------------------------------------ helpers
def _bag_messages(rec):
    from loglio2_ros.io.bags import open_bag

    cfg = Config.from_yaml(rec["params"])
    with open_bag(rec["bag"]) as reader:
        msgs = list(reader.raw_messages([cfg.common.lid_topic, cfg.common.imu_topic]))
    return cfg, msgs


def _read_record(path, topic, cls):
    from rclpy.serialization import deserialize_message

    from loglio2_ros.io.bags import open_bag

    with open_bag(path) as reader:
        return [(t, deserialize_message(raw, cls)) for _, t, raw, _ in reader.raw_messages([topic])]


def _path_length(xyz):
    return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())


# ------------------------------------------------------------------------------------------------ end to end
@pytest.mark.timeout(240)
def test_node_replay_accuracy_outputs_and_offline_match(sim_recording, tmp_path):
    from nav_msgs.msg import Path
    from visualization_msgs.msg import Marker, MarkerArray

    from loglio2_ros.io.trajectory import Trajectory, evaluate, read_tum
    from loglio2_ros.offline import run_pipeline_on_bag
    from loglio2_ros.ros.node_replay import NodeReplay

    cfg, msgs = _bag_messages(sim_recording)
    record = str(tmp_path / "out.mcap")
    with NodeReplay(cfg, record=record, domain_id=next_domain_id()) as rp:
        rp.play(iter(msgs))
        node = rp.node
        drops = rp.drop_counts()
        odo = list(rp.odometry)
        n_scans = sum(1 for m in msgs if m[0] == cfg.common.lid_topic)
    assert drops["scans_published"] == n_scans
    assert drops["scans_lost_transport"] == drops["scans_dropped_queue"] == drops["scans_rejected"] == 0
    assert node.pipeline.scans_received == n_scans  # no scan lost without --rate
    waited = node.pipeline.counters["scans_init_wait"]  # the static initialisation window has no poses
    assert len(odo) == node.counters["results_published"] == len(node.results) > 0.9 * (n_scans - waited)

    # accuracy against ground truth (the motion must be long enough for the bound to mean something)
    gt = read_tum(sim_recording["groundtruth"])
    assert _path_length(gt.xyz) > 3.0
    est = Trajectory(np.array([o[0] for o in odo]), np.array([o[1] for o in odo]), np.array([o[2] for o in odo]))
    metrics = evaluate(gt, est)
    assert metrics["coverage"] > 0.9
    assert metrics["ate_rmse_m"] < ATE_BOUND_M, metrics

    # a growing Path, non-empty plane markers, TF and the registered cloud in the recorded bag
    paths = _read_record(record, "/path", Path)
    lengths = [len(m.poses) for _, m in paths]
    assert len(paths) == len(odo) and lengths == list(range(1, len(odo) + 1))
    last = paths[-1][1].poses[-1].pose.position
    assert np.allclose([last.x, last.y, last.z], odo[-1][1])
    planes = _read_record(record, "/planes", MarkerArray)
    adds = [m for _, ma in planes for m in ma.markers if m.action == Marker.ADD]
    assert len(planes) >= 2 and len(adds) > 2000
    for m in adds[:200]:
        q = np.array([m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-6
        assert m.scale.x >= m.scale.y > 0 and 0 < m.scale.z < m.scale.x
        assert m.type == Marker.CYLINDER and m.header.frame_id == "camera_init"
    from loglio2_ros.io.bags import open_bag

    with open_bag(record) as reader:
        topics = reader.topics()
        tf = [reader._reader.deserialize(raw, typ) for _, _, raw, typ in reader.raw_messages(["/tf"])]
        n_clouds = sum(1 for _ in reader.raw_messages(["/cloud_registered"]))
        n_maps = sum(1 for _ in reader.raw_messages(["/Laser_map"]))
    assert topics["/tf"] == "tf2_msgs/msg/TFMessage" and len(tf) == len(odo)
    tr = tf[-1].transforms[0]
    assert tr.header.frame_id == "camera_init" and tr.child_frame_id == "body"
    assert np.allclose([tr.transform.translation.x, tr.transform.translation.y], odo[-1][1][:2])
    assert n_clouds == len(odo) and n_maps >= 1
    # the registered cloud carries intensity (RViz colours by it): float32 after x, y, z, within the input's range
    from sensor_msgs.msg import PointCloud2

    from loglio2_ros.io.pointcloud import structured_view

    clouds = _read_record(record, "/cloud_registered", PointCloud2)
    names = [(f.name, f.offset, f.datatype) for f in clouds[-1][1].fields]
    assert names == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    inten = structured_view(clouds[-1][1])["intensity"]
    with open_bag(sim_recording["bag"]) as reader:
        lo, hi = zip(*[(x.intensity.min(), x.intensity.max()) for kind, x in
                       reader.records(cfg.common.lid_topic, cfg.common.imu_topic) if kind == "scan"])
    assert inten.shape[0] > 1000 and min(lo) <= inten.min() and inten.max() <= max(hi) and np.std(inten) > 1.0

    # the offline runner on the same bag gives the same trajectory (within 1 mm; in fact bit for bit)
    _, results, _, _ = run_pipeline_on_bag(sim_recording["bag"], cfg, progress=False)
    assert len(results) == len(odo)
    t_off = np.array([r.stamp for r in results])
    p_off = np.array([r.p for r in results])
    q_off = np.array([r.quat for r in results])
    assert np.allclose(t_off, est.t, atol=1e-9)
    assert np.max(np.linalg.norm(p_off - est.xyz, axis=1)) < 1e-9  # the same run
    assert np.max(np.abs(np.abs(np.sum(q_off * est.quat, axis=1)) - 1.0)) < 1e-6


@pytest.mark.timeout(120)
def test_params_yaml_and_overrides_reach_pipeline(ros_context, tmp_path):
    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    yaml_path = tmp_path / "p.yaml"
    # integer literals for float keys must be accepted; -p overrides the file
    yaml_path.write_text("/**:\n  ros__parameters:\n    mapping:\n      voxel_size: 2\n      max_layer: 2\n"
                         "    common:\n      imu_topic: /my/imu\n    publish:\n      scan_queue_size: 3\n")
    node = OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(yaml_path),
                                           "-p", "mapping.max_layer:=1", "-p", "noise_model.ranging_cov:=0.02"])
    try:
        assert node.config.mapping.voxel_size == 2.0 and isinstance(node.config.mapping.voxel_size, float)
        assert node.pipeline.voxel_map.voxel_size == 2.0  # it reached the map
        assert node.config.mapping.max_layer == 1
        assert node.config.noise_model.ranging_cov == 0.02
        assert node.config.publish.scan_queue_size == 3
        assert node.sub_imu.topic_name == "/my/imu"
        assert node.config.preprocess.blind == Config().preprocess.blind  # untouched keys keep the code default
        desc = node.describe_parameter("mapping.voxel_size")
        assert "voxel" in desc.description
        assert node.get_parameter("mapping.voxel_size").value == 2  # as given; Config converted it
    finally:
        node.destroy_node()

    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    mapping:\n      voxel_size: -1.0\n")
    with pytest.raises(ConfigError, match="mapping.voxel_size"):
        OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(bad)])
    with pytest.raises(ConfigError, match="mapping.max_layer"):
        OdomNode(context=ctx, cli_args=["--ros-args", "-p", "mapping.max_layer:=abc"])


def test_reference_and_unknown_parameters_are_logged_and_the_node_starts(ros_context, tmp_path, monkeypatch):
    from loglio2_ros.ros import odom_node

    ctx, _ = ros_context
    warnings = capture_node_warnings(monkeypatch)
    p = tmp_path / "ref.yaml"
    p.write_text("/**:\n  ros__parameters:\n    mapping:\n      max_cov_points_size: 1000\n      voxel_sise: 2.0\n"
                 "    log:\n      enable: false\n")
    node = odom_node.OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(p)])
    try:
        assert node.config.mapping.voxel_size == Config().mapping.voxel_size  # the typo did not reach it
    finally:
        node.destroy_node()
    unused = [w for w in warnings if "is not used by loglio2_ros" in w]
    assert sorted(w.split("'")[1] for w in unused) == ["log.enable", "mapping.max_cov_points_size"]
    typo = [w for w in warnings if "unknown parameter 'mapping.voxel_sise'" in w]
    assert len(typo) == 1 and "did you mean 'mapping.voxel_size'" in typo[0] and typo[0].endswith("ignored")


def _cloud_variants(raw_cloud):
    """(empty cloud, cloud without the time field, undecodable cloud) as CDR, from one good cloud."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2

    from loglio2_ros.io.pointcloud import structured_view, to_pointcloud2

    msg = deserialize_message(raw_cloud, PointCloud2)
    view = structured_view(msg)
    st = (msg.header.stamp.sec, msg.header.stamp.nanosec)
    keep = [n for n in view.dtype.names if n not in ("time", "t", "timestamp", "offset_time")]
    assert len(keep) < len(view.dtype.names), view.dtype.names
    no_time = np.zeros(view.shape[0], dtype=[(n, view.dtype[n]) for n in keep])
    for n in keep:
        no_time[n] = view[n]
    empty = to_pointcloud2(view[:0], st, msg.header.frame_id, PointCloud2)
    broken = deserialize_message(raw_cloud, PointCloud2)
    broken.data = broken.data[: len(broken.data) // 3]  # fewer bytes than width * point_step claims
    return (serialize_message(empty), serialize_message(to_pointcloud2(no_time, st, msg.header.frame_id, PointCloud2)),
            serialize_message(broken))


def _imu_variant(raw_imu, nan=False):
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Imu

    m = deserialize_message(raw_imu, Imu)
    if nan:
        m.angular_velocity.x = float("nan")
    return serialize_message(m)


@pytest.mark.timeout(240)
def test_bad_input_keeps_node_alive_and_counted(sim_recording):
    from loglio2_ros.ros.node_replay import NodeReplay

    cfg, msgs = _bag_messages(sim_recording)
    lid, imu = cfg.common.lid_topic, cfg.common.imu_topic
    scan_idx = [i for i, m in enumerate(msgs) if m[0] == lid]
    first = msgs[: scan_idx[30]]  # 30 scans with their IMU
    second = msgs[scan_idx[30]: scan_idx[36]]
    empty, no_time, broken = _cloud_variants(msgs[scan_idx[36]][2])  # stand-ins for scan 36
    imu_pos = [i for i, m in enumerate(second) if m[0] == imu]
    bad_phase = list(second)
    # a NaN sample, a duplicated (out-of-order) sample, then the three bad clouds, each among good data
    bad_phase.insert(imu_pos[3], (imu, 0, _imu_variant(second[imu_pos[2]][2], nan=True), "sensor_msgs/msg/Imu"))
    bad_phase.insert(imu_pos[6], (imu, 0, second[imu_pos[1]][2], "sensor_msgs/msg/Imu"))
    t36 = msgs[scan_idx[36]][1]
    bad_phase += [(lid, t36, empty, "x"), (lid, t36, broken, "x"), (lid, t36, no_time, "x")]
    bad_phase += msgs[scan_idx[36] + 1: scan_idx[41]]
    looped = msgs[: scan_idx[26]]  # the bag starts again: LiDAR and IMU stamps jump backwards

    with NodeReplay(cfg, domain_id=next_domain_id()) as rp:
        node, pipe = rp.node, rp.node.pipeline
        rp.play(iter(first))
        n1 = len(rp.odometry)
        assert n1 >= 25 - pipe.counters["scans_init_wait"]
        rp.play(iter(bad_phase))
        n2 = len(rp.odometry)
        assert node._worker.is_alive()
        assert n2 - n1 >= 8  # good scans around the bad ones (and the cloud without time) still published
        assert node.counters["cloud_errors"] == 1  # the truncated cloud, rejected with a message
        assert pipe.counters["imu_dropped_nan"] == 1
        assert pipe.counters["imu_dropped_out_of_order"] >= 1
        assert pipe.counters["scans_skipped_empty"] >= 1
        assert node.counters["processing_errors"] == 0
        t_max = max(o[0] for o in rp.odometry)
        rp.play(iter(looped))
        assert node._worker.is_alive()
        assert pipe.counters["resets"] >= 1
        after = rp.odometry[n2:]
        assert len(after) >= 20 and max(o[0] for o in after) < t_max  # publishing again, on the restarted clock
        assert all(np.all(np.isfinite(o[1])) for o in rp.odometry)
        assert len(node.path_msg.poses) == len(after)  # the path restarted with the map
        assert rp.drop_counts()["scans_dropped_queue"] == 0


@pytest.mark.timeout(180)
def test_paced_replay_publishes_clock_and_counts_drops(sim_recording):
    from loglio2_ros.ros.node_replay import NodeReplay

    cfg, msgs = _bag_messages(sim_recording)
    cfg = cfg.replace(**{"publish.scan_queue_size": 2})
    n_scans = sum(1 for m in msgs if m[0] == cfg.common.lid_topic)
    with NodeReplay(cfg, rate=25.0, domain_id=next_domain_id()) as rp:  # 25x real time: far too fast here
        rp.play(iter(msgs))
        node = rp.node
        d = rp.drop_counts()
        c = collections.Counter(node.counters)
        assert node.get_parameter("use_sim_time").value is True
        now = node.get_clock().now().nanoseconds
    assert rp.stats["clock_published"] == len(msgs)
    assert abs(now - msgs[-1][1]) < 50_000_000  # the node's clock is the bag's /clock
    assert d["scans_published"] == n_scans
    # every scan is accounted for: lost in transport, dropped by the bounded queue, or handed to the pipeline
    assert d["scans_lost_transport"] + c["scans_dropped_queue"] + c["scans_consumed"] + c["cloud_errors"] == n_scans
    assert c["scans_dropped_queue"] > 0
    assert node.pipeline.scans_received == c["scans_consumed"]
    assert d["odometry_received"] == c["results_published"] > 0


# ------------------------------------------------------------------------------------------------ markers
def _random_rotation(rng):
    return so3.exp(rng.normal(size=3))


def test_jet_and_colors_closed_form():
    assert np.allclose(mk.jet([0.0, 0.25, 0.5, 0.75, 1.0]),
                       [[0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 1, 0], [1, 0, 0]])
    assert np.allclose(mk.jet([0.125]), [[0, 0.5, 1]])
    # t = (min(tr, 0.25) / 0.25)^0.2: tr = 0.25 * 0.5^5 -> t = 0.5 -> green; tr >= 0.25 -> red; 0 -> blue
    rgba = mk.plane_colors([0.0, 0.25 * 0.5 ** 5, 0.25, 3.0])
    assert np.allclose(rgba[:, :3], [[0, 0, 1], [0, 1, 0], [1, 0, 0], [1, 0, 0]])
    assert np.allclose(rgba[:, 3], mk.ALPHA)


def test_plane_orientation_right_handed_and_aligned():
    rng = np.random.default_rng(1)
    for _ in range(20):
        R = _random_rotation(rng)
        evecs = R.copy()
        evecs[:, 0] *= -1 if rng.random() < 0.5 else 1  # left-handed half of the time, as the reference
        evals = np.sort(rng.uniform(1e-4, 1.0, 3))
        q = mk.plane_orientations(evecs[None])[0]
        M = so3.matrix_from_quat(q)
        assert abs(np.linalg.det(M) - 1.0) < 1e-9
        assert np.allclose(M[:, 0], evecs[:, 2], atol=1e-9)  # marker x: largest spread
        assert np.allclose(M[:, 1], evecs[:, 1], atol=1e-9)
        assert abs(abs(M[:, 2] @ evecs[:, 0]) - 1.0) < 1e-9  # marker z (thickness): the normal
        s = mk.plane_scales(evals[None])[0]
        assert np.allclose(s[:2], 3.0 * np.sqrt(evals[[2, 1]]))
        assert s[2] == pytest.approx(max(2.0 * math.sqrt(evals[0]), mk.MIN_THICKNESS))


def _plane_export(rng, ids, n_pts=400):
    """An export in VoxelMap's form, from points on random planes (eigen-decomposed by numpy)."""
    centers, bases, extents, traces = [], [], [], []
    for _ in ids:
        R = _random_rotation(rng)
        local = rng.normal(size=(n_pts, 3)) * [0.5, 0.2, 0.005]
        pts = local @ R.T + rng.normal(size=3) * 5
        c = pts.mean(0)
        lam, E = np.linalg.eigh(np.cov((pts - c).T))
        B = E[:, ::-1].copy()
        B[:, 2] = np.cross(B[:, 0], B[:, 1])
        centers.append(c), bases.append(B), extents.append(3 * np.sqrt(lam[::-1])), traces.append(rng.uniform(0, .3))
    return {"id": np.asarray(ids, dtype=np.int64), "center": np.array(centers), "basis": np.array(bases),
            "extents": np.array(extents), "trace_nn": np.array(traces), "layer": np.zeros(len(ids), np.int64),
            "changed": np.ones(len(ids), bool), "removed": np.zeros(0, np.int64)}


def test_plane_markers_changed_only_and_deletes():
    from visualization_msgs.msg import Marker

    rng = np.random.default_rng(2)
    pm = mk.PlaneMarkers(max_layer=1)
    exp = _plane_export(rng, [3, 7, 11, 2**40 + 5])
    exp["layer"][1] = 2  # above publish_max_voxel_layer: not shown
    ma = pm.build(exp, 12.5)
    ids = [m.id for m in ma.markers]
    assert ids == [3, 11, mk.marker_id(2**40 + 5)] and all(m.action == Marker.ADD for m in ma.markers)
    m0 = ma.markers[0]
    M = so3.matrix_from_quat(np.array([m0.pose.orientation.x, m0.pose.orientation.y, m0.pose.orientation.z,
                                       m0.pose.orientation.w]))
    assert abs(abs(M[:, 2] @ exp["basis"][0][:, 2]) - 1) < 1e-9
    assert [m0.scale.x, m0.scale.y] == pytest.approx(exp["extents"][0][:2].tolist())
    assert m0.header.stamp.sec == 12 and m0.header.stamp.nanosec == 500_000_000
    assert np.allclose([m0.pose.position.x, m0.pose.position.y, m0.pose.position.z], exp["center"][0])
    # nothing changed -> nothing sent; a removed plane -> one DELETE; an unknown removed id -> nothing
    empty = _plane_export(rng, [])
    assert pm.build(empty, 13.0) is None
    empty["removed"] = np.array([11, 999])
    ma = pm.build(empty, 14.0)
    assert [(m.id, m.action) for m in ma.markers] == [(11, Marker.DELETE)]
    # a shown plane exported with NaNs is deleted, not drawn
    again = _plane_export(rng, [3])
    again["center"][0, 0] = np.nan
    ma = pm.build(again, 15.0)
    assert [(m.id, m.action) for m in ma.markers] == [(3, Marker.DELETE)]
    assert pm.counters["planes_skipped_invalid"] == 1


# ------------------------------------------------------------------------------------------------ messages
class _Res:
    def __init__(self, yaw, v, omega, cov, stamp=5.25):
        self.stamp = stamp
        self.R = so3.exp(np.array([0.0, 0.0, yaw]))
        self.p = np.array([1.0, 2.0, 3.0])
        self.v = np.asarray(v, float)
        self.omega = np.asarray(omega, float)
        self.quat = so3.quat_from_matrix(self.R)
        self.cov6 = cov
        self.status, self.degenerate = "ok", False
        self.points_world = self.points_world_dense = np.zeros((0, 3), np.float32)
        self.intensity_world = self.intensity_world_dense = np.zeros(0, np.float32)


def test_odometry_message_frames_covariance_and_twist():
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cov[0, 3] = cov[3, 0] = 0.5
    res = _Res(math.pi / 2, v=[1.0, 0.0, 0.0], omega=[0.1, 0.2, 0.3], cov=cov)
    msg = conv.odometry_msg(res, "camera_init", "body")
    assert msg.header.frame_id == "camera_init" and msg.child_frame_id == "body"
    assert msg.header.stamp.sec == 5 and msg.header.stamp.nanosec == 250_000_000
    C = np.array(msg.pose.covariance).reshape(6, 6)
    # ROS order x y z rx ry rz, rotations about the odom frame's axes: yawed by +90 deg, the body's x axis is
    # the world's y axis, so body variances (4, 5, 6) about (x, y, z) are (5, 4, 6) about the world axes, and
    # the p_x / theta_x(body) covariance 0.5 becomes p_x / theta_y(world); the position block is unchanged
    expected = np.diag([1.0, 2.0, 3.0, 5.0, 4.0, 6.0])
    expected[0, 4] = expected[4, 0] = 0.5
    assert np.allclose(C, expected, atol=1e-12)
    tw = msg.twist.twist
    # world velocity +x seen from a body yawed by +90 deg is -y in the body frame
    assert np.allclose([tw.linear.x, tw.linear.y, tw.linear.z], [0.0, -1.0, 0.0], atol=1e-12)
    assert np.allclose([tw.angular.x, tw.angular.y, tw.angular.z], [0.1, 0.2, 0.3])
    q = msg.pose.pose.orientation
    assert np.allclose(so3.matrix_from_quat(np.array([q.x, q.y, q.z, q.w])), res.R)
    t, xyz, quat = conv.odometry_to_tum_row(msg)
    assert t == pytest.approx(5.25) and np.allclose(xyz, res.p)


def _voxel_means(points, values, leaf):
    """(centroids, mean values, member counts) of the leaf voxels floor(p / leaf)."""
    _, inv = np.unique(np.floor(points / leaf).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    cen = np.stack([np.bincount(inv, points[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    return cen, np.bincount(inv, values.astype(np.float64)) / cnt, cnt


def test_registered_cloud_message_carries_the_input_intensity():
    """/cloud_registered of a pipeline result on scans with known random intensities (no undistortion, so the kept
    points are input points): fields x, y, z, intensity (float32, 16 bytes a point); the dense cloud's intensity is
    each input point's own, the downsampled cloud's the mean over the kept input points of each leaf voxel."""
    from scipy.spatial import cKDTree
    from sensor_msgs.msg import PointCloud2

    from loglio2_ros.core.measurements import Scan
    from loglio2_ros.core.odometry import Pipeline
    from loglio2_ros.io.pointcloud import structured_view
    from loglio2_ros.sim import generate

    rec = generate("street", seed=2, duration=0.8, lidar="hdl32", n_cols=600, t_rest=0.5)
    cfg = Config.from_flat(dict(rec.params, **{"preprocess.Horizon_SCAN": 600, "odometry.undistort": False,
                                               "odometry.init_time": 0.0}))
    rng = np.random.default_rng(7)
    pipe, results, scans, j = Pipeline(cfg), [], {}, 0
    for s in rec.scans[:4]:
        s = Scan(s.stamp, s.points, rng.uniform(0.0, 100.0, len(s.points)).astype(np.float32), s.ring, s.time, "s")
        scans[round(s.stamp + float(s.time.max()), 6)] = s  # a result's stamp is its scan's end
        while j < len(rec.imu) and rec.imu.t[j] <= s.stamp + s.time.max():
            pipe.add_imu(rec.imu.t[j], rec.imu.gyro[j], rec.imu.acc[j])
            j += 1
        results += pipe.add_scan(s)
    r = next(r for r in results if r.status == "ok")
    s = scans[round(r.stamp, 6)]
    R_LI, t_LI = cfg.extrinsic
    world = lambda x: (x @ R_LI.T + t_LI) @ r.R.T + r.p  # noqa: E731

    dense = conv.result_cloud_msg(r, dense=True, frame_id="camera_init")
    ds = conv.result_cloud_msg(r, dense=False, frame_id="camera_init")
    for msg in (dense, ds):
        assert isinstance(msg, PointCloud2) and msg.header.frame_id == "camera_init"
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == \
            [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]
        assert msg.point_step == 16 and msg.is_dense
    a = structured_view(dense)
    xyz = np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float64)
    d, idx = cKDTree(world(s.points)).query(xyz)
    assert len(a) > 1000 and d.max() < 1e-5 and np.unique(idx).shape[0] == len(idx)
    np.testing.assert_array_equal(a["intensity"], s.intensity[idx])  # exact: each point's own
    b = structured_view(ds)
    cen, mean_i, cnt = _voxel_means(s.points[idx], s.intensity[idx], cfg.mapping.down_sample_size)
    d, g = cKDTree(world(cen)).query(np.stack([b["x"], b["y"], b["z"]], axis=1).astype(np.float64))
    assert len(b) == len(cen) and d.max() < 1e-5  # float32 rounding of world coordinates
    np.testing.assert_allclose(b["intensity"], mean_i[g], rtol=1e-6)  # the voxel mean
    assert np.count_nonzero(cnt[g] >= 2) > 350
    # without intensity the layout stays x, y, z
    plain = conv.cloud_msg(r.points_world, r.stamp)
    assert [f.name for f in plain.fields] == ["x", "y", "z"] and plain.point_step == 12
    with pytest.raises(ValueError):
        conv.cloud_msg(r.points_world, r.stamp, intensity=np.zeros(3))


def test_odometry_covariance_is_the_world_frame_perturbation_monte_carlo():
    """Independent form: sample [dp, dtheta] from the filter's P (dtheta body frame, R' = R Exp(dtheta)),
    express each sample as the odom-frame rotation error Log(R' R^T) (scipy, not the package's so3),
    and compare the sample covariance with what /Odometry publishes, within Monte-Carlo error."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6)) * np.array([0.05, 0.08, 0.03, 0.10, 0.05, 0.15])[:, None]
    P = A @ A.T + np.diag([1e-4, 2e-4, 1e-4, 3e-4, 1e-4, 2e-4])  # correlated position/rotation blocks
    res = _Res(0.0, v=[0.0, 0.0, 0.0], omega=[0.0, 0.0, 0.0], cov=P)
    rot = Rotation.from_rotvec([0.7, -1.1, 1.9])
    res.R, res.quat = rot.as_matrix(), rot.as_quat()
    C = np.array(conv.odometry_msg(res).pose.covariance).reshape(6, 6)

    n = 40_000
    d = rng.multivariate_normal(np.zeros(6), P, size=n)
    perturbed = rot * Rotation.from_rotvec(d[:, 3:])  # R Exp(dtheta), matrix product R @ Exp(dtheta)
    phi = (perturbed * rot.inv()).as_rotvec()  # Log(R' R^T): the error about the world axes
    S = np.cov(np.hstack([d[:, :3], phi]).T)
    var = np.diag(S)
    tol = 5.0 * np.sqrt((np.outer(var, var) + S ** 2) / n)  # 5 sigma of each sample-covariance entry
    assert np.all(np.abs(C - S) < tol), np.abs(C - S) / tol
    assert np.allclose(C[:3, :3], P[:3, :3])  # position block as the filter has it
    assert np.any(np.abs(P - S) > 10 * tol)  # the unrotated copy would fail this check


def test_stamps_and_cdr_header():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    assert conv.split_stamp(1.9999999999) == (2, 0)
    assert conv.split_stamp(-0.5) == (-1, 500_000_000)
    assert conv.stamp_ns(3.000000001) == 3_000_000_001
    m = Imu()
    m.header.stamp.sec, m.header.stamp.nanosec = 1234, 567_000_000
    m.header.frame_id = "imu"
    assert conv.cdr_header_stamp(serialize_message(m)) == pytest.approx(1234.567)
    t, g, a = conv.imu_sample(m)
    assert t == pytest.approx(1234.567) and g.shape == a.shape == (3,)
    with pytest.raises(ValueError):
        conv.split_stamp(float("nan"))


def test_node_stops_promptly_while_idle(ros_context):
    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    node = OdomNode(context=ctx)
    assert node._worker.is_alive() and node._worker.daemon  # never keeps the process alive
    th = threading.Thread(target=node.destroy_node)
    th.start()
    th.join(2.0)
    assert not th.is_alive() and not node._worker.is_alive()


def _queue_scan(node):
    """Hand the worker one (placeholder) scan, as _on_cloud does after conversion."""
    with node._lock:
        node._scans.append(object())
        node._lock.notify_all()


def _node_inside_a_scan(ros_context, monkeypatch, work):
    """An OdomNode whose worker is inside a pipeline call that runs `work()` and then yields one result."""
    from loglio2_ros.ros.odom_node import OdomNode

    node = OdomNode(context=ros_context[0])
    entered = threading.Event()

    def add_scan(scan):
        entered.set()
        work()
        return [_Res(0.3, v=[1.0, 0.0, 0.0], omega=[0.0, 0.0, 0.0], cov=np.eye(6))]

    monkeypatch.setattr(node.pipeline, "add_scan", add_scan)
    _queue_scan(node)
    assert entered.wait(10.0)
    return node


def test_node_stop_is_bounded_while_the_pipeline_is_busy(ros_context, monkeypatch):
    """A scan far longer than the join (a cold numba cache: 20-40 s): stop() waits once, destroy_node()
    does not wait again, and what the worker computes afterwards is discarded, not published."""
    import inspect

    release = threading.Event()
    node = _node_inside_a_scan(ros_context, monkeypatch, lambda: release.wait(30.0))
    join_s = inspect.signature(node.stop).parameters["timeout"].default
    try:
        t0 = time.monotonic()
        assert node.stop() is False  # still busy after the bounded join
        t_stop = time.monotonic() - t0
        node.destroy_node()
        t_all = time.monotonic() - t0
        assert join_s - 0.05 < t_stop < join_s + 0.5
        assert t_all - t_stop < 1.0  # the second stop() (inside destroy_node) did not wait its 1.5 s again
        assert t_all < 2.5
        assert node._worker.is_alive()
    finally:
        release.set()
    node._worker.join(5.0)
    assert not node._worker.is_alive()  # it left after its scan instead of publishing on a destroyed node
    assert node.counters["results_published"] == 0 and node.counters["publish_errors"] == 0
    assert node.counters["results_discarded_stopped"] == 1


def test_node_stop_drains_the_scan_in_progress(ros_context, monkeypatch):
    """A normal stop: the scan being processed is finished and published before the worker leaves."""
    node = _node_inside_a_scan(ros_context, monkeypatch, lambda: time.sleep(0.3))
    try:
        t0 = time.monotonic()
        assert node.stop() is True
        assert time.monotonic() - t0 < 1.0
        assert not node._worker.is_alive()
        assert node.counters["results_published"] == 1 and node.counters["scans_consumed"] == 1
        assert node.counters["results_discarded_stopped"] == 0
    finally:
        node.destroy_node()


def test_plane_marker_counters_are_node_counters(ros_context, monkeypatch):
    """PlaneMarkers' counters (planes_skipped_invalid: a drop) are reported with the node's counters."""
    from loglio2_ros.ros.odom_node import OdomNode

    ctx, _ = ros_context
    node = OdomNode(context=ctx)
    try:
        assert node.summary_counters()["node_planes_skipped_invalid"] == 0  # present before any drop
        exp = _plane_export(np.random.default_rng(5), [3, 7, 9, 12])
        exp["center"][1, 0] = np.nan
        exp["basis"][2, 0, 0] = np.inf
        monkeypatch.setattr(node.pipeline.voxel_map, "export_planes", lambda changed_only=True: exp)
        monkeypatch.setattr(node.pub_planes, "get_subscription_count", lambda: 1)
        node._publish_planes(10.0)
        assert node.counters["planes_published"] == 1
        assert node.counters["planes_skipped_invalid"] == 2 == node.plane_markers.counters["planes_skipped_invalid"]
        assert node.counters["markers_added"] == 2
        s = node.summary_counters()
        assert s["node_planes_skipped_invalid"] == 2 and s["node_markers_added"] == 2
    finally:
        node.destroy_node()


def test_replay_rate_must_be_positive(tmp_path, capsys):
    from loglio2_ros.cli import main
    from loglio2_ros.ros.node_replay import ReplayError, run_node_replay

    for bad in (0.0, -2.0, float("nan"), float("inf")):
        with pytest.raises(ReplayError, match=r"^--rate must be a finite number > 0"):
            run_node_replay(argparse.Namespace(bag=str(tmp_path), rate=bad))  # tmp_path exists
    assert main(["replay", str(tmp_path), "--rate", "0"]) == 2  # the CLI: one line, no traceback
    err = capsys.readouterr().err.strip()
    assert err.startswith("loglio2 replay: error: --rate must be") and "\n" not in err and "Traceback" not in err


def test_rviz_config_shows_the_node_outputs():
    import yaml
    from pathlib import Path

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "loglio2.rviz").read_text())
    vm = doc["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "camera_init"
    topics = {d["Topic"]["Value"]: d["Class"] for d in vm["Displays"] if "Topic" in d}
    # relative names, as the node's: RViz launched in the node's namespace (launch/odom.launch.py) finds them
    assert topics == {"cloud_registered": "rviz_default_plugins/PointCloud2",
                      "Laser_map": "rviz_default_plugins/PointCloud2", "planes": "rviz_default_plugins/MarkerArray",
                      "path": "rviz_default_plugins/Path", "Odometry": "rviz_default_plugins/Odometry"}
    laser_map = next(d for d in vm["Displays"] if d.get("Topic", {}).get("Value") == "Laser_map")
    assert laser_map["Topic"]["Durability Policy"] == "Transient Local"  # as the node publishes it
