"""Livox Avia / Mid-360: simulated non-repetitive patterns, tags, neighbour normals, CustomMsg in and out."""
import logging

import numpy as np
import pytest

from loglio2_ros.core.livox_tags import tag_keep
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.neighbour_normals import (_sym3_eig, choose_normal_method, estimate_neighbour_normals,
                                                 has_ring_structure)
from loglio2_ros.core import preprocess as pre_mod
from loglio2_ros.core.preprocess import preprocess
from loglio2_ros.core.ring_fals import estimate_normals
from loglio2_ros.io.livox import decode_custom, encode_custom_cdr
from loglio2_ros.io.pointcloud import PointCloudError
from loglio2_ros.sim import LIDAR_MODELS as MODELS

T0_NS = 1_700_000_000_123_456_789


def room_scan(model, k=0, sigma=0.01, seed=0, half=(8.0, 6.0), z=(-1.5, 3.0)):
    """Sweep k of `model` from the centre of a box room: points, true normals (facing the sensor), lines."""
    d = model.directions(k)[0].reshape(-1, 3)
    planes = [((1.0, 0, 0), half[0]), ((-1.0, 0, 0), half[0]), ((0, 1.0, 0), half[1]), ((0, -1.0, 0), half[1]),
              ((0, 0, 1.0), z[1]), ((0, 0, -1.0), -z[0])]
    t = np.full(len(d), np.inf)
    nrm = np.zeros_like(d)
    for a, off in planes:  # plane a . p = off, reached where a . d > 0
        a = np.array(a)
        den = d @ a
        with np.errstate(divide="ignore"):
            tt = np.where(den > 1e-9, off / den, np.inf)
        better = tt < t
        t[better] = tt[better]
        nrm[better] = -a
    r = t + sigma * np.random.default_rng(seed).standard_normal(len(t))
    return d * r[:, None], nrm, np.tile(np.arange(model.n_rings), model.n_cols)


def _angles(est, truth):
    ok = np.isfinite(est[:, 0])
    return ok, np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", est[ok], truth[ok]), -1.0, 1.0)))


# ------------------------------------------------------------------------------------------- patterns
@pytest.mark.parametrize("name, rate, az_half, el_range", [("avia", 240_000, 35.2, (-38.6, 38.6)),
                                                           ("mid360", 200_000, 180.0, (-7.0, 52.0))])
def test_pattern_rate_field_of_view_and_non_repetition(name, rate, az_half, el_range):
    m = MODELS[name]
    d = m.directions(0)[0]
    assert d.shape[:2] == (m.n_cols, m.n_rings) and m.n_cols * m.n_rings * m.rate_hz == rate
    az, el = np.degrees(np.arctan2(d[..., 1], d[..., 0])), np.degrees(np.arcsin(d[..., 2]))
    assert np.abs(az).max() <= az_half + 1e-6 and np.abs(az).max() > 0.97 * az_half
    assert el.min() >= el_range[0] - 1e-6 and el.max() <= el_range[1] + 1e-6
    assert el.max() - el.min() > 0.97 * (el_range[1] - el_range[0])

    def covered(n_sweeps):  # 0.5 deg bearing cells hit by n sweeps
        cells = set()
        for k in range(n_sweeps):
            dk = m.directions(k)[0].reshape(-1, 3)
            a = np.floor(np.degrees(np.arctan2(dk[:, 1], dk[:, 0])) / 0.5).astype(int)
            e = np.floor(np.degrees(np.arcsin(dk[:, 2])) / 0.5).astype(int)
            cells |= set(zip(a, e))
        return len(cells)

    # a non-repetitive pattern keeps filling the field of view (measured 1.49x Avia, 4.5x Mid-360 over 1 s)
    assert covered(10) > {"avia": 1.25, "mid360": 2.5}[name] * covered(1)


def test_livox_recording_tags_times_and_mid360_imu_in_g():
    from loglio2_ros.sim import generate

    rec = generate("indoor", 0, 0.5, lidar="mid360")
    assert rec.meta["imu_in_g"] and rec.params["preprocess.lidar_type"] == 1
    rest = np.linalg.norm(rec.imu.acc, axis=1)
    assert abs(rest.mean() - 1.0) < 0.02  # g, at rest
    s = rec.scans[2]
    assert s.lidar_type == "livox" and s.ring.max() == 3
    assert np.all(np.diff(s.time) >= 0) and 0.09 < s.time[-1] < 0.1
    tag = s.tag
    noise = (tag & 0x0F) != 0
    assert np.all(tag & 0x30 == 0x10)
    assert 0.001 < noise.mean() < 0.01  # the sensor's noise returns, flagged (0.4 % of returns)
    assert np.median(np.linalg.norm(s.points[noise], axis=1)) < 0.5 * np.median(np.linalg.norm(s.points, axis=1))


# ------------------------------------------------------------------------------------------- tags
def test_tag_filter_modes_and_preprocess_counts_dropped_points():
    tags = np.array([0x10, 0x00, 0x11, 0x14, 0x12, 0x20, 0x30, 0x1C], np.uint8)
    assert tag_keep(tags, "noise").tolist() == [True, True, False, False, False, True, True, False]
    assert tag_keep(tags, "fastlio").tolist() == [True, True, True, True, True, False, False, True]
    assert tag_keep(tags, "none").all()
    with pytest.raises(ValueError, match="livox_tag_filter"):
        tag_keep(tags, "bogus")
    pts, _, ring = room_scan(MODELS["avia"])
    tag = np.full(len(pts), 0x10, np.uint8)
    tag[::50] = 0x11
    scan = Scan(0.0, pts, ring=ring.astype(np.int16), time=np.linspace(0, 0.1, len(pts)), tag=tag)
    kept = preprocess(scan, 0.5, 1, 6, 1800)
    assert kept.counters["noise_tag_points"] == len(tag[::50]) and len(kept) == len(pts) - len(tag[::50])
    assert len(preprocess(scan, 0.5, 1, 6, 1800, tag_filter="none")) == len(pts)


# ------------------------------------------------------------------------------------------- normals
def test_closed_form_eigen_matches_lapack():
    rng = np.random.default_rng(3)
    for _ in range(200):
        A = rng.normal(size=(3, 3)) * rng.uniform(0.01, 10, 3)
        C = A @ A.T
        l0, l1, l2, *v = _sym3_eig(C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2])
        w, V = np.linalg.eigh(C)
        assert np.allclose([l0, l1, l2], w, rtol=1e-7, atol=1e-9 * w[2])
        if w[1] - w[0] > 1e-6 * w[2]:
            assert abs(abs(np.dot(v, V[:, 0])) - 1.0) < 1e-6


def test_neighbour_normals_match_brute_force_knn_and_pca():
    """Slow form: exact kNN over all points, numpy eigh, the same acceptance tests."""
    pts, _, _ = room_scan(MODELS["mid360"], sigma=0.005)
    pts = pts[::3]
    sel = np.arange(0, len(pts), 5)
    fast = estimate_neighbour_normals(pts, select=sel)
    slow = np.full((len(sel), 3), np.nan)
    for j, q in enumerate(sel):
        d = np.linalg.norm(pts - pts[q], axis=1)
        nb = np.argsort(d)[:10]
        nb = nb[d[nb] <= max(0.3, 0.05 * np.linalg.norm(pts[q]))]
        if len(nb) < 6:
            continue
        w, V = np.linalg.eigh(np.cov(pts[nb].T, bias=True))
        if w[1] >= 0.02 * w[2] and w[0] <= 0.1 * w[1]:
            slow[j] = V[:, 0] * (-1.0 if V[:, 0] @ pts[q] > 0 else 1.0)
    both = np.isfinite(fast[:, 0]) & np.isfinite(slow[:, 0])
    assert both.mean() > 0.6
    agree = np.einsum("ij,ij->i", fast[both], slow[both]) > np.cos(np.radians(0.01))
    assert agree.mean() > 0.95  # measured 0.977: the bearing-cell search finds the exact k nearest almost everywhere
    assert np.isfinite(fast[:, 0]).sum() >= 0.95 * np.isfinite(slow[:, 0]).sum()


@pytest.mark.parametrize("name, med_max, valid_min", [("avia", 6.0, 0.6), ("mid360", 3.5, 0.75)])
def test_neighbour_normals_on_a_livox_room(name, med_max, valid_min):
    m = MODELS[name]
    pts, truth, _ = room_scan(m)
    sel = np.arange(0, len(pts), 3)
    est = estimate_neighbour_normals(pts, select=sel)
    ok, ang = _angles(est, truth[sel])
    # measured: Avia 79 % valid, median 3.0 deg; Mid-360 92 %, 1.7 deg (1 cm range noise)
    assert ok.mean() > valid_min and np.median(ang) < med_max
    assert np.all(np.einsum("ij,ij->i", est[ok], pts[sel][ok]) < 0)  # facing the sensor


def test_ring_fals_on_a_non_repetitive_pattern_is_wrong_and_flagged(caplog):
    """Forced Ring FALS on a rosette: counted and warned about, and its normals are indeed wrong."""
    m = MODELS["avia"]
    pts, truth, ring = room_scan(m)
    assert not has_ring_structure(pts, ring, m.n_rings)
    scan = Scan(0.0, pts, ring=ring.astype(np.int16), time=np.linspace(0, 0.1, len(pts)))
    pre_mod._warned.discard("ring_fals_unstructured")
    with caplog.at_level(logging.WARNING, logger="loglio2_ros.core.preprocess"):
        forced = preprocess(scan, 0.5, 1, m.n_rings, 1800, normal_method="ring_fals")
    assert forced.counters["ring_fals_unstructured"] == 1
    assert any("ring_fals on a cloud whose rings" in r.getMessage() for r in caplog.records)
    order = np.argsort(np.linspace(0, 0.1, len(pts)), kind="stable")
    ok, ang = _angles(forced.normals, truth[order])
    assert np.median(ang) > 45.0  # measured 88 deg: the image neighbours are not surface neighbours
    auto = preprocess(scan, 0.5, 1, m.n_rings, 1800)  # auto: no ring structure -> neighbour normals
    ok, ang = _angles(auto.normals, truth[order])
    assert auto.counters["ring_fals_unstructured"] == 0 and np.median(ang) < 6.0


def test_auto_keeps_ring_fals_for_spinning_lidars():
    from loglio2_ros.sim import generate

    rec = generate("street", 0, 0.3, lidar="hdl32", n_cols=600)
    s = rec.scans[1]
    assert has_ring_structure(s.points, s.ring, 32)
    assert choose_normal_method("auto", None, s.points, s.ring, 32) == ("ring_fals", True)
    assert choose_normal_method("auto", "livox", s.points, s.ring, 32)[0] == "neighbour"
    pre = preprocess(s, 2.0, 1, 32, 600)
    ref = estimate_normals(s.points, s.ring, 32, 600)[np.argsort(s.time, kind="stable")]
    assert np.array_equal(np.isnan(pre.normals), np.isnan(ref))
    assert np.allclose(pre.normals[np.isfinite(ref)], ref[np.isfinite(ref)])


# ------------------------------------------------------------------------------------------- CustomMsg
def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * 5, np.sort(rng.integers(0, 100_000_000, n)), rng.integers(0, 256, n),
            rng.choice([0x10, 0x11, 0x14], n).astype(np.uint8), rng.integers(0, 6, n))


def test_custom_msg_bytes_match_rosbags_from_the_published_definition():
    from loglio2_ros.io.bags import typestore

    ts = typestore()
    pts, off, refl, tag, line = _points(50)
    P = ts.types["livox_ros_driver2/msg/CustomPoint"]
    msg = ts.types["livox_ros_driver2/msg/CustomMsg"](
        header=ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](
            sec=T0_NS // 10**9, nanosec=T0_NS % 10**9), frame_id="livox_frame"),
        timebase=T0_NS, point_num=50, lidar_id=0, rsvd=np.zeros(3, np.uint8),
        points=[P(offset_time=int(o), x=float(p[0]), y=float(p[1]), z=float(p[2]), reflectivity=int(r), tag=int(g),
                  line=int(ln)) for o, p, r, g, ln in zip(off, pts, refl, tag, line)])
    cdr = bytes(ts.serialize_cdr(msg, msg.__msgtype__))
    assert encode_custom_cdr(T0_NS, off, pts, refl, tag, line, "livox_frame") == cdr
    for data, ros1 in ((cdr, False), (bytes(ts.cdr_to_ros1(cdr, "livox_ros_driver/msg/CustomMsg")), True)):
        c = decode_custom(data, ros1=ros1)
        assert c.frame_id == "livox_frame" and c.timebase == T0_NS and c.point_num == 50
        assert np.array_equal(c.points["offset_time"], off) and np.array_equal(c.points["line"], line)
        assert np.allclose(c.points["x"], pts[:, 0].astype(np.float32))
    with pytest.raises(PointCloudError, match="truncated"):
        decode_custom(cdr[:-30])
    bad = bytearray(cdr)
    bad[36:40] = (49).to_bytes(4, "little")  # point_num
    with pytest.raises(PointCloudError, match="point_num"):
        decode_custom(bytes(bad))


@pytest.fixture(scope="module")
def avia_bags(tmp_path_factory):
    from loglio2_ros.sim import generate, write_recording

    rec = generate("street", 1, 4.0, lidar="avia", t_rest=1.0)
    out = {}
    for name, storage, fmt in (("pc2", "mcap", "pointcloud2"), ("custom", "mcap", "custom"),
                               ("custom_ros1", "ros1", "custom")):
        out[name] = write_recording(rec, tmp_path_factory.mktemp(name), storage=storage, livox_format=fmt)
    return rec, out


def test_custom_msg_and_pointcloud2_bags_decode_to_the_same_scans(avia_bags):
    from loglio2_ros.io.bags import open_bag

    rec, paths = avia_bags
    scans = {}
    for name, p in paths.items():
        with open_bag(p["bag"]) as r:
            want = "livox_ros_driver/msg/CustomMsg" if name == "custom_ros1" else (
                "livox_ros_driver2/msg/CustomMsg" if name == "custom" else "sensor_msgs/msg/PointCloud2")
            assert r.topics()["/livox/lidar"] == want
            scans[name] = [s for kind, s in r.records("/livox/lidar", "/imu/data") if kind == "scan"]
    assert len(scans["pc2"]) == len(rec.scans) == 40
    for a, b, c, s in zip(scans["pc2"], scans["custom"], scans["custom_ros1"], rec.scans):
        for x in (b, c):
            assert x.stamp == a.stamp and np.array_equal(x.points, a.points) and np.array_equal(x.time, a.time)
            assert np.array_equal(x.ring, a.ring) and np.array_equal(x.intensity, a.intensity)
            assert np.array_equal(x.tag, a.tag)
        assert np.max(np.abs(a.time - s.time)) < 1e-9 and abs(a.stamp - s.stamp) < 1e-9


def test_custom_msg_and_pointcloud2_bags_give_the_same_trajectory(avia_bags):
    from pathlib import Path

    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import run_pipeline_on_bag

    rec, paths = avia_bags
    cfg = Config.from_yaml(Path(__file__).parents[1] / "config" / "livox_avia.yaml", overrides={
        k: rec.params[k] for k in ("common.imu_topic", "mapping.extrinsic_T", "mapping.extrinsic_R")})
    traj = {}
    for name in ("pc2", "custom"):
        _, results, _, _ = run_pipeline_on_bag(str(paths[name]["bag"]), cfg, progress=False)
        traj[name] = np.array([r.p for r in results])
    assert len(traj["pc2"]) > 30 and traj["pc2"].shape == traj["custom"].shape
    assert np.max(np.abs(traj["pc2"] - traj["custom"])) <= 1e-3  # measured: bit-identical


# ------------------------------------------------------------------------------------------- node side
class _FakeNode:
    def __init__(self, types):
        self.types, self.subs, self.errors, self.infos = types, [], [], []

    def get_topic_names_and_types(self):
        return list(self.types.items())

    def get_logger(self):
        node = self

        class L:
            def error(self, m):
                node.errors.append(m)

            def info(self, m):
                node.infos.append(m)
        return L()

    def create_subscription(self, *a, **k):
        self.subs.append((a, k))
        return object()


def test_topic_watch_names_the_type_and_the_xfer_format_alternative(monkeypatch):
    from loglio2_ros.ros import livox as livox_node
    from loglio2_ros.ros.livox import LivoxTopicWatch, custom_bytes_to_scan

    node = _FakeNode({})
    w = LivoxTopicWatch(node, "/livox/lidar", lambda m: None, None)
    assert w.check() == "waiting"
    node.types["/livox/lidar"] = ["livox_ros_driver2/msg/CustomMsg"]
    assert w.check() == "unavailable" and w.check() == "unavailable"  # once
    assert len(node.errors) == 1 and "livox_ros_driver2/msg/CustomMsg" in node.errors[0]
    assert "xfer_format: 0" in node.errors[0] and not node.subs
    class CustomMsg:  # stands in for the driver's rclpy class
        pass

    monkeypatch.setattr(livox_node, "custom_msg_class", lambda t: CustomMsg)
    n1 = _FakeNode({"/livox/lidar": ["livox_ros_driver2/msg/CustomMsg"]})
    assert LivoxTopicWatch(n1, "/livox/lidar", print, "qos").check() == "custom"
    assert n1.subs == [((CustomMsg, "/livox/lidar", print, "qos"), {"raw": True})] and not n1.errors
    for types, state in ((["sensor_msgs/msg/PointCloud2"], "pointcloud2"), (["std_msgs/msg/String"], "wrong_type")):
        n2 = _FakeNode({"/livox/lidar": types})
        assert LivoxTopicWatch(n2, "/livox/lidar", lambda m: None, None).check() == state
    pts, off, refl, tag, line = _points(30)
    s = custom_bytes_to_scan(encode_custom_cdr(T0_NS, off, pts, refl, tag, line, "l"), time_offset=0.0)
    assert len(s) == 30 and s.lidar_type == "livox" and np.allclose(s.time, (off - off[0]) * 1e-9 + off[0] * 1e-9,
                                                                            atol=1e-6)


def test_cli_sim_writes_livox_custom_msg(tmp_path):
    from loglio2_ros.cli import main
    from loglio2_ros.io.bags import open_bag

    assert main(["sim", "--lidar", "mid360", "--duration", "0.3", "--out", str(tmp_path), "--livox-format",
                 "custom"]) == 0
    with open_bag(tmp_path / "bag") as r:
        assert r.topics()["/livox/lidar"] == "livox_ros_driver2/msg/CustomMsg"
    assert "lidar_type: 1" in (tmp_path / "params.yaml").read_text()


def test_cli_bench_livox_refuses_an_unknown_lidar(capsys):
    from loglio2_ros.cli import main

    assert main(["bench", "livox", "--lidars", "avia,hdl64", "--duration", "1"]) == 2
    assert "hdl64" in capsys.readouterr().err


def test_custom_msg_needs_time_and_line_fields_and_deskewed_livox_is_written_generic(tmp_path):
    from loglio2_ros.io.bags import open_bag
    from loglio2_ros.sim import generate, write_recording

    rec = generate("indoor", 0, 0.2, lidar="avia", n_cols=400, deskewed=True)
    assert all(s.time is None and s.tag is not None for s in rec.scans)
    with pytest.raises(ValueError, match="offset_time and line"):
        write_recording(rec, tmp_path / "c", livox_format="custom")
    paths = write_recording(rec, tmp_path / "p")
    with open_bag(paths["bag"]) as r:
        scans = [s for kind, s in r.records("/livox/lidar", "/imu/data") if kind == "scan"]
    assert len(scans) == 2 and scans[0].time is None and len(scans[0]) == len(rec.scans[0])


def test_no_times_from_the_azimuth_for_a_livox_cloud():
    """A Livox cloud without its time field keeps none: its pattern is no sweep to read times from."""
    from loglio2_ros.sim import generate

    s = generate("indoor", 0, 0.1, lidar="mid360", noise=False).scans[0]
    bare = Scan(s.stamp, s.points, ring=s.ring, tag=s.tag, lidar_type="livox")
    pre = preprocess(bare, 0.1, 1, 4, 1800)
    assert not pre.has_time and pre.counters["derived_times"] == 0 and pre.counters["no_time_scans"] == 1
    assert np.all(pre.times == 0.0) and len(pre) + pre.counters["noise_tag_points"] == len(s)


def test_node_reads_custom_msg_bytes_and_names_an_unreadable_topic_once(ros_context, monkeypatch):
    """OdomNode: raw CustomMsg bytes become Livox scans (bad bytes are counted); a CustomMsg topic whose
    package is missing gets LivoxTopicWatch's one error and no no-data warning besides."""
    from rclpy.parameter import Parameter

    from loglio2_ros.ros import odom_node

    logged = []

    class _Log:
        def __init__(self, real):
            self.real = real

        def warning(self, msg, *a, **k):
            logged.append(("warning", msg))

        def error(self, msg, *a, **k):
            logged.append(("error", msg))

        def __getattr__(self, name):
            return getattr(self.real, name)

    real = odom_node.OdomNode.get_logger
    monkeypatch.setattr(odom_node.OdomNode, "get_logger", lambda self: _Log(real(self)))
    monkeypatch.setattr(odom_node.OdomNode, "get_topic_names_and_types",
                        lambda self: [("/livox/lidar", ["livox_ros_driver2/msg/CustomMsg"])])
    monkeypatch.setattr(odom_node.OdomNode, "_run", lambda self: None)  # no worker: the scans stay queued
    node = odom_node.OdomNode(context=ros_context[0], parameter_overrides=[
        Parameter("common.lid_topic", value="/livox/lidar"), Parameter("publish.no_data_timeout", value=0.3)])
    try:
        pts, off, refl, tag, line = _points(40)
        node._on_cloud(encode_custom_cdr(T0_NS, off, pts, refl, tag, line, "livox_frame"))
        node._on_cloud(b"\x00\x01\x00\x00 not a CustomMsg")
        assert len(node._scans) == 1 and node._scans[0].lidar_type == "livox" and len(node._scans[0]) == 40
        assert node.counters["cloud_errors"] == 1 and any("CustomMsg rejected" in m for _, m in logged)
        node.watchdog.start -= 1.0  # both topics silent for longer than the timeout
        node.watchdog.last["/livox/lidar"] = None
        node._on_diagnostics_timer()
        node._on_livox_timer()
        assert node.livox_watch.state == "unavailable"
        errors = [m for k, m in logged if k == "error"]
        silent = [m for k, m in logged if "no message on" in m]
        assert len(errors) == 1 and "xfer_format: 0" in errors[0]
        assert len(silent) == 1 and "/handsfree/imu" in silent[0]
        assert "no data on /livox/lidar" in node.diagnostics_msg().status[0].message
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def ate_runs():
    """ATE of short recordings of each scene with each sensor's default configuration (6 s, 2 s of them at rest)."""
    from loglio2_ros.bench.livox import run_one

    return {(scene, lidar): run_one(scene, lidar, 6.0, 0) for scene in ("street", "indoor")
            for lidar in ("hdl32", "avia", "mid360")}


# ~2x the measured 6 s ATE (street: hdl32 1.5, Avia 3.6, Mid-360 1.9 mm; indoor: hdl32 1.8, Avia 9.5, Mid-360 1.5 mm)
ATE_BOUND_M = {("street", "avia"): 0.0075, ("street", "mid360"): 0.004, ("indoor", "avia"): 0.019,
               ("indoor", "mid360"): 0.003}


@pytest.mark.parametrize("scene, lidar", list(ATE_BOUND_M))
def test_livox_ate_against_the_32_beam_twin(ate_runs, scene, lidar):
    r, twin = ate_runs[scene, lidar], ate_runs[scene, "hdl32"]
    print(f"{scene}/{lidar}: ATE {r['ate_m'] * 1e3:.2f} mm, hdl32 {twin['ate_m'] * 1e3:.2f} mm, "
          f"{r['ms_mean']:.1f} ms/scan (hdl32 {twin['ms_mean']:.1f})")
    assert r["scans"] == 60 and r["ate_m"] < ATE_BOUND_M[scene, lidar]
    if lidar == "mid360":  # the 360 deg Livox matches the spinning twin; the 70 deg Avia does not indoors
        assert r["ate_m"] < 2.0 * twin["ate_m"]
