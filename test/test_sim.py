"""Simulator (loglio2_ros.sim) against independent forms: IMU strap-down integration, analytic
signed-distance functions of the scene primitives, beam geometry, bag round trips."""
import importlib.util
import time

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from loglio2_ros.core import so3
from loglio2_ros.sim import LIDAR_MODELS, SCENES, generate, params_yaml, write_recording
from loglio2_ros.sim.scenes import BOX, CYL

G = np.array([0.0, 0.0, -9.81])


# ---------------------------------------------------------------------------------------------
# independent slow forms
# ---------------------------------------------------------------------------------------------
def surface_distance(pw, scene):
    """min over primitives of |signed distance| (numpy SDFs, independent of the ray caster)."""
    ptype, pdata, *_ = scene.arrays()
    best = np.full(len(pw), np.inf)
    for t, d in zip(ptype, pdata):
        if t == BOX:
            c, h, co, si = d[:3], d[3:6], d[6], d[7]
            q = pw - c
            loc = np.stack([co * q[:, 0] + si * q[:, 1], -si * q[:, 0] + co * q[:, 1], q[:, 2]], 1)
            e = np.abs(loc) - h
            dist = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
        elif t == CYL:
            e = np.stack([np.hypot(pw[:, 0] - d[0], pw[:, 1] - d[1]) - d[2],
                          np.maximum(d[3] - pw[:, 2], pw[:, 2] - d[4])], 1)
            dist = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
        else:  # quad
            q = pw - d[:3]
            a = np.abs(q @ d[6:9]) - d[12]
            b = np.abs(q @ d[9:12]) - d[13]
            dist = np.sqrt((q @ d[3:6]) ** 2 + np.maximum(a, 0) ** 2 + np.maximum(b, 0) ** 2)
        best = np.minimum(best, np.abs(dist))
    return best


def strapdown(rec):
    """Integrate the IMU from the true initial state (midpoint rotation, trapezoidal velocity)."""
    t, xyz, q = rec.gt
    acc = rec.imu.acc * (9.81 if rec.meta["imu_in_g"] else 1.0)
    R, p, v = so3.matrix_from_quat(q[0]), xyz[0].copy(), np.zeros(3)
    P, Rs = [p.copy()], [R.copy()]
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        R1 = R @ so3.exp(0.5 * (rec.imu.gyro[k] + rec.imu.gyro[k + 1]) * dt)
        a0, a1 = R @ acc[k] + G, R1 @ acc[k + 1] + G
        p = p + v * dt + (2.0 * a0 + a1) / 6.0 * dt * dt
        v = v + 0.5 * (a0 + a1) * dt
        R = R1
        P.append(p.copy())
        Rs.append(R.copy())
    return np.array(P), np.array(Rs)


def world_points(rec, scan, per_column=True):
    """Scan points in the world from GT poses interpolated at each point's column time (or the stamp)."""
    t, xyz, q = rec.gt
    tc = scan.stamp + (scan.time if per_column else np.zeros(len(scan)))
    Rb = Slerp(t, Rotation.from_quat(q))(tc).as_matrix()
    pb = np.stack([np.interp(tc, t, xyz[:, i]) for i in range(3)], 1)
    R_LI, t_LI = rec.extrinsic
    return np.einsum("nij,nj->ni", Rb, scan.points @ R_LI.T + t_LI) + pb


# ---------------------------------------------------------------------------------------------
# IMU consistency
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", ["street", "indoor"])
def test_noiseless_imu_integrates_to_ground_truth(scene):
    rec = generate(scene, 5, 10.0, lidar="vlp16", n_cols=24, noise=False)
    P, Rs = strapdown(rec)
    t, xyz, q = rec.gt
    assert rec.meta["path_length_m"] > (30.0 if scene == "street" else 6.0)
    pos_err = np.linalg.norm(P - xyz, axis=1).max()
    rot_err = max(np.linalg.norm(so3.log(Rs[i].T @ so3.matrix_from_quat(q[i]))) for i in range(0, len(t), 10))
    assert pos_err < 0.03, pos_err
    assert np.rad2deg(rot_err) < 0.1, np.rad2deg(rot_err)
    # and it is not trivially so: integrating with the gyro sign flipped drifts far away
    rec.imu.gyro *= -1.0
    P_bad, _ = strapdown(rec)
    assert np.linalg.norm(P_bad - xyz, axis=1).max() > 1.0


def test_imu_in_g_scales_only_acc():
    a = generate("street", 2, 3.0, lidar="vlp16", n_cols=24, noise=False)
    b = generate("street", 2, 3.0, lidar="vlp16", n_cols=24, noise=False, imu_in_g=True)
    np.testing.assert_allclose(b.imu.acc * 9.81, a.imu.acc, rtol=1e-12)
    np.testing.assert_array_equal(b.imu.gyro, a.imu.gyro)
    assert b.meta["imu_in_g"] and not a.meta["imu_in_g"]


def test_rest_period_and_imu_noise_matches_truth():
    """About the noise model itself: compared with the generator's truth (rec.truth), not the params."""
    rec = generate("street", 7, 4.0, lidar="vlp16", n_cols=90, noise=True)
    t, xyz, q = rec.gt
    rest = t < 2.0
    assert np.all(xyz[rest] == xyz[0]) and np.all(q[rest] == q[0])
    assert np.linalg.norm(xyz[-1] - xyz[0]) > 0.5          # then it drives off
    # at rest: gyro = bias + noise, acc = R^T (-g) + bias + noise; spread = density * sqrt(rate)
    R0 = so3.matrix_from_quat(q[0])
    gyr = rec.imu.gyro[rest] - rec.bias["gyro"][rest]
    acc = rec.imu.acc[rest] - rec.bias["acc"][rest] - R0.T @ (-G)
    p = rec.truth
    assert abs(gyr.var() / p["noise_model.gyr_cov"] - 1.0) < 0.12
    assert abs(acc.var() / p["noise_model.acc_cov"] - 1.0) < 0.12
    assert abs(gyr.mean()) < 4 * np.sqrt(p["noise_model.gyr_cov"] / gyr.size)
    # the biases are random walks with the documented increments
    dbg = np.diff(rec.bias["gyro"], axis=0)[1:]
    assert abs(dbg.var() / (p["noise_model.b_gyr_cov"] / 200.0 ** 2) - 1.0) < 0.1
    # the sweeps at rest see the same geometry: noiseless scans 0 and 15 are identical
    quiet = generate("street", 7, 2.0, lidar="vlp16", n_cols=90, noise=False)
    np.testing.assert_allclose(quiet.scans[0].points, quiet.scans[15].points, atol=1e-9)


def test_noiseless_rest_imu_is_gravity():
    rec = generate("indoor", 1, 2.5, lidar="vlp16", n_cols=24, noise=False)
    rest = rec.gt[0] < 2.0
    R0 = so3.matrix_from_quat(rec.gt[2][0])
    np.testing.assert_allclose(rec.imu.gyro[rest], 0.0, atol=1e-12)
    np.testing.assert_allclose(rec.imu.acc[rest], np.tile(R0.T @ (-G), (rest.sum(), 1)), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# LiDAR geometry and motion distortion
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", ["street", "indoor"])
def test_points_lie_on_surfaces_only_with_per_column_poses(scene):
    rec = generate(scene, 3, 6.0, lidar="hdl32", n_cols=360, noise=False)
    scan = rec.scans[-1]
    speed = np.linalg.norm(np.diff(rec.gt[1][-3:-1], axis=0)) * rec.meta["imu_rate"]
    assert speed > (2.0 if scene == "street" else 0.7)
    r_col = surface_distance(world_points(rec, scan, True), rec.scene)
    r_start = surface_distance(world_points(rec, scan, False), rec.scene)
    # per-column poses: residual = roughness (<= 8 mm amplitude, 1/cos growth clamped) only
    assert np.median(r_col) < 0.004 and np.percentile(r_col, 95) < 0.012, (np.median(r_col), np.percentile(r_col, 95))
    # one pose for the whole sweep: clearly off
    assert np.percentile(r_start, 95) > 0.08 and r_start.mean() > 5 * r_col.mean(), (r_start.mean(), r_col.mean())


def test_noisy_points_residual_is_at_noise_level():
    rec = generate("street", 3, 6.0, lidar="hdl32", n_cols=360, noise=True)
    r = surface_distance(world_points(rec, rec.scans[-1]), rec.scene)
    sd = rec.truth["noise_model.ranging_cov"]
    assert 0.25 * sd < np.median(r) < 1.0 * sd, np.median(r)    # |N(0, s)| has median 0.67 s, s >= sigma_d
    assert np.percentile(r, 99) < 0.25
    drop = rec.meta["counters"]["dropout"] / rec.meta["counters"]["rays"]
    assert 0.015 < drop < 0.025


@pytest.mark.parametrize("kappa", [0.0, 0.5])
def test_floor_residual_follows_range_bearing_incidence_model(kappa):
    """Floor points seen at rest: z_err / cos(a) ~ N(0, s_d^2 + min(k (d s_w tan a)^2, cap) + (d s_w tan a)^2).

    The last term is the first-order effect of the bearing error on a plane; the middle one is eq. (3).
    """
    from loglio2_ros.sim import LidarNoise

    ln = LidarNoise(sigma_d=0.005, sigma_omega_deg=0.1, incident_scale=kappa, incident_max=0.005, dropout=0.0)
    rec = generate("indoor", 6, 0.1, lidar="hdl32", lidar_noise=ln, roughness=False)
    s = rec.scans[0]
    R_WL, p_WL = rec.lidar_pose(np.array([s.stamp]))
    pw = s.points @ R_WL[0].T + p_WL[0]
    d = np.linalg.norm(s.points, axis=1)
    el = np.deg2rad(np.linspace(-30.67, 10.67, 32))[s.ring]
    cos_a = np.abs((s.points / d[:, None]) @ R_WL[0].T[:, 2])
    tan_a = np.sqrt(1 - cos_a ** 2) / cos_a
    b = (d * np.deg2rad(0.1) * tan_a) ** 2
    var_hi = 0.005 ** 2 + np.minimum(0.5 * b, 0.005) + b
    u = pw[:, 2] / cos_a
    # floor returns at incidence below ~70 deg; a 4-sigma gate (of the wider model) drops the few hits on
    # furniture sides just above the floor
    sel = (np.abs(u) < 4.0 * np.sqrt(var_hi)) & (el < np.deg2rad(-20.0)) & (np.abs(pw[:, 2]) < 0.1)
    assert sel.sum() > 5000

    def ratio(k):
        var = 0.005 ** 2 + np.minimum(k * b, 0.005) + b
        return np.mean(u[sel] ** 2 / var[sel])

    assert abs(ratio(kappa) - 1.0) < 0.1, ratio(kappa)
    assert abs(ratio(0.5 - kappa) - 1.0) > 0.2, ratio(0.5 - kappa)   # the other kappa does not explain it


def test_beam_directions_and_fields():
    for name, model in LIDAR_MODELS.items():
        if model.layout == "livox":  # non-repetitive patterns: test_livox.py
            continue
        rec = generate("indoor", 4, 0.2, lidar=name, noise=False)
        assert len(rec.scans) == 2
        period = 1.0 / model.rate_hz
        for s in rec.scans:
            assert s.ring.dtype == np.int16 and s.time_unit == "s" and s.frame_id == "lidar"
            assert s.ring.min() >= 0 and s.ring.max() == model.n_rings - 1
            assert s.time.min() >= 0.0 and s.time.max() < period
            col = s.time / period * model.n_cols
            np.testing.assert_allclose(col, np.round(col), atol=1e-6)
            col = np.round(col).astype(int)
            if model.order == "column":         # column-major: time never decreases
                assert np.all(np.diff(s.time) >= 0)
            else:                               # ring-major rows, time rises along each row
                assert np.all(np.diff(s.ring) >= 0)
                for r in (0, model.n_rings // 2, model.n_rings - 1):
                    assert np.all(np.diff(s.time[s.ring == r]) > 0)
            # noiseless point bearings = nominal beam (azimuth from the column, elevation from the ring)
            d = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
            az = np.pi - 2 * np.pi * col / model.n_cols
            np.testing.assert_allclose(np.cos(np.arctan2(d[:, 1], d[:, 0]) - az), 1.0, atol=1e-9)
            el = model.elevations()[s.ring]
            np.testing.assert_allclose(np.arcsin(d[:, 2]), el, atol=1e-9)
            rng_ = np.linalg.norm(s.points, axis=1)
            assert rng_.min() >= model.min_range and rng_.max() <= model.max_range
        assert rec.params["common.lid_topic"] == model.topic
        assert rec.params["preprocess.scan_line"] == model.n_rings
        assert rec.params["preprocess.Horizon_SCAN"] == model.n_cols
    assert LIDAR_MODELS["os1-64"].topic == "/os_cloud_node/points"


def test_no_return_beyond_max_range():
    # open campus: upward beams and far horizontal ones leave the scene
    rec = generate("campus", 2, 0.1, lidar="hdl32", n_cols=600, noise=False)
    c = rec.meta["counters"]
    n = len(rec.scans[0])
    assert c["no_return"] > 0 and n + c["no_return"] + c["too_close"] + c["dropout"] == c["rays"]
    assert np.linalg.norm(rec.scans[0].points, axis=1).max() <= 100.0


@pytest.mark.parametrize("scene", SCENES)
def test_every_scene_and_lidar_generates(scene):
    for lidar, model in LIDAR_MODELS.items():
        rec = generate(scene, 11, 0.2, lidar=lidar)
        assert len(rec.scans) == 2
        n_rays = model.n_rings * model.n_cols
        for s in rec.scans:
            assert np.isfinite(s.points).all() and s.intensity.dtype == np.float32
            # the Mid-360 looks up to 52 deg: most of its rays leave an open campus
            assert (0.2 if model.layout == "livox" else 0.3) * n_rays < len(s) < n_rays
        assert len(rec.imu) == 41 and rec.gt[1].shape == (41, 3) and rec.gt[2].shape == (41, 4)
        R_LI, t_LI = rec.extrinsic
        np.testing.assert_allclose(np.array(rec.params["mapping.extrinsic_R"]).reshape(3, 3), R_LI)
        np.testing.assert_allclose(rec.params["mapping.extrinsic_T"], t_LI)
        assert 1.0 < np.rad2deg(np.linalg.norm(so3.log(R_LI))) < 10.0 and np.linalg.norm(t_LI) > 0.1


def test_campus_loop_closes_and_indoor_stays_inside_the_hall():
    rec = generate("campus", 1, 40.0, lidar="vlp16", n_cols=8, noise=False)
    xyz = rec.gt[1]
    assert rec.meta["path_length_m"] > 100.0
    assert np.linalg.norm(xyz[-1, :2] - xyz[0, :2]) < 0.5
    assert np.linalg.norm(xyz[len(xyz) // 2, :2] - xyz[0, :2]) > 20.0
    ind = generate("indoor", 1, 30.0, lidar="vlp16", n_cols=8, noise=False)
    p = ind.gt[1]
    assert np.abs(p[:, 0]).max() < 14.0 and np.abs(p[:, 1]).max() < 9.0
    w = np.linalg.norm(np.diff(p, axis=0), axis=1) * 200.0
    assert 0.8 < w[p[:-1, 0] != p[0, 0]].mean() < 1.5       # walking speed


def test_determinism():
    a = generate("campus", 9, 0.3, lidar="vlp16", n_cols=300)
    b = generate("campus", 9, 0.3, lidar="vlp16", n_cols=300)
    c = generate("campus", 10, 0.3, lidar="vlp16", n_cols=300)
    for sa, sb in zip(a.scans, b.scans):
        np.testing.assert_array_equal(sa.points, sb.points)
        np.testing.assert_array_equal(sa.ring, sb.ring)
        np.testing.assert_array_equal(sa.time, sb.time)
    np.testing.assert_array_equal(a.imu.acc, b.imu.acc)
    np.testing.assert_array_equal(a.imu.gyro, b.imu.gyro)
    np.testing.assert_array_equal(a.gt[1], b.gt[1])
    assert not np.array_equal(a.imu.acc, c.imu.acc)
    assert len(a.scans[0]) != len(c.scans[0]) or not np.array_equal(a.scans[0].points, c.scans[0].points)
    assert not np.array_equal(a.scene.arrays()[1], c.scene.arrays()[1])


def test_ray_casting_is_compiled_fast():
    generate("street", 0, 0.1, lidar="hdl32")    # JIT warm-up (cached after the first run)
    t0 = time.perf_counter()
    rec = generate("street", 0, 2.0, lidar="hdl32")
    wall = time.perf_counter() - t0
    assert len(rec.scans) == 20 and np.mean([len(s) for s in rec.scans]) > 40000
    assert wall < 8.0, wall    # ~0.5 s measured; a per-ray Python loop would take minutes


# ---------------------------------------------------------------------------------------------
# params and files
# ---------------------------------------------------------------------------------------------
def test_params_match_sensor_and_load_as_config():
    rec = generate("tunnel", 0, 0.2, lidar="os1-64")
    p = rec.params
    assert p["preprocess.lidar_type"] == 3 and p["common.imu_topic"] == "/imu/data"
    assert not any(k.startswith(("noise_model.", "cov_scale.")) for k in p)   # honest: sensor keys only
    n, t = rec.meta["imu_noise"], rec.truth
    assert t["noise_model.gyr_cov"] == pytest.approx(n["gyro_density"] ** 2 * 200.0)
    assert t["noise_model.b_acc_cov"] == pytest.approx(n["acc_bias_rw"] ** 2 * 200.0)
    assert t["noise_model.ranging_cov"] == rec.meta["lidar_noise"]["sigma_d"]
    grp = yaml.safe_load(params_yaml(t))["/**"]["ros__parameters"]
    assert isinstance(grp["noise_model"]["ranging_cov"], float)
    text = params_yaml(p)
    doc = yaml.safe_load(text)
    grp = doc["/**"]["ros__parameters"]
    assert isinstance(grp["preprocess"]["scan_rate"], float) and isinstance(grp["preprocess"]["scan_line"], int)
    assert all(isinstance(x, float) for x in grp["mapping"]["extrinsic_R"])
    if importlib.util.find_spec("loglio2_ros.core.config") is not None:
        from loglio2_ros.core.config import Config

        cfg = Config.from_flat(p)
        assert cfg.preprocess.scan_line == 64 and cfg.common.lid_topic == "/os_cloud_node/points"


@pytest.mark.parametrize("storage,lidar", [("mcap", "hdl32"), ("ros1", "os1-64"), ("sqlite3", "vlp16")])
def test_write_recording_round_trip(tmp_path, storage, lidar):
    if importlib.util.find_spec("loglio2_ros.io.bags") is None:
        pytest.skip("loglio2_ros.io.bags not available yet")
    from loglio2_ros.io.bags import open_bag
    from loglio2_ros.io.trajectory import read_tum
    from loglio2_ros.core.config import Config

    rec = generate("street", 1, 0.3, lidar=lidar, n_cols=256)
    paths = write_recording(rec, tmp_path / "out", storage=storage)
    assert paths["bag"].exists() and paths["groundtruth"].exists() and paths["params"].exists()
    scans, imu = [], []
    with open_bag(paths["bag"]) as bag:
        topics = bag.topics()
        assert topics[rec.params["common.lid_topic"]] == "sensor_msgs/msg/PointCloud2"
        assert topics["/imu/data"] == "sensor_msgs/msg/Imu"
        for kind, item in bag.records(rec.params["common.lid_topic"], "/imu/data"):
            (scans if kind == "scan" else imu).append(item)
    assert len(scans) == len(rec.scans) and len(imu) == len(rec.imu)
    for got, ref in zip(scans, rec.scans):
        assert got.stamp == pytest.approx(ref.stamp, abs=1e-9)
        np.testing.assert_allclose(got.points, ref.points, atol=1e-5 * 100)   # float32 fields
        np.testing.assert_array_equal(got.ring, ref.ring)
        np.testing.assert_allclose(got.time, ref.time, atol=1e-8)
        assert got.frame_id == "lidar"
    t_imu = np.array([r[0] for r in imu])
    np.testing.assert_allclose(t_imu, rec.imu.t, atol=1e-9)
    np.testing.assert_allclose(np.array([r[1] for r in imu]), rec.imu.gyro, atol=1e-12)
    np.testing.assert_allclose(np.array([r[2] for r in imu]), rec.imu.acc, atol=1e-12)
    gt = read_tum(paths["groundtruth"])
    np.testing.assert_allclose(gt.xyz, rec.gt[1], atol=1e-8)
    cfg = Config.from_yaml(paths["params"])
    assert cfg.preprocess.Horizon_SCAN == 256 and cfg.mapping.extrinsic_T == pytest.approx(list(rec.extrinsic[1]))


def test_write_recording_refuses_then_overwrites(tmp_path):
    if importlib.util.find_spec("loglio2_ros.io.bags") is None:
        pytest.skip("loglio2_ros.io.bags not available yet")
    from loglio2_ros.io.bags import BagError, open_bag

    a = generate("indoor", 1, 0.2, lidar="vlp16", n_cols=64)
    b = generate("indoor", 1, 0.3, lidar="vlp16", n_cols=64)
    write_recording(a, tmp_path)
    with pytest.raises(BagError):
        write_recording(b, tmp_path)
    paths = write_recording(b, tmp_path, overwrite=True)
    with open_bag(paths["bag"]) as bag:
        n = sum(1 for kind, _ in bag.records("/velodyne_points", "/imu/data") if kind == "scan")
    assert n == len(b.scans) == 3
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "bag").mkdir()   # not a bag: never deleted
    with pytest.raises(FileExistsError):
        write_recording(b, tmp_path / "other", overwrite=True)
