"""Livox Avia / Mid-360 against the 32-beam spinning twin of the same scene: ATE and ms per scan.

Each run simulates one recording (scene, seed, duration) with one LiDAR and runs it through the pipeline
with that sensor's default configuration (config/livox_avia.yaml, config/mid360.yaml, config/velodyne32.yaml);
only the topics and the LiDAR-IMU extrinsic (the mounting) come from the recording. Prints one row per
run, the Livox / hdl32 ATE ratio per scene, and writes JSON with --json.

    loglio2 bench livox [--scenes street,indoor] [--lidars avia,mid360,hdl32] [--duration 10] [--seed 0]
                        [--json FILE]     (= python -m loglio2_ros.bench.livox ...)

ms per scan is the pipeline's own `total` timing (mean, p95) after the first scan; the sensor's 10 Hz
gives a 100 ms budget. On a shared machine the wall times include other processes' load; CPU ms per scan
(process CPU time of the run / scans) is less sensitive to it.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from loglio2_ros.core.config import Config
from loglio2_ros.offline import ate_of, run_pipeline_on_recording
from loglio2_ros.sim import generate

CONFIGS = {"avia": "livox_avia.yaml", "mid360": "mid360.yaml", "hdl32": "velodyne32.yaml"}
MOUNTING = ("common.lid_topic", "common.imu_topic", "mapping.extrinsic_T", "mapping.extrinsic_R")


def default_config(rec, lidar: str) -> Config:
    """The sensor's default YAML with the recording's topics and extrinsic."""
    root = Path(__file__).resolve().parents[2]
    return Config.from_yaml(root / "config" / CONFIGS[lidar], overrides={k: rec.params[k] for k in MOUNTING})


def run_one(scene: str, lidar: str, duration: float, seed: int) -> dict:
    rec = generate(scene, seed, duration, lidar=lidar)
    cpu0 = time.process_time()
    pipeline, results, wall = run_pipeline_on_recording(rec, default_config(rec, lidar))
    cpu_ms = (time.process_time() - cpu0) * 1e3 / max(len(results), 1)
    total = np.array([r.timings_ms.get("total", 0.0) for r in results[1:]])
    c = pipeline.summary()["counters"]
    return {"scene": scene, "lidar": lidar, "seed": seed, "duration_s": duration, "scans": len(results),
            "ate_m": float(ate_of(results, rec.gt)["ate_rmse_m"]), "ms_mean": float(total.mean()),
            "ms_p95": float(np.percentile(total, 95)), "cpu_ms_per_scan": cpu_ms,
            "points_per_scan": float(np.mean([len(s) for s in rec.scans])),
            "no_normal_points": int(c.get("no_normal_points", 0))}


def run_cli(a) -> int:
    """`loglio2 bench livox`: every scene x LiDAR, a row each and the ATE ratios to the hdl32 twin, JSON to
    `a.json`; exit 2 and one line on an unknown LiDAR."""
    bad = [x for x in a.lidars.split(",") if x not in CONFIGS]
    if bad:
        print(f"loglio2 bench livox: --lidars {','.join(bad)}: choose from {', '.join(CONFIGS)}", file=sys.stderr)
        return 2
    rows = []
    print(f"{'scene':8s} {'lidar':7s} {'ATE mm':>8s} {'ms mean':>8s} {'ms p95':>8s} {'CPU ms':>8s} {'pts/scan':>9s}")
    for scene in a.scenes.split(","):
        for lidar in a.lidars.split(","):
            t0 = time.perf_counter()
            r = run_one(scene, lidar, a.duration, a.seed)
            r["wall_s"] = time.perf_counter() - t0
            rows.append(r)
            print(f"{scene:8s} {lidar:7s} {r['ate_m'] * 1e3:8.2f} {r['ms_mean']:8.1f} {r['ms_p95']:8.1f} "
                  f"{r['cpu_ms_per_scan']:8.1f} "
                  f"{r['points_per_scan']:9.0f}", flush=True)
    ratios = {}
    for r in rows:
        twin = [q for q in rows if q["scene"] == r["scene"] and q["lidar"] == "hdl32"]
        if r["lidar"] != "hdl32" and twin:
            ratios[f"{r['scene']}/{r['lidar']}"] = r["ate_m"] / twin[0]["ate_m"]
    for k, v in ratios.items():
        print(f"ATE {k} / hdl32: {v:.2f}x")
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": rows, "ate_ratio_vs_hdl32": ratios}, indent=2))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m loglio2_ros.bench.livox", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="street,indoor")
    ap.add_argument("--lidars", default="avia,mid360,hdl32")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    return run_cli(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
