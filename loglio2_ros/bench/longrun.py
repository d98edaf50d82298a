"""`loglio2 bench longrun`: memory and per-scan time over a long simulated run.

Not a paper section: it checks that the odometry of §VI can run for hours. A campus loop (laps of a
~160 m loop at 3-7 m/s) is simulated *lazily*: trajectory, scene and IMU stream are made up front (small),
each sweep is ray cast just before it is fed, and nothing per scan is kept but the pose, so the memory
measured is the pipeline's. `mapping.det_range` keeps the configuration default unless given (the pruning
bound itself is tested in test/test_robustness.py with a small det_range). Reported in 1-minute buckets of sensor time: per-scan time (mean, p95, from the
pipeline's own `total` timing), resident memory (current RSS, not the peak), map roots and bytes; then the
last bucket against the first and the second as ratios (also for the process CPU time of each scan's calls, which a
busy machine does not inflate) (the first bucket holds the numba warm-up, the
second is the steady state) and the ATE of the whole run.
"""
from __future__ import annotations

import json
import logging
import os
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)

BUCKET_S = 60.0
DEFAULT_SCENE = "campus"
DEFAULT_DET_RANGE = None  # None: the configuration default (100 m: the whole loop stays mapped)


def current_rss_mb() -> float:
    """Resident set size now (MB), from /proc/self/statm (falls back to the peak where /proc is absent)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bucketize(t: Sequence[float], scan_ms: Sequence[float], rss_mb: Sequence[float],
              bucket_s: float = BUCKET_S, extra: Optional[Dict[str, Sequence[float]]] = None) -> List[dict]:
    """Per-bucket statistics of per-scan samples at sensor times t (s from the start).

    Bucket b holds the samples with b*bucket_s <= t < (b+1)*bucket_s. Each bucket: start_s, n, scan_ms_mean,
    scan_ms_p95, rss_mb (the last sample's), rss_mb_max, and for each `extra` series its last value.
    """
    t = np.asarray(t, dtype=float)
    ms = np.asarray(scan_ms, dtype=float)
    rss = np.asarray(rss_mb, dtype=float)
    if not (t.shape == ms.shape == rss.shape):
        raise ValueError("t, scan_ms and rss_mb must have the same length")
    if bucket_s <= 0:
        raise ValueError("bucket_s must be > 0")
    out = []
    if t.size == 0:
        return out
    idx = np.floor(t / bucket_s).astype(np.int64)
    for b in np.unique(idx):
        m = idx == b
        row = {"start_s": float(b * bucket_s), "n": int(m.sum()), "scan_ms_mean": float(ms[m].mean()),
               "scan_ms_p95": float(np.percentile(ms[m], 95)), "rss_mb": float(rss[m][-1]),
               "rss_mb_max": float(rss[m].max())}
        for name, series in (extra or {}).items():
            row[name] = float(np.asarray(series, dtype=float)[m][-1])
        out.append(row)
    return out


def ratios(buckets: List[dict], key: str) -> dict:
    """last/first and last/second of buckets[*][key] (None where there are too few buckets)."""
    v = [b[key] for b in buckets]
    return {"last_over_first": v[-1] / v[0] if len(v) >= 2 and v[0] else None,
            "last_over_second": v[-1] / v[1] if len(v) >= 3 and v[1] else None}


class LazyRecording:
    """A simulated recording whose sweeps are ray cast on demand (same models as `sim.generate`)."""

    def __init__(self, scene: str, seed: int, duration: float, lidar: str = "hdl32", n_cols: Optional[int] = None,
                 imu_rate: float = 200.0, t_rest: float = 2.0):
        from loglio2_ros.core import so3
        from loglio2_ros.sim import recording as R
        from loglio2_ros.sim.imu import ImuNoise, simulate_imu
        from loglio2_ros.sim.lidar import LidarNoise, beam_directions, get_model
        from loglio2_ros.sim.motion import make_trajectory
        from loglio2_ros.sim.scenes import build_scene

        self.model = model = get_model(lidar, n_cols)
        r_traj, r_scene, r_imu, self._r_lidar = R._rngs(scene, seed)
        self.duration = float(duration)
        self.traj = traj = make_trajectory(scene, r_traj, self.duration, t_rest)
        ts = np.linspace(0.0, self.duration, max(200, int(self.duration * 20)))
        path_xy = traj.evaluate(ts).p[:, :2]
        if traj.path.closed:
            s_all = np.linspace(0.0, traj.path.perimeter, 720, endpoint=False)
            path_xy = np.vstack([path_xy, traj.path(s_all)[0]])
        sc = build_scene(scene, r_scene, path_xy, (float(path_xy[:, 0].min()), float(path_xy[:, 0].max())))
        self.arrays = tuple(sc.arrays())
        self.lnoise, inoise = LidarNoise(), ImuNoise()
        n_imu = int(np.floor(self.duration * imu_rate + 1e-9)) + 1
        t_imu = np.arange(n_imu) / imu_rate
        st = traj.evaluate(t_imu)
        self.imu, _, _ = simulate_imu(st, inoise, r_imu, imu_rate, False)
        self.gt_t, self.gt_p = t_imu, st.p.copy()
        self.gt_q = np.array([so3.quat_from_matrix(Rm) for Rm in st.R])
        self.extrinsic = (so3.exp(np.array(R.DEFAULT_ROTVEC_LI)), np.array(R.DEFAULT_T_LI))
        self.params = R._params(model, self.lnoise, inoise, imu_rate, *self.extrinsic)
        self.path_length_m = traj.path_length(self.duration)
        self._dirs = beam_directions(model)
        self.period = 1.0 / model.rate_hz
        self.n_scans = int(np.floor(self.duration * model.rate_hz + 1e-9))
        self._col_off = np.arange(model.n_cols) / model.n_cols * self.period

    def scan(self, k: int):
        from loglio2_ros.core.measurements import Scan
        from loglio2_ros.sim.lidar import simulate_sweep

        stamp = k * self.period
        tc = np.minimum(stamp + self._col_off, self.duration)
        sk = self.traj.evaluate(tc)
        R_LI, t_LI = self.extrinsic
        sw = simulate_sweep(self.model, self.arrays, sk.p + sk.R @ t_LI, sk.R @ R_LI, self.lnoise, self._r_lidar,
                            self._dirs)
        return Scan(stamp=stamp, points=sw["points"], intensity=sw["intensity"], ring=sw["ring"],
                    time=self._col_off[sw["col"]], time_unit="s", frame_id="lidar")


def run_longrun(duration: float = 600.0, scene: str = DEFAULT_SCENE, seed: int = 0, n_cols: Optional[int] = None,
                det_range: Optional[float] = DEFAULT_DET_RANGE, bucket_s: float = BUCKET_S, progress: bool = True) -> dict:
    from loglio2_ros.core.config import Config
    from loglio2_ros.core.odometry import Pipeline
    from loglio2_ros.io.trajectory import Trajectory, evaluate

    t_wall = time.perf_counter()
    rec = LazyRecording(scene, seed, duration, n_cols=n_cols)
    over = {} if det_range is None else {"mapping.det_range": float(det_range)}
    from loglio2_ros.bench.peers import sensor_params

    cfg = Config.from_flat(dict(sensor_params(rec.params), **over))
    pipe = Pipeline(cfg)
    imu = rec.imu
    t_s, ms, rss, roots, mbytes = [], [], [], [], []
    cpu_t, cpu_ms = [], []
    est_t, est_p, est_q = [], [], []
    feed_s = 0.0
    sim_s = 0.0
    j = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=rec.n_scans, unit="scan", desc="longrun", leave=False)

    def take(results):
        for r in results:
            t_s.append(r.stamp)
            ms.append(r.timings_ms.get("total", np.nan))
            rss.append(current_rss_mb())
            st = pipe.voxel_map.stats()
            roots.append(st["roots"])
            mbytes.append(st["bytes"] / 2**20)
            est_t.append(r.stamp)
            est_p.append(r.p.copy())
            est_q.append(r.quat.copy())

    for k in range(rec.n_scans):
        t0 = time.perf_counter()
        scan = rec.scan(k)
        sim_s += time.perf_counter() - t0
        arrival = scan.stamp + (float(scan.time.max()) if len(scan.time) else 0.0)
        t0, c0 = time.perf_counter(), time.process_time()
        while j < len(imu) and imu.t[j] <= arrival:
            pipe.add_imu(imu.t[j], imu.gyro[j], imu.acc[j])
            j += 1
        out = pipe.add_scan(scan)
        poll = getattr(pipe, "poll", None)
        if poll is not None:
            out = out + poll()
        feed_s += time.perf_counter() - t0
        cpu_t.append(scan.stamp)
        cpu_ms.append((time.process_time() - c0) * 1e3)  # CPU time of this scan's calls: robust to a busy machine
        take(out)
        if bar is not None:
            bar.update(1)
    while j < len(imu):
        pipe.add_imu(imu.t[j], imu.gyro[j], imu.acc[j])
        j += 1
    take(pipe.flush())
    if bar is not None:
        bar.close()
    ok = np.isfinite(ms)  # scans held for the static initialisation get their pose later, without timings
    buckets = bucketize(np.asarray(t_s)[ok], np.asarray(ms)[ok], np.asarray(rss)[ok], bucket_s,
                        extra={"map_roots": np.asarray(roots)[ok], "map_mb": np.asarray(mbytes)[ok]})
    cpu = bucketize(cpu_t, cpu_ms, np.zeros(len(cpu_ms)), bucket_s)
    for b, c in zip(buckets, cpu):
        if b["start_s"] == c["start_s"]:
            b["cpu_ms_mean"], b["cpu_ms_p95"] = c["scan_ms_mean"], c["scan_ms_p95"]
    ate = None
    if est_t:
        m = evaluate(Trajectory(rec.gt_t, rec.gt_p, rec.gt_q),
                     Trajectory(np.asarray(est_t), np.asarray(est_p), np.asarray(est_q)))
        ate = {"ate_rmse_m": m["ate_rmse_m"], "ate_max_m": m["ate_max_m"], "rel_drift_pct": m.get("rel_drift_pct")}
    summary = pipe.summary()
    return {
        "scene": scene, "seed": seed, "duration_s": float(duration), "lidar": rec.model.name,
        "n_cols": rec.model.n_cols, "det_range_m": float(cfg.mapping.det_range), "path_length_m": float(rec.path_length_m),
        "bucket_s": float(bucket_s), "scans": rec.n_scans, "scans_processed": len(est_t),
        "scans_untimed": int(np.count_nonzero(~ok)),  # results without a 'total' (scans held for the init)
        "buckets": buckets,
        "scan_ms_ratio": ratios(buckets, "scan_ms_mean") if buckets else None,
        "cpu_ms_ratio": ratios(buckets, "cpu_ms_mean") if buckets and all("cpu_ms_mean" in b for b in buckets) else None,
        "rss_ratio": ratios(buckets, "rss_mb") if buckets else None,
        "map_mb_ratio": ratios(buckets, "map_mb") if buckets else None,
        "pipeline_s": feed_s, "simulation_s": sim_s, "wall_s": time.perf_counter() - t_wall,
        "counters": summary["counters"], "map": summary["map"], "ate": ate,
    }


def _fmt_ratio(r: Optional[dict]) -> str:
    if not r:
        return "n/a"
    f = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
    return f"last/first {f(r['last_over_first'])}, last/second {f(r['last_over_second'])}"


def print_report(res: dict) -> None:
    print(f"longrun: {res['scene']} ({res['lidar']} x {res['n_cols']} columns), {res['duration_s']:.0f} s, "
          f"{res['path_length_m']:.0f} m driven, det_range {res['det_range_m']:.0f} m; "
          f"{res['scans_processed']}/{res['scans']} scans processed")
    print(f"{'minute':>6} {'scans':>6} {'ms/scan':>8} {'p95':>7} {'CPU ms':>7} {'RSS MB':>8} {'map MB':>7} {'roots':>6}")
    for b in res["buckets"]:
        print(f"{b['start_s'] / 60:6.1f} {b['n']:6d} {b['scan_ms_mean']:8.1f} {b['scan_ms_p95']:7.1f} "
              f"{b.get('cpu_ms_mean', float('nan')):7.1f} {b['rss_mb']:8.1f} {b['map_mb']:7.1f} {b['map_roots']:6.0f}")
    print(f"per-scan time: {_fmt_ratio(res['scan_ms_ratio'])} (wall, pipeline 'total')")
    print(f"per-scan CPU:  {_fmt_ratio(res.get('cpu_ms_ratio'))}")
    print(f"RSS:           {_fmt_ratio(res['rss_ratio'])}")
    print(f"map bytes:     {_fmt_ratio(res['map_mb_ratio'])}")
    if res.get("ate"):
        print(f"ATE RMSE {res['ate']['ate_rmse_m']:.3f} m (max {res['ate']['ate_max_m']:.3f} m)")
    nz = {k: v for k, v in res["counters"].items() if v}
    if nz:
        print("counters: " + ", ".join(f"{k}={v}" for k, v in nz.items()))
    print(f"wall {res['wall_s']:.0f} s (pipeline {res['pipeline_s']:.0f} s, simulation {res['simulation_s']:.0f} s)")


def run_cli(args) -> int:
    """`loglio2 bench longrun [--duration S] [--json FILE]`."""
    duration = float(getattr(args, "duration", 600.0) or 600.0)
    if duration < 2 * BUCKET_S:
        log.warning("a %.0f s run gives fewer than two %.0f s buckets; the ratios need >= 3 minutes", duration,
                    BUCKET_S)
    res = run_longrun(duration=duration, scene=getattr(args, "scene", DEFAULT_SCENE) or DEFAULT_SCENE,
                      n_cols=getattr(args, "n_cols", None), det_range=getattr(args, "det_range", None),
                      progress=not getattr(args, "no_progress", False))
    print_report(res)
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
