"""The estimator step of the LOG-LIO2 pipeline (paper §VI, Fig. 3), one scan at a time:
pre-processing (§VI-A) -> initialisation / IMU propagation and undistortion -> iterated update (§VI-B, eqs.
(21)-(23)) with re-association to the voxel map every iteration -> map update (§VI-C).

Each stage hands the next what it needs: the propagation its state and covariance, the measurement its points
with their covariances (eq. (5)) and the propagated covariance, the association its plane normals to the map
update. Optional strategies beyond the paper plug in with their own config group: the start-up
(`startup.StartupRest`: rest while IMU and LiDAR agree, a moving start restarted from the first LiDAR velocity) and
degeneracy-aware point selection (`axis_features.AxisFeatures`).
"""
from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, NamedTuple, Optional, Union

import numpy as np

from loglio2_ros.core import ieskf, so3
from loglio2_ros.core import preprocess as pre
from loglio2_ros.core.axis_features import AxisFeatures, Candidates
from loglio2_ros.core.config import Config
from loglio2_ros.core.imu import ImuInitializer, process_noise, propagate, undistort
from loglio2_ros.core.measurements import ImuSamples, Scan
from loglio2_ros.core.startup import StartupRest
from loglio2_ros.core.uncertainty import point_covariance, world_covariance
from loglio2_ros.core.voxel_map import VoxelMap

log = logging.getLogger("loglio2_ros.odometry")

STAGES = ("preprocess", "undistort", "downsample", "ieskf", "map_update", "total")
# preprocess counters summed into the pipeline's counters
# summed over the scans; normal_points / kept is the fraction of kept points with a Ring-FALS normal, derived_rings /
# derived_times count the scans whose ring / time field was recovered, no_time_scans those left without times
PREPROCESS_COUNTERS = ("nan_points", "blind_points", "far_points", "bad_ring_points", "filtered_points",
                       "no_normal_points", "normal_points", "kept", "derived_rings", "derived_times", "no_time_scans",
                       "noise_tag_points", "ring_fals_unstructured")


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
    status: str = "ok"  # ok | init | no_effective_points
    # (N,) float32 aligned with points_world: the mean intensity of each leaf voxel's members
    intensity_world: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # (M,) float32 aligned with points_world_dense: each kept point's own intensity (0 when the cloud has none)
    intensity_world_dense: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))


class Divergence(NamedTuple):
    """The step's outcome when the updated state is implausible (the pipeline resets)."""

    reason: str


class PreparedScan(NamedTuple):
    """A pre-processed scan with its time window: start = stamp + the scan-start shift, end = start + duration
    (s); clock: `time.perf_counter()` when its step began, preprocess_ms its pre-processing time."""

    ps: pre.PreprocessedScan
    start: float
    end: float
    clock: float
    preprocess_ms: float


class Estimator:
    """Filter state, covariance and map of one run (a reset starts a new one).

    counters: the pipeline's counter (shared); warn_once(key, msg, *args): its once-per-run warning."""

    def __init__(self, cfg: Config, counters: collections.Counter, warn_once: Callable[..., None]):
        self.cfg = cfg
        self.counters = counters
        self._warn_once = warn_once
        self.R_LI, self.t_LI = cfg.extrinsic
        self.mode = cfg.odometry.mode
        self.full_model = self.mode in ("loglio2", "log2i")
        nm = cfg.noise_model
        self.Q = process_noise(nm.gyr_cov, nm.acc_cov, nm.b_gyr_cov, nm.b_acc_cov)
        m, ci = cfg.mapping, cfg.cov_incremental
        self._map_args = dict(
            voxel_size=m.voxel_size, max_layer=m.max_layer, layer_point_size=list(m.layer_point_size),
            plannar_threshold=m.plannar_threshold, max_points_size=m.max_points_size, n_min=ci.normal_cov_incre_min,
            n_ctn=ci.normal_cov_update_interval, lambda_threshold=ci.lambda_cov_threshold,
            normal_threshold=ci.normal_cov_threshold, det_range=m.det_range,
            mode="lufa" if self.mode == "loglio2" else "rigorous", check_normal=cfg.normal.check_normal)
        self.voxel_map = VoxelMap(**self._map_args)
        self.initializer = ImuInitializer(min_samples=cfg.odometry.init_imu_samples)
        self.startup = StartupRest(cfg.startup)
        self.axis_features = (AxisFeatures(cfg.axis_features, self.R_LI, self.t_LI, self._rb_covariance)
                              if cfg.axis_features.enable else None)
        self.state: Optional[ieskf.State] = None
        self.P: Optional[np.ndarray] = None
        self.t_last: Optional[float] = None  # time of the current state (last scan end)
        self.last_sample = None  # last IMU sample used (carried into the next propagation)
        self.acc_scale = 1.0
        self.weak_axes = np.zeros((0, 3))  # world axes the last update found without information
        self._first = None  # (PreparedScan, ImuSamples) of the initialisation scan, until the first update

    # ------------------------------------------------------------------ pre-processing
    def prepare(self, scan: Scan) -> Optional[PreparedScan]:
        """Pre-process (fields, blind, decimation, Ring FALS; §VI-A) and find the scan's time window; None (counted
        in scans_skipped_empty) for fewer than 5 valid points, before any IMU is taken for it."""
        cfg = self.cfg
        clock = time.perf_counter()
        ps = pre.preprocess(scan, blind=cfg.preprocess.blind, point_filter_num=cfg.preprocess.point_filter_num,
                            n_rings=cfg.preprocess.scan_line, n_cols=cfg.preprocess.Horizon_SCAN,
                            compute_normals=cfg.normal.compute_normal, max_range=cfg.preprocess.max_range,
                            scan_rate=cfg.preprocess.scan_rate, deskewed=cfg.preprocess.deskewed,
                            time_from_azimuth=cfg.preprocess.time_from_azimuth,
                            ring_recovery=cfg.preprocess.ring_recovery, normal_method=cfg.normal.normal_method,
                            tag_filter=cfg.preprocess.livox_tag_filter)
        for k in PREPROCESS_COUNTERS:
            if k in ps.counters:
                self.counters[k] += int(ps.counters[k])
        if not ps.has_time and cfg.odometry.undistort and not cfg.preprocess.deskewed:
            self._warn_once("notime", "cloud has no per-point time field and none could be recovered: no undistortion")
        if scan.time_unit_detected:
            self._warn_once("time_unit", "preprocess.timestamp_unit forces the per-point times to '%s', but their "
                                         "spread looks like '%s' (set -1 to detect the unit)",
                            scan.time_field_unit, scan.time_unit_detected)
        start = float(scan.stamp) + float(ps.stamp_shift)
        prep = PreparedScan(ps, start, start + float(ps.scan_duration), clock, (time.perf_counter() - clock) * 1e3)
        if len(ps.points) < 5:
            self.counters["scans_skipped_empty"] += 1
            self._warn_once("empty", "scan with fewer than 5 valid points skipped (counted in scans_skipped_empty)")
            return None
        return prep

    # ------------------------------------------------------------------ the step
    def step(self, prep: PreparedScan, imu: ImuSamples,
             gap_expected: bool = False) -> Union[ScanResult, Divergence, None]:
        """One scan with its IMU up to `prep.end` -> its result; None while the filter is not initialised yet;
        Divergence when the updated state is implausible. gap_expected: an IMU gap is already announced (an
        outage), logged at debug level only."""
        timings: Dict[str, float] = {"preprocess": prep.preprocess_ms}
        if self.state is None:
            return self._initialise(prep, imu, timings)
        cfg = self.cfg
        ps = prep.ps

        # --- forward propagation (FAST-LIO2 midpoint) and backward undistortion to the scan end
        t1 = time.perf_counter()
        state, P, traj = propagate(self.state, self.P, imu, self.t_last, prep.end, self.Q, self.acc_scale,
                                   last_sample=self.last_sample, max_gap=cfg.odometry.imu_max_gap)
        if traj.gap_s > cfg.odometry.imu_max_gap:
            self.counters["imu_gaps"] += 1
            (log.debug if gap_expected else log.warning)(
                "IMU gap of %.3f s before the scan at %.3f: propagated with the last sample, P inflated",
                traj.gap_s, prep.end)
        if len(imu):
            self.last_sample = (imu.t[-1], imu.gyro[-1], imu.acc[-1])
        if cfg.odometry.undistort and ps.has_time:
            pts_l = undistort(ps.points, ps.times, prep.start, traj, self.R_LI, self.t_LI)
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
        cov_rb = self._rb_covariance(pts_ds)  # range + bearing, eq. (5) without the surface terms
        cand = (None if self.axis_features is None
                else self.axis_features.candidates(pts_l, ps.normals, state.R, self.weak_axes))
        timings["downsample"] = (time.perf_counter() - t2) * 1e3

        # --- iterated update with re-association every iteration (eqs. 22, 23)
        t3 = time.perf_counter()
        # the gates see the propagated prior P: the pose uncertainty of this scan's points (eq. (23)), not the
        # previous scan's posterior
        measure = self._measurement(pts_ds, nrm_ds, cov_rb, cand, P_gate=P)
        p_prior, p_last = state.p.copy(), self.state.p.copy()
        state, P, info = ieskf.iterated_update(
            state, P, measure, max_iter=cfg.mapping.max_iteration + 1, eps=1e-3, min_effective=5,
            degenerate_ratio=cfg.odometry.degeneracy_threshold, suppress_ratio=cfg.odometry.degeneracy_suppress,
            hold_axes=self.weak_axes)
        timings["ieskf"] = (time.perf_counter() - t3) * 1e3
        # the LiDAR-updated displacement since the last scan: rest needs its agreement, a moving start shows in it
        lidar_speed = float(np.linalg.norm(state.p - p_last)) / max(prep.end - self.t_last, 1e-3)
        if self._first is not None:  # the first update after initialisation
            first, self._first = self._first, None
            if not info["skipped"] and self.startup.moving_start(lidar_speed, self.initializer.result.static):
                return self._restart_moving(first, prep, imu, state.v, gap_expected)
        n_eff = int(info["effective"])
        status = "ok"
        if info["skipped"]:
            self.counters["no_effective_points"] += 1
            status = "no_effective_points"
            log.warning("no effective points in the scan at %.3f: IMU-only prediction kept", prep.end)
        degenerate = bool(info["degenerate"])
        if degenerate:
            self.counters["degenerate_scans"] += 1
        self.counters["axis_feature_rows"] += int(info["n_aligned_rows"])
        # after the LiDAR update: a sensor moving smoothly looks static to the IMU, not to the LiDAR
        state, P, zupt = self.startup.update(state, P, imu, p_prior, prep.end)
        self.counters["zero_velocity_updates"] += int(zupt)

        # --- divergence guard (state and covariance)
        why = ieskf.implausibility(state, max_velocity=cfg.odometry.max_velocity, P=P)
        if why is not None:
            self.counters["divergence_resets"] += 1
            return Divergence(f"state diverged at {prep.end:.3f} ({why})")
        self.state, self.P, self.t_last = state, P, prep.end

        # --- map update with the updated state (§VI-C), the plane normals of the last association
        t4 = time.perf_counter()
        if status == "ok":
            cov_l = self._lidar_covariance(pts_ds, nrm_ds, info["measurement"].extra)
            self._update_map(pts_ds, cov_l, nrm_ds)
            if cand is not None:
                self.axis_features.add(cand, state, cfg.mapping.det_range)
                self.counters["axis_feature_points"] += int(cand.points.shape[0])
        if not info["skipped"]:  # a scan without an update keeps the hold (hysteresis) of the last one
            self.weak_axes = np.asarray(info["weak_axes"]).reshape(-1, 3)
        timings["map_update"] = (time.perf_counter() - t4) * 1e3
        timings["total"] = (time.perf_counter() - prep.clock) * 1e3
        return self._result(prep.end, pts_ds, pts_l, timings, status=status, n_eff=n_eff, degenerate=degenerate,
                            intensity_ds=int_ds, intensity_dense=ps.intensity)

    def _initialise(self, prep: PreparedScan, imu: ImuSamples, timings) -> Optional[ScanResult]:
        """Static IMU initialisation; the first map from the first initialised scan (at rest: not undistorted)."""
        moving = self.startup.observe(imu)
        self.initializer.add(imu)
        if not self.initializer.ready:
            self.counters["scans_skipped_init"] += 1
            return None
        if not (moving or self.startup.span() >= self.cfg.odometry.init_time):
            # at rest: keep averaging (a longer mean gives a better gravity direction); the scan has no pose yet
            self.counters["scans_init_wait"] += 1
            return None
        self.state, self.P, self.acc_scale = self.initializer.initialise()
        self.startup.begin(self.state.p, prep.end, moving)
        self.last_sample = self.initializer.last_sample
        self.t_last = prep.end
        ps = prep.ps
        self._first = (prep, imu)  # until the first update: a moving start rebuilds the first map
        self._update_map(ps.points, self._lidar_covariance(ps.points, ps.normals, None), ps.normals)
        timings["total"] = (time.perf_counter() - prep.clock) * 1e3
        return self._result(prep.end, ps.points, ps.points, timings, status="init", n_eff=0, degenerate=False,
                            intensity_ds=ps.intensity, intensity_dense=ps.intensity)

    def _restart_moving(self, first: tuple, prep: PreparedScan, imu: ImuSamples, v: np.ndarray,
                        gap_expected: bool):
        """A moving start (the first LiDAR update moved the sensor at velocity v, world frame): the filter restarts
        at the initialisation scan with that velocity, the attitude corrected for the acceleration of the motion
        (`StartupRest.moving_gravity`), the first map from that scan undistorted with the motion, and this scan is
        stepped again. The velocity change over one scan is left to the update (P_v = the update's)."""
        first_prep, first_imu = first
        log.info("moving start: |v| = %.2f m/s from the first LiDAR update; the filter restarts with it",
                 np.linalg.norm(v))
        res = self.initializer.result
        x0, P0 = res.state.copy(), res.P.copy()
        x0.v = np.asarray(v, dtype=float).copy()
        sweep = first_imu.t >= first_prep.start
        x0, P0 = self.startup.moving_gravity(
            x0, P0, ImuSamples(first_imu.t[sweep], first_imu.gyro[sweep], first_imu.acc[sweep]), self.acc_scale)
        ps1 = first_prep.ps
        pts1 = ps1.points
        if self.cfg.odometry.undistort and ps1.has_time:
            # relative motion over the first sweep with that velocity (undistortion is relative to the sweep's end)
            _, _, traj1 = propagate(x0, P0, first_imu, first_prep.start, first_prep.end, self.Q, self.acc_scale,
                                    last_sample=None, max_gap=self.cfg.odometry.imu_max_gap)
            pts1 = undistort(ps1.points, ps1.times, first_prep.start, traj1, self.R_LI, self.t_LI)
        self.state, self.P, self.t_last = x0, P0, first_prep.end
        self.last_sample = res.last_sample
        self.voxel_map = VoxelMap(**self._map_args)
        if self.axis_features is not None:
            self.axis_features = AxisFeatures(self.cfg.axis_features, self.R_LI, self.t_LI, self._rb_covariance)
        self.weak_axes = np.zeros((0, 3))
        self._update_map(pts1, self._lidar_covariance(pts1, ps1.normals, None), ps1.normals)
        return self.step(prep, imu, gap_expected=gap_expected)

    # ------------------------------------------------------------------ measurement (eqs. 22, 23)
    def _measurement(self, pts_l: np.ndarray, normals_l: np.ndarray, cov_rb: np.ndarray,
                     cand: Optional[Candidates], P_gate: np.ndarray):
        """h(x) of the iEKF: associate, residuals z = -n^T(p_w - q) (eq. 22), weights 1/sigma^2 (eq. 23).

        P_gate: the propagated (prior) covariance of this scan, whose pose blocks enter the association gate (the
        world point covariance with pose uncertainty, eq. (23)) and the axis-feature gate. cand: candidates of the axis-feature strategy, whose rows are
        appended and flagged as aligned. The Measurement's `extra` is the (N, 3) LiDAR-frame plane normal of each
        point's association (NaN where none), for the map update's point covariance."""
        vm = self.voxel_map
        R_LI, t_LI = self.R_LI, self.t_LI
        pts_b = pts_l @ R_LI.T + t_LI

        def measure(state: ieskf.State) -> ieskf.Measurement:
            R, p = state.R, state.p
            p_w = pts_b @ R.T + p
            cov_w = self._world_cov(pts_l, cov_rb, state, P_gate)  # association gate: pose uncertainty included
            a = vm.associate(p_w, cov_w, sensor_pos=R @ t_LI + p, with_plane_cov=False)
            idx = np.flatnonzero(a.valid)
            n_w = a.normal[idx]
            n_l = n_w @ (R @ R_LI)  # rows: R_wl^T n, the plane normal in the LiDAR frame
            normals_full = np.full_like(pts_l, np.nan)
            normals_full[idx] = n_l
            cov_l = self._lidar_covariance(pts_l[idx], normals_l[idx], n_l)
            # eq. (23): sigma^2 = J Sigma_nq J^T (the plane's share, from the association) + n^T R_wl Sigma_L R_wl^T n
            sigma2 = a.plane_var[idx] + np.einsum("ni,nij,nj->n", n_l, cov_l, n_l)
            sigma2 = np.maximum(sigma2, 1e-12)
            H = ieskf.point_to_plane_jacobian(R, pts_b[idx], n_w)
            z = -a.residual[idx]
            if cand is None or len(self.axis_features.map) == 0:
                return ieskf.Measurement(H, z, 1.0 / sigma2, extra=normals_full)
            Hf, zf, sf = self.axis_features.rows(state, cand, P_gate[0:3, 0:3])
            aligned = np.zeros(z.shape[0] + zf.shape[0], dtype=bool)
            aligned[z.shape[0]:] = True
            return ieskf.Measurement(np.vstack([H, Hf]), np.concatenate([z, zf]),
                                     1.0 / np.concatenate([sigma2, sf]), aligned, extra=normals_full)

        return measure

    # ------------------------------------------------------------------ helpers
    def _rb_covariance(self, pts_l: np.ndarray) -> np.ndarray:
        """Range + bearing LiDAR-frame point covariance, eq. (5) without the surface terms."""
        return point_covariance(pts_l, self.cfg.noise_model.ranging_cov, self.cfg.sigma_omega_rad)

    def _lidar_covariance(self, pts_l: np.ndarray, point_normals: Optional[np.ndarray],
                          plane_normals_l: Optional[np.ndarray]) -> np.ndarray:
        """LiDAR-frame point covariance, eq. (5); surface terms only in the full model and with a plane normal."""
        cfg = self.cfg
        if not self.full_model or plane_normals_l is None:
            return self._rb_covariance(pts_l)
        return point_covariance(pts_l, cfg.noise_model.ranging_cov, cfg.sigma_omega_rad,
                                plane_normals=plane_normals_l, point_normals=point_normals,
                                roughness_eta=cfg.cov_scale.roughness_cov_scale,
                                incident_scale=cfg.cov_scale.incident_cov_scale,
                                incident_max=cfg.cov_scale.incident_cov_max)

    def _world_cov(self, pts_l, cov_l, state, P) -> np.ndarray:
        """World covariance with pose uncertainty (PV-LIO form, LiDAR-frame lever arm; `world_covariance`)."""
        return world_covariance(pts_l, cov_l, state.R, state.p, self.R_LI, self.t_LI, P[3:6, 3:6], P[0:3, 0:3])

    def _update_map(self, pts_l: np.ndarray, cov_l: np.ndarray, normals_l: Optional[np.ndarray]) -> None:
        """The scan's points at the current state into the map (§VI-C), within mapping.det_range; then prune."""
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
        self.voxel_map.update(p_w, cov_w, normals_w, sensor_pos=state.R @ self.t_LI + state.p)
        self.voxel_map.prune(state.p)

    def _result(self, stamp, pts_ds, pts_dense, timings, status, n_eff, degenerate, intensity_ds,
                intensity_dense) -> ScanResult:
        """The registered clouds (world frame, float32) with their intensities (float32, aligned row by row)."""
        s = self.state
        f32 = lambda a: np.asarray(a, dtype=np.float32).reshape(-1)  # noqa: E731
        T = lambda pts: ((pts @ self.R_LI.T + self.t_LI) @ s.R.T + s.p).astype(np.float32)  # noqa: E731
        omega = np.zeros(3) if self.last_sample is None else np.asarray(self.last_sample[1]) - s.bg
        return ScanResult(stamp=stamp, R=s.R.copy(), p=s.p.copy(), v=s.v.copy(), quat=so3.quat_from_matrix(s.R),
                          cov6=self.P[0:6, 0:6].copy(), omega=omega, points_world=T(pts_ds),
                          points_world_dense=T(pts_dense), timings_ms=timings, degenerate=degenerate,
                          n_effective=n_eff, status=status, intensity_world=f32(intensity_ds),
                          intensity_world_dense=f32(intensity_dense))
