"""The one typed configuration of loglio2_ros: defaults in code, ROS 2 params YAML with the reference systems' (LOG-LIO2, FAST-LIO, PV-LIO) dotted names.

Groups and key names follow LOG-LIO2 / PV-LIO / FAST-LIO2 (`common.lid_topic`, `mapping.voxel_size`,
`noise_model.ranging_cov`, `cov_incremental.normal_cov_incre_min`, ...) so their users recognise them;
keys that only this implementation has live in the groups `odometry`, `normal` and `publish`.
Units as in the reference YAML: `noise_model.ranging_cov` is sigma_d in metres, `noise_model.angle_cov` is
sigma_omega in degrees (converted to radians by `Config.sigma_omega_rad`), `cov_scale.*` are variances in m^2.
Over 600 lines: every key's default, type, range and description live here, beside the one loader that reads
them from YAML, flat dicts and ROS parameters and the tables of the reference systems' key names.
"""
from __future__ import annotations

import dataclasses
import difflib
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

LIDAR_TYPES = ("auto", "livox", "velodyne", "ouster", "hesai", "generic")
# integer codes of the reference (preprocess.h: 1 AVIA/Livox, 2 Velodyne, 3 Ouster); 4 Hesai, 5 generic are ours
LIDAR_TYPE_CODES = {1: "livox", 2: "velodyne", 3: "ouster", 4: "hesai", 5: "generic", 0: "auto"}
MODES = ("loglio2", "log2i", "pvlio")
DEFAULT_MODE = "log2i"  # odometry.mode: the exact O(1) rigorous plane covariance from moments
RING_RECOVERY = ("auto", "elevation")
NORMAL_METHODS = ("auto", "ring_fals", "neighbour")  # normal.normal_method
TAG_FILTERS = ("noise", "fastlio", "none")  # preprocess.livox_tag_filter
# preprocess.timestamp_unit: the reference's codes (preprocess.h SEC, MS, US, NS) and -1 = detect from the spread
TIME_UNIT_CODES = {-1: "auto", 0: "s", 1: "ms", 2: "us", 3: "ns"}

log = logging.getLogger(__name__)

# Keys of the reference YAMLs (LOG-LIO2 config/*.yaml, PV-LIO, FAST-LIO ROS 1 and ROS 2 config/*.yaml) that
# this implementation has no use for: accepted with one warning each (why), so a reference file loads as it is.
# A group name ending in "." covers the whole group.
REFERENCE_KEYS_UNUSED = {
    "preprocess.feature_extract_enable": "no feature extraction (Ring-FALS normals instead)",
    "feature_extract_enable": "no feature extraction (Ring-FALS normals instead)",
    "mapping.max_cov_points_size": "plane covariance updates stop at mapping.max_points_size (n_max)",
    "mapping.fov_degree": "unused by the voxel-map reference too",
    "mapping.extrinsic_est_en": "no online extrinsic estimation",
    "normal.project_name": "the Ring-FALS table is computed at start-up, not loaded",
    "normal.compute_table": "the Ring-FALS table is computed at start-up, not loaded",
    "normal.ring_table_dir": "the Ring-FALS table is computed at start-up, not loaded",
    "normal.roughness_max": "legacy key of the reference",
    "cov_scale.roughness_cov_max": "legacy key of the reference",
    "cov_scale.trace_scale": "legacy key of the reference",
    "cov_scale.local_tan_scale": "legacy key of the reference",
    "cov_scale.local_rad_scale": "legacy key of the reference",
    "cov_scale.visual_ray_scale": "visualisation scale of the reference's RViz markers",
    "cov_scale.visual_tan_scale": "visualisation scale of the reference's RViz markers",
    "cov_scale.visual_a_scale": "visualisation scale of the reference's RViz markers",
    "cov_incremental.num_update_thread": "plane updates run in the worker's numba kernels, not a thread pool",
    "ground_truth.": "the reference's evaluation extrinsic (GNSS/prism in the IMU frame), not used by the odometry",
    "filter_size_map": "no ikd-tree: the voxel map keeps up to mapping.max_points_size points per voxel",
    "filter_size_corner": "no corner features",
    "cube_side_length": "no ikd-tree local-map cube: voxels farther than mapping.det_range are dropped",
    "runtime_pos_log_enable": "timing goes into /diagnostics and the run summary",
    "publish.effect_map_en": "no effective-points topic",
    "log.": "timing goes into /diagnostics and the run summary",
}

# Keys of the reference YAMLs with the same meaning as one of ours under another name (FAST-LIO keeps the IMU
# noise in `mapping`, its scan leaf is `filter_size_surf`, ...): read as the key they name, logged once.
REFERENCE_ALIASES = {
    "mapping.acc_cov": "noise_model.acc_cov",
    "mapping.gyr_cov": "noise_model.gyr_cov",
    "mapping.b_acc_cov": "noise_model.b_acc_cov",
    "mapping.b_gyr_cov": "noise_model.b_gyr_cov",
    "common.time_offset_lidar_to_imu": "common.lidar_time_offset",  # both are added to the LiDAR stamps
    "point_filter_num": "preprocess.point_filter_num",
    "max_iteration": "mapping.max_iteration",
    "filter_size_surf": "mapping.down_sample_size",
    "map_file_path": "pcd_save.map_file_path",
}


def reference_key_unused(key: str) -> Optional[str]:
    """Why a reference key is not used here, or None when `key` is not one of REFERENCE_KEYS_UNUSED."""
    if key in REFERENCE_KEYS_UNUSED:
        return REFERENCE_KEYS_UNUSED[key]
    group = key.split(".", 1)[0] + "."
    return REFERENCE_KEYS_UNUSED.get(group) if "." in key else None


def resolve_aliases(values: Dict[str, Any], source: str = "parameters") -> Dict[str, Any]:
    """`values` with the keys of REFERENCE_ALIASES renamed to ours (logged once each). An alias given together
    with its key and a different value is a ConfigError naming both."""
    out = {k: v for k, v in values.items() if k not in REFERENCE_ALIASES}
    errors = []
    for alias, key in REFERENCE_ALIASES.items():
        if alias not in values:
            continue
        if key in values and values[key] != values[alias]:
            errors.append(f"'{alias}' = {values[alias]!r} and '{key}' = {values[key]!r} in {source} disagree "
                          f"(they are the same parameter; keep one)")
            continue
        log.info("parameter '%s' in %s read as '%s'", alias, source, key)
        out[key] = values[alias]
    if errors:
        raise ConfigError("; ".join(errors))
    return out


def unknown_key_message(key: str, known, source: str) -> str:
    """'unknown parameter ...' with the closest known key, for the offline tools' error and the node's log."""
    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    return f"unknown parameter '{key}' in {source}" + (f" (did you mean '{close[0]}'?)" if close else "")


class ConfigError(ValueError):
    """An invalid parameter: the message names the key and what is allowed."""


def _meta(doc: str, check: Optional[Callable[[Any], Optional[str]]] = None) -> dict:
    return {"doc": doc, "check": check}


def _positive(v):
    return None if v > 0 else "must be > 0"


def _non_negative(v):
    return None if v >= 0 else "must be >= 0"


def _range(lo, hi):
    def check(v):
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}]"
    return check


def _choice(options):
    def check(v):
        return None if v in options else f"must be one of {', '.join(map(str, options))}"
    return check


def _length(n):
    def check(v):
        return None if len(v) == n else f"must have {n} values, got {len(v)}"
    return check


def _rotation(v):
    if len(v) != 9:
        return f"must have 9 values (row-major 3x3), got {len(v)}"
    R = np.asarray(v, dtype=float).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        return "must be a rotation matrix (orthonormal, det +1), row-major"
    return None


def _layer_sizes(v):
    if not v:
        return "must have at least one value"
    return None if all(int(x) >= 3 for x in v) else "all values must be >= 3 (a plane needs 3 points)"


@dataclass
class Common:
    lid_topic: str = field(default="/velodyne_points", metadata=_meta("LiDAR topic (sensor_msgs/PointCloud2)"))
    imu_topic: str = field(default="/handsfree/imu", metadata=_meta("IMU topic (sensor_msgs/Imu)"))
    lidar_time_offset: float = field(
        default=0.0, metadata=_meta("seconds added to the scan header stamp (e.g. -0.1 when stamps mark the scan end)"))
    time_sync_en: bool = field(default=False, metadata=_meta("accepted for compatibility; no software time sync is done"))


@dataclass
class Preprocess:
    lidar_type: str = field(default="auto", metadata=_meta(
        "point layout: auto|velodyne|ouster|hesai|livox|generic, or the reference's integers 1 Livox, 2 Velodyne, 3 Ouster",
        _choice(LIDAR_TYPES)))
    scan_line: int = field(default=32, metadata=_meta("number of rings (range-image rows)", _range(1, 256)))
    scan_rate: float = field(default=10.0, metadata=_meta("sweeps per second (Hz)", _positive))
    Horizon_SCAN: int = field(default=1800, metadata=_meta("range-image columns for Ring FALS", _range(16, 8192)))
    blind: float = field(default=2.0, metadata=_meta("minimum range in metres", _non_negative))
    max_range: float = field(default=200.0, metadata=_meta("maximum range in metres", _positive))
    point_filter_num: int = field(default=4, metadata=_meta("keep every n-th point", _range(1, 1000)))
    timestamp_unit: int = field(default=-1, metadata=_meta(
        "unit of the per-point time field: -1 detect it from the spread of the values (default); 0 s, 1 ms, 2 us, "
        "3 ns force it (the reference's codes; a forced unit the values contradict is warned about once)",
        _range(-1, 3)))
    deskewed: bool = field(default=False, metadata=_meta(
        "the clouds are already motion-compensated to their header stamp: per-point times are ignored, not "
        "recovered, and no undistortion is done"))
    time_from_azimuth: bool = field(default=True, metadata=_meta(
        "a spinning LiDAR's cloud without a time field gets per-point times from the azimuth and scan_rate "
        "(rotation direction and start angle read from the point order; a cloud whose order is no sweep keeps none)"))
    ring_recovery: str = field(default="auto", metadata=_meta(
        "rings of a cloud without a ring field: auto (from the point order when the cloud is organised in rows of "
        "beams or ordered laser by laser, else by clustering the elevations), elevation (always by clustering)",
        _choice(RING_RECOVERY)))
    livox_tag_filter: str = field(default="noise", metadata=_meta(
        "Livox clouds: noise drops the points whose tag flags them as noise (spatial or intensity, any "
        "confidence), fastlio keeps returns 0 and 1 only (FAST-LIO), none keeps all; dropped points are counted",
        _choice(TAG_FILTERS)))


@dataclass
class Mapping:
    down_sample_size: float = field(default=0.4, metadata=_meta("voxel-grid leaf of the scan downsampling (m); 0 disables",
                                                                _non_negative))
    max_iteration: int = field(default=3, metadata=_meta(
        "iEKF iterations as in the reference, whose loop i = -1..max_iteration-1 makes up to max_iteration + 1 "
        "updates (fewer when converged)", _range(1, 20)))
    voxel_size: float = field(default=1.6, metadata=_meta("root voxel edge (m)", _positive))
    max_layer: int = field(default=3, metadata=_meta("octree layers below the root (leaf = voxel_size / 2^max_layer)",
                                                     _range(0, 6)))
    layer_point_size: List[int] = field(default_factory=lambda: [5, 5, 5, 5, 5],
                                        metadata=_meta("points a voxel of each layer needs before its plane is fitted",
                                                       _layer_sizes))
    plannar_threshold: float = field(default=0.01, metadata=_meta("plane if lambda_min < this (m^2)", _positive))
    max_points_size: int = field(default=1000, metadata=_meta("n_max: a voxel is frozen at this many points",
                                                              _range(10, 1_000_000)))
    det_range: float = field(default=100.0, metadata=_meta("voxels farther than this from the robot are dropped (m)",
                                                          _positive))
    extrinsic_T: List[float] = field(default_factory=lambda: [0.27255, -0.00053, 0.17954],
                                     metadata=_meta("LiDAR position in the IMU frame (m)", _length(3)))
    extrinsic_R: List[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                                     metadata=_meta("LiDAR rotation in the IMU frame, row-major 3x3", _rotation))


@dataclass
class NoiseModel:
    ranging_cov: float = field(default=0.04, metadata=_meta("sigma_d, range noise standard deviation (m)", _positive))
    angle_cov: float = field(default=0.1, metadata=_meta("sigma_omega, bearing noise standard deviation (deg)", _positive))
    acc_cov: float = field(default=3.7686306102624571e-02, metadata=_meta("accelerometer noise (Q block)", _positive))
    gyr_cov: float = field(default=2.3417543020438883e-03, metadata=_meta("gyroscope noise (Q block)", _positive))
    b_acc_cov: float = field(default=1.1416642385952368e-03, metadata=_meta("accelerometer bias random walk (Q block)",
                                                                           _positive))
    b_gyr_cov: float = field(default=1.4428407712885209e-05, metadata=_meta("gyroscope bias random walk (Q block)",
                                                                           _positive))


@dataclass
class CovScale:
    roughness_cov_scale: float = field(default=0.005, metadata=_meta(
        "eta: roughness variance scale (m^2), sigma_o^2 = eta sin^2(beta), eq. (4)", _non_negative))
    incident_cov_scale: float = field(default=0.5, metadata=_meta("kappa: scale of the incidence variance, eq. (3)",
                                                                   _non_negative))
    incident_cov_max: float = field(default=0.005, metadata=_meta("clamp of the incidence variance (m^2)", _non_negative))


@dataclass
class CovIncremental:
    lambda_cov_threshold: float = field(default=0.001, metadata=_meta("tau_lambda, eigenvalue increment test (eq. 9)",
                                                                       _positive))
    normal_cov_threshold: float = field(default=0.001, metadata=_meta("tau_n, normal increment test (eq. 14)", _positive))
    normal_cov_incre_min: int = field(default=200, metadata=_meta("n_min: LUFA only above this many points",
                                                                  _range(6, 10_000_000)))
    normal_cov_update_interval: int = field(default=100, metadata=_meta("n_ctn: rigorous recompute after this many LUFA steps",
                                                                        _range(1, 10_000_000)))


@dataclass
class Normal:
    compute_normal: bool = field(default=True, metadata=_meta("Ring FALS normals (roughness term, plane orientation)"))
    normal_method: str = field(default="auto", metadata=_meta(
        "ring_fals (range image) | neighbour (3-D neighbours in the scan, for non-repetitive Livox patterns) | "
        "auto: neighbour for Livox clouds and clouds whose rings do not keep one elevation, else ring_fals",
        _choice(NORMAL_METHODS)))
    check_normal: bool = field(default=True, metadata=_meta("reject planes whose normal faces away from the sensor"))


@dataclass
class Odometry:
    mode: str = field(default=DEFAULT_MODE, metadata=_meta(
        "log2i (full point model, rigorous plane covariance recomputed exactly in O(1) from moments; the cheapest "
        "exact mode) | loglio2 (full model + the paper's LUFA, the ablation) | pvlio (range + bearing, rigorous)",
        _choice(MODES)))
    undistort: bool = field(default=True, metadata=_meta("motion-compensate each sweep with the IMU"))
    init_time: float = field(default=0.0, metadata=_meta(
        "static initialisation window: while the IMU stays at rest it is averaged this long (s) before the filter "
        "starts (a longer mean gives a better gravity direction, which matters along an axis without LiDAR "
        "information); scans meanwhile have no pose and are counted in scans_init_wait; motion seen by the IMU "
        "ends the window at once. 0: start as soon as odometry.init_imu_samples are in (the reference)",
        _range(0.0, 60.0)))
    init_imu_samples: int = field(default=20, metadata=_meta("IMU samples averaged at the static initialisation",
                                                             _range(5, 100000)))
    max_gyro: float = field(default=10.0, metadata=_meta("IMU samples with |omega_axis| above this (rad/s) are dropped",
                                                         _positive))
    max_acc: float = field(default=100.0, metadata=_meta(
        "IMU samples with |acc_axis| above this (m/s^2, after the unit scale found at initialisation) are dropped",
        _positive))
    imu_max_gap: float = field(default=0.05, metadata=_meta("an IMU gap longer than this (s) is logged and inflates P",
                                                            _positive))
    imu_wait: float = field(default=0.5, metadata=_meta(
        "how long a scan newer than the newest IMU sample waits for IMU data (s of sensor time)", _non_negative))
    max_velocity: float = field(default=50.0, metadata=_meta("divergence guard: |v| above this (m/s) resets", _positive))
    degeneracy_threshold: float = field(default=0.01, metadata=_meta(
        "a scan is degenerate when the weakest position direction of the information matrix is below this fraction "
        "of the strongest", _range(0.0, 1.0)))
    degeneracy_suppress: float = field(default=0.003, metadata=_meta(
        "directions of the (lever-arm normalised) information below this fraction of the strongest are left to the "
        "IMU prediction (degeneracy-aware update); 0 gives the plain iEKF", _range(0.0, 1.0)))


@dataclass
class StartupConfig:
    """Start-up (`core/startup.py`; no FAST-LIO / LOG-LIO2 equivalent): zero-velocity updates while IMU and LiDAR
    agree the sensor is at rest, what ends the rest, and a moving start."""
    zero_velocity_updates: bool = field(default=True, metadata=_meta(
        "a v = 0 pseudo-measurement per scan while the sensor is at rest after the start"))
    zupt_sigma: float = field(default=0.01, metadata=_meta("standard deviation of the v = 0 pseudo-measurement (m/s)",
                                                           _positive))
    zupt_motion: float = field(default=0.05, metadata=_meta(
        "a LiDAR position correction this large in one scan ends the rest (m)", _positive))
    zupt_max_displacement: float = field(default=0.1, metadata=_meta(
        "a LiDAR position this far from the start ends the rest (m)", _positive))
    zupt_max_time: float = field(default=10.0, metadata=_meta("the rest ends this long after the start at the latest (s)",
                                                              _positive))
    rest_max_speed: float = field(default=0.05, metadata=_meta(
        "rest needs the LiDAR's agreement: a LiDAR-updated displacement from the start faster than this (m/s) ends it",
        _positive))
    rest_window: float = field(default=0.5, metadata=_meta(
        "that speed is the displacement over the time since the start, at least this long (s): a scan's "
        "registration noise is no motion", _positive))
    moving_start_speed: float = field(default=0.5, metadata=_meta(
        "at the first LiDAR update, a speed above this (m/s) is a moving start: the velocity is the LiDAR's, the "
        "first map is rebuilt from that scan undistorted with it", _positive))
    moving_gravity_sigma: float = field(default=0.5, metadata=_meta(
        "at a moving start, the standard deviation given to the gravity vector estimated from the IMU and the "
        "LiDAR velocity (m/s^2)", _positive))
    imu_motion_gyro: float = field(default=0.05, metadata=_meta(
        "the IMU shows motion when a batch's mean angular rate differs from the mean since the start by this (rad/s)",
        _positive))
    imu_motion_acc: float = field(default=0.02, metadata=_meta(
        "... or its mean specific force by this fraction of |mean specific force| (0.02: ~0.2 m/s^2)", _positive))


@dataclass
class AxisFeaturesConfig:
    """Degeneracy-aware point selection (`core/axis_features.py`; no FAST-LIO / LOG-LIO2 equivalent): points whose
    normal lies along a weak axis, against local planes of a feature map of such points."""
    enable: bool = field(default=True, metadata=_meta("select points along the weak axes of the last update"))
    normal_min: float = field(default=0.6, metadata=_meta(
        "|n . a| of a point's Ring FALS normal with a weak axis a to be a candidate", _range(0.0, 1.0)))
    max_candidates: int = field(default=400, metadata=_meta("candidates per scan (the best aligned)", _range(1, 1000000)))
    radius: float = field(default=0.5, metadata=_meta("neighbourhood of a candidate in the feature map (m)", _positive))
    neighbors: int = field(default=20, metadata=_meta("nearest feature-map points examined", _range(3, 1000)))
    min_neighbors: int = field(default=6, metadata=_meta("neighbours with an agreeing normal needed for a local plane",
                                                         _range(3, 1000)))
    normal_agree: float = field(default=0.7, metadata=_meta(
        "cosine between neighbour / query normals and the local plane normal", _range(0.0, 1.0)))
    thickness: float = field(default=0.03, metadata=_meta("maximum RMS distance of the neighbours from their plane (m)",
                                                          _positive))
    max_points: int = field(default=20000, metadata=_meta("feature-map size (the oldest points leave first)",
                                                          _range(1, 10000000)))


@dataclass
class Publish:
    path_en: bool = field(default=True, metadata=_meta("publish /path"))
    scan_publish_en: bool = field(default=True, metadata=_meta("publish /cloud_registered"))
    dense_publish_en: bool = field(default=False, metadata=_meta("registered cloud: all undistorted points, else downsampled"))
    pub_voxel_map: bool = field(default=True, metadata=_meta("publish /planes (MarkerArray)"))
    publish_max_voxel_layer: int = field(default=1, metadata=_meta("publish planes of layers 0..this", _range(0, 6)))
    planes_rate: float = field(default=1.0, metadata=_meta("maximum /planes publish rate (Hz)", _positive))
    scan_queue_size: int = field(default=5, metadata=_meta("scans waiting for the worker; the oldest is dropped and counted",
                                                           _range(1, 1000)))
    odom_frame: str = field(default="camera_init", metadata=_meta("odometry (world) frame id"))
    body_frame: str = field(default="body", metadata=_meta("IMU (body) frame id"))
    base_frame: str = field(default="", metadata=_meta(
        "frame whose pose Odometry and TF carry (e.g. base_link); empty: the IMU (body) frame. The odom frame is "
        "then the base frame at the start: T_odom_base = T_base_imu T_odom_imu T_base_imu^-1"))
    base_extrinsic_T: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0], metadata=_meta(
        "IMU (body) position in publish.base_frame (m), T_base_imu", _length(3)))
    base_extrinsic_R: List[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                                          metadata=_meta("IMU (body) rotation in publish.base_frame, row-major 3x3",
                                                         _rotation))
    base_extrinsic_from_tf: bool = field(default=False, metadata=_meta(
        "look T_base_imu (base_frame <- body_frame) up in TF instead of base_extrinsic_T/R (needs tf2_ros); "
        "odometry waits for it (counted in results_waiting_base_tf)"))
    lidar_frame: str = field(default="", metadata=_meta(
        "LiDAR frame id: the static body -> lidar transform (mapping.extrinsic_*) is sent for it and the clouds' "
        "frame_id is checked against it (warned once); empty: the first cloud's frame_id"))
    tf: bool = field(default=True, metadata=_meta(
        "send odom -> base TF (off when an EKF or wheel odometry publishes that transform)"))
    invert_tf: bool = field(default=False, metadata=_meta(
        "send the TF as base -> odom (for a TF tree where the base frame already has a parent)"))
    scan_bodyframe_pub_en: bool = field(default=True, metadata=_meta(
        "publish cloud_registered_body (the registered scan in the body frame)"))
    map_en: bool = field(default=True, metadata=_meta("publish Laser_map (downsampled map cloud, transient-local)"))
    map_rate: float = field(default=0.2, metadata=_meta("Laser_map publish rate (Hz)", _positive))
    map_voxel_size: float = field(default=0.2, metadata=_meta(
        "leaf of the accumulated map cloud (Laser_map, map_save, pcd_save) (m)", _positive))
    planes_full_period: float = field(default=10.0, metadata=_meta(
        "planes: the whole plane map is re-sent this often (s) and at once to a new subscriber", _positive))
    no_data_timeout: float = field(default=5.0, metadata=_meta(
        "warn when a subscribed topic has delivered nothing for this long (s), naming the publishers seen",
        _positive))
    diagnostics_rate: float = field(default=1.0, metadata=_meta("/diagnostics publish rate (Hz)", _positive))


@dataclass
class PcdSave:
    pcd_save_en: bool = field(default=False, metadata=_meta(
        "write the accumulated map to pcd_save.map_file_path at shutdown (map_save writes it on demand)"))
    interval: int = field(default=-1, metadata=_meta(
        "-1: one file at shutdown; N > 0: also a file of every N scans (<path stem>_<k>.pcd)", _range(-1, 1_000_000)))
    map_file_path: str = field(default="PCD/scans.pcd", metadata=_meta(
        "PCD file map_save and pcd_save write (binary, x y z intensity, odom frame; relative to the working dir)"))


GROUPS = {
    "common": Common,
    "preprocess": Preprocess,
    "mapping": Mapping,
    "noise_model": NoiseModel,
    "cov_scale": CovScale,
    "cov_incremental": CovIncremental,
    "normal": Normal,
    "odometry": Odometry,
    "startup": StartupConfig,
    "axis_features": AxisFeaturesConfig,
    "publish": Publish,
    "pcd_save": PcdSave,
}


@dataclass
class ParamSpec:
    name: str  # dotted, e.g. mapping.voxel_size
    default: Any
    type: type  # bool, int, float, str, list
    item_type: Optional[type]  # for lists
    doc: str


@dataclass
class Config:
    common: Common = field(default_factory=Common)
    preprocess: Preprocess = field(default_factory=Preprocess)
    mapping: Mapping = field(default_factory=Mapping)
    noise_model: NoiseModel = field(default_factory=NoiseModel)
    cov_scale: CovScale = field(default_factory=CovScale)
    cov_incremental: CovIncremental = field(default_factory=CovIncremental)
    normal: Normal = field(default_factory=Normal)
    odometry: Odometry = field(default_factory=Odometry)
    startup: StartupConfig = field(default_factory=StartupConfig)
    axis_features: AxisFeaturesConfig = field(default_factory=AxisFeaturesConfig)
    publish: Publish = field(default_factory=Publish)
    pcd_save: PcdSave = field(default_factory=PcdSave)

    # ---- derived values, resolved in one place ----
    @property
    def sigma_omega_rad(self) -> float:
        return math.radians(self.noise_model.angle_cov)

    @property
    def time_unit(self) -> str:
        """preprocess.timestamp_unit as `pointcloud2_to_scan`'s time_unit: auto | s | ms | us | ns."""
        return TIME_UNIT_CODES[self.preprocess.timestamp_unit]

    @property
    def extrinsic(self) -> Tuple[np.ndarray, np.ndarray]:
        """(R_LI, t_LI): the LiDAR pose in the IMU frame."""
        R = np.asarray(self.mapping.extrinsic_R, dtype=float).reshape(3, 3)
        return R, np.asarray(self.mapping.extrinsic_T, dtype=float)

    # ---- flat (dotted) view ----
    def flat(self) -> Dict[str, Any]:
        out = {}
        for g in GROUPS:
            grp = getattr(self, g)
            for f in dataclasses.fields(grp):
                v = getattr(grp, f.name)
                out[f"{g}.{f.name}"] = list(v) if isinstance(v, list) else v
        return out

    def replace(self, **dotted: Any) -> "Config":
        """A copy with some dotted keys changed: cfg.replace(**{'mapping.voxel_size': 1.0})."""
        flat = self.flat()
        flat.update(dotted)
        return Config.from_flat(flat)

    @staticmethod
    def from_flat(values: Dict[str, Any], source: str = "parameters") -> "Config":
        """Build and validate from dotted keys; unknown keys and wrong types raise ConfigError.

        Keys of the reference YAMLs are read under our name (REFERENCE_ALIASES) or, when not used here
        (REFERENCE_KEYS_UNUSED), skipped with a warning."""
        specs = {s.name: s for s in param_specs()}
        cfg = Config()
        errors = []
        for key, raw in resolve_aliases(values, source).items():
            spec = specs.get(key)
            if spec is None:
                why = reference_key_unused(key)
                if why is not None:
                    log.warning("parameter '%s' in %s is not used by loglio2_ros: %s", key, source, why)
                else:
                    errors.append(unknown_key_message(key, specs.keys(), source))
                continue
            try:
                value = _coerce(spec, raw)
            except ConfigError as e:
                errors.append(str(e))
                continue
            group, name = key.split(".", 1)
            setattr(getattr(cfg, group), name, value)
        if not errors:
            errors.extend(cfg._check_ranges())
        if errors:
            raise ConfigError("; ".join(errors))
        return cfg

    def _check_ranges(self) -> List[str]:
        errors = []
        for g in GROUPS:
            grp = getattr(self, g)
            for f in dataclasses.fields(grp):
                check = f.metadata.get("check")
                if check is not None:
                    msg = check(getattr(grp, f.name))
                    if msg:
                        errors.append(f"{g}.{f.name} = {getattr(grp, f.name)!r} {msg}")
        if self.preprocess.max_range <= self.preprocess.blind:
            errors.append("preprocess.max_range must be larger than preprocess.blind")
        if self.mapping.layer_point_size and self.mapping.max_points_size <= max(self.mapping.layer_point_size):
            errors.append(f"mapping.max_points_size = {self.mapping.max_points_size} must exceed every "
                          f"mapping.layer_point_size (max {max(self.mapping.layer_point_size)})")
        return errors

    @staticmethod
    def from_yaml(path, overrides: Optional[Dict[str, Any]] = None, node_name: Optional[str] = None) -> "Config":
        flat = load_params_yaml(path, node_name=node_name)
        if overrides:
            flat.update(overrides)
        return Config.from_flat(flat, source=str(path))

    def to_yaml(self, node_name: str = "/**") -> str:
        """A ROS 2 params file of this configuration (groups as blocks, lists inline, floats as floats)."""
        import json

        def fmt(v):
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, str):
                return json.dumps(v) if (not v or v[0] in "*&!%@`{[" or ":" in v or v.strip() != v) else v
            if isinstance(v, list):
                return "[" + ", ".join(fmt(x) for x in v) + "]"
            if isinstance(v, float):  # YAML 1.1 (PyYAML) needs a '.' in the mantissa: 4e-06 -> 4.0e-06
                r = repr(v)
                m, e = (r.split("e") + [""])[:2] if "e" in r else (r, None)
                if e is not None and "." not in m:
                    r = f"{m}.0e{e}"
                return r
            return repr(v)

        lines = [f"{node_name}:", "  ros__parameters:"]
        group = None
        for key, v in self.flat().items():
            g, n = key.split(".", 1)
            if g != group:
                lines.append(f"    {g}:")
                group = g
            lines.append(f"      {n}: {fmt(v)}")
        return "\n".join(lines) + "\n"


def _coerce(spec: ParamSpec, raw: Any) -> Any:
    key = spec.name
    if spec.name == "preprocess.lidar_type":
        if isinstance(raw, bool):
            raise ConfigError(f"{key}: expected a name or an integer, got {raw!r}")
        if isinstance(raw, (int, np.integer)):
            if int(raw) not in LIDAR_TYPE_CODES:
                raise ConfigError(f"{key} = {raw} is unknown; allowed: {', '.join(LIDAR_TYPES)} or the integers "
                                  f"{sorted(LIDAR_TYPE_CODES)} ({LIDAR_TYPE_CODES})")
            return LIDAR_TYPE_CODES[int(raw)]
        if isinstance(raw, str):
            name = raw.strip().lower()
            if name not in LIDAR_TYPES:
                raise ConfigError(f"{key} = '{raw}' is unknown; allowed: {', '.join(LIDAR_TYPES)} "
                                  f"or the integers 1 (Livox), 2 (Velodyne), 3 (Ouster)")
            return name
        raise ConfigError(f"{key}: expected a name or an integer, got {type(raw).__name__}")
    return _coerce_value(key, spec.type, spec.item_type, raw)


def _coerce_value(key: str, typ: type, item_type: Optional[type], raw: Any) -> Any:
    tname = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list"}[typ]
    if typ is bool:
        if isinstance(raw, (bool, np.bool_)):
            return bool(raw)
        raise ConfigError(f"{key}: expected {tname} (true/false), got {raw!r}")
    if typ is int:
        if isinstance(raw, (int, np.integer)) and not isinstance(raw, bool):
            return int(raw)
        if isinstance(raw, float) and raw.is_integer():
            return int(raw)
        raise ConfigError(f"{key}: expected {tname}, got {raw!r}")
    if typ is float:
        if isinstance(raw, (int, float, np.integer, np.floating)) and not isinstance(raw, bool):
            v = float(raw)
            if math.isnan(v):
                raise ConfigError(f"{key}: NaN is not allowed")
            return v
        raise ConfigError(f"{key}: expected {tname}, got {raw!r}")
    if typ is str:
        if isinstance(raw, str):
            return raw
        raise ConfigError(f"{key}: expected {tname}, got {raw!r}")
    if typ is list:
        if isinstance(raw, (list, tuple, np.ndarray)):
            return [_coerce_value(f"{key}[{i}]", item_type, None, x) for i, x in enumerate(raw)]
        raise ConfigError(f"{key}: expected {tname}, got {raw!r}")
    raise ConfigError(f"{key}: unsupported type")


def param_specs() -> List[ParamSpec]:
    """Every parameter with its default, type and description (the node declares these)."""
    specs = []
    for g, cls in GROUPS.items():
        inst = cls()
        hints = {f.name: f for f in dataclasses.fields(cls)}
        for name, f in hints.items():
            default = getattr(inst, name)
            ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            if ann.startswith("List[int]"):
                typ, item = list, int
            elif ann.startswith("List[float]"):
                typ, item = list, float
            else:
                typ, item = {"bool": bool, "int": int, "float": float, "str": str}[ann], None
            specs.append(ParamSpec(f"{g}.{name}", default, typ, item, f.metadata.get("doc", "")))
    return specs


def _flatten(prefix: str, node: Any, out: Dict[str, Any]) -> None:
    if isinstance(node, dict):
        for k, v in node.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = node


def _yaml_loader():
    """PyYAML's SafeLoader reading floats as YAML 1.2 and rcl do: `4e-06` (no '.' in the mantissa) is a
    number, not the string YAML 1.1 makes of it (the reference configs write IMU noise that way)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                                 re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
                                 list("-+0123456789."))
    return Loader


def read_yaml(path) -> Any:
    """The document of a YAML file (numbers as `_yaml_loader` reads them); ConfigError when unreadable."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"parameter file not found: {p}")
    try:
        return yaml.load(p.read_text(), Loader=_yaml_loader())  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML ({str(e).splitlines()[0]})") from None


def params_sections(doc: Any) -> Optional[Dict[str, Any]]:
    """The `<node pattern>: {ros__parameters: ...}` sections of a ROS 2 params document, or None when it has
    none (a ROS 1 layout: groups at the top level)."""
    if not isinstance(doc, dict):
        return None
    found = {str(k): v for k, v in doc.items() if isinstance(v, dict) and "ros__parameters" in v}
    return found or None


def section_applies(section: str, node_fqn: str) -> bool:
    """Whether a params-file section name (`/**`, `loglio2_odom`, `/robot1/loglio2_odom`, `/**/loglio2_odom`,
    `*` wildcards) applies to the node with the fully qualified name `node_fqn` (rcl's matching rules)."""
    import re

    fqn = "/" + node_fqn.lstrip("/")
    pat = "/" + section.strip().lstrip("/")
    for p in {pat, pat.replace("/**/", "/")}:  # `/**/` also matches no namespace at all
        rx = "".join(".*" if tok == "**" else "[^/]*" if tok == "*" else re.escape(tok)
                     for tok in re.split(r"(\*\*|\*)", p))
        if re.fullmatch(rx, fqn):
            return True
    return False


def load_params_yaml(path, node_name: Optional[str] = None) -> Dict[str, Any]:
    """Dotted parameters from a ROS 2 params file (`/**:` or `<node>:` -> `ros__parameters:` -> groups).

    With `node_name`, only the sections that apply to it (`section_applies`) are read, else all of them.
    A file without `ros__parameters` (groups at the top level, like a ROS 1 config) is accepted too.
    """
    p = Path(path)
    doc = read_yaml(p)
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level")
    params: Dict[str, Any] = {}
    sections = params_sections(doc)
    if sections:
        for k, v in sections.items():
            if node_name is None or section_applies(k, node_name):
                _flatten("", v["ros__parameters"] or {}, params)
    else:
        _flatten("", doc, params)
    params.pop("use_sim_time", None)  # a ROS parameter every node has; not ours
    return params
