"""Micro-benchmark of the voxel map: update and association ms per scan on a synthetic street.

A 32-beam spinning LiDAR (HDL-32-like elevations, 900 columns) drives at ~10 m/s down a street of
box buildings, parked cars and poles; each scan is ray-cast analytically, voxel-downsampled
(0.4 m by default) and given range/bearing covariances (core.uncertainty). The same scans feed a
LUFA map and a rigorous map, so the two update costs are compared on identical input.

    python bench/bench_map.py [--scans 100] [--leaf 0.4] [--assoc-calls 4] [--json FILE]

Numba warm-up (first update/associate of a fresh map, including cache load/compile) is reported
separately and excluded from the per-scan figures. Wall time and thread CPU time are both given
(the CPU time is less sensitive to other processes on a shared machine).
"""
import argparse
import json
import sys
import time

import numpy as np

from loglio2_ros.core.uncertainty import point_covariance
from loglio2_ros.core.voxel_map import VoxelMap


def make_street(rng, length=400.0):
    """Axis-aligned boxes (lo (B,3), hi (B,3)): ground slab, facades with gaps, cars, poles."""
    lo, hi = [[-50.0, -60.0, -1.0]], [[length + 50.0, 60.0, 0.0]]
    for side in (-1.0, 1.0):
        x = -40.0
        while x < length + 40.0:
            w = rng.uniform(8.0, 25.0)
            depth = rng.uniform(6.0, 15.0)
            y0 = side * rng.uniform(9.0, 12.0)
            y1 = y0 + side * depth
            lo.append([x, min(y0, y1), 0.0])
            hi.append([x + w, max(y0, y1), rng.uniform(6.0, 20.0)])
            x += w + rng.uniform(0.0, 6.0)
        for xc in np.arange(-20.0, length + 20.0, rng.uniform(12.0, 20.0)):
            yc = side * 6.5
            lo.append([xc, yc - 0.15, 0.0])
            hi.append([xc + 0.3, yc + 0.15, 5.0])
        for xc in np.arange(0.0, length, rng.uniform(9.0, 15.0)):
            if rng.random() < 0.5:
                yc = side * rng.uniform(4.0, 5.0)
                lo.append([xc, yc - 0.9, 0.0])
                hi.append([xc + 4.2, yc + 0.9, 1.5])
    return np.array(lo), np.array(hi)


def beam_dirs(n_cols=900):
    elev = np.deg2rad(np.linspace(-30.67, 10.67, 32))
    az = np.linspace(-np.pi, np.pi, n_cols, endpoint=False)
    E, A = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def cast(origin, dirs, lo, hi, max_range=100.0):
    """Slab test of every ray against every box; nearest hit range (inf where none)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        best = np.full(dirs.shape[0], np.inf)
        for b in range(lo.shape[0]):
            t0 = (lo[b] - origin) * inv
            t1 = (hi[b] - origin) * inv
            tmin = np.nanmax(np.minimum(t0, t1), axis=1)
            tmax = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0.0)
            best = np.where(hit & (tmin < best), tmin, best)
    best[best > max_range] = np.inf
    return best


def voxel_downsample(points, leaf):
    key = np.floor(points / leaf).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    out = np.zeros((cnt.size, 3))
    np.add.at(out, inv.ravel(), points)
    return out / cnt[:, None]


def make_scans(n_scans, leaf, seed=0, speed=10.0, sigma_d=0.04, sigma_omega_deg=0.1, pose_sigma=0.02):
    rng = np.random.default_rng(seed)
    lo, hi = make_street(rng, length=speed * n_scans * 0.1 + 100.0)
    dirs = beam_dirs()
    scans = []
    for s in range(n_scans):
        origin = np.array([speed * 0.1 * s, 0.3 * np.sin(0.05 * s), 1.8])
        rng_ = cast(origin, dirs, lo, hi)
        ok = np.isfinite(rng_) & (rng_ > 2.0)
        d = rng_[ok] + rng.normal(0.0, 0.02, ok.sum())
        pts_l = dirs[ok] * d[:, None]
        pts_l = voxel_downsample(pts_l, leaf)
        cov_l = point_covariance(pts_l, sigma_d, np.deg2rad(sigma_omega_deg))
        pts_w = pts_l + origin
        # world covariance with a small isotropic pose term (attitude lever arm + position)
        rr = np.einsum("ij,ij->i", pts_l, pts_l)
        cov_w = cov_l + ((pose_sigma * 0.01) ** 2 * rr + pose_sigma ** 2 * 0.01)[:, None, None] * np.eye(3)
        scans.append((pts_w, cov_w, origin))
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=100)
    ap.add_argument("--leaf", type=float, default=0.4, help="downsampling leaf (m)")
    ap.add_argument("--assoc-calls", type=int, default=4, help="associations per scan (iEKF iterations)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=10.0, help="vehicle speed (m/s); slower = fuller voxels")
    ap.add_argument("--json", help="write results as JSON to this file")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    scans = make_scans(args.scans + 1, args.leaf, seed=args.seed, speed=args.speed)
    gen_s = time.perf_counter() - t0
    res = {"scans": args.scans, "leaf": args.leaf, "speed": args.speed, "scan_generation_s": gen_s}
    for mode in ("lufa", "rigorous"):
        res[mode] = run_map(mode, scans, args.assoc_calls, args.leaf)
    res["update_ratio_lufa_over_rigorous"] = res["lufa"]["update_ms_mean"] / res["rigorous"]["update_ms_mean"]
    print(f"scans {args.scans} at {args.speed} m/s, {res['lufa']['points_per_scan_mean']:.0f} points/scan after {args.leaf} m "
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


if __name__ == "__main__":
    sys.exit(main())
