"""The LOG-LIO2 pipeline (paper §VI, Fig. 3) as one object: sensor synchronisation, then the estimator step.

The ROS node and the offline replay both feed the same `Pipeline` (`add_imu`, `add_scan`, `poll`, `flush`), so
they give the same trajectory. Stages hand values forward:
  `sensor_sync.SensorSync`   buffers, orders and checks scans and IMU samples (pure bookkeeping) and hands out a
                             scan once the IMU covers it, with the IMU up to its end;
  `estimator.Estimator`      `prepare(scan)` pre-processes, `step(scan, imu) -> ScanResult` initialises or
                             propagates, undistorts, runs the iterated update against the voxel map and updates it.
A loop in the stamps or a diverged state resets both (`reset`). Modes reproduce the paper's ablation
(Table I/II):
  loglio2  full point model (range, bearing, incidence, roughness) + LUFA plane covariance
  log2i    full point model, rigorous plane covariance (LOG2-i)
  pvlio    range + bearing only, rigorous plane covariance (PV-LIO / VoxelMap)
"""
from __future__ import annotations

import collections
import logging
from typing import Deque, Dict, List, Optional

import numpy as np

from loglio2_ros.core import sensor_sync
from loglio2_ros.core.config import Config
from loglio2_ros.core.estimator import STAGES, Divergence, Estimator, ScanResult
from loglio2_ros.core.measurements import ImuSamples, Scan

__all__ = ["Pipeline", "ScanResult", "STAGES", "STANDARD_COUNTERS"]

log = logging.getLogger("loglio2_ros.odometry")

TIMING_WINDOW = 36000  # scans (an hour at 10 Hz) kept for the timing statistics
# always in the summary, zero or not, so "0 dropped" reads differently from "not tracked"
STANDARD_COUNTERS = ("nan_points", "blind_points", "far_points", "points_beyond_det_range", "scans_skipped_empty",
                     "scans_skipped_init", "scans_init_wait", "scans_skipped_future_stamp", "scans_skipped_bad_stamp", "scans_imu_late",
                     "scans_failed", "scans_dropped_reset", "imu_dropped_nan", "imu_dropped_out_of_order",
                     "imu_dropped_saturated", "imu_gaps", "resets", "divergence_resets", "degenerate_scans",
                     "no_effective_points", "bag_messages_skipped", "zero_velocity_updates", "axis_feature_rows",
                     "axis_feature_points", "scans_dropped_out_of_order", "scans_dropped_duplicate",
                     "scans_reordered", "imu_outages", "scans_imu_outage", "normal_points", "kept",
                     "derived_rings", "derived_times", "no_time_scans", "noise_tag_points", "ring_fals_unstructured")


class Pipeline:
    """LiDAR-inertial odometry on arrays. See the module docstring."""

    def __init__(self, config: Optional[Config] = None):
        self.cfg = config or Config()
        self.mode = self.cfg.odometry.mode
        self.counters: collections.Counter = collections.Counter()
        # per-stage ms of the last TIMING_WINDOW scans (bounded: a node runs for days)
        self.timings: Dict[str, Deque[float]] = {s: collections.deque(maxlen=TIMING_WINDOW) for s in STAGES}
        self._warned: set = set()
        self.scans_received = 0
        self.scans_processed = 0
        self._ready: List[ScanResult] = []  # finished while resetting; handed out by the next call
        self._new_run()

    def _new_run(self) -> None:
        o = self.cfg.odometry
        pp = self.cfg.preprocess
        # a cloud without a time field whose times the pre-processing recovers ends one sweep after its stamp
        recovered_span = 1.0 / pp.scan_rate if pp.time_from_azimuth and not pp.deskewed else 0.0
        self.sync = sensor_sync.SensorSync(o.imu_wait, pp.scan_rate, o.max_gyro, o.max_acc, self.counters,
                                           self._warn_once, span_without_time=recovered_span)
        self.estimator = Estimator(self.cfg, self.counters, self._warn_once)

    # the estimator's current values (None before initialisation)
    @property
    def state(self):
        return self.estimator.state

    @property
    def P(self):
        return self.estimator.P

    @property
    def voxel_map(self):
        return self.estimator.voxel_map

    def reset(self, reason: str, finish_pending: bool = True) -> None:
        """Clear filter, map and buffers (e.g. the bag looped); counted and logged once per event.

        Scans still waiting are first finished with the IMU of their own epoch (their results come with the
        next `poll`/`add_scan`/`flush`), unless the state is not to be trusted (divergence): then they are
        dropped and counted in scans_dropped_reset.
        """
        log.warning("resetting odometry: %s", reason)
        self.counters["resets"] += 1
        if finish_pending and self.state is not None:
            self._ready.extend(self._drain(final=True))
        else:
            self.counters["scans_dropped_reset"] += len(self.sync)
        self._new_run()

    def _take_ready(self) -> List[ScanResult]:
        out, self._ready = self._ready, []
        return out

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def poll(self) -> List[ScanResult]:
        """Results of buffered scans whose IMU coverage is complete (call after feeding IMU samples)."""
        out = self._take_ready()
        if self.sync.scan_covered():
            out += self._drain(final=False)
        return out

    def add_imu(self, t: float, gyro, acc) -> None:
        """One IMU sample (s, rad/s, m/s^2 or g); checked and buffered by the sensor sync (`SensorSync.add_imu`)."""
        gyro = np.asarray(gyro, dtype=float).reshape(3)
        acc = np.asarray(acc, dtype=float).reshape(3)
        t = float(t)
        acc_scale = self.estimator.acc_scale if self.state is not None else 1.0  # g-unit IMUs read ~1 before init
        loop = self.sync.add_imu(t, gyro, acc, acc_scale)
        if loop is not None:
            self.reset(loop)
            self.sync.add_imu(t, gyro, acc, 1.0)

    def add_imu_batch(self, imu: ImuSamples) -> None:
        for i in range(len(imu)):
            self.add_imu(imu.t[i], imu.gyro[i], imu.acc[i])

    def add_scan(self, scan: Scan) -> List[ScanResult]:
        """Buffer a scan (judged by `SensorSync.add_scan`; a looped stamp resets); process every buffered scan
        whose IMU coverage is complete."""
        self.scans_received += 1
        verdict, reason = self.sync.add_scan(scan, self.estimator.t_last)
        if verdict == sensor_sync.LOOPED:
            self.reset(reason)
            verdict, _ = self.sync.add_scan(scan, self.estimator.t_last)
        if verdict == sensor_sync.DROPPED:
            return []
        return self._take_ready() + self._drain(final=False)

    def flush(self) -> List[ScanResult]:
        """End of data: process what is left with the IMU that exists."""
        return self._take_ready() + self._drain(final=True)

    def _drain(self, final: bool) -> List[ScanResult]:
        out = []
        while True:
            scan = self.sync.next_scan(final)  # self.sync: a reset while processing starts a new, empty one
            if scan is None:
                return out
            res = self._process_guarded(scan)
            out.extend(self._take_ready())  # e.g. the scans that waited for the initialisation, in order
            if res is not None:
                out.append(res)

    def _process_guarded(self, scan: Scan) -> Optional[ScanResult]:
        try:
            return self.process(scan)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as e:
            self.counters["scans_failed"] += 1
            log.error("scan at %.3f failed and was skipped: %s", scan.stamp, e)
            return None

    def process(self, scan: Scan) -> Optional[ScanResult]:
        """One scan through the estimator step with the buffered IMU up to its end."""
        self.counters["scans"] += 1
        est = self.estimator
        prep = est.prepare(scan)
        if prep is None:  # before taking IMU: a skipped scan leaves the samples to the next one
            return None
        imu = self.sync.take_imu(prep.end)
        gap_expected = est.t_last is not None and self.sync.in_outage(est.t_last)
        res = est.step(prep, imu, gap_expected=gap_expected)
        if isinstance(res, Divergence):
            self.reset(res.reason, finish_pending=False)
            return None
        if res is None:
            return None
        if res.status != "init":
            for k, v in res.timings_ms.items():
                self.timings[k].append(v)
        self.scans_processed += 1
        return res

    def summary(self) -> dict:
        """Scans, per-stage timing (mean/p95 ms), counters (the standard ones always present), map, mode."""
        return {
            "scans": int(self.scans_received),
            "scans_processed": int(self.scans_processed),
            "timing_ms": {stage: _stats(self.timings.get(stage, [])) for stage in STAGES},
            "counters": {k: int(v) for k, v in sorted({**dict.fromkeys(STANDARD_COUNTERS, 0),
                                                       **self.counters}.items())},
            "map": self.voxel_map.stats(),
            "mode": self.mode,
            "degenerate_scans": int(self.counters.get("degenerate_scans", 0)),
            # kept points that got a normal (Ring FALS or neighbour normals), over all scans; None before any point was kept
            "normal_fraction": (float(self.counters["normal_points"]) / self.counters["kept"]
                                if self.counters.get("kept") else None),
        }


def _stats(values: List[float]) -> Dict[str, Optional[float]]:
    if not values:
        return {"mean": None, "p95": None}
    a = np.asarray(values)
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95))}
