"""`loglio2 bench peers`: ours beside DLIO, LIO-SAM, SE3-LIO, GenZ-LIO, RKO-LIO and KISS-ICP on the same
simulated recordings.

Every system receives the same in-memory recording (`loglio2_ros.sim.generate`), in arrival order (an IMU sample at its stamp, a scan
when its sweep ends), with the undistortion information it can use, and its *published default*
configuration (only the sensor description — scan lines, extrinsic — is filled in where the peer asks
for it). Ours runs likewise with the default `Config` plus the sensor keys of the recording
(`SENSOR_KEYS`: topics, LiDAR type, ring count, blind distance, extrinsic, deskewed clouds), never the
generator's noise.
Each estimate is brought to the body (IMU) frame and scored with our own
`loglio2_ros.io.trajectory.evaluate` (ATE RMSE after SE(3) alignment). Peers are optional (`pip install
'.[bench]'`): a missing one is reported as skipped with the reason, never an error.

How each peer is driven (read from its installed package source):
- KISS-ICP (`kiss_icp.kiss_icp.KissICP`, LiDAR only): `register_frame(points, per-point time offsets)`;
  it normalises the times to [0, 1] itself and deskews with its constant-velocity model to the sweep end.
  `last_pose` is the LiDAR pose at the sweep end; body pose = T_WL T_LI^-1. Config: `load_config(None)`.
- RKO-LIO (`rko_lio.lio.LIO`, LiDAR-inertial): `add_imu_measurement(acc, gyro, t_ns, extrinsic_imu2base=I)`
  and `register_scan(points, absolute per-point t_ns, extrinsic_lidar2base=T_IL, start_ns, end_ns)`, with
  the base frame = the IMU, so `pose()` is the body pose; IMU fed up to the sweep end, as its sequencer does.
  Config: `LIOConfig()`.
- GenZ-LIO (`genz_lio.GenZLIO`, LiDAR-inertial): its own `_ScanBuffer` pairs the scans (stamp + per-point
  offsets in s, rings, intensities) with the IMU exactly as its rosbag reader does, then
  `register_scan(..., timing_prepared=True)`; `Result.pose` is the body pose. Config: the packaged
  `configs/default/<velodyne|ouster>.yaml` with `preprocess.scan_line` and `mapping.extrinsic_t/_r` set
  from the recording (the file says these are placeholders to fill in).
- DLIO and LIO-SAM (`evalio.pipelines.DLIO` / `LioSAM`, the pipelines compiled into the `evalio` wheel):
  `set_params(default_params())`; `set_imu_params` gets gravity +z and the recording's IMU rate (DLIO
  reads only the gravity; LIO-SAM gets the IMU noise of its published params.yaml, `LIO_SAM_IMU`), `set_lidar_params` the ring count, column count,
  blind distance, maximum range and sweep rate, `set_imu_T_lidar` the extrinsic; then `initialize()`.
  Each scan is handed over in evalio's standard form: stamped at the sweep start, per-point times relative
  to it, organised row (ring) major with the missing returns as zero points, built from a packed cloud by
  `evalio._cpp.helpers.pc2_to_evalio`. IMU samples go in through `add_imu` in arrival order;
  `saved_estimates()` are IMU (body) poses, saved under the sweep start; DLIO's is its state at the
  median point time (DLIO's scan stamp), so it is scored there. Without a ring field the rows are elevation bins, without a
  time field the columns are azimuth bins and every point gets t = 0 (no deskewing information).
- SE3-LIO (`se3_lio.SE3LIO`, LiDAR-inertial): `SE3LIOConfig()` defaults, `lidar_extrinsic` = T_IL;
  scans and IMU are paired by its own `online_sync.OnlineSynchronizer` (the node's rule), then
  `register_frame(points, per-point offsets in s, IMU rows [t, acc, gyro], sweep start)`; returns above
  the blind distance only, as its node's `min_range`. `state.pose` is the body pose.

Absolute times handed to the LiDAR-inertial peers are shifted by `EPOCH_S` (a plausible Unix time, as a
driver would stamp them) and shifted back before scoring.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from loglio2_ros.bench import BenchError
from loglio2_ros.core.config import DEFAULT_MODE
from loglio2_ros.offline import arrival_order, scan_end  # noqa: F401 (the harness's event order, re-exported)

log = logging.getLogger(__name__)

PEERS = ("dlio", "lio-sam", "se3-lio", "genz-lio", "rko-lio", "kiss-icp")
_MODULES = {"kiss-icp": "kiss_icp", "rko-lio": "rko_lio", "genz-lio": "genz_lio", "dlio": "evalio",
            "lio-sam": "evalio", "se3-lio": "se3_lio"}
_DISTRIBUTIONS = {"dlio": "evalio", "lio-sam": "evalio"}   # peers shipped inside another package
# the configuration keys that describe the sensors, not the estimator: all a user sets on a new recording
# what a user sets for a new sensor; preprocess.deskewed says a driver's clouds are already motion-compensated
SENSOR_KEYS = ("common.lid_topic", "common.imu_topic", "preprocess.lidar_type", "preprocess.scan_line",
               "preprocess.blind", "mapping.extrinsic_T", "mapping.extrinsic_R", "preprocess.deskewed")
EPOCH_S = 1_700_000_000  # integer seconds added to the sim clock for peers that expect absolute stamps
DIVERGED_M = 2.0         # an ATE max beyond this counts as a divergence
# the built-in recordings: every scene on the 32-beam head, the street on the 16- and 64-beam heads
RUNS: Tuple[Tuple[str, str], ...] = (("street", "hdl32"), ("indoor", "hdl32"), ("campus", "hdl32"),
                                     ("tunnel", "hdl32"), ("street", "vlp16"), ("street", "os1-64"))

__all__ = ["PEERS", "RUNS", "SENSOR_KEYS", "parse_runs", "parse_peers", "peers_report", "machine_info", "sensor_params", "SystemRun", "peer_status", "arrival_order", "scan_end", "body_from_lidar_poses", "run_ours",
           "run_kiss_icp", "run_rko_lio", "run_genz_lio", "run_dlio", "run_lio_sam", "run_se3_lio", "run_peer", "score", "compare_on", "format_table", "run_cli"]


@dataclass
class SystemRun:
    """One system's trajectory on one recording: body poses at the sweep ends (sim clock) and costs."""

    name: str
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    quat: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    scan_ms: List[float] = field(default_factory=list)   # wall time of each scan's registration call
    wall_s: float = 0.0                                  # wall time of the whole feed loop (IMU included)
    scans_in: int = 0
    skipped: int = 0        # scans that produced no pose (initialisation, rejected input, too few points)
    errors: int = 0         # exceptions raised by the system (scan dropped)
    nonfinite: int = 0      # poses with NaN/inf (dropped before scoring)
    skipped_reason: Optional[str] = None   # set when the system could not run at all (not installed ...)
    config: dict = field(default_factory=dict)
    inputs: str = ""
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# helpers shared by all systems
# ----------------------------------------------------------------------------------------------
def peer_status(name: str) -> Tuple[bool, str]:
    """(installed, reason-or-version) for a peer name of `PEERS`; imports nothing heavy if absent."""
    if name not in _MODULES:
        raise BenchError(f"unknown peer {name!r}; choose from {', '.join(PEERS)}")
    mod, dist = _MODULES[name], _DISTRIBUTIONS.get(name, name)
    if importlib.util.find_spec(mod) is None:
        return False, f"{name} is not installed (pip install {dist}, or pip install '.[bench]')"
    try:
        from importlib.metadata import version

        return True, (version(dist) if dist == name else f"{dist} {version(dist)}")
    except Exception:  # pragma: no cover - metadata missing but importable
        return True, "unknown version"


def _finite_points(scan):
    """Points, per-point offsets, rings, intensities with non-finite points removed (count returned)."""
    ok = np.isfinite(scan.points).all(axis=1)
    if scan.time is not None:
        ok &= np.isfinite(scan.time)
    pts = np.ascontiguousarray(scan.points[ok], dtype=np.float64)
    times = None if scan.time is None else np.ascontiguousarray(scan.time[ok], dtype=np.float64)
    ring = None if scan.ring is None else scan.ring[ok]
    inten = None if scan.intensity is None else scan.intensity[ok]
    return pts, times, ring, inten, int((~ok).sum())


def _acc_mps2(rec) -> np.ndarray:
    """Accelerometer samples in m/s^2 (the sim can report them in g, like a Livox IMU)."""
    acc = np.asarray(rec.imu.acc, float)
    if bool((getattr(rec, "meta", None) or {}).get("imu_in_g", False)):
        acc = acc * 9.80665
    return acc


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _T_IL(rec) -> np.ndarray:
    """LiDAR pose in the IMU frame (maps LiDAR-frame points to the IMU frame)."""
    R_LI, t_LI = rec.extrinsic
    return _T(np.asarray(R_LI, float), np.asarray(t_LI, float))


def body_from_lidar_poses(T_WL: np.ndarray, extrinsic) -> np.ndarray:
    """Body (IMU) poses from LiDAR poses: T_WB = T_WL T_IL^-1, for (4,4) or (N,4,4) T_WL.

    A LiDAR-only system's world is its first LiDAR frame, not the first body frame; the difference is
    a constant rigid transform on the left, which the SE(3) alignment of the ATE absorbs.
    """
    R_LI, t_LI = extrinsic
    T_LI_inv = np.linalg.inv(_T(np.asarray(R_LI, float), np.asarray(t_LI, float)))
    return np.asarray(T_WL, float) @ T_LI_inv


def _poses_to_arrays(run: SystemRun, stamps: List[float], poses: List[np.ndarray]) -> None:
    """Fill run.t/xyz/quat from 4x4 body poses, dropping (and counting) non-finite ones."""
    from loglio2_ros.core.so3 import project_to_so3, quat_from_matrix

    t_out, xyz, quat = [], [], []
    for t, T in zip(stamps, poses):
        T = np.asarray(T, float)
        if not np.isfinite(T).all():
            run.nonfinite += 1
            continue
        t_out.append(t)
        xyz.append(T[:3, 3].copy())
        quat.append(quat_from_matrix(project_to_so3(T[:3, :3])))
    run.t = np.asarray(t_out, float)
    run.xyz = np.asarray(xyz, float).reshape(-1, 3)
    run.quat = np.asarray(quat, float).reshape(-1, 4)


# ----------------------------------------------------------------------------------------------
# ours
# ----------------------------------------------------------------------------------------------
def sensor_params(params: dict) -> dict:
    """The sensor keys (`SENSOR_KEYS`) of a recording's params; the rest (noise, rates) stays at the defaults."""
    return {k: params[k] for k in SENSOR_KEYS if k in params}


def run_ours(rec, cfg=None, mode: Optional[str] = None, name: Optional[str] = None) -> SystemRun:
    """Our pipeline on the recording (`replay.run_pipeline_on_recording`); by default the default `Config`
    with the recording's sensor keys only (`sensor_params`)."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import run_pipeline_on_recording

    source = "given Config"
    if cfg is None:
        flat = sensor_params(rec.params)
        if mode:
            flat["odometry.mode"] = mode
        cfg = Config.from_flat(flat, source="defaults + recording sensor keys")
        source = "defaults + sensor keys " + ", ".join(sorted(flat))
    pipeline, results, wall = run_pipeline_on_recording(rec, cfg)
    run = SystemRun(name=name or f"loglio2_ros ({pipeline.mode})")
    run.scans_in = len(rec.scans)
    run.wall_s = float(wall)
    run.scan_ms = [float(r.timings_ms.get("total", np.nan)) for r in results]
    run.skipped = run.scans_in - len(results)
    poses = [_T(r.R, r.p) for r in results]
    _poses_to_arrays(run, [float(r.stamp) for r in results], poses)
    run.config = {"source": source, "mode": pipeline.mode}
    run.inputs = "raw points with the recording's fields (time, ring where present), IMU, extrinsic (LiDAR-inertial)"
    run.extra = {"degenerate_scans": int(pipeline.counters.get("degenerate_scans", 0)),
                 "resets": int(pipeline.counters.get("resets", 0)),
                 "timing_ms": {s: _mean_p95(v) for s, v in pipeline.timings.items()}}
    return run


def _mean_p95(values) -> dict:
    a = np.asarray([v for v in values if np.isfinite(v)], float)
    if a.size == 0:
        return {"mean": None, "p95": None}
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95))}


def _skipped(run: SystemRun, peer: str) -> bool:
    """True (with the reason in run.skipped_reason) when the peer is not installed."""
    ok, why = peer_status(peer)
    if not ok:
        run.skipped_reason = why
    return not ok


# ----------------------------------------------------------------------------------------------
# KISS-ICP
# ----------------------------------------------------------------------------------------------
def run_kiss_icp(rec) -> SystemRun:
    """KISS-ICP (LiDAR only) with `load_config(None)` (voxel 1.0 m = max_range / 100, deskew on)."""
    run = SystemRun(name="KISS-ICP")
    if _skipped(run, "kiss-icp"):
        return run
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    odom = KissICP(config=config)
    stamps, poses = [], []
    run.scans_in = len(rec.scans)
    t_loop = time.perf_counter()
    for scan in rec.scans:
        pts, times, _, _, _ = _finite_points(scan)
        if len(pts) == 0:
            run.skipped += 1
            continue
        ts = times if times is not None else np.zeros(0)
        t0 = time.perf_counter()
        try:
            odom.register_frame(pts, ts)
        except Exception as e:  # a peer failing is a measured result, not a crash of the benchmark
            run.errors += 1
            log.warning("KISS-ICP raised on scan at %.2f s: %s", scan.stamp, e)
            continue
        run.scan_ms.append((time.perf_counter() - t0) * 1e3)
        stamps.append(scan_end(scan))
        poses.append(body_from_lidar_poses(odom.last_pose, rec.extrinsic))
    run.wall_s = time.perf_counter() - t_loop
    _poses_to_arrays(run, stamps, poses)
    run.config = {"source": "kiss_icp.config.load_config(None) (published defaults)",
                  **json.loads(config.model_dump_json())}
    run.inputs = "raw points (LiDAR frame), per-point time offsets (normalised by KISS-ICP); no IMU"
    return run


# ----------------------------------------------------------------------------------------------
# RKO-LIO
# ----------------------------------------------------------------------------------------------
def run_rko_lio(rec) -> SystemRun:
    """RKO-LIO with `LIOConfig()` defaults, base frame = IMU (extrinsic_imu2base = I, lidar2base = T_IL)."""
    run = SystemRun(name="RKO-LIO")
    if _skipped(run, "rko-lio"):
        return run
    from rko_lio.config import LIOConfig
    from rko_lio.lio import LIO
    try:
        from rko_lio.rko_lio_pybind import InputError
    except ImportError:  # pragma: no cover - older bindings
        InputError = RuntimeError

    config = LIOConfig()
    lio = LIO(config)
    T_imu2base = np.eye(4)
    T_lidar2base = _T_IL(rec)
    imu = rec.imu
    acc = _acc_mps2(rec)
    epoch_ns = EPOCH_S * 1_000_000_000
    imu_ns = epoch_ns + np.round(np.asarray(imu.t, float) * 1e9).astype(np.int64)
    stamps, poses = [], []
    run.scans_in = len(rec.scans)
    t_loop = time.perf_counter()
    for kind, i in arrival_order(rec):
        if kind == "imu":
            lio.add_imu_measurement(acc[i], imu.gyro[i], int(imu_ns[i]), extrinsic_imu2base=T_imu2base)
            continue
        scan = rec.scans[i]
        pts, times, _, _, _ = _finite_points(scan)
        if len(pts) == 0 or times is None:
            run.skipped += 1
            continue
        t_ns = epoch_ns + np.round((scan.stamp + times) * 1e9).astype(np.int64)
        t0 = time.perf_counter()
        try:
            lio.register_scan(pts, t_ns, extrinsic_lidar2base=T_lidar2base,
                              start_time_ns=int(t_ns.min()), end_time_ns=int(t_ns.max()))
        except InputError as e:   # RKO-LIO's own "dropping scan" path
            run.skipped += 1
            log.info("RKO-LIO dropped the scan at %.2f s: %s", scan.stamp, e)
            continue
        except Exception as e:
            run.errors += 1
            log.warning("RKO-LIO raised on scan at %.2f s: %s", scan.stamp, e)
            continue
        run.scan_ms.append((time.perf_counter() - t0) * 1e3)
        stamps.append(int(t_ns.max()) - epoch_ns)
        poses.append(np.asarray(lio.pose()).copy())
    run.wall_s = time.perf_counter() - t_loop
    _poses_to_arrays(run, [s * 1e-9 for s in stamps], poses)
    run.config = {"source": "rko_lio.config.LIOConfig() (published defaults)", **config.to_dict(),
                  "extrinsic_imu2base": "identity (base = IMU)", "extrinsic_lidar2base": "T_IL of the recording"}
    run.inputs = ("raw points (LiDAR frame), absolute per-point stamps in ns, IMU 200 Hz in m/s^2 up to the "
                  "sweep end, extrinsics")
    return run


# ----------------------------------------------------------------------------------------------
# GenZ-LIO
# ----------------------------------------------------------------------------------------------
def _genz_default_yaml(rec) -> Path:
    from genz_lio.packaged_configs import _config_root

    layout = str(getattr(rec, "meta", {}).get("layout", "velodyne"))
    sensor = "ouster" if "ouster" in layout or str(rec.meta.get("lidar", "")).startswith("os") else "velodyne"
    return _config_root() / "default" / f"{sensor}.yaml"


def run_genz_lio(rec) -> SystemRun:
    """GenZ-LIO with its packaged default YAML for the sensor family, scan lines and extrinsic filled in."""
    run = SystemRun(name="GenZ-LIO")
    if _skipped(run, "genz-lio"):
        return run
    import warnings

    import genz_lio
    from genz_lio.genz_lio_pybind import _ScanBuffer

    path = _genz_default_yaml(rec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the file's ROS-only sections (common, publish) are reported as unknown
        config = genz_lio.load_config(path)
    n_rings = int(rec.meta.get("n_rings") or (int(rec.scans[0].ring.max()) + 1))
    config.preprocess.scan_line = n_rings
    R_LI, t_LI = rec.extrinsic
    config.mapping.extrinsic_t = np.asarray(t_LI, float)
    config.mapping.extrinsic_r = np.asarray(R_LI, float)
    if rec.model is not None and getattr(rec.model, "rate_hz", None):
        config.preprocess.scan_rate = int(round(rec.model.rate_hz))
    odom = genz_lio.GenZLIO(config)
    buffer = _ScanBuffer(config.preprocess)
    imu = rec.imu
    acc = _acc_mps2(rec)
    t_imu = np.asarray(imu.t, float) + EPOCH_S
    stamps, poses = [], []
    run.scans_in = len(rec.scans)
    popped = 0
    t_loop = time.perf_counter()

    def drain():
        nonlocal popped
        while True:
            bundle = buffer.pop()
            if bundle is None:
                return
            popped += 1
            points, begin, end, imu_rows, times, intens, rings, _ = bundle
            if len(imu_rows) == 0:
                run.skipped += 1
                continue
            t0 = time.perf_counter()
            try:
                res = odom.register_scan(points, begin, end, imu_rows, timestamps=times, intensities=intens,
                                         rings=rings, timing_prepared=True)
            except Exception as e:
                run.errors += 1
                log.warning("GenZ-LIO raised on the scan ending at %.2f s: %s", end - EPOCH_S, e)
                continue
            run.scan_ms.append((time.perf_counter() - t0) * 1e3)
            if not res.valid:
                run.skipped += 1
                continue
            stamps.append(float(res.timestamp) - EPOCH_S)
            poses.append(np.asarray(res.pose).copy())

    for kind, i in arrival_order(rec):
        if kind == "imu":
            event = buffer.push_imu(np.array([[t_imu[i], *acc[i], *imu.gyro[i]]]))
        else:
            scan = rec.scans[i]
            pts, times, ring, inten, _ = _finite_points(scan)
            if len(pts) == 0:
                run.skipped += 1
                continue
            event = buffer.push_scan(pts, float(scan.stamp) + EPOCH_S, times,
                                     None if inten is None else np.asarray(inten, np.float32),
                                     None if ring is None else np.asarray(ring, np.float64))
            if event == 3:
                run.skipped += 1
        drain()
    drain()
    run.skipped += int(buffer.pending_scans)   # scans left without IMU coverage at the end
    run.wall_s = time.perf_counter() - t_loop
    _poses_to_arrays(run, stamps, poses)
    cfg = {"source": f"genz_lio packaged configs/default/{path.name} (published defaults)",
           "overrides": {"preprocess.scan_line": n_rings, "preprocess.scan_rate": config.preprocess.scan_rate,
                         "mapping.extrinsic_t/r": "T_IL of the recording"},
           "max_threads": int(config.max_threads)}
    run.config = cfg
    run.inputs = ("raw points (LiDAR frame), header stamp + per-point offsets in s, rings, intensities, "
                  "IMU 200 Hz (paired by GenZ-LIO's own ScanBuffer), extrinsic")
    return run


# ----------------------------------------------------------------------------------------------
# DLIO and LIO-SAM (the pipelines compiled into evalio)
# ----------------------------------------------------------------------------------------------
_EVALIO_CLASSES = {"dlio": ("DLIO", "DLIO"), "lio-sam": ("LioSAM", "LIO-SAM")}
# LIO-SAM's published IMU noise (its config/params.yaml); evalio passes ImuParams into these fields, and
# evalio's own ImuParams defaults (1e-5) are placeholders a dataset overrides
LIO_SAM_IMU = {"accel": 3.9939570888238808e-03, "gyro": 1.5636343949698187e-03,
               "accel_bias": 6.4356659353532566e-05, "gyro_bias": 3.5640318696367613e-05}


def _sensor(rec) -> dict:
    """Ring and column counts, sweep rate, blind distance and maximum range of the recording's LiDAR."""
    m = rec.model
    p = rec.params
    return {"rows": int(p.get("preprocess.scan_line") or m.n_rings), "cols": int(m.n_cols),
            "rate": float(m.rate_hz), "blind": float(p.get("preprocess.blind", m.min_range)),
            "max_range": float(m.max_range)}


def _imu_rate(rec) -> float:
    return float(1.0 / np.median(np.diff(rec.imu.t)))


def _organised_cloud(scan, sensor: dict) -> np.ndarray:
    """Row (ring) major packed cloud (x, y, z, intensity f32, t u32 ns from the sweep start, ring u16),
    missing returns as zero points: evalio's standard scan form. Column = the return's firing instant
    (per-point time x rate x columns), or its azimuth bin when the cloud has no time field; row = the ring,
    or the elevation bin between the scan's lowest and highest return (`scan_line` rows) without a ring field."""
    rows, cols = sensor["rows"], sensor["cols"]
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4"), ("ring", "<u2")])
    pts, times, ring, inten, _ = _finite_points(scan)
    if times is not None:
        col = np.round(times * sensor["rate"] * cols).astype(np.int64)
    else:   # the sweep turns clockwise from +x (azimuth decreasing), as the simulated and Velodyne heads do
        az = np.mod(-np.arctan2(pts[:, 1], pts[:, 0]), 2.0 * np.pi)
        col = np.floor(az / (2.0 * np.pi) * cols).astype(np.int64)
    col = np.clip(col, 0, cols - 1)
    if ring is None:
        elev = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
        lo, hi = (float(elev.min()), float(elev.max())) if len(elev) else (0.0, 1.0)
        ring = np.floor((elev - lo) / max(hi - lo, 1e-9) * rows)
    ring = np.clip(np.asarray(ring, np.int64), 0, rows - 1)
    idx = ring * cols + col
    a = np.zeros(rows * cols, dt)
    a["ring"] = np.repeat(np.arange(rows, dtype=np.uint16), cols)
    if times is not None:
        a["t"] = np.tile(np.round(np.arange(cols) / cols / sensor["rate"] * 1e9).astype(np.uint32), rows)
        a["t"][idx] = np.round(times * 1e9).astype(np.uint32)
    a["x"][idx], a["y"][idx], a["z"][idx] = pts.T
    if inten is not None:
        a["intensity"][idx] = inten
    return a


def _evalio_fields():
    from evalio._cpp.helpers import DataType, Field

    names = (("x", "FLOAT32", 0), ("y", "FLOAT32", 4), ("z", "FLOAT32", 8), ("intensity", "FLOAT32", 12),
             ("t", "UINT32", 16), ("ring", "UINT16", 20))
    return [Field(name=n, datatype=getattr(DataType, d), offset=o) for n, d, o in names]


def _run_evalio(rec, peer: str) -> SystemRun:
    cls_name, display = _EVALIO_CLASSES[peer]
    run = SystemRun(name=display)
    if _skipped(run, peer):
        return run
    import evalio.pipelines as pl
    from evalio._cpp.helpers import PointCloudMetadata, fill_col_row_major, pc2_to_evalio
    from evalio._cpp.types import SE3, SO3, ImuMeasurement, ImuParams, LidarParams, Stamp

    from loglio2_ros.core.so3 import quat_from_matrix

    sensor = _sensor(rec)
    pipe = getattr(pl, cls_name)()
    unused = pipe.set_params(pipe.default_params())   # every default explicitly (the C++ fields start unset)
    g = ImuParams.up()
    noise = LIO_SAM_IMU if peer == "lio-sam" else {"accel": g.accel, "gyro": g.gyro, "accel_bias": g.accel_bias,
                                                   "gyro_bias": g.gyro_bias}
    imu_params = ImuParams(**noise, bias_init=g.bias_init, integration=g.integration, gravity=g.gravity,
                           rate=_imu_rate(rec))
    pipe.set_imu_params(imu_params)
    pipe.set_lidar_params(LidarParams(num_rows=sensor["rows"], num_columns=sensor["cols"], min_range=sensor["blind"],
                                      max_range=sensor["max_range"], rate=sensor["rate"]))
    R_LI, t_LI = rec.extrinsic
    q = quat_from_matrix(np.asarray(R_LI, float))
    pipe.set_imu_T_lidar(SE3(SO3(qx=q[0], qy=q[1], qz=q[2], qw=q[3]), np.asarray(t_LI, float)))
    pipe.initialize()
    fields = _evalio_fields()
    imu = rec.imu
    acc = _acc_mps2(rec)
    epoch_ns = EPOCH_S * 1_000_000_000
    imu_ns = epoch_ns + np.round(np.asarray(imu.t, float) * 1e9).astype(np.int64)
    stamps, poses = [], []
    run.scans_in = len(rec.scans)
    # DLIO's state is the pose at the median point time of the scan (its scan_stamp), evalio saves it under
    # the sweep start: the pose is scored at the median time, the others at the stamp they are saved under
    at_median = {}
    t_loop = time.perf_counter()

    def collect():
        for stamp, pose in pipe.saved_estimates():
            ns = stamp.to_nsec()
            stamps.append((ns - epoch_ns) * 1e-9 + at_median.get(ns, 0.0))
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix(pose.rot)
            T[:3, 3] = np.asarray(pose.trans, float)
            poses.append(T)

    def quat_to_matrix(r):
        from loglio2_ros.core.so3 import matrix_from_quat

        return matrix_from_quat(np.array([r.qx, r.qy, r.qz, r.qw]))

    for kind, i in arrival_order(rec):
        if kind == "imu":
            pipe.add_imu(ImuMeasurement(Stamp.from_nsec(int(imu_ns[i])), np.asarray(imu.gyro[i], float),
                                        np.asarray(acc[i], float)))
            collect()
            continue
        scan = rec.scans[i]
        cloud = _organised_cloud(scan, sensor)
        meta = PointCloudMetadata(stamp=Stamp.from_nsec(epoch_ns + int(round(scan.stamp * 1e9))),
                                  width=sensor["cols"], height=sensor["rows"], point_step=cloud.dtype.itemsize,
                                  row_step=cloud.dtype.itemsize * sensor["cols"], is_bigendian=0, is_dense=0)
        if peer == "dlio" and scan.time is not None and len(scan.time):
            at_median[meta.stamp.to_nsec()] = float(np.median(scan.time))
        mm = pc2_to_evalio(meta, fields, cloud.tobytes())
        fill_col_row_major(mm)   # column indices of the organised cloud, as evalio's own loader sets them
        n_before = len(stamps)
        t0 = time.perf_counter()
        try:
            pipe.add_lidar(mm)
        except Exception as e:
            run.errors += 1
            log.warning("%s raised on the scan at %.2f s: %s", display, scan.stamp, e)
            continue
        run.scan_ms.append((time.perf_counter() - t0) * 1e3)
        collect()
        if len(stamps) == n_before:
            run.skipped += 1
    run.wall_s = time.perf_counter() - t_loop
    _poses_to_arrays(run, stamps, poses)
    run.config = {"source": f"evalio.pipelines.{cls_name}.default_params() (published defaults, evalio "
                            f"{pl.__name__.split('.')[0]})",
                  **{k: v for k, v in pipe.default_params().items()},
                  "imu_params": (LIO_SAM_IMU if peer == "lio-sam" else "gravity only (DLIO reads nothing else)"),
                  "lidar_params": sensor, "unused_params": dict(unused)}
    run.inputs = ("organised row-major scan (zero points where no return), stamp = sweep start, per-point t from "
                  "the start (0 without a time field), IMU in m/s^2 in arrival order, extrinsic")
    return run


def run_dlio(rec) -> SystemRun:
    """DLIO (evalio's compiled pipeline) with `DLIO.default_params()`."""
    return _run_evalio(rec, "dlio")


def run_lio_sam(rec) -> SystemRun:
    """LIO-SAM (evalio's compiled pipeline) with `LioSAM.default_params()`."""
    return _run_evalio(rec, "lio-sam")


# ----------------------------------------------------------------------------------------------
# SE3-LIO
# ----------------------------------------------------------------------------------------------
def run_se3_lio(rec) -> SystemRun:
    """SE3-LIO with `SE3LIOConfig()` defaults, paired with the IMU by its own `OnlineSynchronizer`."""
    run = SystemRun(name="SE3-LIO")
    if _skipped(run, "se3-lio"):
        return run
    from se3_lio import SE3LIO, SE3LIOConfig
    from se3_lio.online_sync import OnlineSynchronizer

    config = SE3LIOConfig()
    odom = SE3LIO(config, _T_IL(rec))
    sync = OnlineSynchronizer()
    blind = _sensor(rec)["blind"]
    imu = rec.imu
    acc = _acc_mps2(rec)
    t_imu = np.asarray(imu.t, float) + EPOCH_S
    stamps, poses = [], []
    run.scans_in = len(rec.scans)
    t_loop = time.perf_counter()
    for kind, i in arrival_order(rec):
        if kind == "imu":
            sync.add_imu([t_imu[i], *acc[i], *imu.gyro[i]])
        else:
            scan = rec.scans[i]
            pts, times, _, _, _ = _finite_points(scan)
            keep = np.einsum("ij,ij->i", pts, pts) > blind * blind
            pts = pts[keep]
            times = np.zeros(len(pts)) if times is None else times[keep]
            order = np.argsort(times, kind="stable")
            if len(pts) == 0:
                run.skipped += 1
                continue
            sync.add_scan(float(scan.stamp) + EPOCH_S, pts[order], times[order])
        for frame, imu_block in sync.drain():
            t0 = time.perf_counter()
            try:
                state, _ = odom.register_frame(frame["pts"], frame["offsets"], imu_block, frame["header_ts"])
            except Exception as e:
                run.errors += 1
                log.warning("SE3-LIO raised on the scan at %.2f s: %s", frame["header_ts"] - EPOCH_S, e)
                continue
            run.scan_ms.append((time.perf_counter() - t0) * 1e3)
            stamps.append(float(state.stamp) - EPOCH_S)
            poses.append(np.asarray(state.pose, float).copy())
    run.skipped += run.scans_in - len(stamps) - run.errors - run.skipped
    run.wall_s = time.perf_counter() - t_loop
    _poses_to_arrays(run, stamps, poses)
    run.config = {"source": "se3_lio.SE3LIOConfig() (published defaults)", **config.model_dump(),
                  "lidar_extrinsic": "T_IL of the recording", "min_range": blind}
    run.inputs = ("points above the blind distance (LiDAR frame) sorted by time, per-point offsets in s (0 without "
                  "a time field), IMU rows [t, acc m/s^2, gyro] paired by its OnlineSynchronizer, extrinsic")
    return run


RUNNERS: Dict[str, Callable] = {"dlio": run_dlio, "lio-sam": run_lio_sam, "se3-lio": run_se3_lio,
                                "genz-lio": run_genz_lio, "rko-lio": run_rko_lio, "kiss-icp": run_kiss_icp}


_NAMES = {"dlio": "DLIO", "lio-sam": "LIO-SAM", "se3-lio": "SE3-LIO", "genz-lio": "GenZ-LIO", "rko-lio": "RKO-LIO",
          "kiss-icp": "KISS-ICP"}


def _child(name: str, rec, conn) -> None:
    """Forked worker of `run_peer`: the peer's C++ stdout chatter goes to /dev/null, the run back by pipe."""
    import faulthandler

    faulthandler.disable()   # a native crash is reported by the parent, as the exit signal
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        conn.send(RUNNERS[name](rec))
    except Exception as e:   # a Python-level failure of the harness or the peer: reported, not raised
        conn.send(SystemRun(name=_NAMES[name], errors=1, skipped_reason=f"{name} raised {type(e).__name__}: {e}"))
    finally:
        conn.close()


def run_peer(name: str, rec, isolate: bool = True) -> SystemRun:
    """One peer on one recording; `isolate` runs it in a forked process, so a peer that kills its process
    (a native crash: LIO-SAM, DLIO) becomes a failed row with the exit signal instead of ending the benchmark."""
    if name not in RUNNERS:
        raise BenchError(f"unknown peer {name!r}; choose from {', '.join(PEERS)}")
    if not isolate or not peer_status(name)[0]:
        return RUNNERS[name](rec)
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(name, rec, send), daemon=True)
    proc.start()
    send.close()
    try:
        run = recv.recv()
    except EOFError:
        run = None
    proc.join()
    if run is None:
        code = proc.exitcode
        why = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        run = SystemRun(name=_NAMES[name], scans_in=len(rec.scans), errors=1,
                        skipped_reason=f"{name} crashed ({why})")
        log.warning("%s crashed on this recording (%s)", name, why)
    return run


# ----------------------------------------------------------------------------------------------
# scoring and the comparison
# ----------------------------------------------------------------------------------------------
def score(run: SystemRun, gt) -> dict:
    """ATE (SE(3)-aligned, body frame) and cost of one run; None metrics when it produced < 3 poses."""
    from loglio2_ros.io.trajectory import Trajectory, TrajectoryError, align_umeyama, evaluate, interpolate

    out = {"system": run.name, "scans": run.scans_in, "poses": int(len(run.t)), "skipped": run.skipped,
           "errors": run.errors, "nonfinite": run.nonfinite,
           "ms_per_scan": _mean_p95(run.scan_ms),
           "wall_ms_per_scan": (1e3 * run.wall_s / run.scans_in) if run.scans_in else None,
           "failures": int(run.errors + run.nonfinite),   # exceptions and non-finite poses
           "ate_rmse_m": None, "ate_max_m": None, "end_err_m": None, "coverage": None, "diverged": None,
           "config": run.config, "inputs": run.inputs, **({"extra": run.extra} if run.extra else {})}
    if run.skipped_reason:
        out["skipped_reason"] = run.skipped_reason
        return out
    gtt = gt if isinstance(gt, Trajectory) else Trajectory(*[np.asarray(a, float) for a in gt])
    est = Trajectory(run.t, run.xyz, run.quat)
    try:
        m = evaluate(gtt, est)
    except TrajectoryError as e:
        out["failure"] = str(e)
        out["diverged"] = True
        return out
    ok, gxyz, _ = interpolate(gtt, est.t, 0.02)
    R, t = align_umeyama(gxyz[ok], est.xyz[ok])
    end_err = float(np.linalg.norm(R @ est.xyz[ok][-1] + t - gxyz[ok][-1]))
    out.update({"ate_rmse_m": m["ate_rmse_m"], "ate_max_m": m["ate_max_m"], "end_err_m": end_err,
                "rel_drift_pct": m["rel_drift_pct"], "coverage": m["coverage"], "path_length_m": m["path_length_m"],
                "diverged": bool(m["ate_max_m"] > DIVERGED_M)})
    return out


def compare_on(rec, peers: Sequence[str] = PEERS, ours_modes: Sequence[str] = (DEFAULT_MODE,),
               progress: Optional[Callable[[str], None]] = None) -> List[dict]:
    """Ours (each mode) and every peer on one recording, one after the other in this process."""
    rows = []
    for mode in ours_modes:
        if progress:
            progress(f"loglio2_ros ({mode})")
        rows.append(score(run_ours(rec, mode=mode), rec.gt))
    for name in peers:
        if name not in RUNNERS:
            raise BenchError(f"unknown peer {name!r}; choose from {', '.join(PEERS)}")
        ok, why = peer_status(name)
        if not ok:
            log.warning("skipping %s: %s", name, why)
        elif progress:
            progress(name)
        rows.append(score(run_peer(name, rec), rec.gt))
    return rows


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def format_table(results: Dict[str, List[dict]]) -> str:
    """Plain-text table: one block per recording, one line per system."""
    head = (f"{'recording':<22} {'system':<22} {'ATE rmse':>9} {'ATE max':>9} {'end err':>8} "
            f"{'ms/scan':>8} {'p95':>7} {'poses':>9} {'skip':>5} {'fail':>5}  note")
    lines = [head, "-" * len(head)]
    for key, rows in results.items():
        for r in rows:
            ms = r["ms_per_scan"] or {}
            note = r.get("skipped_reason") or r.get("failure") or ("DIVERGED" if r.get("diverged") else "")
            lines.append(f"{key:<22} {r['system']:<22} {_fmt(r['ate_rmse_m']):>9} {_fmt(r['ate_max_m']):>9} "
                         f"{_fmt(r['end_err_m'], '.2f'):>8} {_fmt(ms.get('mean'), '.1f'):>8} "
                         f"{_fmt(ms.get('p95'), '.1f'):>7} {r['poses']:>4}/{r['scans']:<4} {r['skipped']:>5} "
                         f"{r.get('failures', 0):>5}  {note}")
        lines.append("")
    return "\n".join(lines)


def _warm_up_ours() -> float:
    """Compile / load our numba kernels on a tiny recording so the timed runs carry no JIT."""
    from loglio2_ros.sim import generate

    rec = generate("street", seed=123, duration=1.5, lidar="hdl32")
    t0 = time.perf_counter()
    run_ours(rec)
    return time.perf_counter() - t0


def parse_runs(text: Optional[str]) -> List[Tuple[str, str]]:
    """'street/hdl32,indoor' -> [(scene, lidar)] (lidar hdl32 when omitted); empty -> `RUNS`."""
    if not text:
        return list(RUNS)
    out = []
    for item in text.split(","):
        scene, _, lidar = item.strip().partition("/")
        if scene:
            out.append((scene, lidar or "hdl32"))
    return out


def parse_peers(text: Optional[str]) -> List[str]:
    """Comma list of `PEERS` names; None -> all, 'none' -> []."""
    names = list(PEERS) if text is None else [p.strip() for p in str(text).split(",") if p.strip() and p.strip() != "none"]
    for n in names:
        if n not in RUNNERS:
            raise BenchError(f"unknown peer {n!r}; choose from {', '.join(PEERS)}")
    return names


def peers_report(peers: Sequence[str]) -> dict:
    """{peer: {installed, detail}}, printed one line each (a missing peer: SKIPPED with the reason)."""
    status = {}
    for p in peers:
        ok, why = peer_status(p)
        status[p] = {"installed": ok, "detail": why}
        print(f"{p:<9} {'installed ' + why if ok else 'SKIPPED: ' + why}", flush=True)
    return status


def machine_info() -> dict:
    """CPU count, load average at the start and Python version: the context of every timing."""
    return {"cpus": os.cpu_count(), "load_avg_1_5_15": list(os.getloadavg()), "python": sys.version.split()[0]}


def run_cli(args) -> int:
    """`loglio2 bench peers [--json FILE] [--runs street/hdl32,...] [--duration 20]`."""
    from loglio2_ros.sim import generate

    runs = parse_runs(getattr(args, "runs", None))
    duration = float(getattr(args, "duration", None) or 20.0)
    seed = int(getattr(args, "seed", None) or 0)
    peers = parse_peers(getattr(args, "peers", None))
    modes = [m.strip() for m in str(getattr(args, "modes", None) or DEFAULT_MODE).split(",") if m.strip()]
    report = {"machine": machine_info(), "duration_s": duration, "seed": seed, "peers": peers_report(peers),
              "divergence_threshold_m": DIVERGED_M, "recordings": {}}
    report["ours_warmup_s"] = _warm_up_ours()
    print(f"our JIT warm-up (not in the timings): {report['ours_warmup_s']:.1f} s", flush=True)
    table_in = {}
    for scene, lidar in runs:
        t0 = time.perf_counter()
        rec = generate(scene, seed=seed, duration=duration, lidar=lidar)
        key = f"{scene}/{lidar}/{duration:.0f}s"
        print(f"{key}: simulated in {time.perf_counter() - t0:.1f} s, {len(rec.scans)} scans, "
              f"path {rec.meta.get('path_length_m', float('nan')):.0f} m", flush=True)
        rows = compare_on(rec, peers=peers, ours_modes=modes, progress=lambda n: print(f"  running {n} ...", flush=True))
        report["recordings"][key] = {"scene": scene, "lidar": lidar, "seed": seed, "duration_s": duration,
                                     "path_length_m": rec.meta.get("path_length_m"), "systems": rows}
        table_in[key] = rows
        del rec
    report["machine"]["load_avg_end"] = list(os.getloadavg())
    print()
    print(format_table(table_in))
    print(f"machine: {report['machine']}")
    if getattr(args, "json", None):
        Path(args.json).write_text(json.dumps(report, indent=2, default=_json_default))
        print(f"wrote {args.json}")
    return 0


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


def main(argv: Optional[List[str]] = None) -> int:
    """`python -m loglio2_ros.bench.peers ...` is `loglio2 bench peers ...`."""
    from loglio2_ros.cli import main as cli_main

    return cli_main(["bench", "peers", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
