"""The LOG-LIO2 pipeline (paper §VI, Fig. 3): pre-processing, IMU propagation and undistortion, iEKF with
uncertainty-weighted point-to-plane residuals, voxel-map update. One object owns a scan's whole trip.

The ROS node and the offline replay both feed the same `Pipeline` (`add_imu`, `add_scan`, `flush`), so
they give the same trajectory. Modes reproduce the paper's ablation (Table I/II):
  loglio2  full point model (range, bearing, incidence, roughness) + LUFA plane covariance
  log2i    full point model, rigorous plane covariance (LOG2-i)
  pvlio    range + bearing only, rigorous plane covariance (PV-LIO / VoxelMap)

Near-degenerate scenes (a tunnel; beyond the paper, which leaves them to the plain iEKF): the iEKF leaves an
axis without information to the IMU prediction (Schmidt update, `ieskf.iterated_update`). Two things give it
back what exists: (1) zero-velocity updates during the initial rest (until the IMU first shows motion), so the
gravity / accelerometer-bias error of the 0.1 s initialisation does not integrate along the axis; (2)
degeneracy-aware point selection: once an update reports a weak axis, the undistorted, not downsampled points
whose Ring FALS normal lies along it go to a small feature map (`_AxisFeatures`, their own local planes: the
faces concerned, e.g. a wall cabinet's end, are thinner than a leaf voxel of the map), and the next scans'
such points are associated with those planes; their rows keep their information along the axis. Measured,
simulated hdl32 tunnel, 60 s, SE(3)-aligned ATE: 34.6 m -> 0.12 m (seed 0), 0.27 m (seed 1), 0.29 m (seed 2).
Scenes without a weak axis never select such points. The axes an update reports weak are passed to the next
one (`hold_axes`): an axis stays weak until its information is WEAK_HOLD_FACTOR times the threshold (the pvlio
model, without the incidence term, puts the tunnel axis just above the threshold in the first seconds of driving).

Input timing (`add_scan`): a scan up to SCAN_REORDER_TOLERANCE late is sorted in or dropped, never a reset; an
IMU that goes quiet while the scans keep coming is an IMU outage, bridged by LiDAR-corrected propagation with
the last sample held (measured, 2 s outage while driving on the 4.5 s street of test_robustness: within 5.5 cm
of the clean run, 2.3 cm once the IMU is back).
"""
from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass, field
from typing import Deque, Dict, List, Optional

import numpy as np
from scipy.spatial import cKDTree

from loglio2_ros.core import ieskf, so3
from loglio2_ros.core import preprocess as pre
from loglio2_ros.core.config import Config
from loglio2_ros.core.imu import ImuInitializer, process_noise, propagate, undistort
from loglio2_ros.core.measurements import ImuSamples, Scan
from loglio2_ros.core.uncertainty import point_covariance, world_covariance
from loglio2_ros.core.voxel_map import VoxelMap

log = logging.getLogger("loglio2_ros.odometry")

TIMING_WINDOW = 36000  # scans (an hour at 10 Hz) kept for the timing statistics
# always in the summary, zero or not, so "0 dropped" reads differently from "not tracked"
STANDARD_COUNTERS = ("nan_points", "blind_points", "far_points", "points_beyond_det_range", "scans_skipped_empty",
                     "scans_skipped_init", "scans_init_wait", "scans_skipped_future_stamp", "scans_skipped_bad_stamp", "scans_imu_late",
                     "scans_failed", "scans_dropped_reset", "imu_dropped_nan", "imu_dropped_out_of_order",
                     "imu_dropped_saturated", "imu_gaps", "resets", "divergence_resets", "degenerate_scans",
                     "no_effective_points", "bag_messages_skipped", "zero_velocity_updates", "axis_feature_rows",
                     "axis_feature_points", "scans_dropped_out_of_order", "scans_dropped_duplicate",
                     "scans_reordered", "imu_outages", "scans_imu_outage")


ZUPT_SIGMA = 0.01  # m/s, zero-velocity pseudo-measurement at the initial rest
ZUPT_MOTION = 0.05  # m, a LiDAR position correction this large in one scan ends the rest (0.5 m/s at 10 Hz)
ZUPT_MAX_DISPLACEMENT = 0.1  # m from the initial position: ends the rest
ZUPT_MAX_S = 10.0  # s after initialisation: the rest ends (bounds the harm when a constant-velocity start fools both)
# degeneracy-aware point selection (see `_AxisFeatures`)
FEATURE_NORMAL_MIN = 0.6  # |n . a| of a point's Ring FALS normal with a weak axis a to be a candidate
FEATURE_RADIUS = 0.5  # m, neighbourhood of a candidate in the feature map
FEATURE_K = 20  # nearest feature-map points examined
FEATURE_MIN_NB = 6  # neighbours (with an agreeing normal) needed for a local plane
FEATURE_NORMAL_AGREE = 0.7  # cosine between neighbour / query normals and the local plane normal
FEATURE_THICKNESS = 0.03  # m, maximum RMS distance of the neighbours from their plane
FEATURE_MAX_POINTS = 20000
FEATURE_MAX_CANDIDATES = 400

# LiDAR stamps: a scan older than the newest one by less than this (s) is late (best-effort QoS reorders), not a
# loop: sorted into the buffer when its predecessors are not processed yet, else dropped and counted. A larger
# backwards step is a looped bag (reset). The IMU has the same tolerance (`add_imu`).
SCAN_REORDER_TOLERANCE = 1.0
# scans ahead of the IMU by more than the horizon and of the last scan accepted: the first two of a run spaced like
# scans are taken for glitched stamps, the third makes it an IMU outage (after a LiDAR gap, or a clock step forward)
FUTURE_RUN_OUTAGE = 3
STAGES = ("preprocess", "undistort", "downsample", "ieskf", "map_update", "total")


@dataclass
class ScanResult:
    stamp: float  # scan end time (s): the time of the pose
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    quat: np.ndarray  # (x, y, z, w)
    # pose covariance over [p, theta], ROS order [x y z rx ry rz]; theta is the body-frame right perturbation
    # R Exp(theta) (core/ieskf.py), so the rotation block is in body axes: `ros/messages.pose_covariance_world`
    # turns it into the odom-frame covariance /Odometry carries
    cov6: np.ndarray
    omega: np.ndarray  # body angular velocity (bias corrected)
    points_world: np.ndarray  # (N, 3) float32, downsampled, registered
    points_world_dense: np.ndarray  # (M, 3) float32, all kept points, registered
    timings_ms: Dict[str, float] = field(default_factory=dict)
    degenerate: bool = False
    n_effective: int = 0
    status: str = "ok"  # ok | init | no_effective_points | reset
    # (N,) float32 aligned with points_world: the mean intensity of each leaf voxel's members
    intensity_world: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # (M,) float32 aligned with points_world_dense: each kept point's own intensity (0 when the cloud has none)
    intensity_world_dense: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))


class _AxisFeatures:
    """World points whose Ring FALS normal faces a weak (degenerate) axis, with local planes fitted on demand.

    In a tunnel the voxel map holds almost no plane facing the axis: the few faces that do (a cabinet's end,
    0.08-0.2 m wide) are thinner than a leaf voxel, which then mixes them with the wall and is no plane. These
    points are kept here at full resolution (not downsampled); a new point is associated with the plane
    through its feature-map neighbours (PCA, checked against their normals and for thickness), and its
    point-to-plane residual constrains the otherwise free axis.
    """

    def __init__(self):
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self._tree = None

    def __len__(self):
        return int(self.points.shape[0])

    def add(self, points_w: np.ndarray, normals_w: np.ndarray, position: np.ndarray, max_range: float) -> None:
        pts = np.vstack([self.points, points_w])
        nrm = np.vstack([self.normals, normals_w])
        d = pts - position
        near = np.einsum("ij,ij->i", d, d) <= max_range ** 2
        pts, nrm = pts[near], nrm[near]
        if pts.shape[0] > FEATURE_MAX_POINTS:  # oldest first out
            pts, nrm = pts[-FEATURE_MAX_POINTS:], nrm[-FEATURE_MAX_POINTS:]
        self.points, self.normals = pts, nrm
        self._tree = None

    def associate(self, q: np.ndarray, nq: np.ndarray):
        """-> (valid (m,), normal (m,3), center (m,3), var (m,)) of the local plane of each query point."""
        m = q.shape[0]
        valid = np.zeros(m, dtype=bool)
        normal = np.zeros((m, 3))
        center = np.zeros((m, 3))
        var = np.zeros(m)
        n_map = len(self)
        if m == 0 or n_map < FEATURE_MIN_NB:
            return valid, normal, center, var
        if self._tree is None:
            self._tree = cKDTree(self.points)
        k = min(FEATURE_K, n_map)
        dist, idx = self._tree.query(q, k=k, distance_upper_bound=FEATURE_RADIUS)
        dist, idx = dist.reshape(m, k), idx.reshape(m, k)
        found = np.isfinite(dist)
        idx_c = np.where(found, idx, 0)
        P = self.points[idx_c]  # (m, k, 3)
        Nn = self.normals[idx_c]
        use = found & (np.einsum("mkj,mj->mk", Nn, nq) > FEATURE_NORMAL_AGREE)
        cnt = use.sum(axis=1)
        ok = cnt >= FEATURE_MIN_NB
        if not ok.any():
            return valid, normal, center, var
        w = use[ok].astype(float)
        Po = P[ok]
        c = np.einsum("mk,mkj->mj", w, Po) / cnt[ok, None]
        D = (Po - c[:, None, :]) * w[:, :, None]
        C = np.einsum("mki,mkj->mij", D, D) / cnt[ok, None, None]
        lam, vec = np.linalg.eigh(C)
        u = vec[:, :, 0]
        nqo = nq[ok]
        s = np.einsum("mj,mj->m", u, nqo)
        u = u * np.where(s < 0, -1.0, 1.0)[:, None]
        good = (np.abs(s) > FEATURE_NORMAL_AGREE) & (lam[:, 0] <= FEATURE_THICKNESS ** 2) & (lam[:, 1] > 4.0 * lam[:, 0])
        rows = np.flatnonzero(ok)[good]
        valid[rows] = True
        normal[rows] = u[good]
        center[rows] = c[good]
        n_nb = cnt[ok][good]
        dq = q[rows] - c[good]
        # centre and normal uncertainty of the fit: lambda_0 / n along u, tilt variance lambda_0 / (n lambda_1)
        var[rows] = lam[good, 0] / n_nb * (1.0 + np.einsum("mj,mj->m", dq, dq) / lam[good, 1])
        return valid, normal, center, var


class Pipeline:
    """LiDAR-inertial odometry on arrays. See the module docstring."""

    def __init__(self, config: Optional[Config] = None):
        self.cfg = cfg = config or Config()
        self._assoc_normals = None
        self.R_LI, self.t_LI = cfg.extrinsic
        self.mode = cfg.odometry.mode
        self.full_model = self.mode in ("loglio2", "log2i")
        self._map_args = dict(
            voxel_size=cfg.mapping.voxel_size, max_layer=cfg.mapping.max_layer,
            layer_point_size=list(cfg.mapping.layer_point_size), plannar_threshold=cfg.mapping.plannar_threshold,
            max_points_size=cfg.mapping.max_points_size, n_min=cfg.cov_incremental.normal_cov_incre_min,
            n_ctn=cfg.cov_incremental.normal_cov_update_interval,
            lambda_threshold=cfg.cov_incremental.lambda_cov_threshold,
            normal_threshold=cfg.cov_incremental.normal_cov_threshold, det_range=cfg.mapping.det_range,
            mode="lufa" if self.mode == "loglio2" else "rigorous")
        nm = cfg.noise_model
        self.Q = process_noise(nm.gyr_cov, nm.acc_cov, nm.b_gyr_cov, nm.b_acc_cov)
        self.counters: collections.Counter = collections.Counter()
        # per-stage ms of the last TIMING_WINDOW scans (bounded: a node runs for days)
        self.timings: Dict[str, Deque[float]] = {s: collections.deque(maxlen=TIMING_WINDOW) for s in STAGES}
        self._warned: set = set()
        self.scans_received = 0
        self.scans_processed = 0
        self._ready: List[ScanResult] = []  # finished while resetting; handed out by the next call
        self._reset_state()
        from loglio2_ros.warmup import start_background_warmup  # cold numba cache: compile the back half on core 2

        start_background_warmup()

    # ------------------------------------------------------------------ buffering / synchronisation
    def _reset_state(self) -> None:
        self.voxel_map = VoxelMap(**self._map_args)
        self._imu_t: Deque[float] = collections.deque()
        self._imu_g: Deque[np.ndarray] = collections.deque()
        self._imu_a: Deque[np.ndarray] = collections.deque()
        self._scans: Deque[Scan] = collections.deque()
        self._last_imu_t = -np.inf
        self._last_scan_stamp = -np.inf  # newest scan stamp buffered
        self._last_taken_stamp = -np.inf  # newest scan stamp taken out of the buffer (processed or consumed)
        self._future_stamp = None  # stamp of the last scan dropped as ahead of the IMU (see `add_scan`)
        self._future_run = 0  # consecutive such drops spaced like scans
        self._outage_since = None  # newest IMU stamp when an IMU outage was declared (None: no outage)
        self._outage_scans = 0  # scans of the current outage
        self._outage_until = -np.inf  # stamp of the first IMU sample after the last outage
        self._initializer = ImuInitializer(min_samples=self.cfg.odometry.init_imu_samples)
        self.state = None
        self.P = None
        self._t_last = None  # time of the current state (last scan end)
        self._last_sample = None  # last IMU sample used (carried into the next propagation)
        self._acc_scale = 1.0
        self._scans_since_init = 0
        self._init_t0 = self._init_t1 = 0.0  # the static initialisation window (see `_init_batch_moving`)
        self._init_gyro_sum = np.zeros(3)
        self._init_acc_sum = np.zeros(3)
        self._init_n = 0
        self._at_rest = True  # from the start until the IMU first shows motion: zero-velocity updates
        self._features = _AxisFeatures()
        self._weak_axes = np.zeros((0, 3))  # world axes the last update found without information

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
            self.counters["scans_dropped_reset"] += len(self._scans)
        self._reset_state()

    def _take_ready(self) -> List[ScanResult]:
        out, self._ready = self._ready, []
        return out

    def poll(self) -> List[ScanResult]:
        """Results of buffered scans whose IMU coverage is now complete (call after feeding IMU samples)."""
        out = self._take_ready()
        if self._scans and self._last_imu_t >= self._scans[0].stamp:
            out += self._drain(final=False)
        return out

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def add_imu(self, t: float, gyro, acc) -> None:
        gyro = np.asarray(gyro, dtype=float).reshape(3)
        acc = np.asarray(acc, dtype=float).reshape(3)
        t = float(t)
        if not (np.isfinite(t) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(acc))):
            self.counters["imu_dropped_nan"] += 1
            self._warn_once("imu_nan", "IMU sample with NaN/inf dropped (counted in imu_dropped_nan)")
            return
        if t <= self._last_imu_t:
            if t < self._last_imu_t - SCAN_REORDER_TOLERANCE:
                self.reset(f"IMU stamp jumped backwards by {self._last_imu_t - t:.3f} s")
            else:
                self.counters["imu_dropped_out_of_order"] += 1
                self._warn_once("imu_order", "duplicate or out-of-order IMU stamp dropped "
                                             "(counted in imu_dropped_out_of_order)")
                return
        acc_scale = self._acc_scale if self.state is not None else 1.0  # g-unit IMUs read ~1 before init
        if (np.max(np.abs(gyro)) > self.cfg.odometry.max_gyro
                or np.max(np.abs(acc)) * acc_scale > self.cfg.odometry.max_acc):
            self.counters["imu_dropped_saturated"] += 1
            self._warn_once("imu_sat", "saturated IMU sample dropped (|omega| > odometry.max_gyro = %.1f rad/s or "
                                       "|acc| > odometry.max_acc = %.1f m/s^2; counted in imu_dropped_saturated)",
                            self.cfg.odometry.max_gyro, self.cfg.odometry.max_acc)
            return
        if self._outage_since is not None and t >= self._last_scan_stamp - self._imu_horizon():
            # back when it has caught up with the scans (an IMU lagging by more than the wait stays an outage)
            log.warning("IMU back at %.3f after an outage of %.2f s: %d scans arrived meanwhile (processed without "
                        "IMU, counted in scans_imu_outage)", t, t - self._outage_since, self._outage_scans)
            self._outage_since = None
            self._outage_until = t
        self._imu_t.append(t)
        self._imu_g.append(gyro)
        self._imu_a.append(acc)
        self._last_imu_t = t

    def add_imu_batch(self, imu: ImuSamples) -> None:
        for i in range(len(imu)):
            self.add_imu(imu.t[i], imu.gyro[i], imu.acc[i])

    def add_scan(self, scan: Scan) -> List[ScanResult]:
        """Buffer a scan; process every buffered scan whose IMU coverage is complete.

        Stamps, in this order:
        - not finite: dropped (scans_skipped_bad_stamp, one warning).
        - older than the newest scan by more than SCAN_REORDER_TOLERANCE: a looped bag, `reset`.
        - older than the newest scan by less (a late scan, e.g. best-effort QoS): a copy of a scan still buffered is
          dropped (scans_dropped_duplicate); else sorted into the buffer when it ends after the last scan taken out
          of it (scans_reordered), else dropped (scans_dropped_out_of_order); one warning each, then counted.
        - within 1 ms of the newest scan: a second copy, dropped (scans_dropped_duplicate): its points would enter
          the update and the map twice. (A driver whose header stamp never changes gets only its first scan in.)
        - more than `odometry.imu_wait` + 2 scan periods ahead of the newest IMU sample: a scan that far ahead of
          the last scan accepted too is a glitched stamp, dropped (scans_skipped_future_stamp), unless it is the
          FUTURE_RUN_OUTAGE-th of a run of such scans spaced like scans (a LiDAR gap during an IMU outage, a
          clock step). Scans that keep their normal spacing mean the IMU has gone quiet: an IMU outage
          (imu_outages, one warning at its start, one when the IMU is back). Outage scans (scans_imu_outage) are
          buffered as usual and, after waiting `odometry.imu_wait` for IMU, processed without it (also counted in
          scans_imu_late): the propagation holds the last IMU sample with the process noise inflated
          (`imu.propagate` gap handling), and the LiDAR
          update corrects the pose scan by scan. The IMU-gap warning is not repeated for each of them.
        """
        self.scans_received += 1
        stamp = float(scan.stamp)
        if not np.isfinite(stamp):
            self.counters["scans_skipped_bad_stamp"] += 1
            self._warn_once("bad_stamp", "scan with a non-finite stamp (%s) dropped (counted in "
                                         "scans_skipped_bad_stamp)", stamp)
            return []
        back = self._last_scan_stamp - stamp
        if back > SCAN_REORDER_TOLERANCE:
            self.reset(f"LiDAR stamp jumped backwards by {back:.3f} s (looped bag?)")
        elif back > 1e-3:
            return self._add_late_scan(scan, stamp, back)
        elif back >= -1e-3:  # the newest scan again
            return self._drop_duplicate(stamp)
        horizon = self._imu_horizon()
        if np.isfinite(self._last_imu_t) and stamp > self._last_imu_t + horizon:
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
                # ahead of the live IMU clock and of the scans: a glitched stamp. Queuing it would push the scans
                # before it out without IMU and make the next good scan look like a loop (a reset).
                self._future_stamp = stamp
                self.counters["scans_skipped_future_stamp"] += 1
                self._warn_once("future", "scan stamped %.3f s ahead of the newest IMU sample (and %.3f s after the "
                                          "previous scan) dropped (counted in scans_skipped_future_stamp)",
                                stamp - self._last_imu_t, stamp - self._last_scan_stamp)
                return []
            if self._outage_since is None:
                self._outage_since = self._last_imu_t
                self._outage_scans = 0
                self.counters["imu_outages"] += 1
                log.warning("IMU outage: the newest IMU sample (%.3f) is %.2f s older than the scan at %.3f while "
                            "scans keep arriving; scans are processed without IMU (last sample held, P inflated) "
                            "until it is back (counted in scans_imu_outage)", self._last_imu_t,
                            stamp - self._last_imu_t, stamp)
            self._outage_scans += 1
            self.counters["scans_imu_outage"] += 1
        self._future_stamp = None
        self._future_run = 0
        self._last_scan_stamp = stamp
        self._scans.append(scan)
        return self._take_ready() + self._drain(final=False)

    def _imu_horizon(self) -> float:
        """How far (s) a scan may be ahead of the newest IMU sample before it is a glitch or an IMU outage."""
        return self.cfg.odometry.imu_wait + 2.0 / self.cfg.preprocess.scan_rate

    def _drop_duplicate(self, stamp: float) -> List[ScanResult]:
        """A second copy of a scan (stamp within 1 ms of the newest or of one buffered): its points would count twice."""
        self.counters["scans_dropped_duplicate"] += 1
        self._warn_once("scan_dup", "scan stamped %.6f received twice: the copy is dropped (counted in "
                                    "scans_dropped_duplicate)", stamp)
        return []

    def _add_late_scan(self, scan: Scan, stamp: float, back: float) -> List[ScanResult]:
        """A scan older than the newest buffered one by less than SCAN_REORDER_TOLERANCE (see `add_scan`)."""
        if any(abs(s.stamp - stamp) <= 1e-3 for s in self._scans):
            return self._drop_duplicate(stamp)
        end_guess = stamp + self._scan_span(scan)
        t_last = self._t_last if self._t_last is not None else -np.inf
        if stamp <= self._last_taken_stamp + 1e-3 or end_guess <= t_last:
            self.counters["scans_dropped_out_of_order"] += 1
            self._warn_once("scan_order", "scan arriving %.3f s out of order, after a newer scan was processed, "
                                          "dropped (counted in scans_dropped_out_of_order)", back)
            return []
        self.counters["scans_reordered"] += 1
        self._warn_once("scan_reorder", "scan arriving %.3f s out of order sorted into the buffer (counted in "
                                        "scans_reordered)", back)
        i = len(self._scans)
        while i > 0 and self._scans[i - 1].stamp > stamp:
            i -= 1
        self._scans.insert(i, scan)
        return self._take_ready() + self._drain(final=False)

    def flush(self) -> List[ScanResult]:
        """End of data: process what is left with the IMU that exists."""
        return self._take_ready() + self._drain(final=True)

    def _drain(self, final: bool) -> List[ScanResult]:
        out = []
        while self._scans:
            scan = self._scans[0]
            end_guess = scan.stamp + self._scan_span(scan)
            newest_scan = self._scans[-1].stamp
            covered = self._last_imu_t >= end_guess
            waited_out = newest_scan - end_guess > self.cfg.odometry.imu_wait
            if not (covered or waited_out or final):
                break
            self._scans.popleft()
            self._last_taken_stamp = max(self._last_taken_stamp, float(scan.stamp))
            if not covered:
                self.counters["scans_imu_late"] += 1
                self._warn_once("imu_late", "scan processed without IMU up to its end (IMU late or missing; "
                                            "counted in scans_imu_late)")
            res = self._process_guarded(scan)
            out.extend(self._take_ready())  # e.g. the scans that waited for the initialisation, in order
            if res is not None:
                out.append(res)
        return out

    def _scan_span(self, scan: Scan) -> float:
        if scan.time is None or len(scan.time) == 0:
            return 0.0
        t = scan.time[np.isfinite(scan.time)]
        return float(max(t.max(), 0.0)) if t.size else 0.0

    def _take_imu(self, t_end: float) -> ImuSamples:
        """IMU samples up to t_end (inclusive); removed from the buffer."""
        ts, gs, accs = [], [], []
        while self._imu_t and self._imu_t[0] <= t_end:
            ts.append(self._imu_t.popleft())
            gs.append(self._imu_g.popleft())
            accs.append(self._imu_a.popleft())
        if not ts:
            return ImuSamples.empty()
        return ImuSamples(np.asarray(ts), np.asarray(gs), np.asarray(accs))

    # ------------------------------------------------------------------ processing
    def _process_guarded(self, scan: Scan) -> Optional[ScanResult]:
        try:
            return self.process(scan)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as e:
            self.counters["scans_failed"] += 1
            log.error("scan at %.3f failed and was skipped: %s", scan.stamp, e)
            return None

    def process(self, scan: Scan) -> Optional[ScanResult]:
        """One scan through the whole graph (IMU must already be buffered up to the scan end)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        timings: Dict[str, float] = {}
        self.counters["scans"] += 1

        # --- pre-processing: fields, blind, decimation, Ring FALS (§VI-A)
        ps = pre.preprocess(scan, blind=cfg.preprocess.blind, point_filter_num=cfg.preprocess.point_filter_num,
                            n_rings=cfg.preprocess.scan_line, n_cols=cfg.preprocess.Horizon_SCAN,
                            compute_normals=cfg.normal.compute_normal, max_range=cfg.preprocess.max_range)
        for k, v in ps.counters.items():
            if k in ("nan_points", "blind_points", "far_points", "bad_ring_points", "filtered_points", "no_normal_points"):
                self.counters[k] += int(v)
        if ps.counters.get("derived_rings"):
            self._warn_once("rings", "cloud has no ring field: rings derived from elevation angles")
        if not ps.has_time and cfg.odometry.undistort:
            self._warn_once("notime", "cloud has no per-point time field: no undistortion")
        if scan.meta.get("time_unit_detected"):
            self._warn_once("time_unit", "preprocess.timestamp_unit forces the per-point times to '%s', but their "
                                         "spread looks like '%s' (set -1 to detect the unit)",
                            scan.meta.get("time_field_unit"), scan.meta["time_unit_detected"])
        scan_start = float(scan.stamp) + float(ps.counters.get("stamp_shift", 0.0))
        scan_end = scan_start + float(ps.scan_duration)
        timings["preprocess"] = (time.perf_counter() - t0) * 1e3
        if len(ps.points) < 5:  # before taking IMU: a skipped scan leaves the samples to the next one
            self.counters["scans_skipped_empty"] += 1
            self._warn_once("empty", "scan with fewer than 5 valid points skipped (counted in scans_skipped_empty)")
            return None
        imu = self._take_imu(scan_end)

        # --- IMU initialisation (static), first map from the first initialised scan
        if self.state is None:
            moving = self._init_batch_moving(imu)
            self._initializer.add(imu)
            if not self._initializer.ready:
                self.counters["scans_skipped_init"] += 1
                return None
            if not (moving or self._init_span() >= cfg.odometry.init_time):
                # at rest: keep averaging (a 0.1 s mean leaves a tilt error of a few mrad that nothing corrects
                # along an unobservable axis, e.g. a tunnel's); the scan has no pose yet and is counted
                self.counters["scans_init_wait"] += 1
                return None
            self.state, self.P, self._acc_scale = self._initializer.initialise()
            self._at_rest = not moving  # a reset is a clean restart: the guards of `_rest_update` end a false rest
            self._rest_origin = (self.state.p.copy(), scan_end)
            self._last_sample = self._initializer.last_sample
            self._t_last = scan_end
            pts_l = ps.points  # at rest: no undistortion needed for the first map
            cov_l = self._lidar_covariance(pts_l, ps.normals, None)
            self._update_map(pts_l, cov_l, ps.normals)
            timings["total"] = (time.perf_counter() - t0) * 1e3
            self.scans_processed += 1
            return self._result(scan_end, pts_l, pts_l, timings, status="init", n_eff=0, degenerate=False,
                                intensity_ds=ps.intensity, intensity_dense=ps.intensity)

        # --- forward propagation (FAST-LIO2 midpoint) and backward undistortion to the scan end
        t1 = time.perf_counter()
        state, P, traj = propagate(
            self.state, self.P, imu, self._t_last, scan_end, self.Q, self._acc_scale,
            last_sample=self._last_sample, max_gap=cfg.odometry.imu_max_gap)
        if traj.gap_s > cfg.odometry.imu_max_gap:
            self.counters["imu_gaps"] += 1
            # an outage's scans (and the first one after it) were announced by the outage's own two log lines
            in_outage = self._outage_since is not None or self._t_last < self._outage_until
            (log.debug if in_outage else log.warning)(
                "IMU gap of %.3f s before the scan at %.3f: propagated with the last sample, P inflated",
                traj.gap_s, scan_end)
        if len(imu):
            self._last_sample = (imu.t[-1], imu.gyro[-1], imu.acc[-1])
        if cfg.odometry.undistort and ps.has_time:
            pts_l = undistort(ps.points, ps.times, scan_start, traj, self.R_LI, self.t_LI)
        else:
            pts_l = ps.points
        timings["undistort"] = (time.perf_counter() - t1) * 1e3

        # --- downsampling and point covariance (§IV)
        t2 = time.perf_counter()
        if cfg.mapping.down_sample_size > 0:
            pts_ds, _, nrm_ds, int_ds = pre.voxel_downsample(  # int_ds: the mean intensity per leaf voxel
                pts_l, ps.times, ps.normals, cfg.mapping.down_sample_size, intensity=ps.intensity)
        else:
            pts_ds, nrm_ds, int_ds = pts_l, ps.normals, ps.intensity
        cov_rb = self._lidar_covariance(pts_ds, None, None)  # range + bearing, eq. (5) without the surface terms
        feat = self._feature_candidates(pts_l, ps.normals, state)
        timings["downsample"] = (time.perf_counter() - t2) * 1e3

        # --- iterated update with re-association every iteration (eqs. 22, 23)
        t3 = time.perf_counter()
        measure = self._make_measurement(pts_ds, nrm_ds, cov_rb, feat)
        p_prior = state.p.copy()
        state, P, info = ieskf.iterated_update(
            state, P, measure, max_iter=cfg.mapping.max_iteration + 1, eps=1e-3, min_effective=5,
            degenerate_ratio=cfg.odometry.degeneracy_threshold, suppress_ratio=cfg.odometry.degeneracy_suppress,
            suppress_align=cfg.odometry.degeneracy_align, hold_axes=self._weak_axes)
        timings["ieskf"] = (time.perf_counter() - t3) * 1e3
        n_eff = int(info.get("effective", 0))
        status = "ok"
        if info.get("skipped"):
            self.counters["no_effective_points"] += 1
            status = "no_effective_points"
            log.warning("no effective points in the scan at %.3f: IMU-only prediction kept", scan_end)
        degenerate = bool(info.get("degenerate", False))
        if degenerate:
            self.counters["degenerate_scans"] += 1
        self.counters["axis_feature_rows"] += int(info.get("n_aligned_rows", 0))
        if self._at_rest:  # after the LiDAR update: a sensor moving smoothly looks static to the IMU, not to the LiDAR
            state, P = self._rest_update(state, P, imu, p_prior, scan_end)

        # --- divergence guard (state and covariance)
        why = ieskf.implausibility(state, max_velocity=cfg.odometry.max_velocity, P=P)
        if why is not None:
            self.counters["divergence_resets"] += 1
            self.reset(f"state diverged at {scan_end:.3f} ({why})", finish_pending=False)
            return None
        self.state, self.P, self._t_last = state, P, scan_end
        self._scans_since_init += 1
        if self._scans_since_init <= 5 and np.linalg.norm(state.v) > 0.5:
            self._warn_once("moving_start", "the sensor was moving at initialisation (|v| = %.2f m/s after %d scans): "
                                            "initialised anyway; the first map is not motion compensated",
                            np.linalg.norm(state.v), self._scans_since_init)

        # --- map update with the updated state (§VI-C)
        t4 = time.perf_counter()
        if status == "ok":
            cov_l = self._lidar_covariance(pts_ds, nrm_ds, self._last_assoc_normals(pts_ds))
            self._update_map(pts_ds, cov_l, nrm_ds)
            if feat is not None:
                R_wl = state.R @ self.R_LI
                self._features.add((feat[0] @ self.R_LI.T + self.t_LI) @ state.R.T + state.p, feat[1] @ R_wl.T,
                                   state.p, cfg.mapping.det_range)
                self.counters["axis_feature_points"] += int(feat[0].shape[0])
        if not info.get("skipped", False):  # a scan without an update keeps the hold (hysteresis) of the last one
            self._weak_axes = np.asarray(info.get("weak_axes", np.zeros((0, 3)))).reshape(-1, 3)
        timings["map_update"] = (time.perf_counter() - t4) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        for k, v in timings.items():
            self.timings[k].append(v)
        self.scans_processed += 1
        return self._result(scan_end, pts_ds, pts_l, timings, status=status, n_eff=n_eff, degenerate=degenerate,
                            intensity_ds=int_ds, intensity_dense=ps.intensity)

    # ------------------------------------------------------------------ helpers of `process`
    def _init_span(self) -> float:
        """Seconds of IMU the initialiser has averaged so far."""
        return (self._init_t1 - self._init_t0) if self._init_n >= 2 else 0.0

    def _init_batch_moving(self, imu: ImuSamples) -> bool:
        """Does this IMU batch show motion against the samples averaged so far? (ends the static window)"""
        if len(imu) == 0:
            return False
        if self._init_n == 0:
            self._init_t0 = float(imu.t[0])
        self._init_t1 = float(imu.t[-1])
        moving = False
        if self._init_n:
            mg = self._init_gyro_sum / self._init_n
            ma = self._init_acc_sum / self._init_n
            dg = np.linalg.norm(imu.gyro.mean(axis=0) - mg)  # batch means: robust to white noise
            da = np.linalg.norm(imu.acc.mean(axis=0) - ma) / max(np.linalg.norm(ma), 1e-9)
            moving = bool(dg > 0.05 or da > 0.02)  # rad/s; ~0.2 m/s^2 of specific-force change
        self._init_gyro_sum += imu.gyro.sum(axis=0)
        self._init_acc_sum += imu.acc.sum(axis=0)
        self._init_n += len(imu)
        return moving

    def _rest_update(self, state, P, imu: ImuSamples, p_prior, t: float):
        """Start-up rest: a v = 0 pseudo-measurement per scan while the sensor has not moved (then never again).

        The initialiser assumes rest; v = 0 turns the integration error of the first 0.1 s gravity estimate into a
        correction of g and b_a. The rest ends for good when the IMU shows motion (`_init_batch_moving` against
        the means of all samples since the start), when the LiDAR corrects the position by more than ZUPT_MOTION
        in one scan or has moved it ZUPT_MAX_DISPLACEMENT from the start (a smooth or constant-velocity start looks
        static to an IMU, not to the LiDAR), and ZUPT_MAX_S after initialisation at the latest (a constant-velocity
        start along a degenerate axis fools both).
        """
        p0, t0 = self._rest_origin
        jump = float(np.linalg.norm(state.p - p_prior))
        why = None
        if len(imu) and self._init_batch_moving(imu):
            why = "the IMU shows motion after %.2f s at rest" % self._init_span()
        elif jump > ZUPT_MOTION:
            why = "LiDAR correction of %.2f m in one scan" % jump
        elif np.linalg.norm(state.p - p0) > ZUPT_MAX_DISPLACEMENT:
            why = "moved %.2f m since initialisation" % np.linalg.norm(state.p - p0)
        elif t - t0 > ZUPT_MAX_S:
            why = "%.0f s since initialisation" % ZUPT_MAX_S
        if why is not None:
            self._at_rest = False
            log.info("%s: zero-velocity updates end", why)
            return state, P
        if len(imu) == 0:
            return state, P
        self.counters["zero_velocity_updates"] += 1
        return ieskf.zero_velocity_update(state, P, ZUPT_SIGMA)

    def _lidar_covariance(self, pts_l: np.ndarray, point_normals: Optional[np.ndarray],
                          plane_normals_l: Optional[np.ndarray]) -> np.ndarray:
        """LiDAR-frame point covariance, eq. (5); surface terms only in the full model and with a plane normal."""
        cfg = self.cfg
        if not self.full_model or plane_normals_l is None:
            return point_covariance(pts_l, cfg.noise_model.ranging_cov, cfg.sigma_omega_rad)
        return point_covariance(pts_l, cfg.noise_model.ranging_cov, cfg.sigma_omega_rad,
                                plane_normals=plane_normals_l, point_normals=point_normals,
                                roughness_eta=cfg.cov_scale.roughness_cov_scale,
                                incident_scale=cfg.cov_scale.incident_cov_scale,
                                incident_max=cfg.cov_scale.incident_cov_max)

    def _world_cov(self, pts_l, cov_l, state, P) -> np.ndarray:
        """World covariance with pose uncertainty (anchors §2.1; LiDAR-frame lever arm)."""
        return world_covariance(pts_l, cov_l, state.R, state.p, self.R_LI, self.t_LI, P[3:6, 3:6], P[0:3, 0:3])

    def _feature_candidates(self, pts_l: np.ndarray, normals_l: np.ndarray, state):
        """Degeneracy-aware point selection: the undistorted, not downsampled points whose Ring FALS normal has
        a large component (>= FEATURE_NORMAL_MIN) along an axis the previous update found without information.
        -> (points_l (k,3), normals_l (k,3), cov_l (k,3,3)) or None (no weak axis: nothing changes)."""
        if self._weak_axes.shape[0] == 0 or normals_l is None or pts_l.shape[0] == 0:
            return None
        n_w = normals_l @ (state.R @ self.R_LI).T
        align = np.abs(n_w @ self._weak_axes.T).max(axis=1)  # NaN normals compare False
        idx = np.flatnonzero(align >= FEATURE_NORMAL_MIN)
        if idx.size == 0:
            return None
        if idx.size > FEATURE_MAX_CANDIDATES:  # the best aligned ones
            idx = idx[np.argsort(-align[idx], kind="stable")[:FEATURE_MAX_CANDIDATES]]
        pts = np.ascontiguousarray(pts_l[idx])
        return pts, np.ascontiguousarray(normals_l[idx]), self._lidar_covariance(pts, None, None)

    def _make_measurement(self, pts_l: np.ndarray, normals_l: np.ndarray, cov_rb: np.ndarray, feat=None):
        """h(x) of the iEKF: associate, residuals z = -n^T(p_w - q) (eq. 22), weights 1/sigma^2 (eq. 23).

        feat (points_l, normals_l, cov_l) of `_feature_candidates`: those points are associated with the local
        planes of the feature map instead, and their rows are flagged as aligned with the weak axes."""
        P_prior = self.P
        vm = self.voxel_map
        R_LI, t_LI = self.R_LI, self.t_LI
        pts_b = pts_l @ R_LI.T + t_LI
        self._assoc_normals = None

        def measure(state):
            R, p = state.R, state.p
            p_w = pts_b @ R.T + p
            cov_w = self._world_cov(pts_l, cov_rb, state, P_prior)  # association gate: pose uncertainty included
            a = vm.associate(p_w, cov_w, sensor_pos=R @ t_LI + p, with_plane_cov=False)
            idx = np.flatnonzero(a.valid)
            n_w = a.normal[idx]
            R_wl = R @ R_LI
            n_l = n_w @ R_wl  # rows: R_wl^T n, the plane normal in the LiDAR frame
            normals_full = np.full_like(pts_l, np.nan)
            normals_full[idx] = n_l
            self._assoc_normals = normals_full
            cov_l = self._lidar_covariance(pts_l[idx], normals_l[idx], n_l)
            # eq. (23): sigma^2 = J Sigma_nq J^T (the plane's share, from the association) + n^T R_wl Sigma_L R_wl^T n
            sigma2 = a.plane_var[idx] + np.einsum("ni,nij,nj->n", n_l, cov_l, n_l)
            sigma2 = np.maximum(sigma2, 1e-12)
            H = ieskf.point_to_plane_jacobian(R, pts_b[idx], n_w)
            z = -a.residual[idx]
            if feat is None or len(self._features) == 0:
                return H, z, 1.0 / sigma2
            Hf, zf, sf = self._feature_rows(state, feat, R_wl, P_prior)
            aligned = np.zeros(z.shape[0] + zf.shape[0], dtype=bool)
            aligned[z.shape[0]:] = True
            return np.vstack([H, Hf]), np.concatenate([z, zf]), 1.0 / np.concatenate([sigma2, sf]), aligned

        return measure

    def _feature_rows(self, state, feat, R_wl, P_prior):
        """Point-to-plane rows of the feature candidates against the feature map's local planes."""
        pts_l, nrm_l, cov_l = feat
        pts_b = pts_l @ self.R_LI.T + self.t_LI
        q = pts_b @ state.R.T + state.p
        valid, n_w, c_w, var = self._features.associate(q, nrm_l @ R_wl.T)
        i = np.flatnonzero(valid)
        n_w, c_w = n_w[i], c_w[i]
        h = np.einsum("ij,ij->i", n_w, q[i] - c_w)
        n_l = n_w @ R_wl  # the plane normal in the LiDAR frame
        sigma2 = np.einsum("ij,ijk,ik->i", n_l, cov_l[i], n_l) + var[i]
        # 3-sigma gate with the prior position uncertainty along the normal (a wrong plane, a moved object)
        gate = h * h <= 9.0 * (sigma2 + np.einsum("ij,jk,ik->i", n_w, P_prior[0:3, 0:3], n_w))
        i, n_w, h, sigma2 = i[gate], n_w[gate], h[gate], np.maximum(sigma2[gate], 1e-12)
        return ieskf.point_to_plane_jacobian(state.R, pts_b[i], n_w), -h, sigma2

    def _last_assoc_normals(self, pts_l: np.ndarray) -> Optional[np.ndarray]:
        n = self._assoc_normals
        return n if n is not None and n.shape == pts_l.shape else None

    def _update_map(self, pts_l: np.ndarray, cov_l: np.ndarray, normals_l: Optional[np.ndarray]) -> None:
        state, P = self.state, self.P
        R_wl = state.R @ self.R_LI
        p_w = (pts_l @ self.R_LI.T + self.t_LI) @ state.R.T + state.p
        cov_w = self._world_cov(pts_l, cov_l, state, P)
        normals_w = None if normals_l is None else normals_l @ R_wl.T
        d = p_w - state.p
        near = np.einsum("ij,ij->i", d, d) <= self.cfg.mapping.det_range ** 2  # the map's documented extent
        if not near.all():
            self.counters["points_beyond_det_range"] += int(np.count_nonzero(~near))
            p_w, cov_w = p_w[near], cov_w[near]
            normals_w = None if normals_w is None else normals_w[near]
        sensor = state.R @ self.t_LI + state.p
        self.voxel_map.update(p_w, cov_w, normals_w, sensor_pos=sensor)
        self.voxel_map.prune(state.p)

    def _result(self, stamp, pts_ds, pts_dense, timings, status, n_eff, degenerate, intensity_ds,
                intensity_dense) -> ScanResult:
        """The registered clouds (world frame, float32) with their intensities (float32, aligned row by row)."""
        s = self.state
        f32 = lambda a: np.asarray(a, dtype=np.float32).reshape(-1)  # noqa: E731
        T = lambda pts: ((pts @ self.R_LI.T + self.t_LI) @ s.R.T + s.p).astype(np.float32)  # noqa: E731
        omega = np.zeros(3) if self._last_sample is None else np.asarray(self._last_sample[1]) - s.bg
        return ScanResult(stamp=stamp, R=s.R.copy(), p=s.p.copy(), v=s.v.copy(), quat=so3.quat_from_matrix(s.R),
                          cov6=self.P[0:6, 0:6].copy(), omega=omega, points_world=T(pts_ds),
                          points_world_dense=T(pts_dense), timings_ms=timings, degenerate=degenerate,
                          n_effective=n_eff, status=status, intensity_world=f32(intensity_ds),
                          intensity_world_dense=f32(intensity_dense))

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
        }


def _stats(values: List[float]) -> Dict[str, Optional[float]]:
    if not values:
        return {"mean": None, "p95": None}
    a = np.asarray(values)
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95))}
