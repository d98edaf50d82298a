"""Scan-layout recovery: per-point times from the azimuth, rings from the point order or the elevations.

Checked against the simulator's true fields, an independent slow form, a shuffled cloud (refused), an
unevenly spaced 64-beam head (HDL-64E-like table built here) and one real Ouster OS-1-128 scan
(test/data/ouster_os1_128_scan.cdr.xz: the CDR bytes of one /ouster/points PointCloud2, 128 x 1024,
measurement-column order, from the Ouster SDK's test data, BSD-3-Clause, Copyright Ouster, Inc.).
"""
import lzma
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.preprocess import preprocess
from loglio2_ros.core.scan_layout import (beam_origin_height, recover_rings, rings_from_elevation, rings_from_order,
                                            rings_from_sweeps, scan_angles, times_from_azimuth)
from loglio2_ros.sim import generate, lidar as sim_lidar

REAL_SCAN = Path(__file__).parent / "data" / "ouster_os1_128_scan.cdr.xz"
# HDL-64E-like: upper block 32 lasers 1/3 deg apart, lower block 32 lasers ~1/2 deg apart (uneven head)
HDL64_EL = np.r_[np.linspace(-24.9, -8.87, 32), np.linspace(-8.33, 2.0, 32)]


@dataclass(frozen=True)
class _TableModel(sim_lidar.LidarModel):
    """A simulated head with an explicit elevation table (deg, ascending)."""
    table: tuple = ()

    def elevations(self):
        return np.deg2rad(np.asarray(self.table))


def _hdl64(layout, duration):
    order = "ring" if layout == "ouster" else "column"  # the drivers' point orders: laser by laser, column by column
    model = _TableModel("hdl64-uneven", 64, -24.9, 2.0, 2000, table=tuple(HDL64_EL), max_range=120.0, layout=layout,
                        order=order)
    mp = pytest.MonkeyPatch()
    mp.setitem(sim_lidar.MODELS, "hdl64-uneven", model)
    try:
        return generate("street", 2, duration, lidar="hdl64-uneven", t_rest=0.0).scans
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def hdl64_scans():
    """Column-major (Velodyne firing order), dropped returns left out."""
    return _hdl64("velodyne", 0.3)


@pytest.fixture(scope="module")
def hdl64_by_laser():
    """Ordered laser by laser, dropped returns left out (as KITTI-like clouds are)."""
    return _hdl64("ouster", 0.2)


@pytest.fixture(scope="module")
def real_scan():
    from loglio2_ros.io.bags import typestore
    from loglio2_ros.io.pointcloud import pointcloud2_to_scan

    msg = typestore().deserialize_cdr(lzma.decompress(REAL_SCAN.read_bytes()), "sensor_msgs/msg/PointCloud2")
    return msg, pointcloud2_to_scan(msg)


def slow_times(points, ring, rate, sign, a0, slack, jitter):
    """O(N) Python form of the azimuth times: per ring, unwrap the azimuth along the cloud order."""
    prev, phase, out = {}, {}, np.zeros(len(points))
    for i, (x, y, z) in enumerate(points):
        if x * x + y * y + z * z <= 1e-6 or not (0 <= ring[i]):
            continue
        a = math.atan2(y, x)
        g = int(ring[i])
        if g in prev:
            d = (sign * (a - prev[g]) + jitter) % (2 * math.pi) - jitter
            phase[g] += d
        else:
            phase[g] = (sign * (a - a0) + slack) % (2 * math.pi) - slack
        prev[g] = a
        out[i] = max(phase[g], 0.0)
    return out / (2 * math.pi * rate)


@pytest.fixture(scope="module")
def hdl32_scan():
    return generate("street", 1, 0.5, lidar="hdl32", n_cols=900, t_rest=0.0).scans[3]


def test_times_from_azimuth_match_the_true_times_and_the_slow_form(hdl32_scan):
    s = hdl32_scan
    t, info = times_from_azimuth(s.points, s.ring, 32, 10.0)
    assert info["direction"] == -1 and info["start_deg"] == pytest.approx(180.0, abs=0.2)  # sim: clockwise, -x
    assert 355.0 < info["sweep_deg"] < 361.0 and info["backward"] == 0
    # bearing noise 0.05 deg is 14 us of rotation at 10 Hz
    assert np.abs(t - s.time).max() < 5e-5
    ref = slow_times(s.points, s.ring, 10.0, -1.0, math.radians(info["start_deg"]), math.radians(10), math.radians(2))
    np.testing.assert_allclose(t, ref, atol=1e-8)  # the kernel's atan2 is good to 2.5e-7 rad
    # mirrored (counter-clockwise) head: same times, direction +1
    m = s.points * np.array([1.0, -1.0, 1.0])
    t2, info2 = times_from_azimuth(m, s.ring, 32, 10.0)
    assert info2["direction"] == 1
    np.testing.assert_allclose(t2, t, atol=1e-9)
    # a 20 Hz head: half the times
    np.testing.assert_allclose(times_from_azimuth(s.points, s.ring, 32, 20.0)[0], t / 2, atol=1e-12)


def test_times_from_azimuth_refuse_a_cloud_that_is_no_sweep(hdl32_scan):
    s = hdl32_scan
    perm = np.random.default_rng(0).permutation(len(s))
    t, info = times_from_azimuth(s.points[perm], s.ring[perm], 32, 10.0)
    assert t is None and "not one sweep" in info["reason"] and info["backward"] > 0.3 * len(s)
    t, info = times_from_azimuth(s.points[:10], s.ring[:10], 32, 10.0)
    assert t is None and "too few" in info["reason"]
    # in preprocess: no times, counted
    out = preprocess(Scan(0.0, s.points[perm], ring=s.ring[perm]), 1.0, 1, 32, 900)
    assert not out.has_time and out.counters["no_time_scans"] == 1 and out.counters["derived_times"] == 0


def test_preprocess_recovers_times_or_trusts_a_deskewed_cloud(hdl32_scan):
    s = hdl32_scan
    ref = preprocess(Scan(0.0, s.points, ring=s.ring, time=s.time), 1.0, 4, 32, 900)
    rec = preprocess(Scan(0.0, s.points, ring=s.ring), 1.0, 4, 32, 900, scan_rate=10.0)
    assert rec.has_time and rec.counters["derived_times"] == 1 and rec.counters["no_time_scans"] == 0
    assert len(rec) == len(ref) and rec.scan_duration == pytest.approx(ref.scan_duration, abs=1e-4)
    assert np.abs(rec.times - ref.times).max() < 5e-5
    zeros = preprocess(Scan(0.0, s.points, ring=s.ring, time=np.zeros(len(s))), 1.0, 4, 32, 900)
    assert zeros.counters["derived_times"] == 1 and np.abs(zeros.times - rec.times).max() == 0.0
    for sc in (Scan(0.0, s.points, ring=s.ring, time=s.time), Scan(0.0, s.points, ring=s.ring)):
        d = preprocess(sc, 1.0, 4, 32, 900, deskewed=True)
        assert not d.has_time and d.scan_duration == 0.0 and np.all(d.times == 0.0)
        assert d.counters["no_time_scans"] == 0 and d.counters["derived_times"] == 0


def _elevation_jitter(pts, sigma_deg, seed=0):
    """The points with their elevation perturbed by N(0, sigma) (range and azimuth kept)."""
    r = np.linalg.norm(pts, axis=1)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    el = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    el = el + np.random.default_rng(seed).normal(0.0, np.radians(sigma_deg), len(pts))
    return np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]


def _normals_kept(pts, ring, time, n_rings, n_cols, **kw):
    """(points with a normal given the true rings, fraction of them that get one with recovered rings)."""
    a = preprocess(Scan(0.0, pts, ring=ring, time=time), 2.0, 4, n_rings, n_cols)
    b = preprocess(Scan(0.0, pts, time=time), 2.0, 4, n_rings, n_cols, **kw)
    assert b.counters["derived_rings"] == 1
    assert b.counters["normal_points"] == np.count_nonzero(np.isfinite(b.normals[:, 0]))
    return a.counters["normal_points"] / len(a), b.counters["normal_points"] / a.counters["normal_points"]


@pytest.mark.parametrize("dz, sigma, right", [(0.0, 0.08, 0.96), (0.2, 0.05, 0.998), (-0.15, 0.0, 0.999)])
def test_rings_of_an_uneven_64_beam_head(hdl64_scans, dz, sigma, right):
    """Elevation clustering separates every laser of an HDL-64E-like table (1/3 and 1/2 deg spacings) under
    elevation noise, also with the frame origin dz below the beams' origin (elevations that change with
    range: `beam_origin_height` finds dz), and Ring FALS then gives a normal to every point that gets one with
    the true ring field (the target: 95 %)."""
    for s in hdl64_scans:
        pts = _elevation_jitter(s.points + np.array([0.0, 0.0, dz]), sigma)
        ring, how = recover_rings(pts, 64)
        assert how == "elevation"  # dropped returns: not an organised cloud, and column by column
        valid = np.isfinite(scan_angles(pts)[1])
        assert beam_origin_height(pts, valid, np.radians(26.9 / 63)) == pytest.approx(dz, abs=0.011)
        with_true, kept = _normals_kept(pts, s.ring, s.time, 64, 2000)
        print(f"uneven 64, dz {dz}: rings right {np.mean(ring == s.ring):.4f}, normals {with_true:.4f} kept {kept:.4f}")
        assert np.mean(ring == s.ring) > right
        assert with_true > 0.99 and kept >= 0.99


def test_rings_of_a_cloud_ordered_by_laser_with_an_offset_origin(hdl64_by_laser):
    """Laser by laser, the frame origin 0.2 m below the beams' origin (elevations change with range) and 0.05 deg
    of elevation noise: the rows come from the sweeps of the point order, and so do the times; elevation
    clustering, forced, gets there too."""
    for s in hdl64_by_laser:
        pts = _elevation_jitter(s.points + np.array([0.0, 0.0, 0.2]), 0.05)
        ring, how = recover_rings(pts, 64)
        assert how == "order" and np.mean(ring == s.ring) > 0.9998
        with_true, kept = _normals_kept(pts, s.ring, s.time, 64, 2000)
        _, kept_el = _normals_kept(pts, s.ring, s.time, 64, 2000, ring_recovery="elevation")
        print(f"by laser, offset: normals {with_true:.4f}, kept {kept:.4f}, by elevations {kept_el:.4f}")
        assert with_true > 0.99 and kept >= 0.99 and kept_el >= 0.99
        b = preprocess(Scan(0.0, pts), 2.0, 4, 64, 2000)
        a = preprocess(Scan(0.0, pts, ring=s.ring, time=s.time), 2.0, 4, 64, 2000)
        assert b.counters["derived_times"] == 1 and np.abs(np.sort(b.times) - np.sort(a.times)).max() < 1e-3
        perm = np.random.default_rng(1).permutation(len(pts))
        assert rings_from_sweeps(pts[perm], 64) is None


def test_rings_from_order_of_an_organised_cloud(hdl64_scans):
    """An organised cloud (row-major or column-major, invalid returns as zeros) gives its rows back, numbered
    by elevation; a cloud whose order is not its rows is refused."""
    el = np.deg2rad(HDL64_EL)
    rng = np.random.default_rng(3)
    C = 300
    az = -2 * np.pi * np.arange(C) / C
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
    rho = rng.uniform(3.0, 40.0, E.shape)
    rho[rng.random(E.shape) < 0.2] = 0.0  # invalid returns
    pts = d * rho[..., None]
    perm = rng.permutation(64)  # laser order of the rows is not the elevation order
    truth = np.broadcast_to(np.arange(64)[:, None], E.shape)
    for p, t in ((pts[perm].reshape(-1, 3), truth[perm].ravel()),
                 (pts[perm].swapaxes(0, 1).reshape(-1, 3), truth[perm].T.ravel())):
        r = rings_from_order(p, 64)
        ok = np.linalg.norm(p, axis=1) > 0
        np.testing.assert_array_equal(r[ok], t[ok])
        assert np.all(r[~ok] == -1)
    assert rings_from_order(pts.reshape(-1, 3)[rng.permutation(64 * C)], 64) is None
    assert rings_from_order(pts.reshape(-1, 3)[:-1], 64) is None  # not rows x columns


def test_real_ouster_rings_times_and_normals(real_scan):
    """The real 128-beam scan (invalid returns as zeros, the reader's test is in test_pointcloud.py)."""
    _, s = real_scan
    valid = np.any(s.points != 0.0, axis=1)
    out0 = preprocess(s, 0.0, 1, 128, 1024)  # no blind distance: the zeros are still no points
    assert out0.counters["blind_points"] == np.count_nonzero(~valid) and len(out0) == np.count_nonzero(valid)
    assert np.all(np.any(out0.points != 0.0, axis=1))
    truth = 127 - s.ring.astype(np.int64)  # Ouster's ring 0 is the top beam
    ring, how = recover_rings(s.points, 128)
    assert how == "order"
    np.testing.assert_array_equal(ring[valid], truth[valid])
    assert np.mean(rings_from_elevation(s.points, 128)[valid] == truth[valid]) > 0.999
    # azimuth times: the beams are staggered in azimuth (up to ~4 deg), the measurement times per column are not
    t, info = times_from_azimuth(s.points, ring, 128, 10.0)
    assert info["direction"] == -1
    err = np.abs(t - s.time)[valid]
    assert np.median(err) < 1.6e-3 and err.max() < 5e-3
    a = preprocess(s, 1.0, 4, 128, 1024)
    b = preprocess(Scan(s.stamp, s.points), 1.0, 4, 128, 1024)
    assert a.counters["normal_points"] > 0.8 * len(a)  # 128-beam Ring FALS on real data
    assert b.counters["derived_rings"] == 1 and b.counters["derived_times"] == 1
    assert b.counters["normal_points"] >= 0.95 * a.counters["normal_points"]


def test_pipeline_without_a_time_field_keeps_its_accuracy():
    """A spinning LiDAR's recording without the time field, default configuration plus the sensor keys: the
    azimuth times keep the undistortion, so the ATE is that of the recording with the field; the same clouds
    shuffled (no sweep order: no times, no undistortion) show what is at stake."""
    import dataclasses

    from loglio2_ros.core.config import Config
    from loglio2_ros.core.odometry import Pipeline
    from loglio2_ros.offline import ate_of

    rec = generate("street", 3, 4.0, lidar="hdl32", n_cols=600)
    keys = ("common.lid_topic", "common.imu_topic", "preprocess.lidar_type", "preprocess.scan_line",
            "preprocess.scan_rate", "preprocess.Horizon_SCAN", "preprocess.blind", "mapping.extrinsic_T",
            "mapping.extrinsic_R")
    cfg = Config.from_flat({k: rec.params[k] for k in keys})

    def ate(scans):
        pipe = Pipeline(cfg)
        ev = [(float(t), 0, j) for j, t in enumerate(rec.imu.t)] + [(s.stamp + 0.1, 1, s) for s in scans]
        out = []
        for t, kind, x in sorted(ev, key=lambda e: (e[0], e[1])):
            if kind == 0:
                pipe.add_imu(t, rec.imu.gyro[x], rec.imu.acc[x])
            else:
                out += pipe.add_scan(x)
        return ate_of(out + pipe.flush(), rec.gt)["ate_rmse_m"]

    rng = np.random.default_rng(0)

    def shuffled(s):
        p = rng.permutation(len(s))
        return dataclasses.replace(s, points=s.points[p], ring=s.ring[p], intensity=s.intensity[p], time=None)

    with_time = ate(rec.scans)
    recovered = ate([dataclasses.replace(s, time=None) for s in rec.scans])
    none = ate([shuffled(s) for s in rec.scans])
    print(f"ATE with the time field {with_time:.4f} m, azimuth times {recovered:.4f} m, none {none:.4f} m")
    assert recovered <= 1.1 * with_time
    assert none > 1.8 * with_time


def test_pipeline_summary_reports_the_normal_fraction_with_and_without_the_ring_field():
    """The summary's normal_fraction (kept points with a Ring-FALS normal): with rings recovered from the point
    order it stays within 5 % of the fraction the true ring field gives."""
    import dataclasses

    from loglio2_ros.core.config import Config
    from loglio2_ros.core.odometry import Pipeline

    rec = generate("street", 4, 3.0, lidar="hdl32", n_cols=600)
    cfg = Config.from_flat(rec.params)

    def fraction(scans):
        pipe = Pipeline(cfg)
        pipe.add_imu_batch(rec.imu)
        for s in scans:
            pipe.add_scan(s)
        pipe.flush()
        summary = pipe.summary()
        assert summary["counters"]["kept"] > 0
        return summary["normal_fraction"], summary["counters"]["derived_rings"]

    with_ring, derived = fraction(rec.scans)
    without, derived_without = fraction([dataclasses.replace(s, ring=None) for s in rec.scans])
    print(f"normal fraction with the ring field {with_ring:.4f}, rings recovered {without:.4f}")
    assert derived == 0 and derived_without == len(rec.scans)
    assert 0.5 < with_ring <= 1.0
    assert without >= 0.95 * with_ring
