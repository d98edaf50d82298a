"""`loglio2 bench node-latency`: end-to-end latency of the ROS 2 node (cloud published -> /Odometry received)
against the offline per-scan time of the same pipeline on the same recording (target: the node's latency
at most `TARGET` x the offline per-scan time).

    loglio2 bench node-latency [--bag DIR --params YAML] [--duration 10] [--json out.json]

Without --bag a street recording is simulated. The node replay runs first (numba caches warm on the first
scans of both runs alike: the first 10 % of scans are left out of both statistics).
"""
import json
import os
import tempfile
import time

import numpy as np

TARGET = 1.5


def stats_ms(a):
    a = np.asarray(a) * 1e3
    if a.size == 0:
        return {"mean": None, "p50": None, "p95": None, "max": None}
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def run_cli(args) -> int:
    """Node replay, then the offline run of the same messages; figures printed, JSON to `args.json`.
    Exit code 1 when the latency ratio misses `TARGET`."""
    os.environ.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "UDPv4")   # a local graph, before rclpy starts
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from loglio2_ros.core.config import Config
    from loglio2_ros.io.bags import open_bag
    from loglio2_ros.offline import run_pipeline_on_bag
    from loglio2_ros.ros.node_replay import NodeReplay

    tmp = None
    if args.bag is None:
        from loglio2_ros.sim import generate, write_recording

        tmp = tempfile.mkdtemp(prefix="loglio2_latency_")
        rec = generate("street", seed=0, duration=args.duration, lidar="hdl32", n_cols=args.n_cols)
        paths = write_recording(rec, tmp, storage="mcap")
        args.bag, args.params = str(paths["bag"]), str(paths["params"])
    cfg = Config.from_yaml(args.params) if args.params else Config()
    with open_bag(args.bag) as reader:
        msgs = list(reader.raw_messages([cfg.common.lid_topic, cfg.common.imu_topic]))

    with NodeReplay(cfg, domain_id=args.domain_id) as rp:
        t0 = time.perf_counter()
        rp.play(iter(msgs))
        node_wall = time.perf_counter() - t0
        lat = rp.latencies()
        node_total = [r.timings_ms.get("total", np.nan) * 1e-3 for r in rp.node.results]
        n_node = len(rp.odometry)

    t0 = time.perf_counter()
    _, results, off_wall, _ = run_pipeline_on_bag(args.bag, cfg, progress=False)
    off_total = np.array([r.timings_ms.get("total", np.nan) * 1e-3 for r in results])
    skip = max(1, len(off_total) // 10)
    lat_s, off_s, node_s = lat[skip:], off_total[skip:], np.asarray(node_total[skip:])
    off_per_scan_wall = off_wall / max(len(results), 1)
    ratio = float(np.mean(lat_s) / np.mean(off_s)) if len(lat_s) and len(off_s) else None
    out = {
        "bag": args.bag,
        "scans": {"node": n_node, "offline": len(results), "matched_latencies": int(lat.size),
                  "warmup_skipped": skip},
        "node_latency_ms": stats_ms(lat_s),
        "node_pipeline_total_ms": stats_ms(node_s),
        "offline_pipeline_total_ms": stats_ms(off_s),
        "offline_wall_per_scan_ms": off_per_scan_wall * 1e3,
        "node_wall_s": node_wall,
        "offline_wall_s": off_wall,
        "latency_over_offline": ratio,
        "latency_over_offline_wall_per_scan": float(np.mean(lat_s) / off_per_scan_wall) if len(lat_s) else None,
        "target": TARGET,
        "pass": ratio is not None and ratio <= TARGET,
    }
    L, O = out["node_latency_ms"], out["offline_pipeline_total_ms"]
    print(f"node latency (cloud published -> /Odometry received): mean {L['mean']:.1f} ms, p50 {L['p50']:.1f}, "
          f"p95 {L['p95']:.1f}, max {L['max']:.1f} over {lat_s.size} scans")
    print(f"offline per-scan pipeline time:                      mean {O['mean']:.1f} ms, p50 {O['p50']:.1f}, "
          f"p95 {O['p95']:.1f}; offline wall per scan {out['offline_wall_per_scan_ms']:.1f} ms")
    print(f"latency / offline per-scan time = {ratio:.2f} (target <= {TARGET}): {'PASS' if out['pass'] else 'FAIL'}")
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if tmp is not None:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if out["pass"] else 1
