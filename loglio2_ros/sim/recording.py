"""Synthetic LiDAR-inertial recordings: generate in memory, write as a bag + ground truth + params.

Not a paper section: it replaces the M2DGR-style recordings of the paper's experiments (§VI) with
scenes whose geometry, motion and sensor noise are known exactly. The LiDAR pose is
T_WL(t) = T_WB(t) * T_LI (body = IMU), with every column cast from its own T_WL(t_c).
"""
from dataclasses import dataclass, field
import logging
from pathlib import Path
import time
import zlib

import numpy as np

from ..core import so3
from ..core.measurements import ImuSamples, Scan
from .imu import GRAVITY, ImuNoise, simulate_imu
from .lidar import LidarModel, LidarNoise, get_model
from .motion import Trajectory, make_trajectory
from .scenes import SCENES, Scene, build_scene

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

    scans:     list[Scan] (LiDAR frame, motion distorted, ring, time offsets in s, stamp = column 0)
    imu:       ImuSamples (body frame; acc in m/s^2, or g when meta['imu_in_g'])
    gt:        (t (K,), xyz (K,3), quat (K,4) xyzw): body (IMU) pose in the world at the IMU rate
    extrinsic: (R_LI (3,3), t_LI (3,)): LiDAR pose in the IMU frame
    params:    dotted ROS parameter names -> values matching the simulated sensors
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
    trajectory: Trajectory = None
    model: LidarModel = None
    bias: dict = field(default_factory=dict)

    def lidar_pose(self, t):
        """World pose of the LiDAR at times t: (R_WL (N,3,3), p_WL (N,3)), exact (analytic)."""
        st = self.trajectory.evaluate(t)
        R_LI, t_LI = self.extrinsic
        return st.R @ R_LI, st.p + st.R @ t_LI


def _rngs(scene, seed):
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(scene.encode())])
    return [np.random.default_rng(s) for s in ss.spawn(4)]   # trajectory, scene, imu, lidar


def _params(model: LidarModel, lnoise: LidarNoise, inoise: ImuNoise, imu_rate, R_LI, t_LI) -> dict:
    q = inoise.q_blocks(imu_rate)
    return {
        "common.lid_topic": model.topic,
        "common.imu_topic": IMU_TOPIC,
        "common.lidar_time_offset": 0.0,
        "preprocess.lidar_type": model.lidar_type,
        "preprocess.scan_line": model.n_rings,
        "preprocess.scan_rate": float(model.rate_hz),
        "preprocess.Horizon_SCAN": model.n_cols,
        "preprocess.blind": float(model.min_range),
        "preprocess.max_range": float(model.max_range),
        "mapping.extrinsic_T": [float(x) for x in t_LI],
        "mapping.extrinsic_R": [float(x) for x in np.asarray(R_LI).reshape(-1)],
        "noise_model.ranging_cov": float(lnoise.sigma_d),
        "noise_model.angle_cov": float(lnoise.sigma_omega_deg),
        "noise_model.acc_cov": float(q["acc_cov"]),
        "noise_model.gyr_cov": float(q["gyr_cov"]),
        "noise_model.b_acc_cov": float(q["b_acc_cov"]),
        "noise_model.b_gyr_cov": float(q["b_gyr_cov"]),
        "cov_scale.incident_cov_scale": float(lnoise.incident_scale),
        "cov_scale.incident_cov_max": float(lnoise.incident_max),
    }


def generate(scene, seed, duration, lidar="hdl32", imu_rate=200.0, imu_in_g=False, noise=True, *,
             n_cols=None, roughness=True, t_rest=2.0, lidar_noise=None, imu_noise=None,
             extrinsic=None) -> Recording:
    """Simulate `duration` seconds of `scene` with LiDAR `lidar` and a 6-axis IMU.

    noise=False turns off all sensor noise (LiDAR range/bearing/dropouts, IMU white noise and
    biases); the scene's surface roughness stays unless roughness=False. n_cols overrides the
    LiDAR's columns (fast tests). lidar_noise / imu_noise replace the default noise models.
    The params always describe the nominal noise models (a filter needs non-zero variances).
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
    imu_in_g = bool(imu_in_g) or model.imu_in_g
    r_traj, r_scene, r_imu, r_lidar = _rngs(scene, seed)
    lnoise_nom = lidar_noise or LidarNoise()
    inoise_nom = imu_noise or ImuNoise()
    lnoise = lnoise_nom if noise else LidarNoise.none()
    inoise = inoise_nom if noise else ImuNoise.none()
    if extrinsic is None:
        R_LI, t_LI = so3.exp(np.array(DEFAULT_ROTVEC_LI)), np.array(DEFAULT_T_LI)
    else:
        R_LI, t_LI = np.asarray(extrinsic[0], float), np.asarray(extrinsic[1], float)

    # trajectory, then a scene laid out around it
    traj = make_trajectory(scene, r_traj, duration, t_rest)
    ts = np.linspace(0.0, duration, max(200, int(duration * 20)))
    path_xy = traj.evaluate(ts).p[:, :2]
    if traj.path.closed:   # lay the scene out around the whole loop, not just the driven part
        s_all = np.linspace(0.0, traj.path.perimeter, 720, endpoint=False)
        path_xy = np.vstack([path_xy, traj.path(s_all)[0]])
    sc = build_scene(scene, r_scene, path_xy, (float(path_xy[:, 0].min()), float(path_xy[:, 0].max())))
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
    col_off = np.arange(model.n_cols) / model.n_cols * period
    scans = []
    totals = {"rays": 0, "no_return": 0, "too_close": 0, "dropout": 0}
    t_cast = 0.0
    for k in range(n_scans):
        stamp = k * period
        tc = np.minimum(stamp + col_off, duration)
        sk = traj.evaluate(tc)
        R_WL = sk.R @ R_LI
        p_WL = sk.p + sk.R @ t_LI
        t0 = time.perf_counter()
        sw = model.sweep(stamp, arrays, p_WL, R_WL, lnoise, r_lidar)
        t_cast += time.perf_counter() - t0
        for key in totals:
            totals[key] += sw["counters"][key]
        scan_meta = {"counters": sw["counters"]}
        if "tag" in sw:  # Livox: the driver's per-point tags
            scan_meta.update(tag=sw["tag"], lidar_type="livox")
        scans.append(Scan(stamp=stamp, points=sw["points"], intensity=sw["intensity"], ring=sw["ring"],
                          time=col_off[sw["col"]], time_unit="s", frame_id=LIDAR_FRAME, meta=scan_meta))
    wall = time.perf_counter() - t_wall
    meta = {
        "scene": scene, "seed": int(seed), "duration": duration, "lidar": model.name, "n_cols": model.n_cols,
        "n_rings": model.n_rings, "layout": model.layout, "imu_rate": float(imu_rate), "imu_in_g": bool(imu_in_g),
        "gravity": GRAVITY, "noise": bool(noise), "roughness": bool(roughness), "t_rest": float(t_rest),
        "lidar_noise": lnoise.__dict__.copy(), "imu_noise": inoise.__dict__.copy(),
        "counters": totals, "n_primitives": len(sc), "primitives": sc.counts(),
        "path_length_m": traj.path_length(duration), "wall_s": wall, "cast_s": t_cast,
        "imu_topic": IMU_TOPIC, "lidar_topic": model.topic, "lidar_frame": LIDAR_FRAME, "imu_frame": IMU_FRAME,
    }
    log.info("simulated %s/%s: %d scans, %.0f points/scan, %d IMU samples in %.1f s", scene, model.name,
             len(scans), np.mean([len(s) for s in scans]) if scans else 0.0, len(imu), wall)
    return Recording(scans, imu, gt, (R_LI, t_LI), _params(model, lnoise_nom, inoise_nom, imu_rate, R_LI, t_LI),
                     meta, sc, traj, model, {"gyro": bg, "acc": ba})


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
    """Write out_dir/bag (ROS 2 bag dir, or bag.bag for ros1), groundtruth.tum, params.yaml.

    Messages are written in arrival order: a sweep when its last column has fired (bag time =
    stamp + period, header stamp = scan start), IMU samples at their stamps. An existing bag is
    an error unless overwrite=True. Returns dict(bag=Path, groundtruth=Path, params=Path).
    """
    from ..io.bags import BagWriter, imu_message, pointcloud_message
    from ..io.pointcloud import cloud_array
    from ..io.trajectory import write_tum
    from .livox import custom_msgtype, livox_cdr

    if storage not in ("mcap", "sqlite3", "ros1"):
        raise ValueError(f"unknown storage {storage!r}; use mcap, sqlite3 or ros1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / ("bag.bag" if storage == "ros1" else "bag")
    if overwrite:
        _remove_old_bag(bag)
    layout = rec.meta.get("layout", "velodyne")
    lid_topic = rec.params["common.lid_topic"]
    imu_topic = rec.params["common.imu_topic"]
    period = 1.0 / float(rec.params["preprocess.scan_rate"])
    events = [(float(s.stamp) + period, 0, i) for i, s in enumerate(rec.scans)]
    events += [(float(t), 1, j) for j, t in enumerate(rec.imu.t)]
    events.sort()
    with BagWriter(bag, storage=storage) as w:
        w.add_topic(imu_topic, "sensor_msgs/msg/Imu")
        custom = layout == "livox" and livox_format == "custom"
        w.add_topic(lid_topic, custom_msgtype(storage) if custom else "sensor_msgs/msg/PointCloud2")
        for t_arr, kind, i in events:
            t_ns = int(round(t_arr * 1e9))
            if kind == 1:
                w.write(imu_topic, t_ns, imu_message(rec.imu.t[i], rec.imu.gyro[i], rec.imu.acc[i], frame_id=IMU_FRAME))
            else:
                s = rec.scans[i]
                if layout == "livox":
                    w.write_raw(lid_topic, t_ns, livox_cdr(s, livox_format, LIDAR_FRAME))
                    continue
                arr = cloud_array(s.points, intensity=s.intensity, ring=s.ring, time=s.time, layout=layout)
                w.write(lid_topic, t_ns, pointcloud_message(arr, s.stamp, frame_id=LIDAR_FRAME))
    gt_path = out / "groundtruth.tum"
    write_tum(gt_path, *rec.gt)
    params_path = out / "params.yaml"
    params_path.write_text(params_yaml(rec.params))
    return {"bag": bag, "groundtruth": gt_path, "params": params_path}


def run_cli(args) -> int:
    """`loglio2 sim`: generate and write a recording, print what was generated."""
    t0 = time.perf_counter()
    rec = generate(args.scene, seed=args.seed, duration=args.duration, lidar=getattr(args, "lidar", "hdl32"),
                   imu_in_g=bool(getattr(args, "imu_in_g", False)))
    t_gen = time.perf_counter() - t0
    paths = write_recording(rec, args.out, storage=getattr(args, "format", "mcap"),
                            overwrite=bool(getattr(args, "overwrite", False)),
                            livox_format=getattr(args, "livox_format", "pointcloud2"))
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
    for k, p in paths.items():
        print(f"  {k}: {p}")
    return 0
