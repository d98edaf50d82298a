"""Robustness of the offline runner and the pipeline (offline side): bad clouds, bad IMU streams,
time faults, damaged bags, estimation faults, long-run bounds, determinism and config validation.

Every case runs a short reduced recording (600 columns, 4.5 s) through `Pipeline` directly, through
`replay.run_pipeline_on_bag` on a written bag, or through `loglio2 replay --offline`, and checks the
behaviour the issue asks for against an independent reference: the clean run of the same data (bit for
bit where the fault must be dropped without a trace), the ground truth, or the fault's own construction.
The node-side cases live in test/test_node.py.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import re

import numpy as np
import pytest

from loglio2_ros.core.config import Config
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.odometry import Pipeline
from loglio2_ros.offline import ate_of, run_pipeline_on_bag
from loglio2_ros.sim import generate

N_COLS = 600
PERIOD = 0.1


# ------------------------------------------------------------------------------------------------ helpers
def _cfg(rec, **over) -> Config:
    return Config.from_flat(dict(rec.params, **{"preprocess.Horizon_SCAN": N_COLS}, **over))


def _copy_scan(s: Scan, **kw) -> Scan:
    return dataclasses.replace(s, **kw)


def arrival_events(rec):
    """Sensor events in arrival order: ("imu", t, gyro, acc) at its stamp, ("scan", Scan) when its sweep ends."""
    ev = [(float(t), 0, ("imu", float(t), rec.imu.gyro[j], rec.imu.acc[j])) for j, t in enumerate(rec.imu.t)]
    ev += [(s.stamp + float(s.time.max()), 1, ("scan", s)) for s in rec.scans]
    ev.sort(key=lambda e: (e[0], e[1]))
    return [e[2] for e in ev]


def feed(pipe: Pipeline, events, flush=True):
    out = []
    for e in events:
        if e[0] == "imu":
            pipe.add_imu(e[1], e[2], e[3])
        else:
            out += pipe.add_scan(e[1])
    if flush:
        out += pipe.flush()
    return out


def run_events(rec, events, cfg=None):
    pipe = Pipeline(cfg or _cfg(rec))
    return pipe, feed(pipe, events)


def traj(results):
    """(stamps, positions, rotations) stacked, for bit-for-bit comparisons."""
    return (np.array([r.stamp for r in results]), np.array([r.p for r in results]),
            np.array([r.R for r in results]))


def assert_same_trajectory(a, b):
    ta, tb = traj(a), traj(b)
    assert len(a) == len(b)
    for x, y in zip(ta, tb):
        np.testing.assert_array_equal(x, y)


def assert_finite(results):
    for r in results:
        assert np.all(np.isfinite(r.p)) and np.all(np.isfinite(r.R)) and np.all(np.isfinite(r.v))
        assert np.all(np.isfinite(r.cov6)) and np.all(np.isfinite(r.points_world))


def warnings_matching(caplog, text):
    return [r for r in caplog.records if r.levelno >= logging.WARNING and text in r.getMessage()]


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def rec():
    """4.5 s hdl32 street at 600 columns, 1 s at rest then driving."""
    return generate("street", seed=5, duration=4.5, lidar="hdl32", n_cols=N_COLS, t_rest=1.0)


@pytest.fixture(scope="module")
def events(rec):
    return arrival_events(rec)


@pytest.fixture(scope="module")
def baseline(rec, events):
    pipe, results = run_events(rec, events)
    return pipe, results


def test_baseline_is_sane(rec, baseline):
    """The reference every fault is compared with: every scan processed, accurate, moving."""
    pipe, results = baseline
    n_init = pipe.counters["scans_skipped_init"]
    assert n_init * PERIOD <= max(getattr(pipe.cfg.odometry, "init_time", 0.0), 0.1) + PERIOD + 1e-9  # static init
    assert len(results) == len(rec.scans) - n_init
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.006  # measured 0.0027 m
    assert np.linalg.norm(results[-1].p - results[0].p) > 5.0
    assert pipe.counters["resets"] == 0


# ------------------------------------------------------------------------------------------------ determinism
def test_same_input_twice_is_bit_identical(rec, events, baseline):
    _, again = run_events(rec, events)
    assert_same_trajectory(baseline[1], again)
    for a, b in zip(baseline[1], again):
        np.testing.assert_array_equal(a.cov6, b.cov6)
        np.testing.assert_array_equal(a.points_world, b.points_world)


# ------------------------------------------------------------------------------------------------ IMU faults
def _insert_after(events, pred_idx, items):
    """events with items[k] inserted right after the event at index pred_idx[k]."""
    out, extra = [], {}
    for i, it in zip(pred_idx, items):
        extra.setdefault(i, []).append(it)
    for i, e in enumerate(events):
        out.append(e)
        out += extra.get(i, [])
    return out


def test_imu_duplicates_out_of_order_nan_and_gyro_spikes_dropped_without_trace(rec, events, baseline):
    """Bad samples interleaved with the good stream are dropped and counted; what remains is exactly the clean
    stream, so the trajectory is bit-identical to the clean run."""
    imu_idx = [i for i, e in enumerate(events) if e[0] == "imu"]
    rng = np.random.default_rng(0)
    where = sorted(rng.choice(imu_idx[30:-30], size=40, replace=False))
    items, n = [], {"dup": 0, "ooo": 0, "nan": 0, "sat": 0}
    for k, i in enumerate(where):
        _, t, g, a = events[i]
        kind = ("dup", "ooo", "nan", "sat")[k % 4]
        n[kind] += 1
        if kind == "dup":
            items.append(("imu", t, g, a))  # the same sample again
        elif kind == "ooo":
            items.append(("imu", t - 0.02, g + 0.1, a + 1.0))  # an older sample arriving late
        elif kind == "nan":
            bad_g, bad_a = g.copy(), a.copy()
            (bad_g if k % 8 < 4 else bad_a)[k % 3] = np.nan if k % 3 else np.inf
            items.append(("imu", t + 0.001, bad_g, bad_a))
        else:
            items.append(("imu", t + 0.001, np.array([0.0, 0.0, 35.0]) * (1 if k % 2 else -1), a))  # gyro rail
    items.append(("imu", float("nan"), events[where[0]][2], events[where[0]][3]))  # NaN stamp
    n["nan"] += 1
    pipe, results = run_events(rec, _insert_after(events, where + [where[0]], items))
    assert pipe.counters["imu_dropped_nan"] == n["nan"]
    assert pipe.counters["imu_dropped_out_of_order"] == n["dup"] + n["ooo"]
    assert pipe.counters["imu_dropped_saturated"] == n["sat"]
    assert pipe.counters["resets"] == 0
    assert_same_trajectory(baseline[1], results)
    summary = pipe.summary()["counters"]
    assert summary["imu_dropped_nan"] == n["nan"] and summary["imu_dropped_saturated"] == n["sat"]


def test_accelerometer_saturation_spike_dropped(rec, events, baseline):
    """A spike at the rail of a +-16 g accelerometer (one sample between two good ones) must not reach the
    filter: dropped and counted, trajectory unchanged."""
    imu_idx = [i for i, e in enumerate(events) if e[0] == "imu"]
    where = imu_idx[400:700:60]
    items = [("imu", events[i][1] + 0.001, events[i][2], np.array([16 * 9.81, -16 * 9.81, 16 * 9.81]))
             for i in where]
    pipe, results = run_events(rec, _insert_after(events, where, items))
    assert pipe.counters["imu_dropped_saturated"] == len(where)
    assert_same_trajectory(baseline[1], results)


def test_imu_gap_propagates_logs_and_inflates_covariance(rec, events, baseline, caplog):
    """0.5 s without IMU while driving: the scans in the gap are still processed (propagated with the last
    sample), a log line says so, and the covariance after the gap is larger than in the clean run."""
    t0, t1 = 2.5, 3.0
    gap_events = [e for e in events if not (e[0] == "imu" and t0 < e[1] < t1)]
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results = run_events(rec, gap_events)
    assert_finite(results)
    assert pipe.counters["imu_gaps"] >= 1
    assert warnings_matching(caplog, "IMU gap")
    assert len(results) >= len(baseline[1]) - 1
    assert pipe.counters["resets"] == 0
    base = {round(r.stamp, 6): r for r in baseline[1]}
    after = [r for r in results if t0 < r.stamp <= t1 + 0.1 and round(r.stamp, 6) in base]
    assert after, "no scan inside the gap was processed"
    ratios = [np.trace(r.cov6[:3, :3]) / np.trace(base[round(r.stamp, 6)].cov6[:3, :3]) for r in after]
    print("position covariance trace ratio gap / clean:", np.round(ratios, 2))
    assert max(ratios) > 1.5
    # it recovers: ATE over the whole run stays small
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.008  # measured 0.0040 m


def test_scan_newer_than_newest_imu_waits_bounded(rec, events):
    """IMU stops at 3.0 s while scans keep coming: a scan waits at most `odometry.imu_wait` of sensor time, then
    is processed with the IMU that exists or dropped, and either way counted; the output lags boundedly."""
    cfg = _cfg(rec)
    pipe = Pipeline(cfg)
    lags, out = [], []
    for e in events:
        if e[0] == "imu":
            if e[1] < 3.0:
                pipe.add_imu(e[1], e[2], e[3])
            continue
        new = pipe.add_scan(e[1])
        arrival = e[1].stamp + float(e[1].time.max())
        # sensor time from a scan's end to its result (results of scans held for the static initialisation
        # come out when the initial pose is known: not a wait for IMU)
        lags += [arrival - r.stamp for r in new if r.status != "init"]
        out += new
    assert_finite(out)
    assert lags and max(lags) <= cfg.odometry.imu_wait + 2 * PERIOD + 1e-6
    out += pipe.flush()
    after = [r for r in out if r.stamp > 3.0]
    assert len(after) >= int(cfg.odometry.imu_wait / PERIOD) - 1  # the wait: scans shortly after the stop still out
    assert pipe.counters["scans_imu_late"] >= 8
    skipped = sum(v for k, v in pipe.counters.items() if k.startswith("scans_skipped"))
    assert len(out) + skipped == len(rec.scans)  # every scan accounted for


@pytest.mark.parametrize("ahead", [100.0, 1.2])
def test_scan_stamped_in_the_future_dropped_without_reset(rec, events, baseline, ahead):
    """A glitched scan stamped `ahead` s in the future is dropped and counted; it neither stalls nor resets the
    filter, and the rest of the run is bit-identical to the clean run."""
    scan_idx = [i for i, e in enumerate(events) if e[0] == "scan"]
    i = scan_idx[25]
    s = events[i][1]
    bad = ("scan", _copy_scan(s, stamp=s.stamp + ahead))
    pipe, results = run_events(rec, _insert_after(events, [i], [bad]))
    assert pipe.counters["resets"] == 0
    assert pipe.counters["scans_skipped_future_stamp"] == 1
    assert sum(v for k, v in pipe.counters.items() if k.startswith("scans_skipped")) == \
        1 + baseline[0].counters["scans_skipped_init"]
    assert_same_trajectory(baseline[1], results)


def test_two_glitched_stamps_in_a_row_are_dropped_not_an_outage(rec, events, baseline):
    """Two consecutive scans stamped 100 s ahead: both glitches (each far ahead of the last scan accepted), not an
    IMU outage; the next good scan is no loop (no reset) and the run is the clean run bit for bit."""
    scan_idx = [i for i, e in enumerate(events) if e[0] == "scan"]
    i = scan_idx[25]
    bad = [("scan", _copy_scan(events[j][1], stamp=events[j][1].stamp + 100.0)) for j in (scan_idx[25], scan_idx[26])]
    pipe, results = run_events(rec, _insert_after(events, [i, i], bad))
    assert pipe.counters["resets"] == 0 and pipe.counters["imu_outages"] == 0
    assert pipe.counters["scans_skipped_future_stamp"] == 2
    assert_same_trajectory(baseline[1], results)


def test_imu_outage_with_a_lidar_gap_is_still_an_outage(rec, events, baseline):
    """The IMU goes quiet at 2 s and the LiDAR has a 0.8 s gap (longer than the glitch horizon) at the same time:
    the first scans after the gap are far ahead of the IMU and of the last scan accepted, but they keep the scan
    spacing among themselves, so the FUTURE_RUN_OUTAGE-th of them declares the outage instead of every later scan
    being dropped as a glitch (what happened when only the last accepted scan counted). With neither IMU nor LiDAR
    for 1 s while driving the pose drifts about twice as far as through the outage alone; the counters are the
    point, the bound keeps the drift from growing unseen."""
    from loglio2_ros.core.sensor_sync import FUTURE_RUN_OUTAGE
    t0, t1 = OUTAGE
    ev = [e for e in events if not (e[0] == "imu" and t0 < e[1] < t1)
          and not (e[0] == "scan" and 2.0 < e[1].stamp < 2.8)]
    n_gap = sum(1 for s in rec.scans if 2.0 < s.stamp < 2.8)
    pipe, results = run_events(rec, ev)
    assert pipe.counters["imu_outages"] == 1 and pipe.counters["resets"] == 0
    assert pipe.counters["scans_skipped_future_stamp"] == FUTURE_RUN_OUTAGE - 1
    assert len(results) == len(baseline[1]) - n_gap - (FUTURE_RUN_OUTAGE - 1)
    assert_finite(results)
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.05  # measured 0.026 m


# ------------------------------------------------------------------------------------------------ scan order
def _scan_positions(events):
    return [i for i, e in enumerate(events) if e[0] == "scan"]


def test_scans_swapped_in_arrival_are_sorted_in_without_reset(rec, events, baseline, caplog):
    """Scans 20 and 21 arrive in swapped order (best-effort QoS; the review's case, which reset the odometry and
    restarted it while moving): the late scan is sorted into the buffer, where its successor still waits for its
    IMU. No reset, one warning, and the run is the in-order run bit for bit."""
    idx = _scan_positions(events)
    ev = list(events)
    ev[idx[20]], ev[idx[21]] = events[idx[21]], events[idx[20]]
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results = run_events(rec, ev)
    assert pipe.counters["resets"] == 0 and not warnings_matching(caplog, "resetting")
    assert pipe.counters["scans_reordered"] == 1 and pipe.counters["scans_dropped_out_of_order"] == 0
    assert len(warnings_matching(caplog, "out of order")) == 1
    assert_same_trajectory(baseline[1], results)


@pytest.mark.parametrize("case", ["newest_twice", "late_copy_of_a_buffered_scan"])
def test_a_scan_received_twice_is_processed_once(rec, events, baseline, caplog, case):
    """A second copy of a scan (a re-sent message) is dropped and counted, whether it repeats the newest scan or a
    late scan still waiting in the buffer; its points would otherwise enter the update and the map twice. The run
    is the clean run bit for bit."""
    idx = _scan_positions(events)
    ev = list(events)
    if case == "newest_twice":
        ev.insert(idx[20] + 1, events[idx[20]])
    else:  # 21 arrives right after 20, then 20 once more (late), while both still wait for their IMU
        del ev[idx[21]]
        ev[idx[20] + 1:idx[20] + 1] = [events[idx[21]], events[idx[20]]]
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results = run_events(rec, ev)
    assert pipe.counters["scans_dropped_duplicate"] == 1 and pipe.counters["resets"] == 0
    assert len(warnings_matching(caplog, "received twice")) == 1
    assert_same_trajectory(baseline[1], results)


def test_late_scans_after_a_newer_one_was_processed_are_dropped_and_counted(rec, events, baseline, caplog):
    """Scans 20 and 30 arrive two scans late (after newer scans were processed) and scan 10 is sent again 1 s
    later (0.5 s out of order, below the loop tolerance): all three are dropped and counted, one warning, no
    reset; the other scans' poses stay within 4 mm of the in-order run (they lose at most one scan's map points)."""
    idx = _scan_positions(events)
    late = {idx[20]: idx[22], idx[30]: idx[32]}
    ev = []
    for i, e in enumerate(events):
        if i in late:
            continue
        ev.append(e)
        ev += [events[j] for j, after in late.items() if after == i]
        if i == idx[15]:
            ev.append(events[idx[10]])
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results = run_events(rec, ev)
    assert pipe.counters["resets"] == 0 and not warnings_matching(caplog, "resetting")
    assert pipe.counters["scans_dropped_out_of_order"] == 3
    assert len(warnings_matching(caplog, "scans_dropped_out_of_order")) == 1
    base = {r.stamp: r for r in baseline[1]}
    assert len(results) == len(baseline[1]) - 2
    assert all(r.stamp in base for r in results)
    dp = max(float(np.linalg.norm(r.p - base[r.stamp].p)) for r in results)
    print(f"largest position difference from the in-order run: {dp * 1e3:.2f} mm")
    assert dp < 0.004  # measured 2.1 mm
    assert ate_of(results, rec.gt)["ate_rmse_m"] < ate_of(baseline[1], rec.gt)["ate_rmse_m"] + 0.001


def test_scan_stamp_far_backwards_still_resets(rec, events):
    """Above the 1 s tolerance a backwards stamp is a loop: one reset (the looped-bag tests cover the rest)."""
    idx = _scan_positions(events)
    ev = events[:idx[30] + 1] + [events[idx[15]]]
    pipe, _ = run_events(rec, ev)
    assert pipe.counters["resets"] == 1 and pipe.counters["scans_dropped_out_of_order"] == 0


# ------------------------------------------------------------------------------------------------ IMU outage
OUTAGE = (2.0, 4.0)  # s: the IMU stream stops while driving at ~2.6 m/s and resumes 2 s later


@pytest.fixture(scope="module")
def imu_outage(rec, events):
    t0, t1 = OUTAGE
    handler = _ListHandler()
    lg = logging.getLogger("loglio2_ros")
    lg.addHandler(handler)
    try:
        pipe, results = run_events(rec, [e for e in events if not (e[0] == "imu" and t0 < e[1] < t1)])
    finally:
        lg.removeHandler(handler)
    return pipe, results, [r for r in handler.records if r.levelno >= logging.WARNING]


def test_imu_outage_is_logged_and_counted_as_such(rec, imu_outage):
    """Scans keep their 0.1 s spacing while the IMU is quiet: an outage, not glitched stamps. One warning when
    it starts, one when the IMU is back; imu_outages = 1; every scan that arrived more than the wait ahead of
    the last IMU sample is counted in scans_imu_outage; none is dropped as a future stamp; the IMU-gap warning is
    not repeated for each outage scan."""
    pipe, results, records = imu_outage
    cfg = _cfg(rec)
    t0, t1 = OUTAGE
    horizon = cfg.odometry.imu_wait + 2.0 / cfg.preprocess.scan_rate
    last_imu = rec.imu.t[rec.imu.t <= t0][-1]
    back = rec.imu.t[rec.imu.t >= t1][0]
    expected = sum(1 for s in rec.scans if s.stamp > last_imu + horizon and s.stamp + float(s.time.max()) < back)
    msgs = [r.getMessage() for r in records]
    assert pipe.counters["imu_outages"] == 1
    assert pipe.counters["scans_imu_outage"] == expected >= 10
    assert pipe.counters["scans_skipped_future_stamp"] == 0 and pipe.counters["resets"] == 0
    assert len([m for m in msgs if "IMU outage" in m]) == 1
    assert len([m for m in msgs if m.startswith("IMU back")]) == 1
    n_gap_lines = len([m for m in msgs if "IMU gap" in m])
    assert n_gap_lines <= horizon * cfg.preprocess.scan_rate + 1 < pipe.counters["imu_gaps"]


def test_imu_outage_scans_processed_and_trajectory_sane(rec, baseline, imu_outage):
    """Through the outage the scans are processed without IMU (last sample held, P inflated, the LiDAR update
    correcting every scan): none is lost, the covariance grows during the outage, and the poses stay within
    7 cm of the clean run's (1.4 % of the 5 m driven in the outage, well inside a map leaf voxel, so the map stays
    consistent), 2 cm by the end of the recording."""
    pipe, results, _ = imu_outage
    t0, t1 = OUTAGE
    assert_finite(results)
    base = {round(r.stamp, 6): r for r in baseline[1]}
    assert [round(r.stamp, 6) for r in results] == list(base)
    dp = np.array([np.linalg.norm(r.p - base[round(r.stamp, 6)].p) for r in results])
    print(f"position difference from the clean run: max {dp.max() * 100:.1f} cm, last {dp[-1] * 100:.1f} cm")
    assert dp.max() < 0.07 and dp[-1] < 0.02  # measured 3.4 cm, 1.1 cm
    during = [r for r in results if t0 + 0.5 < r.stamp < t1]
    ratio = max(np.trace(r.cov6[:3, :3]) / np.trace(base[round(r.stamp, 6)].cov6[:3, :3]) for r in during)
    assert ratio > 1.5
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.026  # measured 0.013 m


def _from(events, t0):
    """The events from sensor time t0 on (the node started while the recording plays)."""
    return [e for e in events if (e[1] if e[0] == "imu" else e[1].stamp) >= t0]


@pytest.fixture(scope="module")
def moving_start(rec, events):
    """The street run started at 2.5 s, driving at 2.6 m/s and accelerating (smoothly: the IMU looks static)."""
    return run_events(rec, _from(events, 2.5))


def test_start_while_moving_restarts_with_the_lidar_velocity(rec, events, caplog):
    """A start while driving (invisible to the IMU at constant velocity) is seen at the first LiDAR update: the filter
    restarts with the LiDAR's velocity (logged) and tracks the 11 m path from its first scan (bound ~2x measured)."""
    with caplog.at_level(logging.INFO, logger="loglio2_ros"):
        pipe, results = run_events(rec, _from(events, 2.5))
    assert_finite(results)
    assert len(results) >= 20 - pipe.counters["scans_skipped_init"] - 2
    m = ate_of(results, rec.gt)
    print("start while moving: ATE", m["ate_rmse_m"], "path", m.get("path_length_m"))
    assert any("moving start" in r.getMessage() for r in caplog.records)
    assert pipe.counters["zero_velocity_updates"] == 0 and pipe.counters["resets"] == 0
    assert m["ate_rmse_m"] < 0.05


def test_start_while_moving_no_nan(moving_start):
    pipe, results = moving_start
    assert_finite(results)
    assert len(results) >= 20 - pipe.counters["scans_skipped_init"] - 2 and pipe.counters["resets"] == 0


def test_two_pipelines_in_one_process_share_nothing(rec, events, baseline, moving_start):
    """Two pipelines fed alternately (different inputs) give exactly their solo trajectories."""
    ev_b = _from(events, 2.5)
    pa, pb = Pipeline(_cfg(rec)), Pipeline(_cfg(rec))
    out_a, out_b = [], []
    ia = ib = 0
    while ia < len(events) or ib < len(ev_b):  # interleave, a few events of each in turn
        out_a += feed(pa, events[ia:ia + 7], flush=False)
        out_b += feed(pb, ev_b[ib:ib + 5], flush=False)
        ia, ib = ia + 7, ib + 5
    out_a += pa.flush()
    out_b += pb.flush()
    assert_same_trajectory(baseline[1], out_a)
    assert_same_trajectory(moving_start[1], out_b)


# ------------------------------------------------------------------------------------------------ cloud faults
def test_empty_and_all_nan_scans_skipped_without_trace(rec, events, baseline):
    """An empty cloud and an all-NaN cloud arriving between two good scans are skipped and counted, and leave
    no trace: they must not eat the IMU samples of the next scan (trajectory bit-identical to the clean run)."""
    scan_idx = [i for i, e in enumerate(events) if e[0] == "scan"]
    bad, where = [], []
    for k, i in enumerate(scan_idx[15:35:4]):
        s = events[i][1]
        n = len(s.points) if k % 2 else 0
        pts = np.full((n, 3), np.nan)
        bad.append(("scan", Scan(s.stamp + 0.05, pts, None, None, np.linspace(0, 0.1, n) if n else None, "s")))
        where.append(i)
    for i in scan_idx[17:35:4]:  # too few points (4 valid ones, late in the sweep): skipped as well
        s = events[i][1]
        pts = np.full((200, 3), np.nan)
        pts[-4:] = s.points[-4:]
        bad.append(("scan", Scan(s.stamp + 0.05, pts, None, None, np.full(200, 0.09), "s")))
        where.append(i)
    pipe, results = run_events(rec, _insert_after(events, where, bad))
    n_nan = sum(int(np.isnan(b[1].points[:, 0]).sum()) for b in bad)
    assert pipe.counters["scans_skipped_empty"] == len(bad)
    assert pipe.counters["nan_points"] == n_nan
    assert pipe.counters["imu_gaps"] == 0 and pipe.counters["resets"] == 0
    assert_same_trajectory(baseline[1], results)


def bag_items(rec, layout="velodyne"):
    """[(t_ns, topic, msg)] in arrival order, as `sim.write_recording` writes them (scan at stamp + period)."""
    from loglio2_ros.io.bags import imu_message, pointcloud_message
    from loglio2_ros.io.pointcloud import cloud_array

    lid, imu = rec.params["common.lid_topic"], rec.params["common.imu_topic"]
    items = [(int(round(t * 1e9)), 1, imu, imu_message(t, rec.imu.gyro[j], rec.imu.acc[j]))
             for j, t in enumerate(rec.imu.t)]
    for s in rec.scans:
        arr = cloud_array(s.points, intensity=s.intensity, ring=s.ring, time=s.time, layout=layout)
        items.append((int(round((s.stamp + PERIOD) * 1e9)), 0, lid, pointcloud_message(arr, s.stamp, "lidar")))
    items.sort(key=lambda x: (x[0], x[1]))
    return [(t, topic, msg) for t, _, topic, msg in items]


def write_bag(path, items):
    from loglio2_ros.io.bags import BagWriter

    with BagWriter(path, storage="mcap") as w:
        for t_ns, topic, msg in items:
            if isinstance(msg, (bytes, bytearray)):
                w.write_raw(topic, t_ns, msg)
            else:
                w.write(topic, t_ns, msg)
    return str(path)


def _scan_items(items, topic):
    return [i for i, it in enumerate(items) if it[1] == topic]


def _cloud(points, stamp, dtype=None, is_dense=False, **cols):
    from loglio2_ros.io.bags import pointcloud_message

    if dtype is None:
        from loglio2_ros.io.pointcloud import cloud_array

        arr = cloud_array(points, layout="velodyne", **cols)
    else:
        arr = np.zeros(len(points), dtype=dtype)
        for c, k in zip("xyz", range(3)):
            arr[c] = points[:, k]
        for name, v in cols.items():
            arr[name] = v
    msg = pointcloud_message(arr, stamp, "lidar")
    return dataclasses.replace(msg, is_dense=is_dense)


def test_bad_clouds_in_a_bag_rejected_or_cleaned_and_counted(rec, tmp_path, caplog):
    """Through the offline runner: clouds that cannot be read safely are rejected with a clear message and
    counted (the run continues); clouds that can be read are cleaned, and what was dropped is counted."""
    items = bag_items(rec)
    lid = rec.params["common.lid_topic"]
    idx = _scan_items(items, lid)
    scans = rec.scans
    rng = np.random.default_rng(1)
    expect_nan = 0
    rejected = {}

    def put(k, msg):
        items[idx[k]] = (items[idx[k]][0], lid, msg)

    s = scans[14]
    put(14, _cloud(np.empty((0, 3)), s.stamp))  # empty
    s = scans[17]
    put(17, _cloud(np.full((len(s.points), 3), np.nan), s.stamp, time=s.time, ring=s.ring))  # all NaN
    expect_nan += len(s.points)
    s = scans[20]
    pts = s.points.copy()
    hit = rng.random(len(pts)) < 0.3
    pts[hit] = [np.nan, np.inf, -np.inf]  # partly NaN/inf, and is_dense claims there are none
    expect_nan += int(hit.sum())
    put(20, _cloud(pts, s.stamp, is_dense=True, time=s.time, ring=s.ring, intensity=s.intensity))
    s = scans[23]
    m = _cloud(s.points, s.stamp, time=s.time, ring=s.ring)
    put(23, dataclasses.replace(m, point_step=16, row_step=16 * m.width))  # fields past point_step
    rejected[23] = "point_step"
    s = scans[26]
    put(26, _cloud(np.round(s.points), s.stamp, dtype=np.dtype([("x", "<i2"), ("y", "<i2"), ("z", "<i2")])))
    rejected[26] = "x/y/z must be float"
    s = scans[29]
    m = _cloud(s.points, s.stamp, time=s.time, ring=s.ring)
    put(29, dataclasses.replace(m, data=m.data[: len(m.data) // 2]))  # data shorter than the header claims
    rejected[29] = "truncated"
    s = scans[32]
    m = _cloud(s.points, s.stamp, time=s.time, ring=s.ring)
    put(32, dataclasses.replace(m, fields=[dataclasses.replace(m.fields[0], datatype=11)] + list(m.fields[1:])))
    rejected[32] = "datatype"
    s = scans[35]  # unusual but valid types: float64 xyz, float32 ring, float64 time
    odd = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("ring", "<f4"), ("time", "<f8")])
    put(35, _cloud(s.points, s.stamp, dtype=odd, ring=s.ring.astype(np.float32), time=s.time))
    bag = write_bag(tmp_path / "bad_clouds", items)

    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results, _, _ = run_pipeline_on_bag(bag, _cfg(rec), progress=False)
    assert_finite(results)
    assert pipe.counters["bag_messages_skipped"] == len(rejected)
    assert pipe.counters["scans_skipped_empty"] == 2
    assert pipe.counters["nan_points"] == expect_nan
    assert len(results) == len(scans) - 2 - len(rejected) - pipe.counters["scans_skipped_init"]
    stamps = np.array([r.stamp for r in results])
    assert np.any(np.abs(stamps - (scans[35].stamp + scans[35].time.max())) < 1e-3)  # the odd-typed cloud
    assert np.any(np.abs(stamps - (scans[20].stamp + scans[20].time[~hit].max())) < 1e-3)  # the cleaned one
    msgs = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    for k, text in rejected.items():
        assert any(text in m for m in msgs), f"no clear message for the cloud with a bad {text}: {msgs}"
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.005  # measured 0.0023 m


def test_missing_time_and_ring_fields_fall_back_warned_once(rec, events, caplog, monkeypatch):
    """Clouds without per-point time (recovered from the azimuth: undistortion stays on) and without ring
    (rings recovered): one log line for each recovery for the whole run, no warning, both counted per scan,
    every scan processed, the estimate still follows the ground truth."""
    bare = [("scan", _copy_scan(e[1], ring=None, time=None)) if e[0] == "scan" else e for e in events]
    from loglio2_ros.core import preprocess

    monkeypatch.setattr(preprocess, "_warned", set())  # its once-per-process log lines, as in a fresh process
    with caplog.at_level(logging.INFO, logger="loglio2_ros"):
        pipe, results = run_events(rec, bare)
    assert not warnings_matching(caplog, "no per-point time") and not warnings_matching(caplog, "no ring field")
    assert len([r for r in caplog.records if "no ring field: rings recovered" in r.getMessage()]) == 1
    assert len([r for r in caplog.records if "no time field: per-point times from the azimuth" in r.getMessage()]) == 1
    assert pipe.counters["derived_rings"] == pipe.counters["derived_times"] == pipe.counters["scans"]
    assert_finite(results)
    assert len(results) >= len(rec.scans) - pipe.counters["scans_skipped_init"] - 1
    ate = ate_of(results, rec.gt)["ate_rmse_m"]
    print("no time / no ring: ATE", ate)
    assert ate < 0.006


def test_missing_fields_in_pointcloud2_detected():
    """The I/O layer reports the fallbacks the pipeline warns about: no time -> Scan.time None, no ring -> None."""
    from loglio2_ros.io.pointcloud import pointcloud2_to_scan

    pts = np.random.default_rng(2).normal(size=(50, 3)) * 10
    scan = pointcloud2_to_scan(_cloud(pts, 12.5, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])))
    assert scan.time is None and scan.ring is None
    np.testing.assert_allclose(scan.points, pts.astype(np.float32))
    assert scan.stamp == 12.5


def test_ten_times_the_points(rec, events, baseline):
    """Clouds with 10x the usual points (ten jittered copies) are processed; the pose stays where the clean
    run puts it (the extra points carry the same geometry) and nothing is dropped."""
    rng = np.random.default_rng(3)
    scan_idx = [i for i, e in enumerate(events) if e[0] == "scan"]
    dense = list(events)
    for i in scan_idx[20:23]:
        s = events[i][1]
        reps = 10
        jitter = rng.normal(scale=0.002, size=(reps * len(s.points), 3))
        dense[i] = ("scan", _copy_scan(s, points=np.tile(s.points, (reps, 1)) + jitter,
                                       intensity=np.tile(s.intensity, reps), ring=np.tile(s.ring, reps),
                                       time=np.tile(s.time, reps)))
    pipe, results = run_events(rec, dense)
    assert_finite(results)
    assert len(results) == len(baseline[1])
    d = max(np.linalg.norm(a.p - b.p) for a, b in zip(results, baseline[1]))
    print("10x points: max position difference to the clean run", d)
    assert d < 0.0025  # measured 1.2 mm
    assert pipe.counters["scans_failed"] == 0


# ------------------------------------------------------------------------------------------------ time faults
@pytest.fixture(scope="module")
def clean_bag(rec, tmp_path_factory):
    path = write_bag(tmp_path_factory.mktemp("clean") / "bag", bag_items(rec))
    pipe, results, _, _ = run_pipeline_on_bag(path, _cfg(rec), progress=False)
    return path, pipe, results


def test_bag_run_matches_in_memory_run(rec, clean_bag, baseline):
    """The bag path (float32 clouds) tracks like the in-memory run: the reference of the bag cases below."""
    _, pipe, results = clean_bag
    assert len(results) == len(baseline[1])
    assert pipe.counters.get("bag_messages_skipped", 0) == 0
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.006  # measured 0.0027 m


def _restamped_items(rec, header_shift, time_shift):
    """Clouds with header stamp = scan start + header_shift and point times = offsets + time_shift."""
    items = bag_items(rec)
    lid = rec.params["common.lid_topic"]
    for k, i in enumerate(_scan_items(items, lid)):
        s = rec.scans[k]
        items[i] = (items[i][0], lid, _cloud(s.points, s.stamp + header_shift, time=s.time + time_shift,
                                             ring=s.ring, intensity=s.intensity))
    return items


def _max_pose_diff(a, b):
    assert len(a) == len(b)
    dt = max(abs(x.stamp - y.stamp) for x, y in zip(a, b))
    dp = max(np.linalg.norm(x.p - y.p) for x, y in zip(a, b))
    return dt, dp


def test_header_stamp_at_scan_end_detected_from_point_times(rec, clean_bag, tmp_path):
    """A driver that stamps the header at the sweep end with negative point times (-0.1..0 s): the scan start is
    found from the point times, and the run equals the normally stamped one."""
    bag = write_bag(tmp_path / "end_stamped", _restamped_items(rec, PERIOD, -PERIOD))
    pipe, results, _, _ = run_pipeline_on_bag(bag, _cfg(rec), progress=False)
    dt, dp = _max_pose_diff(results, clean_bag[2])
    print(f"end-stamped header: max |dt| {dt:.2e} s, max |dp| {dp:.2e} m")
    assert dt < 1e-8 and dp < 1e-7  # rounding of the shifted stamps only: measured 1.3e-9 s, 9e-9 m
    assert pipe.counters["resets"] == 0


def test_lidar_time_offset_parameter(rec, clean_bag, tmp_path):
    """Header stamped at the sweep end but point times counted from the start (nothing to detect):
    `common.lidar_time_offset = -0.1` restores the clean run; without it the run is measurably worse."""
    bag = write_bag(tmp_path / "late_header", _restamped_items(rec, PERIOD, 0.0))
    _, fixed, _, _ = run_pipeline_on_bag(bag, _cfg(rec, **{"common.lidar_time_offset": -PERIOD}), progress=False)
    dt, dp = _max_pose_diff(fixed, clean_bag[2])
    assert dt < 1e-8 and dp < 1e-7  # rounding of the shifted stamps only
    _, late, _, _ = run_pipeline_on_bag(bag, _cfg(rec), progress=False)
    ate_clean = ate_of(clean_bag[2], rec.gt)["ate_rmse_m"]
    ate_late = ate_of(late, rec.gt)["ate_rmse_m"]
    print(f"ATE clean {ate_clean:.4f} m, header 0.1 s late without the offset {ate_late:.4f} m")
    assert ate_late > 50 * ate_clean  # measured ratio 111


@pytest.fixture(scope="module")
def looped_run(rec, tmp_path_factory):
    """The bag played twice in a row (bag time goes on, header stamps jump back to the start)."""
    items = bag_items(rec)
    t_end = items[-1][0]
    looped = items + [(t + t_end + 10**9, topic, msg) for t, topic, msg in items]
    bag = write_bag(tmp_path_factory.mktemp("looped") / "bag", looped)
    handler = _ListHandler()
    lg = logging.getLogger("loglio2_ros")
    old_level = lg.level
    lg.setLevel(logging.INFO)
    lg.addHandler(handler)
    try:
        pipe, results, _, _ = run_pipeline_on_bag(bag, _cfg(rec), progress=False)
    finally:
        lg.removeHandler(handler)
        lg.setLevel(old_level)
    return pipe, results, handler.records


class _ListHandler(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records = []

    def emit(self, record):
        self.records.append(record)


def test_looped_bag_resets_once_with_one_log_line(clean_bag, looped_run, rec):
    """One reset, one log line, and the second pass is exactly a fresh run of the recording."""
    pipe, results, records = looped_run
    assert pipe.counters["resets"] == 1
    lines = [r for r in records if "reset" in r.getMessage().lower()]
    assert len(lines) == 1, [r.getMessage() for r in lines]
    n = len(clean_bag[2])
    assert_finite(results)
    k = next(i for i in range(1, len(results)) if results[i].stamp < results[i - 1].stamp)
    first, second = results[:k], results[k:]
    assert len(first) >= n - 1 and len(second) == n
    assert ate_of(second, rec.gt)["ate_rmse_m"] < 0.006  # measured 0.0027 m
    dt, dp = _max_pose_diff(second, clean_bag[2])  # a clean restart: the same run again
    assert dt < 1e-9 and dp < 1e-9


def test_reset_loses_no_pending_scan_silently(clean_bag, looped_run):
    pipe, results, _ = looped_run
    n = len(clean_bag[2])
    k = next(i for i in range(1, len(results)) if results[i].stamp < results[i - 1].stamp)
    lost = n - k
    counted = sum(v for key, v in pipe.counters.items() if "skipped" in key or "dropped" in key)
    assert lost == 0 or counted >= lost


def _poll(pipe):
    poll = getattr(pipe, "poll", None)
    return poll() if poll is not None else []


def test_scan_result_as_soon_as_its_imu_arrives(rec, events):
    """Live latency: once the IMU sample covering a scan's end has been added, the scan's result is out (from
    add_scan, or from `poll()` after add_imu) -- it does not wait for the next scan, 100 ms later."""
    pipe = Pipeline(_cfg(rec))
    out_at = {}  # result stamp -> index of the event after which it came out
    ends = []  # scan end times
    imu_at = []  # (t, event index)
    for k, e in enumerate(events[: len(events) * 2 // 3]):
        if e[0] == "imu":
            pipe.add_imu(e[1], e[2], e[3])
            imu_at.append((e[1], k))
            out = _poll(pipe)
        else:
            out = pipe.add_scan(e[1])
            ends.append(e[1].stamp + float(e[1].time.max()))
        for r in out:
            if r.status != "init":  # held for the static initialisation, out when the initial pose is known
                out_at[round(r.stamp, 6)] = k
    late = []
    imu_t = np.array([t for t, _ in imu_at])
    for t_end in ends:
        if round(t_end, 6) not in out_at:
            continue  # skipped (initialisation) or still waiting at the end of the feed
        j = int(np.searchsorted(imu_t, t_end - 1e-9))
        if j < len(imu_at) and out_at[round(t_end, 6)] > imu_at[j][1]:
            late.append(t_end)
    assert len(out_at) > 14
    assert not late, f"{len(late)} scans waited for the next scan although their IMU had arrived"


def test_truncated_bag_processes_readable_part_and_counts_skipped(rec, clean_bag, tmp_path):
    import shutil

    src = clean_bag[0]
    dst = tmp_path / "truncated"
    shutil.copytree(src, dst)
    mcap = next(dst.glob("*.mcap"))
    size = mcap.stat().st_size
    with open(mcap, "r+b") as f:
        f.truncate(int(size * 0.6))
    pipe, results, _, _ = run_pipeline_on_bag(str(dst), _cfg(rec), progress=False)
    n = len(clean_bag[2])
    print(f"truncated at 60 %: {len(results)}/{n} scans, skipped {pipe.counters['bag_messages_skipped']}")
    assert 0.5 * n < len(results) < 0.7 * n  # measured 0.6 n
    assert pipe.counters["bag_messages_skipped"] > 0
    assert_finite(results)
    dt, dp = _max_pose_diff(results, clean_bag[2][:len(results)])  # the readable part is the same run
    assert dt < 1e-9 and dp < 1e-9


# ------------------------------------------------------------------------------------------------ estimation faults
def test_degenerate_stretch_flagged_covariance_grows_and_recovers(rec, events, baseline):
    """1 s of scans that see only the ground near the car (no walls: x, y and yaw unobservable): no NaN, the
    scans are flagged degenerate and counted in the summary, the horizontal position covariance grows against
    the clean run, and once the walls return the flag clears, the covariance shrinks back and the run tracks."""
    t0, t1 = 2.0, 3.0
    deg = []
    for e in events:
        if e[0] == "scan" and t0 <= e[1].stamp < t1:
            s = e[1]
            r = np.linalg.norm(s.points, axis=1)
            keep = (s.points[:, 2] < -1.3) & (r < 12.0)  # the road surface only
            deg.append(("scan", _copy_scan(s, points=s.points[keep], intensity=s.intensity[keep],
                                           ring=s.ring[keep], time=s.time[keep])))
        else:
            deg.append(e)
    pipe, results = run_events(rec, deg)
    assert_finite(results)
    assert len(results) == len(baseline[1])
    base = {round(r.stamp, 6): r for r in baseline[1]}
    inside = [r for r in results if t0 + 0.1 < r.stamp < t1]
    late = [r for r in results if t1 + 0.3 < r.stamp < t1 + 1.0]
    assert sum(r.degenerate for r in inside) >= 0.8 * len(inside)
    assert not any(r.degenerate for r in late)
    summary = pipe.summary()
    assert summary["counters"]["degenerate_scans"] >= sum(r.degenerate for r in results) > 0
    assert summary["degenerate_scans"] == summary["counters"]["degenerate_scans"]

    def ratio(r):
        return np.trace(r.cov6[:2, :2]) / np.trace(base[round(r.stamp, 6)].cov6[:2, :2])

    grow = ratio(inside[-1])
    back = ratio(late[-1])
    print(f"horizontal position covariance vs clean: end of the stretch x{grow:.1f}, 1 s after x{back:.2f}")
    assert grow > 10.0 and back < 1.1  # measured x21, x1.045
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.007  # measured 0.0034 m


def test_tunnel_no_nan_degeneracy_in_summary_bounded_error():
    """The near-degenerate tunnel: no NaN, most scans flagged and counted in the summary, the aligned error stays
    within 0.3 m."""
    tun = generate("tunnel", seed=2, duration=4.5, lidar="hdl32", n_cols=N_COLS, t_rest=1.0)
    pipe, results = run_events(tun, arrival_events(tun))
    assert_finite(results)
    assert len(results) >= len(tun.scans) - pipe.counters["scans_skipped_init"] - 1
    s = pipe.summary()
    assert s["degenerate_scans"] >= 0.5 * len(results)
    m = ate_of(results, tun.gt)
    print(f"tunnel: {s['degenerate_scans']}/{len(results)} degenerate, ATE {m['ate_rmse_m']:.3f} m, "
          f"max {m['ate_max_m']:.3f} m")
    assert m["ate_max_m"] < 0.3  # measured 0.14 m


def _acc_fault(events, t0, t1, acc):
    return [("imu", e[1], e[2], e[3] + np.asarray(acc)) if e[0] == "imu" and t0 <= e[1] < t1 else e
            for e in events]


@pytest.fixture(scope="module")
def diverged(rec, events):
    """A corrupted IMU: +90 m/s^2 along x (below the saturation limit) from 2.5 s to 3.5 s, in a street whose
    along-track direction the LiDAR barely constrains."""
    handler = _ListHandler()
    lg = logging.getLogger("loglio2_ros")
    lg.addHandler(handler)
    try:
        pipe, results = run_events(rec, _acc_fault(events, 2.5, 3.5, [90.0, 0.0, 0.0]))
    finally:
        lg.removeHandler(handler)
    return pipe, results, handler.records


def test_divergence_guard_resets_with_a_log_line(rec, diverged):
    pipe, results, records = diverged
    cfg = _cfg(rec)
    assert_finite(results)
    assert pipe.counters["divergence_resets"] >= 1
    lines = [r.getMessage() for r in records if "diverged" in r.getMessage() and r.levelno >= logging.WARNING]
    assert lines
    # the reason `ieskf.implausibility` gives, not a fixed text: here the velocity the +90 m/s^2 fault builds up
    assert all(re.search(r"state diverged at [0-9.]+ \(\|v\| = [0-9.]+ m/s > 50\)", m) for m in lines), lines
    assert all(np.linalg.norm(r.v) <= cfg.odometry.max_velocity for r in results)  # nothing absurd published
    assert any(r.stamp > 3.5 for r in results)  # and it keeps publishing


def test_non_finite_covariance_resets_with_its_reason(rec, events, monkeypatch, caplog):
    """A covariance gone non-finite in the update (the state itself plausible) is a divergence too: reset, and the
    log line says why."""
    import loglio2_ros.core.estimator as odo

    real = odo.ieskf.iterated_update
    calls = {"n": 0}

    def poisoned(state, P, *a, **kw):
        x, P_post, info = real(state, P, *a, **kw)
        calls["n"] += 1
        if calls["n"] == 20:
            P_post = P_post.copy()
            P_post[7, 7] = np.nan
        return x, P_post, info

    monkeypatch.setattr(odo.ieskf, "iterated_update", poisoned)
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        pipe, results = run_events(rec, events)
    assert pipe.counters["divergence_resets"] == 1
    assert len(warnings_matching(caplog, "state diverged")) == 1
    assert warnings_matching(caplog, "(non-finite covariance)")
    assert_finite(results)


def test_after_a_divergence_reset_the_odometry_tracks_again(rec, diverged):
    """Once the IMU is sane again (from 3.5 s), the re-initialised odometry follows the motion: it must not
    re-initialise from the corrupted batch (gravity direction and accelerometer scale from a 9 g mean)."""
    _, results, _ = diverged
    after = [r for r in results if r.stamp > 3.7]
    assert len(after) >= 6
    m = ate_of(after, rec.gt)
    gt_t, gt_p = rec.gt[0], rec.gt[1]
    d_gt = np.linalg.norm(gt_p[np.searchsorted(gt_t, after[-1].stamp)] - gt_p[np.searchsorted(gt_t, after[0].stamp)])
    d_est = np.linalg.norm(after[-1].p - after[0].p)
    print(f"after the reset: ATE {m['ate_rmse_m']:.3f} m, travelled {d_est:.2f} m (truth {d_gt:.2f} m)")
    assert m["ate_rmse_m"] < 0.5
    assert abs(d_est - d_gt) < 0.15 * d_gt  # measured 0.06 d_gt


# ------------------------------------------------------------------------------------------------ long runs
def test_map_pruned_to_det_range_while_moving(rec, events, baseline):
    """With a small `mapping.det_range` the map holds only what is near the robot: every plane lies within
    det_range (+ the lazy prune step and a voxel diagonal) of the current position, far voxels were pruned, and
    the map is a fraction of the unpruned one."""
    det = 12.0
    cfg = _cfg(rec, **{"mapping.det_range": det})
    pipe = Pipeline(cfg)
    roots, worst = [], 0.0
    vm = None
    for e in events:  # the map after each scan against the pose of that scan
        if e[0] == "imu":
            pipe.add_imu(e[1], e[2], e[3])
            continue
        for r in pipe.poll() + pipe.add_scan(e[1]):
            vm = pipe.voxel_map
            centers = vm.export_planes(changed_only=False)["center"]
            if len(centers):
                worst = max(worst, float(np.linalg.norm(centers - r.p, axis=1).max()) - det)
            roots.append(vm.stats()["roots"])
    bound = vm.prune_step + cfg.mapping.voxel_size * math.sqrt(3) + np.linalg.norm(cfg.extrinsic[1])
    st = vm.stats()
    print(f"planes beyond det_range by at most {worst:.2f} m (bound {bound:.2f}); roots {st['roots']} vs unpruned "
          f"{baseline[0].voxel_map.stats()['roots']}, pruned {st['pruned_roots']}")
    assert worst <= bound
    assert st["pruned_roots"] > 0
    assert st["roots"] < 0.2 * baseline[0].voxel_map.stats()["roots"]  # measured 0.08
    assert max(roots[len(roots) // 2:]) < 1.2 * max(roots[: len(roots) // 2])  # no growth with distance


# ------------------------------------------------------------------------------------------------ config
def _violations():
    """(key, value, allowed-text) for every parameter that has a range/choice check: a value it must refuse."""
    from loglio2_ros.core import config as C

    out = []
    for g, cls in C.GROUPS.items():
        for f in dataclasses.fields(cls):
            check = f.metadata.get("check")
            if check is None:
                continue
            default = getattr(cls(), f.name)
            if isinstance(default, list):
                cands = [[], [0] * len(default), [1.0] * (len(default) + 1), [2.0] * len(default)]
            elif isinstance(default, str):
                cands = ["bogus"]
            elif isinstance(default, int):
                cands = [-1, 0, 10**9]
            else:
                cands = [-1.0, 0.0, 1e9]
            for v in cands:
                try:
                    msg = check(v)
                except Exception:  # noqa: BLE001 - the check itself cannot take this candidate
                    continue
                if msg:
                    out.append((f"{g}.{f.name}", v, msg))
                    break
    return out


VIOLATIONS = _violations()


def _replay(argv, capsys):
    from loglio2_ros.cli import main

    rc = main(argv)
    err = capsys.readouterr().err
    return rc, [line for line in err.splitlines() if line.startswith("loglio2 ")], err


def test_every_checked_parameter_has_a_violation_case():
    assert len(VIOLATIONS) >= 30


@pytest.mark.parametrize("key,value,allowed", VIOLATIONS, ids=[v[0] for v in VIOLATIONS])
def test_invalid_parameter_refused_via_set(key, value, allowed, clean_bag, capsys):
    import yaml

    rc, lines, err = _replay(["replay", clean_bag[0], "--offline", "--no-progress",
                              "--set", f"{key}={yaml.safe_dump(value, default_flow_style=True).strip()}"], capsys)
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert key in lines[0] and (allowed in lines[0] or "allowed:" in lines[0]), lines[0]


@pytest.mark.parametrize("key,value,expect", [
    ("mapping.voxel_size", -0.5, "> 0"),
    ("mapping.max_layer", 9, "[0, 6]"),
    ("preprocess.lidar_type", "solid_state", "velodyne"),
    ("preprocess.lidar_type", 7, "livox"),
    ("mapping.extrinsic_T", [0.1, 0.2], "3 values"),
    ("mapping.extrinsic_R", [1.0, 0.0, 0.0, 1.0], "9 values"),
    ("mapping.extrinsic_R", [2.0, 0, 0, 0, 1, 0, 0, 0, 1], "rotation"),
    ("mapping.voxel_size", "big", "number"),
    ("odometry.undistort", "maybe", "boolean"),
    ("mapping.voxel_sise", 1.0, "mapping.voxel_size"),  # unknown key: suggests the close one
])
def test_invalid_params_file_refused(key, value, expect, clean_bag, tmp_path, capsys):
    import yaml

    group, name = key.split(".")
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": {group: {name: value}}}}))
    rc, lines, err = _replay(["replay", clean_bag[0], "--offline", "--no-progress", "--params", str(p)], capsys)
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert key in lines[0] and expect in lines[0], lines[0]


@pytest.mark.parametrize("sets", [
    ["mapping.layer_point_size=[1, 1, 1, 1]"],  # the voxel map needs >= 3 points per plane
    ["mapping.layer_point_size=[50, 50, 50, 50]", "mapping.max_points_size=20"],
    ["preprocess.blind=5.0", "preprocess.max_range=4.0"],
])
def test_inconsistent_parameters_refused_at_start(sets, clean_bag, capsys):
    """Combinations the components would reject later are refused at start, as one line naming the key."""
    argv = ["replay", clean_bag[0], "--offline", "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    rc, lines, err = _replay(argv, capsys)
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert any(s.split("=")[0] in lines[0] for s in sets), lines[0]


# ------------------------------------------------------------------------------------------------ longrun bench
def test_longrun_buckets_against_brute_force():
    """`bench longrun` statistics: per-bucket mean/p95/last against a direct loop over the samples."""
    from loglio2_ros.bench.longrun import bucketize, ratios

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 250, 700))
    ms = rng.gamma(3.0, 10.0, t.size)
    rss = 100 + np.cumsum(rng.uniform(0, 0.1, t.size))
    roots = rng.integers(0, 1000, t.size)
    b = bucketize(t, ms, rss, 60.0, extra={"roots": roots})
    assert [x["start_s"] for x in b] == [0.0, 60.0, 120.0, 180.0, 240.0]
    for x in b:
        sel = [i for i in range(t.size) if x["start_s"] <= t[i] < x["start_s"] + 60.0]
        assert x["n"] == len(sel)
        assert math.isclose(x["scan_ms_mean"], sum(ms[i] for i in sel) / len(sel), rel_tol=1e-12)
        srt = sorted(ms[i] for i in sel)
        pos = 0.95 * (len(srt) - 1)  # linear interpolation between order statistics
        lo = int(math.floor(pos))
        p95 = srt[lo] + (srt[min(lo + 1, len(srt) - 1)] - srt[lo]) * (pos - lo)
        assert math.isclose(x["scan_ms_p95"], p95, rel_tol=1e-12)
        assert x["rss_mb"] == rss[sel[-1]] and x["roots"] == roots[sel[-1]]
    r = ratios(b, "scan_ms_mean")
    assert math.isclose(r["last_over_first"], b[-1]["scan_ms_mean"] / b[0]["scan_ms_mean"])
    assert math.isclose(r["last_over_second"], b[-1]["scan_ms_mean"] / b[1]["scan_ms_mean"])
    assert ratios(b[:1], "rss_mb") == {"last_over_first": None, "last_over_second": None}


def test_longrun_short_run_end_to_end():
    """A 3 s lazily simulated run at 600 columns: every scan processed, buckets cover all results, the
    estimate tracks the campus loop."""
    from loglio2_ros.bench.longrun import run_longrun

    res = run_longrun(duration=3.0, n_cols=N_COLS, bucket_s=1.0, progress=False)
    assert res["scans_processed"] >= res["scans"] - res["counters"].get("scans_skipped_init", 0) - 1
    assert sum(b["n"] for b in res["buckets"]) + res["scans_untimed"] == res["scans_processed"]
    assert res["scans_untimed"] <= res["counters"].get("scans_init_wait", 0)  # only scans held for the init
    assert all(b["rss_mb"] > 10 and b["scan_ms_mean"] > 0 for b in res["buckets"])
    assert res["ate"]["ate_rmse_m"] < 0.005  # measured 0.0024 m


def test_nothing_outlives_a_run(rec, events):
    """After a run, dropping the pipeline frees it and its map (no module-level registry or cache holds them),
    so repeated runs in one process do not accumulate state."""
    import gc
    import weakref

    pipe = Pipeline(_cfg(rec))
    results = feed(pipe, events[: len(events) // 3])
    assert results
    refs = [weakref.ref(pipe), weakref.ref(pipe.voxel_map)]
    del pipe, results
    gc.collect()
    assert all(r() is None for r in refs)


def test_offline_runner_does_not_hoard_clouds(clean_bag):
    """The offline runner keeps what the outputs need (poses, timings, flags), not every registered cloud:
    240 kB per hdl32 scan would be 1.4 GB per 10 minutes of bag (the node strips them the same way)."""
    _, _, results = clean_bag
    kept = sum(r.points_world.nbytes + r.points_world_dense.nbytes for r in results)
    assert kept <= 1024 * len(results), f"{kept / len(results) / 1e3:.0f} kB of clouds kept per scan"
    assert all(r.p.shape == (3,) and r.quat.shape == (4,) and r.timings_ms for r in results)
