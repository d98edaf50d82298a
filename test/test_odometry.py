"""The whole pipeline on simulated recordings: accuracy bounds, undistortion, synchronisation, resets."""
import numpy as np
import pytest

from loglio2_ros.core.config import Config
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.odometry import Pipeline
from loglio2_ros.offline import ate_of, run_pipeline_on_recording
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
    cfg = pipeline.cfg
    assert pipeline.counters["scans_init_wait"] <= round(cfg.odometry.init_time * cfg.preprocess.scan_rate) + 1
    assert len(results) >= len(street20.scans) - pipeline.counters["scans_init_wait"] - 2
    assert m["coverage"] > 0.95
    assert m["ate_rmse_m"] < 0.007  # measured 0.0034 m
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
    assert off > 20.0 * on  # measured ratio 54


def test_result_fields(street20, street_run):
    _, results, _ = street_run
    r = results[len(results) // 2]
    assert r.R.shape == (3, 3) and np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.norm(r.quat), 1.0)
    assert r.cov6.shape == (6, 6) and np.allclose(r.cov6, r.cov6.T)
    assert np.all(np.linalg.eigvalsh(r.cov6) > 0)
    assert r.points_world.dtype == np.float32 and len(r.points_world) > 1000
    assert r.n_effective > 2500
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
    assert p.sync.n_imu == 2


def test_looped_recording_resets_once_and_recovers(short_rec):
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600}))
    p = Pipeline(cfg)
    first = _feed(p, short_rec)
    second = _feed(p, short_rec)  # the bag loops: stamps jump back to the start
    assert p.counters["resets"] == 1
    a, b = ate_of(first, short_rec.gt), ate_of(second, short_rec.gt)
    assert b["ate_rmse_m"] < 0.009 and a["ate_rmse_m"] < 0.009  # measured 0.0044 m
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
    assert np.all(np.isfinite(results[-1].p)) and n >= len(short_rec.scans) - 2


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


def test_bad_stamp_scans_dropped_counted_and_warned_once(short_rec, caplog):
    import dataclasses
    import logging

    p = Pipeline(Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600})))
    s = short_rec.scans[0]
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        for t in (np.nan, np.inf, -np.inf):
            assert p.add_scan(dataclasses.replace(s, stamp=t)) == []
    assert p.counters["scans_skipped_bad_stamp"] == 3
    lines = [r for r in caplog.records if "scans_skipped_bad_stamp" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert p.counters["resets"] == 0 and len(p.sync) == 0


def test_scan_order_and_outage_counters_always_in_the_summary(short_rec):
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600}))
    counters = Pipeline(cfg).summary()["counters"]
    for k in ("scans_dropped_out_of_order", "scans_reordered", "imu_outages", "scans_imu_outage",
              "scans_skipped_bad_stamp", "scans_skipped_future_stamp"):
        assert counters[k] == 0


def _raw_with_intensity(rec, n_scans, seed=0):
    rng = np.random.default_rng(seed)
    return [Scan(s.stamp, s.points, rng.uniform(0.0, 255.0, len(s.points)).astype(np.float32), s.ring, s.time, "s")
            for s in rec.scans[:n_scans]]


def test_registered_clouds_carry_the_input_intensity(short_rec):
    """Without undistortion the kept points are the input points, so the registered clouds can be checked against
    the input alone: each dense point's intensity is the intensity of the input point it came from (exactly), each
    downsampled point's the mean over the kept input points of its leaf voxel (the centroid's voxel)."""
    from scipy.spatial import cKDTree

    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600, "odometry.undistort": False,
                                                     "odometry.init_time": 0.0}))
    p = Pipeline(cfg)
    scans = _raw_with_intensity(short_rec, 8)
    j, results = 0, []
    imu = short_rec.imu
    for s in scans:
        while j < len(imu) and imu.t[j] <= s.stamp + s.time.max():
            p.add_imu(imu.t[j], imu.gyro[j], imu.acc[j])
            j += 1
        results += p.add_scan(s)
    results += p.flush()
    by_stamp = {round(s.stamp + float(s.time.max()), 6): s for s in scans}
    R_LI, t_LI = cfg.extrinsic
    leaf = cfg.mapping.down_sample_size
    checked = 0
    for r in results:
        s = by_stamp[round(r.stamp, 6)]
        to_world = lambda x: ((x @ R_LI.T + t_LI) @ r.R.T + r.p)  # noqa: E731
        assert r.intensity_world_dense.dtype == np.float32 and r.intensity_world.dtype == np.float32
        assert r.intensity_world_dense.shape == (len(r.points_world_dense),)
        assert r.intensity_world.shape == (len(r.points_world),)
        # dense: every point is an input point, with its intensity
        d, idx = cKDTree(to_world(s.points)).query(r.points_world_dense.astype(np.float64))
        assert d.max() < 1e-5  # float32 rounding of world coordinates
        np.testing.assert_array_equal(r.intensity_world_dense, s.intensity[idx])
        if r.status == "init":  # the first map is not downsampled
            np.testing.assert_array_equal(r.intensity_world, r.intensity_world_dense)
            continue
        # downsampled: leaf voxels of the kept input points (LiDAR frame), centroid and mean intensity
        kept = np.unique(idx)
        assert kept.shape[0] == idx.shape[0]
        pts = s.points[kept]
        keys, inv = np.unique(np.floor(pts / leaf).astype(np.int64), axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        cnt = np.bincount(inv)
        cen = np.stack([np.bincount(inv, pts[:, k]) for k in range(3)], axis=1) / cnt[:, None]
        mean_i = np.bincount(inv, s.intensity[kept].astype(np.float64)) / cnt
        assert len(r.points_world) == len(keys)
        d, g = cKDTree(to_world(cen)).query(r.points_world.astype(np.float64))
        assert d.max() < 1e-5 and np.unique(g).shape[0] == len(g)
        np.testing.assert_allclose(r.intensity_world, mean_i[g], rtol=1e-6)
        assert np.count_nonzero(cnt[g] >= 2) > 350  # many voxels really average several points
        checked += 1
    assert checked == len(results) - 1  # every scan but the first map


def test_the_measurement_gates_with_the_propagated_covariance(short_rec, monkeypatch):
    """The association gate and the axis-feature gate use the covariance of the propagated prior, the one the
    iterated update starts from (eq. (23): the pose uncertainty of the point being associated), not the previous
    scan's posterior."""
    from loglio2_ros.core import estimator

    seen = []
    real_measurement, real_update = estimator.Estimator._measurement, estimator.ieskf.iterated_update

    def measurement(self, *args, P_gate):
        seen.append({"gate": P_gate.copy(), "posterior": self.P.copy()})
        return real_measurement(self, *args, P_gate=P_gate)

    def update(state, P, measure, **kw):
        seen[-1]["prior"] = P.copy()
        return real_update(state, P, measure, **kw)

    monkeypatch.setattr(estimator.Estimator, "_measurement", measurement)
    monkeypatch.setattr(estimator.ieskf, "iterated_update", update)
    cfg = Config.from_flat(dict(short_rec.params, **{"preprocess.Horizon_SCAN": 600}))
    _feed(Pipeline(cfg), short_rec)
    assert len(seen) > 20
    for s in seen:
        np.testing.assert_array_equal(s["gate"], s["prior"])
    # propagation grows the pose blocks: the gate is wider than with the previous posterior
    assert all(np.trace(s["gate"][:3, :3]) > np.trace(s["posterior"][:3, :3]) for s in seen)


def test_check_normal_reaches_the_map():
    assert Pipeline(Config()).voxel_map.check_normal is True
    assert Pipeline(Config.from_flat({"normal.check_normal": False})).voxel_map.check_normal is False


def test_the_pipeline_starts_no_process_and_the_import_changes_no_environment(monkeypatch):
    """Warm-up and process settings are the entry points' business (`loglio2_ros.prepare_process`)."""
    import subprocess
    import sys

    from loglio2_ros import warmup

    monkeypatch.setattr(warmup, "start_background_warmup", lambda: pytest.fail("Pipeline() started the warm-up"))
    Pipeline(Config())
    code = ("import os\nos.environ.pop('OMP_WAIT_POLICY', None)\nimport loglio2_ros.core.odometry\n"
            "print(os.environ.get('OMP_WAIT_POLICY'))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "None"
