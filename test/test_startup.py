"""Motion-aware start-up: rest only when IMU and LiDAR agree, zero-velocity updates only then, and a moving start
initialised from the first LiDAR update (velocity, map, gravity)."""
import copy

import numpy as np
import pytest

from loglio2_ros.core import ieskf, startup
from loglio2_ros.core.config import Config, StartupConfig
from loglio2_ros.core.measurements import ImuSamples
from loglio2_ros.offline import ate_of, run_pipeline_on_recording
from loglio2_ros.sim import generate

# the sensor keys only: everything else is the default configuration
SENSOR_KEYS = ("common.lid_topic", "common.imu_topic", "preprocess.lidar_type", "preprocess.scan_line",
               "preprocess.blind", "mapping.extrinsic_T", "mapping.extrinsic_R")


def _imu(n=20, acc=(0.0, 0.0, 9.81), gyro=(0.0, 0.0, 0.0), t0=0.0):
    t = t0 + 0.005 * np.arange(n)
    return ImuSamples(t, np.tile(gyro, (n, 1)).astype(float), np.tile(acc, (n, 1)).astype(float))


def test_rest_needs_the_lidars_agreement():
    cfg = StartupConfig()
    rest = startup.StartupRest(cfg)
    rest.observe(_imu())
    rest.begin(np.zeros(3), 0.1, moving=False)
    x, P = ieskf.State(v=np.array([0.02, 0.0, 0.0])), np.eye(18)
    # registration noise of a few mm in one scan is no motion (the speed is over at least rest_window)
    x.p = np.array([0.8 * cfg.rest_max_speed * cfg.rest_window, 0.0, 0.0])
    x1, P1, applied = rest.update(x, P, _imu(t0=0.1), x.p, 0.2)
    assert applied and abs(x1.v[0]) < 1e-3 * abs(x.v[0]) and rest.at_rest
    x1.p = np.array([1.2 * cfg.rest_max_speed * cfg.rest_window, 0.0, 0.0])
    x2, _, applied = rest.update(x1, P1, _imu(t0=0.2), x1.p, 0.3)
    assert not applied and not rest.at_rest and x2 is x1  # the LiDAR moved: the rest is over, for good
    x1.p = np.zeros(3)
    _, _, applied = rest.update(x1, P1, _imu(t0=0.3), x1.p, 0.4)
    assert not applied


def test_moving_start_attitude_from_imu_and_lidar_velocity():
    """Turning at constant speed: the accelerometer reads the centripetal acceleration w x v minus gravity; the
    attitude from it (the world gravity-aligned) takes the true gravity onto -z; the gravity covariance opens."""
    from loglio2_ros.core import so3

    cfg = StartupConfig()
    rest = startup.StartupRest(cfg)
    R_true = so3.exp(np.array([0.04, -0.03, 0.5]))
    w, v_b = np.array([0.01, -0.02, 0.3]), np.array([5.0, 0.2, 0.0])
    g_b = R_true.T @ np.array([0.0, 0.0, -9.81])
    f = np.cross(w, v_b) - g_b  # what the accelerometer reads
    x = ieskf.State(R=so3.exp(np.array([0.0, 0.0, 0.5])), v=so3.exp(np.array([0.0, 0.0, 0.5])) @ v_b)
    assert rest.moving_start(5.0, imu_static=True) and not rest.at_rest
    x1, P1 = rest.moving_gravity(x, np.eye(18) * 1e-4, _imu(acc=f, gyro=w), 1.0)
    np.testing.assert_allclose(x1.R @ g_b, [0.0, 0.0, -9.81], atol=1e-9)
    np.testing.assert_allclose(x1.R.T @ x1.v, v_b, atol=1e-9)  # the body velocity is kept
    Pg = P1[15:18, 15:18]
    assert np.allclose(Pg[:2, :2], np.eye(2) * cfg.moving_gravity_sigma ** 2) and Pg[2, 2] == pytest.approx(1e-5)
    assert P1[0, 15] == 0.0  # the tilt of g opens, |g| does not
    # the naive attitude from the accelerometer alone is off by the centripetal acceleration (~0.15 rad here)
    assert np.linalg.norm(np.cross(f / np.linalg.norm(f), -g_b / 9.81)) > 0.1


def _speed(rec, t):
    v = np.gradient(rec.gt[1], rec.gt[0], axis=0)
    return np.linalg.norm(v[np.searchsorted(rec.gt[0], t).clip(0, len(rec.gt[0]) - 1)], axis=-1)


def _crop(rec, t0):
    """The recording from t0 on: the vehicle is driving at its first scan (a moving start)."""
    r = copy.copy(rec)
    r.scans = [s for s in rec.scans if s.stamp >= t0]
    k = np.searchsorted(rec.imu.t, t0 - 0.05)
    r.imu = ImuSamples(rec.imu.t[k:], rec.imu.gyro[k:], rec.imu.acc[k:])
    return r


def _run(rec, cfg, monkeypatch):
    """-> (pipeline, results, stamps of the zero-velocity updates applied)."""
    zupts = []
    real = startup.StartupRest.update

    def update(self, *args):
        out = real(self, *args)
        if out[2]:
            zupts.append(args[-1])
        return out

    monkeypatch.setattr(startup.StartupRest, "update", update)
    pipe, res, _ = run_pipeline_on_recording(rec, cfg)
    monkeypatch.undo()
    return pipe, res, np.array(zupts)


@pytest.mark.parametrize("scene,seed,lidar,crop,bound,first_bound", [("street", 0, "hdl32", 4.0, 0.012, 0.018),
                                                                     ("campus", 1, "os1-64", 4.0, 0.013, 0.021)])
def test_a_moving_start_is_tracked_from_its_first_scan(scene, seed, lidar, crop, bound, first_bound, monkeypatch):
    """The drive from t = crop on, once cropped (the vehicle at > 2 m/s in its first scan, the IMU window looks
    static or turning) and once with its rest before (the twin, its ATE over the same window): the moving start
    has no zero-velocity update, the twin's are all at < 0.1 m/s of ground-truth speed, and the moving start's
    ATE (over all, and over its first 1.5 s) stays bounded. Default configuration, sensor keys only."""
    rec = generate(scene, seed=seed, duration=crop + 6.0, lidar=lidar)
    assert _speed(rec, crop) > 2.0  # really a moving start
    cfg = Config.from_flat({k: rec.params[k] for k in SENSOR_KEYS})
    _, res_rest, z_rest = _run(rec, cfg, monkeypatch)
    pipe, res_mov, z_mov = _run(_crop(rec, crop), cfg, monkeypatch)
    window = lambda res: [r for r in res if r.stamp >= crop]  # noqa: E731
    ate_rest = ate_of(window(res_rest), rec.gt)["ate_rmse_m"]
    m = ate_of(window(res_mov), rec.gt)
    first = ate_of(window(res_mov)[:15], rec.gt)["ate_rmse_m"]
    print(scene, lidar, "rest", ate_rest, "moving", m["ate_rmse_m"], "first 1.5 s", first, dict(pipe.counters))
    assert pipe.counters["resets"] == 0 and m["coverage"] > 0.95
    assert len(z_mov) == 0 and len(z_rest) > 10  # no rest at a moving start; the rest twin has one
    assert _speed(rec, z_rest).max() < 0.03  # never a zero-velocity update while moving (measured 0.014 m/s)
    assert m["ate_rmse_m"] < bound and first < first_bound
