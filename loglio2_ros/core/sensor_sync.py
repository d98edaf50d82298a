"""Sensor synchronisation ahead of the estimator (paper Fig. 3, the IMU and LiDAR buffers of the input side).

Pure bookkeeping on stamps (numpy only, no numba): scans and IMU samples are buffered, checked and ordered, and a
scan is handed out once the IMU covers it (or has been waited for long enough), with the IMU up to its end taken
by the caller. Faults of the input are decided here and counted in the shared counters:

- IMU: non-finite samples, duplicates / out-of-order stamps, saturated samples dropped; a stamp more than
  SCAN_REORDER_TOLERANCE behind the newest one is a looped recording (the caller resets).
- scans: non-finite stamps; a scan more than SCAN_REORDER_TOLERANCE behind the newest one is a loop (reset);
  a late scan is sorted in or dropped; a second copy of a scan is dropped; a scan far ahead of the IMU is a
  glitched stamp or, when scans keep their spacing, an IMU outage (the scans then go out without IMU).
"""
from __future__ import annotations

import collections
import logging
from typing import Callable, Deque, Optional

import numpy as np

from loglio2_ros.core.measurements import ImuSamples, Scan

log = logging.getLogger("loglio2_ros.odometry")

# a scan (or IMU sample) older than the newest one by less than this (s) is late, e.g. reordered by best-effort
# QoS; by more, the recording looped (reset)
SCAN_REORDER_TOLERANCE = 1.0
# stamps within this (s) of a buffered scan's are the same scan received twice
DUPLICATE_STAMP = 1e-3
# scans ahead of the IMU by more than the horizon and of the last scan accepted: the first FUTURE_RUN_OUTAGE - 1
# of a run spaced like scans are glitched stamps, the next makes it an IMU outage (a LiDAR gap during the outage,
# a clock step forward)
FUTURE_RUN_OUTAGE = 3

# `SensorSync.add_scan` verdicts
QUEUED, DROPPED, LOOPED = "queued", "dropped", "looped"


def scan_span(scan: Scan, without_time: float = 0.0) -> float:
    """Seconds from the scan stamp to its last finite point time (`without_time` without a time field: the
    sweep period when the pre-processing recovers the times from the azimuth, 0 for a deskewed cloud)."""
    if scan.time is None or len(scan.time) == 0:
        return float(without_time)
    t = scan.time[np.isfinite(scan.time)]
    return float(max(t.max(), 0.0)) if t.size else 0.0


class SensorSync:
    """Buffers of one run (a reset starts a new one).

    imu_wait: how long (s of sensor time) a scan waits for IMU past its end; scan_rate (Hz): the scan spacing;
    span_without_time (s): how far past its stamp a scan without a time field ends (`scan_span`);
    max_gyro (rad/s), max_acc (m/s^2, after the caller's unit scale): saturation limits per axis.
    counters: the pipeline's counter (shared); warn_once(key, msg, *args): its once-per-run warning.
    """

    def __init__(self, imu_wait: float, scan_rate: float, max_gyro: float, max_acc: float,
                 counters: collections.Counter, warn_once: Callable[..., None], span_without_time: float = 0.0):
        self.imu_wait = float(imu_wait)
        self.span_without_time = float(span_without_time)
        self.horizon = self.imu_wait + 2.0 / float(scan_rate)  # a scan this far ahead of the IMU: glitch or outage
        self.max_gyro, self.max_acc = float(max_gyro), float(max_acc)
        self.counters = counters
        self._warn_once = warn_once
        self._imu_t: Deque[float] = collections.deque()
        self._imu_g: Deque[np.ndarray] = collections.deque()
        self._imu_a: Deque[np.ndarray] = collections.deque()
        self._scans: Deque[Scan] = collections.deque()
        self.last_imu_t = -np.inf
        self._last_scan_stamp = -np.inf  # newest scan stamp buffered
        self._last_taken_stamp = -np.inf  # newest scan stamp handed out
        self._future_stamp = None  # stamp of the last scan dropped as a glitched future stamp
        self._future_run = 0  # consecutive such drops spaced like scans
        self._outage_since = None  # newest IMU stamp when an IMU outage was declared (None: no outage)
        self._outage_scans = 0  # scans of the current outage
        self._outage_until = -np.inf  # stamp of the first IMU sample after the last outage

    def __len__(self) -> int:
        """Scans buffered."""
        return len(self._scans)

    @property
    def n_imu(self) -> int:
        """IMU samples buffered."""
        return len(self._imu_t)

    def in_outage(self, t: float) -> bool:
        """Is `t` inside an IMU outage (or before the first sample after the last one)?"""
        return self._outage_since is not None or t < self._outage_until

    def scan_covered(self) -> bool:
        """Has the IMU reached the oldest buffered scan's stamp (worth a `next_scan` after new IMU)?"""
        return bool(self._scans) and self.last_imu_t >= self._scans[0].stamp

    # ------------------------------------------------------------------ IMU
    def add_imu(self, t: float, gyro: np.ndarray, acc: np.ndarray, acc_scale: float) -> Optional[str]:
        """Buffer one sample (gyro, acc (3,) float). -> None, or the reason for a reset (stamp looped back);
        the caller resets and offers the sample to the new run."""
        if not (np.isfinite(t) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(acc))):
            self.counters["imu_dropped_nan"] += 1
            self._warn_once("imu_nan", "IMU sample with NaN/inf dropped (counted in imu_dropped_nan)")
            return None
        if t <= self.last_imu_t:
            if t < self.last_imu_t - SCAN_REORDER_TOLERANCE:
                return f"IMU stamp jumped backwards by {self.last_imu_t - t:.3f} s"
            self.counters["imu_dropped_out_of_order"] += 1
            self._warn_once("imu_order", "duplicate or out-of-order IMU stamp dropped "
                                         "(counted in imu_dropped_out_of_order)")
            return None
        if np.max(np.abs(gyro)) > self.max_gyro or np.max(np.abs(acc)) * acc_scale > self.max_acc:
            self.counters["imu_dropped_saturated"] += 1
            self._warn_once("imu_sat", "saturated IMU sample dropped (|omega| > odometry.max_gyro = %.1f rad/s or "
                                       "|acc| > odometry.max_acc = %.1f m/s^2; counted in imu_dropped_saturated)",
                            self.max_gyro, self.max_acc)
            return None
        if self._outage_since is not None and t >= self._last_scan_stamp - self.horizon:
            # back when it has caught up with the scans (an IMU lagging by more than the wait stays an outage)
            log.warning("IMU back at %.3f after an outage of %.2f s: %d scans arrived meanwhile (processed without "
                        "IMU, counted in scans_imu_outage)", t, t - self._outage_since, self._outage_scans)
            self._outage_since = None
            self._outage_until = t
        self._imu_t.append(t)
        self._imu_g.append(gyro)
        self._imu_a.append(acc)
        self.last_imu_t = t
        return None

    def take_imu(self, t_end: float) -> ImuSamples:
        """IMU samples up to t_end (inclusive), removed from the buffer."""
        ts, gs, accs = [], [], []
        while self._imu_t and self._imu_t[0] <= t_end:
            ts.append(self._imu_t.popleft())
            gs.append(self._imu_g.popleft())
            accs.append(self._imu_a.popleft())
        if not ts:
            return ImuSamples.empty()
        return ImuSamples(np.asarray(ts), np.asarray(gs), np.asarray(accs))

    # ------------------------------------------------------------------ scans
    def add_scan(self, scan: Scan, t_state: Optional[float]) -> tuple:
        """Judge a scan by its stamp; t_state: the estimator's current time (None before initialisation).

        -> (QUEUED, None) | (DROPPED, None) | (LOOPED, reason): a loop is the caller's reset, after which it
        offers the scan to the new run. In this order:
        - not finite: dropped (scans_skipped_bad_stamp).
        - older than the newest scan by more than SCAN_REORDER_TOLERANCE: LOOPED.
        - older by less (late): a copy of a buffered scan is dropped (scans_dropped_duplicate); else sorted in
          when it ends after the last scan handed out (scans_reordered), else dropped (scans_dropped_out_of_order).
        - within DUPLICATE_STAMP of the newest scan: a second copy, dropped (scans_dropped_duplicate).
        - more than `horizon` ahead of the newest IMU sample and of the last scan accepted: a glitched stamp,
          dropped (scans_skipped_future_stamp), unless it is the FUTURE_RUN_OUTAGE-th of a run of such scans
          spaced like scans. Scans keeping their spacing mean the IMU went quiet: an IMU outage (imu_outages,
          scans_imu_outage); they are queued and, after `imu_wait`, handed out without IMU.
        One warning per kind, then counted.
        """
        stamp = float(scan.stamp)
        if not np.isfinite(stamp):
            self.counters["scans_skipped_bad_stamp"] += 1
            self._warn_once("bad_stamp", "scan with a non-finite stamp (%s) dropped (counted in "
                                         "scans_skipped_bad_stamp)", stamp)
            return DROPPED, None
        back = self._last_scan_stamp - stamp
        if back > SCAN_REORDER_TOLERANCE:
            return LOOPED, f"LiDAR stamp jumped backwards by {back:.3f} s (looped bag?)"
        if back > DUPLICATE_STAMP:
            return self._add_late_scan(scan, stamp, back, t_state)
        if back >= -DUPLICATE_STAMP:  # the newest scan again
            return self._drop_duplicate(stamp)
        horizon = self.horizon
        if np.isfinite(self.last_imu_t) and stamp > self.last_imu_t + horizon:
            # spaced like the scans accepted before it: the IMU is quiet, not the stamp. Only before any scan was
            # accepted (an IMU lagging from the start) the last scan dropped here stands in for them; two glitched
            # stamps in a row must not pass as an outage (the next good scan would look like a loop).
            prev = self._last_scan_stamp
            if self._future_stamp is not None and (not np.isfinite(prev)
                                                   or self._future_run >= FUTURE_RUN_OUTAGE - 1):
                prev = max(prev, self._future_stamp)
            if not (stamp - prev <= horizon):
                spaced = self._future_stamp is not None and 0.0 < stamp - self._future_stamp <= horizon
                self._future_run = self._future_run + 1 if spaced else 1
                # queuing it would push the scans before it out without IMU and make the next good scan look
                # like a loop
                self._future_stamp = stamp
                self.counters["scans_skipped_future_stamp"] += 1
                self._warn_once("future", "scan stamped %.3f s ahead of the newest IMU sample (and %.3f s after the "
                                          "previous scan) dropped (counted in scans_skipped_future_stamp)",
                                stamp - self.last_imu_t, stamp - self._last_scan_stamp)
                return DROPPED, None
            if self._outage_since is None:
                self._outage_since = self.last_imu_t
                self._outage_scans = 0
                self.counters["imu_outages"] += 1
                log.warning("IMU outage: the newest IMU sample (%.3f) is %.2f s older than the scan at %.3f while "
                            "scans keep arriving; scans are processed without IMU (last sample held, P inflated) "
                            "until it is back (counted in scans_imu_outage)", self.last_imu_t,
                            stamp - self.last_imu_t, stamp)
            self._outage_scans += 1
            self.counters["scans_imu_outage"] += 1
        self._future_stamp = None
        self._future_run = 0
        self._last_scan_stamp = stamp
        self._scans.append(scan)
        return QUEUED, None

    def _drop_duplicate(self, stamp: float) -> tuple:
        self.counters["scans_dropped_duplicate"] += 1
        self._warn_once("scan_dup", "scan stamped %.6f received twice: the copy is dropped (counted in "
                                    "scans_dropped_duplicate)", stamp)
        return DROPPED, None

    def _add_late_scan(self, scan: Scan, stamp: float, back: float, t_state: Optional[float]) -> tuple:
        if any(abs(s.stamp - stamp) <= DUPLICATE_STAMP for s in self._scans):
            return self._drop_duplicate(stamp)
        end_guess = stamp + scan_span(scan, self.span_without_time)
        t_last = t_state if t_state is not None else -np.inf
        if stamp <= self._last_taken_stamp + DUPLICATE_STAMP or end_guess <= t_last:
            self.counters["scans_dropped_out_of_order"] += 1
            self._warn_once("scan_order", "scan arriving %.3f s out of order, after a newer scan was processed, "
                                          "dropped (counted in scans_dropped_out_of_order)", back)
            return DROPPED, None
        self.counters["scans_reordered"] += 1
        self._warn_once("scan_reorder", "scan arriving %.3f s out of order sorted into the buffer (counted in "
                                        "scans_reordered)", back)
        i = len(self._scans)
        while i > 0 and self._scans[i - 1].stamp > stamp:
            i -= 1
        self._scans.insert(i, scan)
        return QUEUED, None

    def next_scan(self, final: bool) -> Optional[Scan]:
        """The oldest buffered scan once the IMU covers its end, or the newest scan is `imu_wait` past it, or at
        the end of data (final); None otherwise. A scan handed out before the IMU covers it is counted in
        scans_imu_late."""
        if not self._scans:
            return None
        scan = self._scans[0]
        end_guess = scan.stamp + scan_span(scan, self.span_without_time)
        covered = self.last_imu_t >= end_guess
        waited_out = self._scans[-1].stamp - end_guess > self.imu_wait
        if not (covered or waited_out or final):
            return None
        self._scans.popleft()
        self._last_taken_stamp = max(self._last_taken_stamp, float(scan.stamp))
        if not covered:
            self.counters["scans_imu_late"] += 1
            self._warn_once("imu_late", "scan processed without IMU up to its end (IMU late or missing; "
                                        "counted in scans_imu_late)")
        return scan
