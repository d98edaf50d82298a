"""The simulator's harder variations (moving start, missing fields, deskewed clouds, dense heads, IMU grades,
noise scales, clock offset, moving objects, vegetation) and its honest params, against independent forms."""
import importlib.util

import numpy as np
import pytest
import yaml

from loglio2_ros.core import so3
from loglio2_ros.sim import LIDAR_MODELS, LidarNoise, generate, write_recording
from loglio2_ros.sim.scenes import BOX, CYL, VEG
from test_sim import surface_distance, world_points

G = np.array([0.0, 0.0, -9.81])
NOISE_KEYS = ("noise_model.", "cov_scale.")


def _needs_bags():
    if importlib.util.find_spec("loglio2_ros.io.bags") is None:
        pytest.skip("loglio2_ros.io.bags not available yet")


def _read_scans(path, topic):
    from loglio2_ros.io.bags import open_bag

    with open_bag(path) as bag:
        return [item for kind, item in bag.records(topic, "/imu/data") if kind == "scan"]


# ---------------------------------------------------------------------------------------------
# moving start
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene,v0", [("street", 12.0), ("campus", 6.0)])
def test_moving_start_imu_matches_finite_differences_of_the_trajectory(scene, v0):
    rec = generate(scene, 4, 3.0, lidar="vlp16", n_cols=24, noise=False, t_rest=0.0, initial_speed=v0)
    tr, h = rec.trajectory, 1e-3
    p = tr.evaluate(np.array([-h, 0.0, h])).p
    R = tr.evaluate(np.array([-h, 0.0, h])).R
    v_fd = (p[2] - p[0]) / (2 * h)
    a_fd = (p[2] - 2 * p[1] + p[0]) / h ** 2
    w_fd = so3.log(R[0].T @ R[2]) / (2 * h)
    assert abs(np.linalg.norm(v_fd) - v0) < 1e-3 * v0, np.linalg.norm(v_fd)
    np.testing.assert_allclose(rec.imu.acc[0], R[1].T @ (a_fd - G), atol=2e-3)
    np.testing.assert_allclose(rec.imu.gyro[0], w_fd, atol=1e-5)
    # along a bend: a centripetal acceleration and a yaw rate at t = 0
    lat = np.linalg.norm(a_fd[:2] - (a_fd[:2] @ v_fd[:2]) * v_fd[:2] / (v_fd[:2] @ v_fd[:2]))
    assert lat > 0.3 and abs(w_fd[2]) > 0.03, (lat, w_fd)
    # no rest anywhere in the first second, and the ground truth starts at t = 0 where the IMU does
    speed = np.linalg.norm(np.diff(rec.gt[1], axis=0), axis=1) * rec.meta["imu_rate"]
    assert speed[:200].min() > 0.8 * v0 and rec.gt[0][0] == rec.imu.t[0] == 0.0


def test_moving_start_strapdown_from_the_true_velocity_reaches_ground_truth():
    rec = generate("street", 5, 6.0, lidar="vlp16", n_cols=24, noise=False, t_rest=0.0, initial_speed=15.0)
    t, xyz, q = rec.gt
    v = rec.trajectory.evaluate(np.array([0.0])).v[0]
    R, p = so3.matrix_from_quat(q[0]), xyz[0].copy()
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        R1 = R @ so3.exp(0.5 * (rec.imu.gyro[k] + rec.imu.gyro[k + 1]) * dt)
        a0, a1 = R @ rec.imu.acc[k] + G, R1 @ rec.imu.acc[k + 1] + G
        p = p + v * dt + (2.0 * a0 + a1) / 6.0 * dt * dt
        v, R = v + 0.5 * (a0 + a1) * dt, R1
    assert rec.meta["path_length_m"] > 70.0
    assert np.linalg.norm(p - xyz[-1]) < 0.05, np.linalg.norm(p - xyz[-1])


def test_moving_start_options_are_checked():
    with pytest.raises(ValueError, match="t_rest=0"):
        generate("street", 0, 1.0, lidar="vlp16", n_cols=24, initial_speed=5.0)
    with pytest.raises(ValueError, match="0..15"):
        generate("street", 0, 1.0, lidar="vlp16", n_cols=24, t_rest=0.0, initial_speed=20.0)


# ---------------------------------------------------------------------------------------------
# what the cloud carries
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("drop", [("time",), ("ring",), ("time", "ring")])
def test_dropped_fields_are_absent_in_memory_and_in_the_bag(tmp_path, drop):
    _needs_bags()
    rec = generate("street", 1, 0.3, lidar="hdl32", n_cols=256, drop_fields=drop)
    ref = generate("street", 1, 0.3, lidar="hdl32", n_cols=256)
    for s, r in zip(rec.scans, ref.scans):
        np.testing.assert_array_equal(s.points, r.points)
        assert (s.time is None) == ("time" in drop) and (s.ring is None) == ("ring" in drop)
    got = _read_scans(write_recording(rec, tmp_path)["bag"], rec.params["common.lid_topic"])
    assert len(got) == 3
    for g, r in zip(got, rec.scans):
        np.testing.assert_allclose(g.points, r.points, atol=1e-4)
        assert (g.ring is None) == ("ring" in drop)
        assert (g.time is None or g.time.size == 0) == ("time" in drop)
        if "ring" not in drop:
            np.testing.assert_array_equal(g.ring, r.ring)


def test_deskewed_clouds_lie_on_the_scene_from_the_stamp_pose_alone():
    raw = generate("street", 3, 6.0, lidar="hdl32", n_cols=360, noise=False)
    rec = generate("street", 3, 6.0, lidar="hdl32", n_cols=360, noise=False, deskewed=True)
    s = rec.scans[-1]
    assert s.time is None and s.ring is not None and len(s) == len(raw.scans[-1])
    assert rec.params["preprocess.deskewed"] is True and "preprocess.deskewed" not in raw.params
    r = surface_distance(world_points(rec, s, per_column=False), rec.scene)
    r_raw = surface_distance(world_points(raw, raw.scans[-1], per_column=False), raw.scene)
    assert np.median(r) < 0.004 and np.percentile(r, 95) < 0.012, (np.median(r), np.percentile(r, 95))
    assert np.percentile(r_raw, 95) > 0.08, np.percentile(r_raw, 95)
    from loglio2_ros.core.config import Config

    assert Config.from_flat(rec.params).preprocess.deskewed is True


# ---------------------------------------------------------------------------------------------
# dense heads
# ---------------------------------------------------------------------------------------------
def test_hdl64_lasers_are_unevenly_spaced_and_points_ordered_by_laser():
    m = LIDAR_MODELS["hdl64"]
    el = np.rad2deg(m.elevations())
    assert m.n_rings == 64 and 1900 <= m.n_cols <= 2100
    assert el[0] == pytest.approx(-24.9) and el[-1] == pytest.approx(2.0) and np.all(np.diff(el) > 0)
    gaps = np.diff(el)
    assert 0.45 < np.median(gaps[:31]) < 0.6 and 0.28 < np.median(gaps[33:]) < 0.38, (gaps[:31], gaps[33:])
    rec = generate("street", 2, 0.1, lidar="hdl64", noise=False)
    s = rec.scans[0]
    assert 100_000 < len(s) < m.n_rings * m.n_cols, len(s)
    assert np.all(np.diff(s.ring) >= 0)                      # laser by laser
    for r in (0, 31, 63):
        assert np.all(np.diff(s.time[s.ring == r]) > 0)      # and in firing order within a laser
    d = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    np.testing.assert_allclose(np.rad2deg(np.arcsin(d[:, 2])), el[s.ring], atol=1e-7)
    assert rec.params["preprocess.scan_line"] == 64 and rec.params["preprocess.lidar_type"] == 2


def test_os1_128_layout():
    m = LIDAR_MODELS["os1-128"]
    assert (m.n_rings, m.n_cols, m.layout, m.order) == (128, 2048, "ouster", "ring")
    np.testing.assert_allclose(np.diff(np.rad2deg(m.elevations())), 45.0 / 127, atol=1e-9)
    rec = generate("indoor", 2, 0.1, lidar="os1-128", noise=False)
    assert 0.8 * 128 * 2048 < len(rec.scans[0]) <= 128 * 2048, len(rec.scans[0])
    assert rec.params["preprocess.Horizon_SCAN"] == 2048 and rec.params["preprocess.lidar_type"] == 3


# ---------------------------------------------------------------------------------------------
# IMU grade and noise scales
# ---------------------------------------------------------------------------------------------
def _rest_noise(rec):
    rest = rec.gt[0] < 2.0
    R0 = so3.matrix_from_quat(rec.gt[2][0])
    gyr = rec.imu.gyro[rest] - rec.bias["gyro"][rest]
    acc = rec.imu.acc[rest] - rec.bias["acc"][rest] - R0.T @ (-G)
    return gyr.var(), acc.var()


def test_tactical_imu_noise_matches_its_model_and_is_far_below_mems():
    """About the noise model itself: compared with the generator's truth."""
    tac = generate("street", 7, 2.5, lidar="vlp16", n_cols=24, imu_rate=100.0, imu_grade="tactical")
    mems = generate("street", 7, 2.5, lidar="vlp16", n_cols=24, imu_rate=100.0)
    vg, va = _rest_noise(tac)
    assert abs(vg / tac.truth["noise_model.gyr_cov"] - 1.0) < 0.15, vg / tac.truth["noise_model.gyr_cov"]
    assert abs(va / tac.truth["noise_model.acc_cov"] - 1.0) < 0.15, va / tac.truth["noise_model.acc_cov"]
    assert tac.truth["noise_model.gyr_cov"] == pytest.approx(5.0e-5 ** 2 * 100.0)
    mg, ma = _rest_noise(mems)
    assert 200 < mg / vg < 800 and 50 < ma / va < 200, (mg / vg, ma / va)
    assert np.abs(tac.bias["gyro"]).max() < 3e-4 < np.abs(mems.bias["gyro"]).max()
    assert len(tac.imu) == 251


def test_imu_noise_scale():
    a = generate("street", 7, 2.5, lidar="vlp16", n_cols=24)
    b = generate("street", 7, 2.5, lidar="vlp16", n_cols=24, imu_noise_scale=2.0)
    (ga, aa), (gb, ab) = _rest_noise(a), _rest_noise(b)
    assert 3.4 < gb / ga < 4.6 and 3.4 < ab / aa < 4.6, (gb / ga, ab / aa)
    assert b.truth["noise_model.acc_cov"] == pytest.approx(4.0 * a.truth["noise_model.acc_cov"])


def _floor(rec):
    """Floor returns of the first (resting) scan: range error u = z / cos(incidence), range d."""
    s = rec.scans[0]
    R_WL, p_WL = rec.lidar_pose(np.array([s.stamp]))
    pw = s.points @ R_WL[0].T + p_WL[0]
    d = np.linalg.norm(s.points, axis=1)
    cos_a = np.abs((s.points / d[:, None]) @ R_WL[0].T[:, 2])
    sel = (np.rad2deg(np.arcsin(s.points[:, 2] / d)) < -15.0) & (np.abs(pw[:, 2]) < 0.15)
    return pw[sel, 2] / cos_a[sel], d[sel]


def test_range_dependent_noise_and_lidar_noise_scale():
    """Floor at rest, bearing noise off: range error variance = (f sigma_d)^2 + (slope d)^2."""
    ln = LidarNoise(sigma_d=0.005, sigma_omega_deg=0.0, incident_scale=0.0, incident_max=0.0, dropout=0.0)
    rec = generate("indoor", 6, 0.1, lidar="hdl32", lidar_noise=ln, roughness=False, range_noise_slope=0.005)
    u, d = _floor(rec)
    assert len(u) > 5000 and d.max() > 6.0

    # a 4-sigma gate (of the range-dependent model) drops the few hits on furniture just above the floor
    keep = np.abs(u) < 4.0 * np.sqrt(0.005 ** 2 + (0.005 * d) ** 2)
    assert keep.mean() > 0.97
    u, d = u[keep], d[keep]

    def ratio(sd, slope):
        return np.mean(u ** 2 / (sd ** 2 + (slope * d) ** 2))

    assert abs(ratio(0.005, 0.005) - 1.0) < 0.1, ratio(0.005, 0.005)
    assert ratio(0.005, 0.0) > 3.0                         # constant noise does not explain it
    assert np.std(u[d > 5.5]) > 1.5 * np.std(u[d < 3.5])
    twice = generate("indoor", 6, 0.1, lidar="hdl32", lidar_noise=ln, roughness=False, lidar_noise_scale=2.0)
    u2, _ = _floor(twice)
    u2 = u2[np.abs(u2) < 0.04]
    assert abs(np.std(u2) / 0.010 - 1.0) < 0.1, np.std(u2)
    assert twice.truth["noise_model.ranging_cov"] == pytest.approx(0.010)


def test_dropout_adds_to_the_sensor_dropouts():
    rec = generate("indoor", 3, 0.3, lidar="vlp16", n_cols=600, dropout=0.1)
    c = rec.meta["counters"]
    frac = c["dropout"] / (c["rays"] - c["no_return"] - c["too_close"])
    assert abs(frac - (1.0 - 0.98 * 0.9)) < 0.01, frac


# ---------------------------------------------------------------------------------------------
# clock offset
# ---------------------------------------------------------------------------------------------
def test_time_offset_shifts_only_the_lidar_stamps(tmp_path):
    _needs_bags()
    a = generate("street", 1, 0.5, lidar="vlp16", n_cols=128)
    b = generate("street", 1, 0.5, lidar="vlp16", n_cols=128, time_offset=0.015)
    np.testing.assert_array_equal(a.imu.acc, b.imu.acc)
    np.testing.assert_array_equal(a.gt[1], b.gt[1])
    for sa, sb in zip(a.scans, b.scans):
        assert sb.stamp - sa.stamp == pytest.approx(0.015, abs=1e-12)
        np.testing.assert_array_equal(sa.points, sb.points)
    assert b.truth["common.lidar_time_offset"] == -0.015 and "common.lidar_time_offset" not in b.params
    got = _read_scans(write_recording(b, tmp_path)["bag"], b.params["common.lid_topic"])
    assert [g.stamp for g in got] == pytest.approx([s.stamp for s in b.scans], abs=1e-9)


# ---------------------------------------------------------------------------------------------
# moving objects and vegetation
# ---------------------------------------------------------------------------------------------
def _moved(scene, t):
    """The scene's primitive arrays with every moving primitive at its place at time t."""
    ptype, pdata, bc, br, rough, refl, waves, vel, moving = scene.arrays()
    pdata = pdata.copy()
    for i in np.flatnonzero(moving):   # box centre / cylinder axis (x, y) come first in both
        assert ptype[i] in (BOX, CYL)
        pdata[i, :2] += vel[i, :2] * t
    return ptype, pdata


class _Arrays:
    def __init__(self, ptype, pdata):
        self._a = (ptype, pdata)

    def arrays(self):
        return self._a


def test_moving_objects_are_seen_where_they_are_when_each_column_fires():
    rec = generate("street", 2, 4.0, lidar="hdl32", n_cols=360, noise=False, dynamic_objects=10)
    lab = rec.scene.counts()
    assert lab.get("moving_car", 0) + lab.get("pedestrian", 0) == 10
    assert rec.meta["dynamic_points"] > 500, rec.meta["dynamic_points"]
    s = rec.scans[-1]
    pw = world_points(rec, s, True)
    t_pt = s.stamp + s.time
    # slow independent form: residual to the scene as it is at each point's own firing time
    r_now = np.full(len(pw), np.inf)
    for tc in np.unique(np.round(t_pt, 9)):
        sel = np.abs(t_pt - tc) < 1e-9
        r_now[sel] = surface_distance(pw[sel], _Arrays(*_moved(rec.scene, tc)))
    r_t0 = surface_distance(pw, _Arrays(*_moved(rec.scene, 0.0)))
    assert np.median(r_now) < 0.004 and np.percentile(r_now, 99.5) < 0.03, np.percentile(r_now, 99.5)
    off = r_t0 > 0.1                      # points on objects that have moved since t = 0
    assert off.sum() > 100, off.sum()


def test_vegetation_returns_scatter_inside_the_foliage():
    rec = generate("street", 1, 0.2, lidar="hdl32", n_cols=900, noise=False, roughness=False, vegetation=True)
    ptype, pdata, *_ = rec.scene.arrays()
    veg = ptype == VEG
    assert veg.sum() > 10
    s = rec.scans[0]
    pw = world_points(rec, s, True)
    # signed distance to the foliage cylinders (negative inside)
    sd = np.full(len(pw), np.inf)
    for d in pdata[veg]:
        e = np.stack([np.hypot(pw[:, 0] - d[0], pw[:, 1] - d[1]) - d[2],
                      np.maximum(d[3] - pw[:, 2], pw[:, 2] - d[4])], 1)
        sd = np.minimum(sd, np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0))
    inside = sd < -1e-6
    assert inside.sum() > 300, inside.sum()
    depth = -sd[inside]
    assert 0.05 < np.median(depth) < 0.6, np.median(depth)    # scattered through the volume, not on a surface
    solid = surface_distance(pw[sd > 1e-6], _Arrays(ptype[~veg], pdata[~veg]))
    assert np.median(solid) < 1e-6 and np.percentile(solid, 99) < 1e-3


# ---------------------------------------------------------------------------------------------
# honest params, truth and the command line
# ---------------------------------------------------------------------------------------------
def test_params_carry_only_sensor_keys_and_truth_the_noise(tmp_path):
    rec = generate("street", 0, 0.2, lidar="hdl32", n_cols=128, lidar_noise_scale=2.0)
    assert not [k for k in rec.params if k.startswith(NOISE_KEYS)]
    assert {"common.lid_topic", "common.imu_topic", "preprocess.lidar_type", "preprocess.scan_line",
            "preprocess.blind", "mapping.extrinsic_T", "mapping.extrinsic_R"} <= set(rec.params)
    assert rec.truth["noise_model.ranging_cov"] == pytest.approx(0.04)
    assert rec.truth["noise_model.angle_cov"] == pytest.approx(0.1)
    if importlib.util.find_spec("loglio2_ros.io.bags") is None:
        return
    paths = write_recording(rec, tmp_path)
    text = paths["params"].read_text()
    assert "noise_model" not in text and "cov_scale" not in text
    truth = yaml.safe_load(paths["truth"].read_text())["/**"]["ros__parameters"]
    assert truth["noise_model"]["ranging_cov"] == pytest.approx(0.04)
    from loglio2_ros.core.config import Config

    cfg = Config.from_flat(dict(rec.params, **rec.truth))
    assert cfg.noise_model.ranging_cov == pytest.approx(0.04) and cfg.preprocess.Horizon_SCAN == 128


def test_cli_sim_variations(tmp_path, capsys):
    _needs_bags()
    from loglio2_ros.cli import main

    out = tmp_path / "rec"
    rc = main(["sim", "--scene", "street", "--duration", "0.5", "--lidar", "vlp16", "--out", str(out),
               "--initial-speed", "8", "--drop-fields", "time,ring", "--time-offset", "0.01",
               "--dynamic-objects", "3", "--vegetation", "--imu-grade", "tactical", "--imu-rate", "100"])
    text = capsys.readouterr().out
    assert rc == 0 and "initial_speed=8.0" in text and "drop_fields=('time', 'ring')" in text
    got = _read_scans(out / "bag", "/velodyne_points")
    assert len(got) == 5 and got[0].ring is None and got[0].stamp == pytest.approx(0.01)
    truth = yaml.safe_load((out / "truth.yaml").read_text())["/**"]["ros__parameters"]
    assert truth["common"]["lidar_time_offset"] == -0.01
    assert truth["noise_model"]["gyr_cov"] == pytest.approx(5.0e-5 ** 2 * 100.0)
    assert main(["sim", "--duration", "0.5", "--out", str(tmp_path / "bad"), "--initial-speed", "30"]) == 2
    assert "0..15" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# the layout table's extension point (a non-repetitive pattern, as a Livox model registers itself)
# ---------------------------------------------------------------------------------------------
def test_a_registered_pattern_that_changes_every_sweep():
    import dataclasses

    from loglio2_ros.sim import LidarModel, register_lidar

    @dataclasses.dataclass(frozen=True)
    class Rosette(LidarModel):
        def directions(self, k):
            C, R = self.n_cols, self.n_rings
            phase = 2.0 * np.pi * (np.arange(C)[:, None] / C * 7.0 + np.arange(R)[None, :] / R) + 2.4 * k
            half = np.deg2rad(35.0) * np.abs(np.sin(0.5 * phase))      # petals inside a 70 deg cone
            d = np.stack([np.cos(half), np.sin(half) * np.cos(phase), np.sin(half) * np.sin(phase)], -1)
            e1 = np.cross(d, [0.0, 0.0, 1.0])
            e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
            return d, e1, np.cross(d, e1)

    model = Rosette("rosette-test", 4, -35.0, 35.0, 500, layout="generic", lidar_type=5, topic="/rosette")
    register_lidar(model)
    try:
        rec = generate("indoor", 2, 0.2, lidar="rosette-test", noise=False)
    finally:
        LIDAR_MODELS.pop("rosette-test")
    assert len(rec.scans) == 2
    for k, s in enumerate(rec.scans):
        col = np.round(s.time * 10.0 * 500).astype(int)
        d_ref = model.directions(k)[0][col, s.ring]
        d = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
        np.testing.assert_allclose(d, d_ref, atol=1e-9)
        assert len(s) > 0.9 * 2000
    a, b = (model.directions(k)[0] for k in (0, 1))
    assert np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1))).mean() > 1.0   # not repeating
