"""`loglio2 bench map`: update and association ms per scan of the voxel map, LUFA against rigorous.

The scans of a simulated street (`sim.generate`, hdl32, from `DRIVE_IN_S` on) are brought to the world frame with the exact
LiDAR pose of every point's firing instant (ground-truth undistortion, so the map sees no odometry error),
voxel-downsampled with `core.preprocess.voxel_downsample` (0.4 m by default) and given range/bearing
covariances (`core.uncertainty.point_covariance`) plus a small isotropic pose term. The same scans feed a
LUFA map and a rigorous map, so the two update costs are compared on identical input.

    loglio2 bench map [--scans 100] [--leaf 0.4] [--assoc-calls 4] [--json FILE]

Numba warm-up (first update/associate of a fresh map, including cache load/compile) is reported
separately and excluded from the per-scan figures. Wall time and thread CPU time are both given
(the CPU time is less sensitive to other processes on a shared machine).
"""
import json
import time

import numpy as np

from loglio2_ros.core import so3
from loglio2_ros.core.preprocess import voxel_downsample
from loglio2_ros.core.uncertainty import point_covariance
from loglio2_ros.core.voxel_map import VoxelMap


DRIVE_IN_S = 6.0   # the simulated drive starts at rest: the scans from here on are at street speed


def make_scans(n_scans, leaf, seed=0, sigma_d=0.04, sigma_omega_deg=0.1, pose_sigma=0.02):
    """[(points_w (M,3), covs_w (M,3,3), sensor position (3,))] of `n_scans` simulated street scans."""
    from loglio2_ros.sim import generate

    rec = generate("street", seed=seed, duration=DRIVE_IN_S + (n_scans + 1) * 0.1, lidar="hdl32")
    scans = []
    for scan in [s for s in rec.scans if s.stamp >= DRIVE_IN_S][:n_scans]:
        ok = np.isfinite(scan.points).all(axis=1) & (np.linalg.norm(scan.points, axis=1) > 2.0)
        pts_l, t = scan.points[ok].astype(float), scan.stamp + scan.time[ok]
        R_WL, p_WL = rec.lidar_pose(t)
        pts_w = np.einsum("nij,nj->ni", R_WL, pts_l) + p_WL     # each point from its own LiDAR pose
        R0, p0 = rec.lidar_pose(np.array([scan.stamp]))
        local = (pts_w - p0[0]) @ R0[0]                           # undistorted, in the LiDAR frame at the stamp
        nan_normals = np.full_like(local, np.nan)
        local, _, _ = voxel_downsample(local, np.zeros(len(local)), nan_normals, leaf)
        cov_l = point_covariance(local, sigma_d, np.deg2rad(sigma_omega_deg))
        rr = np.einsum("ij,ij->i", local, local)
        # world covariance: rotated sensor covariance plus a small isotropic pose term (attitude lever arm + position)
        cov_w = np.einsum("ij,njk,lk->nil", R0[0], cov_l, R0[0])
        cov_w += ((pose_sigma * 0.01) ** 2 * rr + pose_sigma ** 2 * 0.01)[:, None, None] * np.eye(3)
        scans.append((local @ R0[0].T + p0[0], cov_w, p0[0].copy()))
    return scans


def run_map(mode, scans, assoc_calls, leaf):
    vm = VoxelMap(mode=mode)
    t0 = time.perf_counter()
    vm.update(scans[0][0], scans[0][1], sensor_pos=scans[0][2])
    warm_update = time.perf_counter() - t0
    t0 = time.perf_counter()
    vm.associate(scans[1][0], scans[1][1], sensor_pos=scans[1][2])
    warm_assoc = time.perf_counter() - t0
    upd, asc, npts, valid, upd_cpu, asc_cpu = [], [], [], [], [], []
    counts = {"rigorous": 0, "lufa": 0}
    for pts, cov, origin in scans[1:]:
        a = None
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(assoc_calls):
            a = vm.associate(pts, cov, sensor_pos=origin)
        asc.append((time.perf_counter() - t0) / assoc_calls * 1e3)
        asc_cpu.append((time.thread_time() - c0) / assoc_calls * 1e3)
        valid.append(float(a.valid.mean()))
        t0, c0 = time.perf_counter(), time.thread_time()
        info = vm.update(pts, cov, sensor_pos=origin)
        upd.append((time.perf_counter() - t0) * 1e3)
        upd_cpu.append((time.thread_time() - c0) * 1e3)
        vm.prune(origin)
        npts.append(pts.shape[0])
        counts["rigorous"] += info["rigorous"]
        counts["lufa"] += info["lufa"]
    upd, asc = np.array(upd), np.array(asc)
    st = vm.stats()
    return {
        "mode": mode,
        "warmup_update_s": warm_update,
        "warmup_associate_s": warm_assoc,
        "update_ms_mean": float(upd.mean()), "update_ms_p95": float(np.percentile(upd, 95)),
        "update_ms_median": float(np.median(upd)),
        "update_cpu_ms_mean": float(np.mean(upd_cpu)),
        "associate_cpu_ms_mean": float(np.mean(asc_cpu)),
        "associate_ms_mean": float(asc.mean()), "associate_ms_p95": float(np.percentile(asc, 95)),
        "points_per_scan_mean": float(np.mean(npts)),
        "valid_fraction_mean": float(np.mean(valid)),
        "rigorous_per_scan": counts["rigorous"] / len(upd),
        "lufa_per_scan": counts["lufa"] / len(upd),
        "map": {k: st[k] for k in ("roots", "voxels", "planes", "frozen", "voxels_per_layer",
                                   "points_absorbed", "dropped_frozen", "bytes")},
        "update_ms_series": upd.round(3).tolist(),
    }


def run_cli(args) -> int:
    """`loglio2 bench map`: both maps on the same scans, figures printed, JSON written to `args.json`."""
    t0 = time.perf_counter()
    scans = make_scans(args.scans + 1, args.leaf, seed=args.seed)
    gen_s = time.perf_counter() - t0
    res = {"scans": args.scans, "leaf": args.leaf, "scan_generation_s": gen_s}
    for mode in ("lufa", "rigorous"):
        res[mode] = run_map(mode, scans, args.assoc_calls, args.leaf)
    res["update_ratio_lufa_over_rigorous"] = res["lufa"]["update_ms_mean"] / res["rigorous"]["update_ms_mean"]
    print(f"scans {args.scans}, {res['lufa']['points_per_scan_mean']:.0f} points/scan after {args.leaf} m "
          f"downsampling (generated in {gen_s:.1f} s)")
    for mode in ("lufa", "rigorous"):
        r = res[mode]
        print(f"{mode:9s} update mean {r['update_ms_mean']:6.2f} ms (cpu {r['update_cpu_ms_mean']:6.2f}) "
              f"p95 {r['update_ms_p95']:6.2f} ms | associate mean {r['associate_ms_mean']:5.2f} ms "
              f"(cpu {r['associate_cpu_ms_mean']:5.2f}) p95 {r['associate_ms_p95']:5.2f} ms | "
              f"valid {r['valid_fraction_mean']:.2f} | rigorous/scan {r['rigorous_per_scan']:.0f} "
              f"lufa/scan {r['lufa_per_scan']:.0f} | warm-up update {r['warmup_update_s']:.2f} s "
              f"associate {r['warmup_associate_s']:.2f} s")
        print(f"{'':9s} map: {r['map']}")
    print(f"update ratio lufa / rigorous = {res['update_ratio_lufa_over_rigorous']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0
