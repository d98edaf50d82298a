"""The sensor-sync stage alone: stamps in, verdicts and scans out, counters; no numba, no estimator."""
import collections
import subprocess
import sys

import numpy as np

from loglio2_ros.core import sensor_sync as ss
from loglio2_ros.core.measurements import Scan


def _sync(imu_wait=0.5, rate=10.0):
    warned = []
    c = collections.Counter()
    s = ss.SensorSync(imu_wait, rate, max_gyro=10.0, max_acc=100.0, counters=c,
                      warn_once=lambda key, *a: warned.append(key))
    return s, c, warned


def _scan(stamp, span=0.1):
    return Scan(stamp=stamp, points=np.zeros((10, 3)), time=np.linspace(0.0, span, 10))


def _imu(s, t0, t1, rate=200.0):
    for t in np.arange(t0, t1 + 1e-9, 1.0 / rate):
        assert s.add_imu(float(t), np.zeros(3), np.array([0.0, 0.0, 9.81]), 1.0) is None


def test_importing_the_stage_compiles_nothing():
    code = ("import sys\nimport loglio2_ros.core.sensor_sync\n"
            "print('numba' in sys.modules, 'loglio2_ros.core.ieskf' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_scans_wait_for_the_imu_and_go_out_in_order():
    s, c, _ = _sync()
    _imu(s, 0.0, 0.15)
    for t in (0.0, 0.1, 0.2):
        assert s.add_scan(_scan(t), None) == (ss.QUEUED, None)
    assert s.next_scan(False).stamp == 0.0  # covered: 0.0 + 0.1 <= 0.15
    assert s.next_scan(False) is None  # 0.1 + 0.1 > 0.15 and not waited out
    assert s.take_imu(0.1).t.shape[0] == 21 and s.n_imu == 10  # samples 0.000 ... 0.100 inclusive
    _imu(s, 0.155, 0.4)
    assert [s.next_scan(False).stamp for _ in range(2)] == [0.1, 0.2]
    assert len(s) == 0 and c["scans_imu_late"] == 0


def test_late_scans_are_sorted_in_or_dropped_and_copies_dropped():
    s, c, warned = _sync()
    _imu(s, 0.0, 0.05)
    assert s.add_scan(_scan(0.2), None)[0] == ss.QUEUED
    assert s.add_scan(_scan(0.1), None)[0] == ss.QUEUED  # late, nothing newer handed out: sorted in
    assert s.add_scan(_scan(0.1005), None)[0] == ss.DROPPED  # a copy of a buffered one
    assert s.add_scan(_scan(0.2), None)[0] == ss.DROPPED  # the newest again
    _imu(s, 0.055, 0.35)
    assert [s.next_scan(False).stamp for _ in range(2)] == [0.1, 0.2]
    assert s.add_scan(_scan(0.15), 0.3)[0] == ss.DROPPED  # behind what was handed out
    assert (c["scans_reordered"], c["scans_dropped_duplicate"], c["scans_dropped_out_of_order"]) == (1, 2, 1)
    assert {"scan_reorder", "scan_dup", "scan_order"} <= set(warned)


def test_a_loop_asks_for_a_reset_and_bad_stamps_are_dropped():
    s, c, _ = _sync()
    _imu(s, 0.0, 5.0)
    assert s.add_scan(_scan(4.0), None)[0] == ss.QUEUED
    verdict, why = s.add_scan(_scan(2.0), None)
    assert verdict == ss.LOOPED and "backwards by 2.000 s" in why
    assert s.add_scan(_scan(float("nan")), None)[0] == ss.DROPPED and c["scans_skipped_bad_stamp"] == 1
    assert "jumped backwards" in s.add_imu(3.0, np.zeros(3), np.zeros(3), 1.0)


def test_imu_faults_are_counted():
    s, c, _ = _sync()
    assert s.add_imu(0.0, np.zeros(3), np.array([0.0, 0.0, 9.8]), 1.0) is None
    s.add_imu(0.0, np.zeros(3), np.zeros(3), 1.0)  # duplicate stamp
    s.add_imu(0.1, np.array([np.nan, 0, 0]), np.zeros(3), 1.0)
    s.add_imu(0.2, np.array([11.0, 0, 0]), np.zeros(3), 1.0)  # above max_gyro
    s.add_imu(0.3, np.zeros(3), np.array([0.0, 0.0, 1.2]), 90.0)  # 108 m/s^2 after the scale: saturated
    assert s.n_imu == 1
    assert (c["imu_dropped_out_of_order"], c["imu_dropped_nan"], c["imu_dropped_saturated"]) == (1, 1, 2)


def test_glitched_future_stamps_then_an_outage():
    """Scans far ahead of the IMU: the first two of a run spaced like scans are glitches, the third an outage;
    outage scans go out without IMU once waited out; the IMU catching up ends the outage."""
    s, c, _ = _sync()
    _imu(s, 0.0, 1.0)
    for t in np.arange(0.0, 0.95, 0.1):
        s.add_scan(_scan(float(t)), None)
    while s.next_scan(False) is not None:
        pass
    assert not s.in_outage(0.9)
    verdicts = [s.add_scan(_scan(t), 0.9)[0] for t in (3.0, 3.1, 3.2, 3.3)]
    assert verdicts == [ss.DROPPED, ss.DROPPED, ss.QUEUED, ss.QUEUED]
    assert c["scans_skipped_future_stamp"] == 2 and c["imu_outages"] == 1 and c["scans_imu_outage"] == 2
    assert s.in_outage(0.9)
    for t in (3.4, 3.5, 3.6, 3.7, 3.8, 3.9):
        s.add_scan(_scan(t), 0.9)
    out = s.next_scan(False)
    assert out.stamp == 3.2 and c["scans_imu_late"] == 1  # waited out: 3.9 - 3.3 > imu_wait
    _imu(s, 3.5, 3.9)
    assert not s.in_outage(3.95) and s.in_outage(3.4)  # before the first sample after the outage


def test_scan_span_ignores_non_finite_times():
    assert ss.scan_span(Scan(0.0, np.zeros((3, 3)), time=np.array([0.0, np.nan, 0.08]))) == 0.08
    assert ss.scan_span(Scan(0.0, np.zeros((3, 3)))) == 0.0


def test_a_scan_without_times_waits_for_the_imu_of_its_whole_sweep():
    """A cloud without a time field whose times the pre-processing recovers ends one sweep after its stamp: it is
    handed out once the IMU reaches stamp + span_without_time, not at its stamp (its end would lack IMU)."""
    import collections

    sync = ss.SensorSync(0.5, 10.0, 35.0, 30.0, collections.Counter(), lambda *a: None, span_without_time=0.1)
    assert ss.scan_span(Scan(0.0, np.zeros((3, 3))), 0.1) == 0.1
    for t in np.arange(0.0, 1.001, 0.01):
        sync.add_imu(float(t), np.zeros(3), np.array([0.0, 0.0, 9.81]), 1.0)
    sync.add_scan(Scan(1.0, np.zeros((10, 3))), None)
    assert sync.next_scan(final=False) is None  # the IMU ends at the stamp
    for t in np.arange(1.01, 1.101, 0.01):
        sync.add_imu(float(t), np.zeros(3), np.array([0.0, 0.0, 9.81]), 1.0)
    scan = sync.next_scan(final=False)
    assert scan is not None and scan.stamp == 1.0 and sync.counters["scans_imu_late"] == 0
