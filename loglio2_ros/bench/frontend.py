"""Front-end cost per scan and per raw point: PointCloud2 parsing, ring and time recovery, the blind / range /
decimation filters, and Ring FALS on the range image (image, FALS, median), on 16- to 128-beam clouds.

Clouds: simulated VLP-16 (16 x 1800), HDL-32 (32 x 1800), a 64 x 2000 head (`loglio2 sim`'s 64-beam layout
when there is one, else a uniform 64-beam table) and the real Ouster OS-1-128 scan shipped in test/data
(128 x 1024, organised, invalid returns as zeros). Each stage is timed alone (median of `repeats` runs after a
warm-up call); "preprocess" is the whole `preprocess.preprocess` call with the default configuration, once with
the cloud's ring and time fields and once without them (recovered). Prints a table and writes JSON.

Usage: loglio2 bench frontend [--json out.json] [--repeats N] (from a source checkout: the real scan is test/data)
"""
from __future__ import annotations

import json
import lzma
import sys
import time
from pathlib import Path

import numpy as np

from loglio2_ros.core import ring_fals as rf
from loglio2_ros.core.config import Config
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.preprocess import _filter_chain, preprocess
from loglio2_ros.core.scan_layout import recover_rings, times_from_azimuth

REAL_SCAN = Path(__file__).resolve().parents[2] / "test" / "data" / "ouster_os1_128_scan.cdr.xz"


def _median_ms(fn, repeats):
    """Median ms of CPU time of this thread (numba kernels and numpy run in it), after a warm-up call: on a
    shared machine wall time mostly measures the other processes."""
    fn()  # warm-up (compilation, caches)
    ts = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        ts.append((time.thread_time() - t0) * 1e3)
    return float(np.median(ts))


def _wall_ms(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def _sim_cloud(lidar, n_cols=None):
    from loglio2_ros.sim import generate, lidar as sim_lidar

    if lidar not in sim_lidar.MODELS:  # a uniform stand-in for a 64-beam layout the simulator lacks
        sim_lidar.MODELS[lidar] = sim_lidar.LidarModel(lidar, 64, -24.9, 2.0, 2000, max_range=120.0)
    s = generate("street", 1, 0.3, lidar=lidar, n_cols=n_cols, t_rest=0.0).scans[-1]
    return None, s


def _real_cloud():
    from loglio2_ros.io.bags import typestore

    msg = typestore().deserialize_cdr(lzma.decompress(REAL_SCAN.read_bytes()), "sensor_msgs/msg/PointCloud2")
    from loglio2_ros.io.pointcloud import pointcloud2_to_scan

    return msg, pointcloud2_to_scan(msg)


def bench_cloud(name, msg, scan, cfg, repeats):
    """Per-stage milliseconds for one cloud (dict)."""
    pp = cfg.preprocess
    n_rings, n_cols = int(scan.ring.max()) + 1, int(pp.Horizon_SCAN)
    kw = dict(blind=pp.blind, point_filter_num=pp.point_filter_num, n_rings=n_rings, n_cols=n_cols,
              max_range=pp.max_range, scan_rate=pp.scan_rate)
    pts = np.ascontiguousarray(scan.points, dtype=np.float64)
    ring = scan.ring.astype(np.int64)
    bare = Scan(scan.stamp, scan.points, intensity=scan.intensity)
    out = preprocess(scan, **kw)
    row = {"cloud": name, "raw_points": int(len(scan)), "kept_points": int(len(out)),
           "normal_fraction": out.counters["normal_points"] / max(1, len(out))}
    if msg is not None:
        from loglio2_ros.io.pointcloud import pointcloud2_to_scan

        row["parse"] = _median_ms(lambda: pointcloud2_to_scan(msg), repeats)
    row["rings"] = _median_ms(lambda: recover_rings(pts, n_rings), repeats)
    row["times"] = _median_ms(lambda: times_from_azimuth(pts, ring, n_rings, pp.scan_rate), repeats)
    row["filter"] = _median_ms(lambda: preprocess(scan, compute_normals=False, **kw), repeats)
    rng = np.zeros((n_rings, n_cols))
    vec = np.zeros((n_rings, n_cols, 3))
    pix = np.empty(len(pts), dtype=np.int64)
    row["fals_image"] = _median_ms(lambda: rf._build_image(pts, ring, n_rings, n_cols, rng, vec, pix), repeats)
    nrmp = np.full((n_rings + 2 * rf._PAD, n_cols, 3), np.nan)
    nrm = nrmp[rf._PAD:n_rings + rf._PAD]
    row["fals_normals"] = _median_ms(
        lambda: rf._fals_normals(rng, vec, 1, 5, False, np.zeros(n_rings), nrm), repeats)
    sel = np.empty(len(pts), dtype=np.int64)  # the kept points, as preprocess selects them
    n_sel = _filter_chain(pts, np.zeros(0), False, ring.copy(), n_rings, pp.blind ** 2, pp.max_range ** 2,
                          pp.point_filter_num, sel)[-1]
    kept_pix = np.ascontiguousarray(pix[sel[:n_sel]])
    med = np.empty((kept_pix.shape[0], 3))
    row["fals_median"] = _median_ms(lambda: rf._median_gather(nrmp, 2, kept_pix, med), repeats)
    row["preprocess"] = _median_ms(lambda: preprocess(scan, **kw), repeats)
    row["preprocess_no_fields"] = _median_ms(lambda: preprocess(bare, **kw), repeats)
    row["preprocess_wall"] = _wall_ms(lambda: preprocess(scan, **kw), repeats)
    row["us_per_raw_point"] = 1e3 * row["preprocess"] / max(1, len(scan))
    row["us_per_raw_point_no_fields"] = 1e3 * row["preprocess_no_fields"] / max(1, len(scan))
    return row


def run_cli(args) -> int:
    """`loglio2 bench frontend [--json F] [--repeats N]`."""
    clouds = []
    for name, lidar, cols in (("vlp16 16x1800", "vlp16", None), ("hdl32 32x1800", "hdl32", None),
                              ("64x2000", "hdl64", 2000)):
        clouds.append((name,) + _sim_cloud(lidar, cols))
    clouds.append(("real os1-128 128x1024",) + _real_cloud())
    rows = []
    for name, msg, scan in clouds:
        n_rings = int(scan.ring.max()) + 1
        cols = 1024 if "os1" in name else (2000 if "64x" in name else 1800)
        cfg = Config.from_flat({"preprocess.scan_line": n_rings, "preprocess.Horizon_SCAN": cols,
                                "preprocess.blind": 1.0 if "os1" in name else 2.0})
        rows.append(bench_cloud(name, msg, scan, cfg, args.repeats))
    keys = ["parse", "rings", "times", "filter", "fals_image", "fals_normals", "fals_median", "preprocess",
            "preprocess_no_fields", "preprocess_wall"]
    short = ["parse", "rings", "times", "filter", "image", "fals", "median", "total", "no fields", "wall"]
    print(f"{'cloud':22s} {'raw':>7s} {'kept':>6s} " + " ".join(f"{k:>9s}" for k in short) + "  us/raw pt")
    for r in rows:
        print(f"{r['cloud']:22s} {r['raw_points']:7d} {r['kept_points']:6d} "
              + " ".join(f"{r.get(k, float('nan')):9.2f}" for k in keys)
              + f"  {r['us_per_raw_point']:.3f} / {r['us_per_raw_point_no_fields']:.3f}")
    print(f"(ms of CPU per scan, median of {args.repeats} runs; total = preprocess with the ring and time fields, "
          "no fields = the same cloud without them (recovered), wall = total in wall time; us per raw point with / "
          "without the fields)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    from loglio2_ros.cli import main

    sys.exit(main(["bench", "frontend"] + sys.argv[1:]))
