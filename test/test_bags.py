"""Bags through rosbags: write/read round trips (mcap, sqlite3, ROS 1), damaged files, topic errors."""
import logging
import os
import shutil

import numpy as np
import pytest

from loglio2_ros.io import bags
from loglio2_ros.io.bags import BagError, BagWriter, imu_message, open_bag, pointcloud_message
from loglio2_ros.io.pointcloud import cloud_array

N_SCANS, IMU_PER_SCAN, N_PTS = 12, 10, 800
T0 = 1_700_000_000.0


def write_recording(path, storage):
    rng = np.random.default_rng(42)
    truth = {"scans": [], "imu": []}
    with BagWriter(path, storage) as w:
        for k in range(N_SCANS):
            t = T0 + 0.1 * k
            for j in range(IMU_PER_SCAN):
                ti = t + 0.01 * j
                g, a = rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81]
                w.write("/imu", int(round(ti * 1e9)), imu_message(ti, g, a))
                truth["imu"].append((ti, g, a))
            pts = rng.normal(size=(N_PTS, 3)) * 10
            tt = np.sort(rng.uniform(0, 0.1, N_PTS))
            ring = rng.integers(0, 32, N_PTS)
            w.write("/velodyne_points", int(round(t * 1e9)) + 1, pointcloud_message(cloud_array(pts, None, ring, tt), t, "velodyne"))
            truth["scans"].append((t, pts, ring, tt))
        ts = bags.typestore()
        tf = ts.types["tf2_msgs/msg/TFMessage"](transforms=[])
        w.write("/tf", int(round(T0 * 1e9)), tf)
        odom = ts.types["nav_msgs/msg/Odometry"]
        w.add_topic("/Odometry", odom.__msgtype__)
        w.add_topic("/path", "nav_msgs/msg/Path")
        w.add_topic("/markers", "visualization_msgs/msg/MarkerArray")
        w.write("/markers", int(round(T0 * 1e9)), ts.types["visualization_msgs/msg/MarkerArray"](markers=[]))
    return truth


STORAGES = [("mcap", "rec_mcap"), ("sqlite3", "rec_db3"), ("ros1", "rec.bag")]


@pytest.fixture(scope="module", params=STORAGES, ids=[s for s, _ in STORAGES])
def recording(request, tmp_path_factory):
    storage, name = request.param
    path = tmp_path_factory.mktemp(storage) / name
    return storage, path, write_recording(path, storage)


def test_round_trip_records(recording):
    storage, path, truth = recording
    with open_bag(path) as r:
        topics = r.topics()
        assert topics["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
        assert topics["/imu"] == "sensor_msgs/msg/Imu"
        assert topics["/tf"] == "tf2_msgs/msg/TFMessage"
        assert r.start_s == pytest.approx(T0, abs=1e-6)
        assert r.duration_s == pytest.approx(0.1 * (N_SCANS - 1) + 0.01 * (IMU_PER_SCAN - 1), abs=1e-6)
        recs = list(r.records("/velodyne_points", "/imu", time_offset=0.25))
        assert r.skipped == 0 and not r.recovered
    scans = [x for k, x in recs if k == "scan"]
    imus = [x for k, x in recs if k == "imu"]
    assert len(scans) == N_SCANS and len(imus) == N_SCANS * IMU_PER_SCAN
    kinds = [k for k, _ in recs]  # time order: 10 IMU then the scan stamped 1 ns after the block start
    assert kinds[:IMU_PER_SCAN + 1] == ["imu"] + ["scan"] + ["imu"] * (IMU_PER_SCAN - 1)
    for s, (t, pts, ring, tt) in zip(scans, truth["scans"]):
        assert s.stamp == pytest.approx(t + 0.25, abs=1e-6)
        np.testing.assert_array_equal(s.points, pts.astype(np.float32))
        np.testing.assert_array_equal(s.ring, ring)
        np.testing.assert_allclose(s.time, tt, atol=1e-8)
        assert s.time_unit == "s" and s.frame_id == "velodyne"
    for (t, g, a), (ti, gi, ai) in zip(imus, truth["imu"]):
        assert t == pytest.approx(ti, abs=1e-6)
        np.testing.assert_array_equal(g, gi)
        np.testing.assert_array_equal(a, ai)


def test_raw_messages_are_cdr(recording):
    storage, path, truth = recording
    ts = bags.typestore()
    with open_bag(path) as r:
        raws = list(r.raw_messages(["/imu", "/tf"]))
    assert len(raws) == N_SCANS * IMU_PER_SCAN + 1
    topic, t_ns, cdr, msgtype = next(x for x in raws if x[0] == "/imu")
    msg = ts.deserialize_cdr(cdr, msgtype)  # CDR also for ROS 1 bags
    assert msg.orientation_covariance[0] == -1.0
    assert msg.header.frame_id == "imu"
    np.testing.assert_array_equal([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z], truth["imu"][0][1])


def test_topic_errors(recording):
    storage, path, _ = recording
    with open_bag(path) as r:
        with pytest.raises(BagError, match=r"topic '/points' not in bag .*topics found: .*/velodyne_points \(sensor_msgs/msg/PointCloud2\)"):
            next(r.records("/points", "/imu"))
        with pytest.raises(BagError, match=r"topic '/velodyne_points' has type sensor_msgs/msg/PointCloud2, expected sensor_msgs/msg/Imu"):
            next(r.records("/velodyne_points", "/velodyne_points"))


def _storage_file(path):
    if path.is_dir():
        return next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    return path


@pytest.mark.parametrize("frac", [0.5, 0.97])
def test_truncated_bag_yields_readable_prefix(recording, tmp_path, frac, caplog):
    storage, path, truth = recording
    dst = tmp_path / path.name
    (shutil.copytree if path.is_dir() else shutil.copy)(path, dst)
    f = _storage_file(dst)
    os.truncate(f, int(f.stat().st_size * frac))
    with caplog.at_level(logging.WARNING, logger="loglio2_ros.io.bags"):
        with open_bag(dst) as r:
            recs = list(r.records("/velodyne_points", "/imu"))
            assert r.recovered
            total = N_SCANS * (IMU_PER_SCAN + 1)
            if storage != "ros1":  # metadata.yaml knows the totals: exact accounting
                assert len(recs) + r.skipped == total
            else:  # a ROS 1 bag's totals are in the (lost) index: at least one is counted
                assert (r.skipped >= 1) == (len(recs) < total)
    assert 0 < len(recs) <= total
    if frac == 0.5:
        assert len(recs) < total and r.skipped >= 1
    assert any("damaged" in m for m in caplog.messages)
    # what was read is correct
    scans = [x for k, x in recs if k == "scan"]
    for s in scans:
        k = int(round((s.stamp - T0) / 0.1))
        np.testing.assert_array_equal(s.points, truth["scans"][k][1].astype(np.float32))
    assert len(recs) > frac * total * 0.8


def test_unindexed_single_mcap_file_is_scanned(tmp_path):
    path = tmp_path / "b"
    write_recording(path, "mcap")
    f = _storage_file(path)
    (path / "metadata.yaml").unlink()
    with open_bag(f) as r:
        recs = list(r.records("/velodyne_points", "/imu"))
        assert r.recovered and r.skipped == 0
    assert len(recs) == N_SCANS * (IMU_PER_SCAN + 1)


def test_open_errors(tmp_path):
    with pytest.raises(BagError, match="bag not found"):
        open_bag(tmp_path / "nope")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "readme.txt").write_text("x")
    with pytest.raises(BagError, match=r"not a bag directory.*readme.txt"):
        open_bag(tmp_path / "d")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(BagError, match="is not a bag"):
        open_bag(tmp_path / "x.txt")
    (tmp_path / "junk.bag").write_bytes(b"garbage" * 100)
    with pytest.raises(BagError, match="junk.bag"):
        open_bag(tmp_path / "junk.bag")
    with pytest.raises(BagError, match="unknown storage"):
        BagWriter(tmp_path / "o", "zip")


def test_bag_error_messages_are_one_line(tmp_path):
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x01" * 50)
    with pytest.raises(BagError) as e:
        open_bag(tmp_path / "junk.bag")
    assert "\n" not in str(e.value)


def test_many_bad_clouds_are_all_counted_and_the_log_is_capped(tmp_path, caplog):
    import dataclasses
    n_bad = bags.SKIP_LOG_MAX + 15
    path = tmp_path / "bad_clouds"
    rng = np.random.default_rng(3)
    with BagWriter(path, "mcap") as w:
        for k in range(n_bad + 2):
            t = T0 + 0.1 * k
            w.write("/imu", int(round(t * 1e9)), imu_message(t, np.zeros(3), np.array([0, 0, 9.81])))
            msg = pointcloud_message(cloud_array(rng.normal(size=(50, 3)), None, rng.integers(0, 32, 50),
                                                 np.linspace(0, 0.1, 50)), t, "velodyne")
            if k >= 2:  # fewer bytes than width * point_step claims
                msg = dataclasses.replace(msg, data=msg.data[: len(msg.data) // 3])
            w.write("/velodyne_points", int(round(t * 1e9)) + 1, msg)
    with caplog.at_level(logging.WARNING, logger="loglio2_ros.io.bags"), open_bag(path) as r:
        recs = list(r.records("/velodyne_points", "/imu"))
        skipped = r.skipped
    assert sum(kind == "scan" for kind, _ in recs) == 2 and sum(kind == "imu" for kind, _ in recs) == n_bad + 2
    assert skipped == n_bad
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "loglio2_ros.io.bags"]
    assert len(lines) == bags.SKIP_LOG_MAX + 1
    assert all("bad PointCloud2" in m for m in lines[:-1]) and "counted (bag_messages_skipped)" in lines[-1]
