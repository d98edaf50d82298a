"""The whole pipeline on simulated recordings: accuracy bounds, undistortion, synchronisation, resets."""
import numpy as np
import pytest

from loglio2_ros.core.config import Config
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.odometry import Pipeline
from loglio2_ros.replay import ate_of, run_pipeline_on_recording
from loglio2_ros.sim import generate


@pytest.fixture(scope="module")
def street20():
    return generate("street", seed=3, duration=20.0, lidar="hdl32")


@pytest.fixture(scope="module")
def street_run(street20):
    cfg = Config.from_flat(street20.params)
    return run_pipeline_on_recording(street20, cfg)


def test_street_20s_ate_bound(street20, street_run):
    pipeline, results, _ = street_run
    m = ate_of(results, street20.gt)
    print("street 20 s ATE", m["ate_rmse_m"], "max", m["ate_max_m"])
    # every scan has a pose but those of the static initialisation window (odometry.init_time at rest)
    assert pipeline.counters["scans_init_wait"] <= 16
    assert len(results) >= len(street20.scans) - pipeline.counters["scans_init_wait"] - 2
    assert m["coverage"] > 0.95
    assert m["ate_rmse_m"] < 0.05
    assert pipeline.counters["resets"] == 0
    # the trajectory really moves: the bound is not met by standing still
    assert np.linalg.norm(results[-1].p - results[0].p) > 40.0


def test_undistortion_matters(street20, street_run):
    _, results, _ = street_run
    cfg = Config.from_flat(dict(street20.params, **{"odometry.undistort": False}))
    _, results_off, _ = run_pipeline_on_recording(street20, cfg)
    on = ate_of(results, street20.gt)["ate_rmse_m"]
    off = ate_of(results_off, street20.gt)["ate_rmse_m"]
    print(f"ATE with undistortion {on:.4f} m, without {off:.4f} m")
    assert off > 2.0 * on


def test_result_fields(street20, street_run):
    _, results, _ = street_run
    r = results[len(results) // 2]
    assert r.R.shape == (3, 3) and np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.norm(r.quat), 1.0)
    assert r.cov6.shape == (6, 6) and np.allclose(r.cov6, r.cov6.T)
    assert np.all(np.linalg.eigvalsh(r.cov6) > 0)
    assert r.points_world.dtype == np.float32 and len(r.points_world) > 1000
    assert r.n_effective > 500
    for stage in ("preprocess", "undistort", "downsample", "ieskf", "map_update", "total"):
        assert r.timings_ms[stage] >= 0


@pytest.fixture(scope="module")
def short_rec():
    return generate("street", seed=5, duration=4.0, lidar="hdl32", n_cols=600)


def _feed(pipeline, rec, t_shift=0.0):
    out = []
    j = 0
    for s in rec.scans:
        end = s.stamp + s.time.max()
        while j < len(rec.imu) and rec.imu.t[j] <= end:
            pipeline.add_imu(rec.imu.t[j] + t_shift, rec.imu.gyro[j], rec.imu.acc[j])
            j += 1
        out += pipeline.add_scan(Scan(s.stamp + t_shift, s.points, s.intensity, s.ring, s.time, "s"))
    return out + pipeline.flush()


def test_bad_imu_samples_are_dropped_and_counted(short_rec):
    p = Pipeline(Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600})))
    imu = short_rec.imu
    p.add_imu(imu.t[0], imu.gyro[0], imu.acc[0])
    p.add_imu(imu.t[1], [np.nan, 0, 0], imu.acc[1])  # NaN
    p.add_imu(imu.t[0], imu.gyro[0], imu.acc[0])  # duplicate stamp
    p.add_imu(imu.t[2], imu.gyro[2], imu.acc[2])
    p.add_imu(imu.t[1], imu.gyro[1], imu.acc[1])  # out of order
    p.add_imu(imu.t[3], [20.0, 0, 0], imu.acc[3])  # saturated gyro
    assert p.counters["imu_dropped_nan"] == 1
    assert p.counters["imu_dropped_out_of_order"] == 2
    assert p.counters["imu_dropped_saturated"] == 1
    assert len(p._imu_t) == 2


def test_looped_recording_resets_once_and_recovers(short_rec):
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600}))
    p = Pipeline(cfg)
    first = _feed(p, short_rec)
    second = _feed(p, short_rec)  # the bag loops: stamps jump back to the start
    assert p.counters["resets"] == 1
    a, b = ate_of(first, short_rec.gt), ate_of(second, short_rec.gt)
    assert b["ate_rmse_m"] < 0.05 and a["ate_rmse_m"] < 0.05
    assert len(second) >= len(first) - 1


def test_scans_wait_for_imu_then_process(short_rec):
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600, "odometry.init_time": 0.0}))
    p = Pipeline(cfg)
    imu = short_rec.imu
    s0 = short_rec.scans[0]
    assert p.add_scan(s0) == []  # no IMU yet: waits
    for j in range(len(imu)):
        if imu.t[j] <= 0.12:
            p.add_imu(imu.t[j], imu.gyro[j], imu.acc[j])
    res = p.add_scan(short_rec.scans[1])  # first scan now covered -> initialises and builds the map
    assert [r.status for r in res] == ["init"]
    assert p.counters["scans_imu_late"] == 0


def test_empty_and_nan_scans_are_skipped_and_counted(short_rec):
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600}))
    p = Pipeline(cfg)
    results = _feed(p, short_rec)
    n = len(results)
    t = short_rec.scans[-1].stamp + 0.1
    empty = Scan(t, np.empty((0, 3)), None, None, None)
    nan = Scan(t + 0.1, np.full((100, 3), np.nan), None, None, None)
    p.add_imu(t + 0.5, short_rec.imu.gyro[-1], short_rec.imu.acc[-1])
    assert p.add_scan(empty) == [] and p.add_scan(nan) == []
    assert p.counters["scans_skipped_empty"] == 2
    assert p.counters["nan_points"] >= 100
    assert np.all(np.isfinite(results[-1].p)) and n > 30


@pytest.mark.parametrize("init_time", [0.0, 1.0])
def test_static_initialisation_window(short_rec, init_time):
    """At rest the IMU is averaged for odometry.init_time before the filter starts; the scans of that window
    have no pose and are counted."""
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600, "odometry.init_time": init_time}))
    p = Pipeline(cfg)
    results = _feed(p, short_rec)
    first = results[0]
    assert first.status == "init"
    assert max(init_time, 0.1) - 0.01 <= first.stamp <= init_time + 0.25
    waited = p.counters["scans_init_wait"]
    assert waited == round(first.stamp * cfg.preprocess.scan_rate) - 1 - p.counters["scans_skipped_init"]
    assert len(results) == len(short_rec.scans) - waited - p.counters["scans_skipped_init"]


def test_motion_ends_the_initialisation_window():
    """A recording that starts while driving initialises at once instead of waiting init_time."""
    rec = generate("street", seed=5, duration=5.0, lidar="hdl32", n_cols=600, t_rest=0.3)
    cfg = Config.from_flat(dict(rec.params, **{"preprocess.Horizon_SCAN": 600, "odometry.init_time": 3.0}))
    p = Pipeline(cfg)
    results = _feed(p, rec)
    assert results[0].stamp < 1.5  # well before the 3 s window: motion was detected
    assert np.all(np.isfinite([r.p for r in results]))
