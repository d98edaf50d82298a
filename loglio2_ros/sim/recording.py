"""Synthetic LiDAR-inertial recordings: generate in memory, write as a bag + ground truth + params.

Not a paper section: it replaces the M2DGR-style recordings of the paper's experiments (§VI) with
scenes whose geometry, motion and sensor noise are known exactly. The LiDAR pose is
T_WL(t) = T_WB(t) * T_LI (body = IMU), with every column cast from its own T_WL(t_c).
"""
import dataclasses
from dataclasses import dataclass, field
import logging
from pathlib import Path
import time
import zlib

import numpy as np

from ..core import so3
from ..core.measurements import ImuSamples, Scan
from .imu import GRAVITY, ImuNoise, simulate_imu
from .lidar import LidarModel, LidarNoise, get_model, simulate_sweep
from .motion import Motion, make_trajectory
from .scenes import SCENES, Scene, add_dynamic_objects, add_vegetation, build_scene

log = logging.getLogger(__name__)

IMU_TOPIC = "/imu/data"
LIDAR_FRAME = "lidar"
IMU_FRAME = "imu"
# a non-trivial LiDAR pose in the IMU frame: p_I = R_LI p_L + t_LI
DEFAULT_T_LI = (0.1, -0.05, 0.2)
DEFAULT_ROTVEC_LI = (0.02, -0.035, 0.05)   # rad (about 1.1, -2.0, 2.9 deg)


@dataclass
class Recording:
    """A simulated recording.

    scans:     list[Scan] (LiDAR frame, motion distorted unless deskewed, ring, time offsets in s,
               stamp = column 0 on the LiDAR clock = true time + meta['time_offset'])
    imu:       ImuSamples (body frame; acc in m/s^2, or g when meta['imu_in_g'])
    gt:        (t (K,), xyz (K,3), quat (K,4) xyzw): body (IMU) pose in the world at the IMU rate (IMU clock)
    extrinsic: (R_LI (3,3), t_LI (3,)): LiDAR pose in the IMU frame
    params:    dotted ROS parameter names -> values a user knows of the sensors (topics, LiDAR type and
               geometry, blind distance, extrinsic, what the cloud carries): never the noise
    truth:     the generator's noise model as config keys (noise_model.*, cov_scale.*, and the
               common.lidar_time_offset that undoes the clock offset), for tests about the noise model
    meta:      scene, seed, lidar, noise settings, counters, timing
    scene, trajectory, model: the exact scene primitives, analytic trajectory and LiDAR model
    """

    scans: list
    imu: ImuSamples
    gt: tuple
    extrinsic: tuple
    params: dict
    meta: dict = field(default_factory=dict)
    scene: Scene = None
    trajectory: Motion = None
    model: LidarModel = None
    bias: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)

    def lidar_pose(self, t):
        """World pose of the LiDAR at true (IMU-clock) times t: (R_WL (N,3,3), p_WL (N,3)), exact (analytic)."""
        st = self.trajectory.evaluate(t)
        R_LI, t_LI = self.extrinsic
        return st.R @ R_LI, st.p + st.R @ t_LI


def _rngs(scene, seed, n=4):
    """Independent streams: trajectory, scene, imu, lidar, then with n=7 (used only by the optional
    layers) moving objects, vegetation layout, foliage return depths; the first four do not depend on n."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(scene.encode())])
    return [np.random.default_rng(s) for s in ss.spawn(n)]


def sensor_params(model: LidarModel, R_LI, t_LI, deskewed=False) -> dict:
    """The parameters a user sets for these sensors: topics, LiDAR type and geometry, blind distance,
    extrinsic, and preprocess.deskewed for clouds that are already motion-compensated (no times, none recovered,
    no undistortion)."""
    p = {
        "common.lid_topic": model.topic,
        "common.imu_topic": IMU_TOPIC,
        "preprocess.lidar_type": model.lidar_type,
        "preprocess.scan_line": model.n_rings,
        "preprocess.scan_rate": float(model.rate_hz),
        "preprocess.Horizon_SCAN": model.n_cols,
        "preprocess.blind": float(model.min_range),
        "preprocess.max_range": float(model.max_range),
        "mapping.extrinsic_T": [float(x) for x in t_LI],
        "mapping.extrinsic_R": [float(x) for x in np.asarray(R_LI).reshape(-1)],
    }
    if deskewed:
        p["preprocess.deskewed"] = True
    return p


def truth_params(lnoise: LidarNoise, inoise: ImuNoise, imu_rate, time_offset=0.0) -> dict:
    """The generator's noise model (and clock offset) as config keys; not part of a recording's params."""
    q = inoise.q_blocks(imu_rate)
    return {
        "common.lidar_time_offset": -float(time_offset) if time_offset else 0.0,
        "noise_model.ranging_cov": float(lnoise.sigma_d),
        "noise_model.angle_cov": float(lnoise.sigma_omega_deg),
        "noise_model.acc_cov": float(q["acc_cov"]),
        "noise_model.gyr_cov": float(q["gyr_cov"]),
        "noise_model.b_acc_cov": float(q["b_acc_cov"]),
        "noise_model.b_gyr_cov": float(q["b_gyr_cov"]),
        "cov_scale.incident_cov_scale": float(lnoise.incident_scale),
        "cov_scale.incident_cov_max": float(lnoise.incident_max),
    }


def _params(model: LidarModel, lnoise: LidarNoise, inoise: ImuNoise, imu_rate, R_LI, t_LI) -> dict:
    """A recording's params (bench.longrun builds its lazily generated recording with this): the sensor
    keys only; the noise arguments are the generator's and stay out of them."""
    return sensor_params(model, R_LI, t_LI)


DROPPABLE_FIELDS = ("time", "ring")
# generate()'s keyword arguments that `loglio2 sim` exposes as flags, with their defaults
DEFAULTS = {"t_rest": 2.0, "imu_rate": 200.0, "initial_speed": 0.0, "drop_fields": (), "deskewed": False,
            "imu_grade": "mems", "lidar_noise_scale": 1.0, "imu_noise_scale": 1.0, "range_noise_slope": 0.0,
            "dropout": 0.0, "time_offset": 0.0, "dynamic_objects": 0, "vegetation": False}
VARIATIONS = tuple(DEFAULTS)


def _check_options(drop_fields, imu_grade, lidar_noise_scale, imu_noise_scale, range_noise_slope, dropout,
                   time_offset, dynamic_objects):
    bad = [f for f in drop_fields if f not in DROPPABLE_FIELDS]
    if bad:
        raise ValueError(f"drop_fields {bad}: only {', '.join(DROPPABLE_FIELDS)} can be dropped")
    if imu_grade not in ("mems", "tactical"):
        raise ValueError(f"unknown imu_grade {imu_grade!r}; use mems or tactical")
    if not (lidar_noise_scale > 0 and imu_noise_scale > 0):
        raise ValueError("lidar_noise_scale and imu_noise_scale must be positive")
    if not range_noise_slope >= 0:
        raise ValueError("range_noise_slope must be >= 0")
    if not 0.0 <= dropout < 1.0:
        raise ValueError("dropout must be in [0, 1)")
    if not abs(time_offset) < 0.5:
        raise ValueError("time_offset must be within +-0.5 s")
    if int(dynamic_objects) != dynamic_objects or dynamic_objects < 0:
        raise ValueError("dynamic_objects must be a non-negative integer")


def _deskew(points, col, R_WL, p_WL):
    """Points of each column moved into the LiDAR frame of column 0 (the scan stamp):
    p' = R_0^T (R_c p + p_c - p_0)."""
    pw = np.einsum("nij,nj->ni", R_WL[col], points) + p_WL[col]
    return (pw - p_WL[0]) @ R_WL[0]


def generate(scene, seed, duration, lidar="hdl32", imu_rate=200.0, imu_in_g=False, noise=True, *,
             n_cols=None, roughness=True, t_rest=2.0, lidar_noise=None, imu_noise=None, extrinsic=None,
             initial_speed=0.0, drop_fields=(), deskewed=False, imu_grade="mems", lidar_noise_scale=1.0,
             imu_noise_scale=1.0, range_noise_slope=0.0, dropout=0.0, time_offset=0.0, dynamic_objects=0,
             vegetation=False) -> Recording:
    """Simulate `duration` seconds of `scene` with LiDAR `lidar` and a 6-axis IMU.

    noise=False turns off all sensor noise (LiDAR range/bearing/dropouts, IMU white noise and
    biases); the scene's surface roughness stays unless roughness=False. n_cols overrides the
    LiDAR's columns (fast tests). lidar_noise / imu_noise replace the default noise models
    (imu_grade "mems" or "tactical" picks the IMU's default); lidar_noise_scale / imu_noise_scale
    multiply their standard deviations; range_noise_slope adds sigma = slope x range to the ranging
    noise; dropout is a fraction of returns missing on top of the sensor's own.
    initial_speed > 0 with t_rest=0: a moving start along a bend. drop_fields ("time", "ring")
    leaves those fields out of the clouds; deskewed=True writes clouds motion-compensated to the
    scan stamp's pose, without a time field. time_offset shifts the LiDAR stamps against the IMU
    clock (ground truth stays on the IMU clock). dynamic_objects cars/pedestrians move through the
    scene; vegetation adds bushes and tree crowns with scattered returns. The IMU reports g when
    imu_in_g or when the LiDAR's built-in IMU does (model.imu_in_g: Mid-360).
    The params carry only what a user knows of the sensors; rec.truth the generator's noise model
    (nominal even when noise=False, so a filter given it has non-zero variances).
    """
    t_wall = time.perf_counter()
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {', '.join(SCENES)}")
    model = get_model(lidar, n_cols)
    duration = float(duration)
    if not duration >= 1.0 / model.rate_hz:
        raise ValueError(f"duration {duration} s is shorter than one sweep ({1.0 / model.rate_hz} s)")
    if imu_rate <= 0:
        raise ValueError("imu_rate must be positive")
    drop_fields = tuple(drop_fields)
    _check_options(drop_fields, imu_grade, lidar_noise_scale, imu_noise_scale, range_noise_slope, dropout,
                   time_offset, dynamic_objects)
    imu_in_g = bool(imu_in_g) or model.imu_in_g
    r_traj, r_scene, r_imu, r_lidar, r_dyn, r_veg, r_depth = _rngs(scene, seed, 7)
    lnoise_nom = lidar_noise or LidarNoise()
    inoise_nom = imu_noise or ImuNoise.grade(imu_grade)
    if lidar_noise_scale != 1.0:
        lnoise_nom = lnoise_nom.scaled(lidar_noise_scale)
    if imu_noise_scale != 1.0:
        inoise_nom = inoise_nom.scaled(imu_noise_scale)
    if range_noise_slope > 0:
        lnoise_nom = dataclasses.replace(lnoise_nom, range_slope=float(range_noise_slope))
    if dropout > 0:
        lnoise_nom = dataclasses.replace(lnoise_nom, dropout=1.0 - (1.0 - lnoise_nom.dropout) * (1.0 - dropout))
    lnoise = lnoise_nom if noise else LidarNoise.none()
    inoise = inoise_nom if noise else ImuNoise.none()
    if extrinsic is None:
        R_LI, t_LI = so3.exp(np.array(DEFAULT_ROTVEC_LI)), np.array(DEFAULT_T_LI)
    else:
        R_LI, t_LI = np.asarray(extrinsic[0], float), np.asarray(extrinsic[1], float)

    # trajectory, then a scene laid out around it
    traj = make_trajectory(scene, r_traj, duration, t_rest, initial_speed)
    ts = np.linspace(0.0, duration, max(200, int(duration * 20)))
    path_t = traj.evaluate(ts).p[:, :2]
    path_xy = path_t
    if traj.path.closed:   # lay the scene out around the whole loop, not just the driven part
        s_all = np.linspace(0.0, traj.path.perimeter, 720, endpoint=False)
        path_xy = np.vstack([path_xy, traj.path(s_all)[0]])
    x_range = (float(path_xy[:, 0].min()), float(path_xy[:, 0].max()))
    sc = build_scene(scene, r_scene, path_xy, x_range)
    if vegetation:
        add_vegetation(sc, r_veg, path_xy, x_range)
    if dynamic_objects:
        add_dynamic_objects(sc, r_dyn, dynamic_objects, ts, path_t, duration)
    arrays = list(sc.arrays())
    if not roughness:
        arrays[4] = np.zeros_like(arrays[4])
    arrays = tuple(arrays)

    # IMU and ground truth at the IMU rate
    n_imu = int(np.floor(duration * imu_rate + 1e-9)) + 1
    t_imu = np.arange(n_imu) / imu_rate
    st = traj.evaluate(t_imu)
    imu, bg, ba = simulate_imu(st, inoise, r_imu, imu_rate, imu_in_g)
    quat = np.array([so3.quat_from_matrix(R) for R in st.R])
    gt = (t_imu, st.p.copy(), quat)

    # motion-distorted sweeps
    n_scans = int(np.floor(duration * model.rate_hz + 1e-9))
    period = 1.0 / model.rate_hz
    col_off = model.column_offsets()
    has_time = "time" not in drop_fields and not deskewed
    has_ring = "ring" not in drop_fields
    scans = []
    totals = {"rays": 0, "no_return": 0, "too_close": 0, "dropout": 0}
    t_cast = 0.0
    n_dynamic_pts = 0
    moving = arrays[8]
    for k in range(n_scans):
        stamp = k * period
        tc = np.minimum(stamp + col_off, duration)
        sk = traj.evaluate(tc)
        R_WL = sk.R @ R_LI
        p_WL = sk.p + sk.R @ t_LI
        t0 = time.perf_counter()
        sw = simulate_sweep(model, arrays, p_WL, R_WL, lnoise, r_lidar, model.directions(k), t_col=tc,
                            veg_rng=r_depth)
        sw = model.driver_output(sw, r_lidar)
        t_cast += time.perf_counter() - t0
        for key, v in sw["counters"].items():  # (Livox adds noise_returns)
            totals[key] = totals.get(key, 0) + v
        prim = sw["prim"]
        n_dynamic_pts += int(moving[prim[prim >= 0]].sum())  # prim -1: a return of no primitive (noise)
        pts = _deskew(sw["points"], sw["col"], R_WL, p_WL) if deskewed else sw["points"]
        livox = {"tag": sw["tag"], "lidar_type": "livox"} if "tag" in sw else {}  # the driver's per-point tags
        scans.append(Scan(stamp=stamp + time_offset, points=pts,
                          intensity=sw["intensity"], ring=sw["ring"] if has_ring else None,
                          time=col_off[sw["col"]] if has_time else None, time_unit="s" if has_time else "none",
                          frame_id=LIDAR_FRAME, **livox))
    wall = time.perf_counter() - t_wall
    meta = {
        "scene": scene, "seed": int(seed), "duration": duration, "lidar": model.name, "n_cols": model.n_cols,
        "n_rings": model.n_rings, "layout": model.layout, "imu_rate": float(imu_rate), "imu_in_g": bool(imu_in_g),
        "gravity": GRAVITY, "noise": bool(noise), "roughness": bool(roughness), "t_rest": float(t_rest),
        "lidar_noise": lnoise.__dict__.copy(), "imu_noise": inoise.__dict__.copy(),
        "counters": totals, "n_primitives": len(sc), "primitives": sc.counts(),
        "path_length_m": traj.path_length(duration), "wall_s": wall, "cast_s": t_cast,
        "imu_topic": IMU_TOPIC, "lidar_topic": model.topic, "lidar_frame": LIDAR_FRAME, "imu_frame": IMU_FRAME,
        "initial_speed": float(initial_speed), "drop_fields": drop_fields, "deskewed": bool(deskewed),
        "imu_grade": imu_grade, "lidar_noise_scale": float(lidar_noise_scale),
        "imu_noise_scale": float(imu_noise_scale), "range_noise_slope": float(range_noise_slope),
        "dropout": float(dropout), "time_offset": float(time_offset), "dynamic_objects": int(dynamic_objects),
        "dynamic_points": n_dynamic_pts, "vegetation": bool(vegetation),
    }
    log.info("simulated %s/%s: %d scans, %.0f points/scan, %d IMU samples in %.1f s", scene, model.name,
             len(scans), np.mean([len(s) for s in scans]) if scans else 0.0, len(imu), wall)
    return Recording(scans, imu, gt, (R_LI, t_LI), sensor_params(model, R_LI, t_LI, deskewed), meta, sc, traj,
                     model, {"gyro": bg, "acc": ba}, truth_params(lnoise_nom, inoise_nom, imu_rate, time_offset))


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------

def params_yaml(params: dict, node="/**") -> str:
    """ROS 2 params-file text: node -> ros__parameters -> nested groups (floats stay floats)."""
    import yaml

    nested: dict = {}
    for key, value in params.items():
        parts = key.split(".")
        d = nested
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        if isinstance(value, np.generic):
            value = value.item()
        d[parts[-1]] = value
    return yaml.safe_dump({node: {"ros__parameters": nested}}, sort_keys=False, default_flow_style=None)


def _remove_old_bag(bag: Path) -> None:
    """Delete a previous output bag at `bag` (a ROS 2 bag directory or a ROS 1 file) only."""
    import shutil

    if bag.is_dir():
        if not (bag / "metadata.yaml").exists():
            raise FileExistsError(f"{bag} exists and is not a ROS 2 bag directory; not overwriting it")
        shutil.rmtree(bag)
    elif bag.exists():
        bag.unlink()


def write_recording(rec: Recording, out_dir, storage="mcap", overwrite=False, livox_format="pointcloud2") -> dict:
    """Write out_dir/bag (ROS 2 bag dir, or bag.bag for ros1), groundtruth.tum, params.yaml (the
    sensor keys, rec.params) and truth.yaml (the generator's noise model, rec.truth, in the same
    format: a config overlay for tests about the noise model).

    Messages are written in arrival order: a sweep when its last column has fired (bag time =
    true stamp + period, header stamp = scan start on the LiDAR clock), IMU samples at their
    stamps. A cloud lacking its time or ring field is written with the generic layout holding only
    the fields it has. Livox sweeps are written as the driver publishes them (`livox.livox_cdr`):
    `livox_format` pointcloud2 (xfer_format 0) or custom (CustomMsg, which needs the time and line
    fields). An existing bag is an error unless overwrite=True.
    Returns dict(bag=Path, groundtruth=Path, params=Path, truth=Path).
    """
    from ..io.bags import BagWriter, imu_message, pointcloud_message
    from ..io.pointcloud import cloud_array
    from ..io.trajectory import write_tum
    from .livox import LIVOX_FORMATS, custom_msgtype, livox_cdr

    if storage not in ("mcap", "sqlite3", "ros1"):
        raise ValueError(f"unknown storage {storage!r}; use mcap, sqlite3 or ros1")
    if livox_format not in LIVOX_FORMATS:
        raise ValueError(f"unknown livox_format {livox_format!r}; use {' or '.join(LIVOX_FORMATS)}")
    layout = rec.meta.get("layout", "velodyne")
    custom = layout == "livox" and livox_format == "custom"
    if custom and any(s.ring is None or s.time is None for s in rec.scans):
        raise ValueError("a Livox CustomMsg carries every point's offset_time and line: write clouds without "
                         "time or ring (drop_fields, deskewed) with livox_format pointcloud2")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / ("bag.bag" if storage == "ros1" else "bag")
    if overwrite:
        _remove_old_bag(bag)
    lid_topic = rec.params["common.lid_topic"]
    imu_topic = rec.params["common.imu_topic"]
    period = 1.0 / float(rec.params["preprocess.scan_rate"])
    offset = float(rec.meta.get("time_offset", 0.0))
    events = [(float(s.stamp) - offset + period, 0, i) for i, s in enumerate(rec.scans)]
    events += [(float(t), 1, j) for j, t in enumerate(rec.imu.t)]
    events.sort()
    with BagWriter(bag, storage=storage) as w:
        w.add_topic(imu_topic, "sensor_msgs/msg/Imu")
        w.add_topic(lid_topic, custom_msgtype(storage) if custom else "sensor_msgs/msg/PointCloud2")
        for t_arr, kind, i in events:
            t_ns = int(round(t_arr * 1e9))
            if kind == 1:
                w.write(imu_topic, t_ns, imu_message(rec.imu.t[i], rec.imu.gyro[i], rec.imu.acc[i], frame_id=IMU_FRAME))
            else:
                s = rec.scans[i]
                full = s.ring is not None and s.time is not None
                if layout == "livox" and full:
                    w.write_raw(lid_topic, t_ns, livox_cdr(s, livox_format, LIDAR_FRAME))
                    continue
                arr = cloud_array(s.points, intensity=s.intensity, ring=s.ring, time=s.time,
                                  layout=layout if full else "generic", stamp=s.stamp)  # (hesai: absolute times)
                w.write(lid_topic, t_ns, pointcloud_message(arr, s.stamp, frame_id=LIDAR_FRAME))
    gt_path = out / "groundtruth.tum"
    write_tum(gt_path, *rec.gt)
    params_path = out / "params.yaml"
    params_path.write_text(params_yaml(rec.params))
    truth_path = out / "truth.yaml"
    truth_path.write_text(params_yaml(rec.truth))
    return {"bag": bag, "groundtruth": gt_path, "params": params_path, "truth": truth_path}


def run_cli(args) -> int:
    """`loglio2 sim`: generate and write a recording, print what was generated (exit 2 and one line
    on an invalid option)."""
    import sys

    t0 = time.perf_counter()
    variations = {k: getattr(args, k) for k in VARIATIONS if getattr(args, k, None) is not None}
    if "t_rest" not in variations:
        variations["t_rest"] = 0.0 if variations.get("initial_speed", 0.0) > 0 else 2.0
    try:
        rec = generate(args.scene, seed=args.seed, duration=args.duration, lidar=getattr(args, "lidar", "hdl32"),
                       imu_in_g=bool(getattr(args, "imu_in_g", False)), **variations)
        t_gen = time.perf_counter() - t0
        paths = write_recording(rec, args.out, storage=getattr(args, "format", "mcap"),
                                overwrite=bool(getattr(args, "overwrite", False)),
                                livox_format=getattr(args, "livox_format", "pointcloud2"))
    except ValueError as e:
        print(f"loglio2 sim: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    m = rec.meta
    pts = np.array([len(s) for s in rec.scans])
    c = m["counters"]
    print(f"scene {m['scene']} seed {m['seed']}, lidar {m['lidar']} ({m['n_rings']}x{m['n_cols']}), "
          f"{m['duration']:.1f} s, {m['n_primitives']} primitives")
    print(f"scans: {len(rec.scans)}, points/scan: mean {pts.mean():.0f} (min {pts.min()}, max {pts.max()}); "
          f"dropped rays: no return {c['no_return']}, too close {c['too_close']}, dropout {c['dropout']}")
    print(f"IMU samples: {len(rec.imu)} at {m['imu_rate']:.0f} Hz{' (acc in g)' if m['imu_in_g'] else ''}; "
          f"path length {m['path_length_m']:.1f} m")
    print(f"wall time: {wall:.1f} s (generate {t_gen:.1f} s, ray casting {m['cast_s']:.1f} s, "
          f"writing {wall - t_gen:.1f} s)")
    changed = {k: m[k] for k in VARIATIONS if k in m and m[k] != DEFAULTS.get(k)}
    if changed:
        print("variations: " + ", ".join(f"{k}={v}" for k, v in changed.items()) +
              (f"; {m['dynamic_points']} points on moving objects" if m["dynamic_objects"] else ""))
    for k, p in paths.items():
        print(f"  {k}: {p}")
    return 0
