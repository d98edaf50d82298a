"""Offline runner (`loglio2 replay BAG --offline`), the run summary shared with the node replay, plots, demo.

No ROS needed: a bag (read with rosbags, decoded to arrays) or an in-memory recording (`arrival_order`:
the order a driver delivers its messages in) is fed to the same `Pipeline` the node uses. The replay
through the ROS 2 node is `loglio2_ros.ros.node_replay`; it writes its summary with `finish_run` from here.
"""
from __future__ import annotations

import json
import logging
import resource
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from loglio2_ros.core.config import Config, ConfigError
from loglio2_ros.core.odometry import STAGES, Pipeline, ScanResult  # noqa: F401 (STAGES re-exported)

log = logging.getLogger("loglio2_ros.offline")


def parse_overrides(items: Sequence[str]) -> Dict[str, object]:
    """`KEY=VALUE` strings -> dict, values parsed as YAML scalars/lists (1.0, true, [1, 2])."""
    import yaml

    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got '{item}'")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def config_from_args(args) -> Config:
    overrides = parse_overrides(getattr(args, "set", []))
    if getattr(args, "mode", None):
        overrides["odometry.mode"] = args.mode
    if getattr(args, "lidar_topic", None):
        overrides["common.lid_topic"] = args.lidar_topic
    if getattr(args, "imu_topic", None):
        overrides["common.imu_topic"] = args.imu_topic
    if getattr(args, "no_undistort", False):
        overrides["odometry.undistort"] = False
    if getattr(args, "params", None):
        return Config.from_yaml(args.params, overrides=overrides)
    return Config.from_flat(overrides, source="command line")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_summary(pipeline: Pipeline, results: List[ScanResult], wall_s: float, duration_s: float,
                  gt_path: Optional[str] = None, extra: Optional[dict] = None) -> dict:
    """The summary JSON of a run (offline replay, node replay and benchmarks write the same fields)."""
    summary = pipeline.summary()
    summary.update({
        "duration_s": float(duration_s),
        "wall_s": float(wall_s),
        "realtime_factor": float(duration_s / wall_s) if wall_s > 0 else None,
        "peak_rss_mb": peak_rss_mb(),
        "ate_rmse_m": None,
    })
    if gt_path and results:
        from loglio2_ros.io.trajectory import read_tum

        metrics = ate_of(results, read_tum(gt_path))
        summary.update({"ate_rmse_m": metrics["ate_rmse_m"], "ate_max_m": metrics["ate_max_m"],
                        "rel_drift_pct": metrics.get("rel_drift_pct"), "coverage": metrics.get("coverage")})
    if extra:
        summary.update(extra)
    return summary


def write_tum_results(path: str, results: List[ScanResult]) -> None:
    from loglio2_ros.io.trajectory import write_tum

    write_tum(path, np.array([r.stamp for r in results]), np.array([r.p for r in results]).reshape(-1, 3),
              np.array([r.quat for r in results]).reshape(-1, 4))


def plot_run(path: str, results: List[ScanResult], gt_path: Optional[str] = None, title: str = "",
             timings: Optional[Dict[str, List[float]]] = None) -> None:
    """Top view of the estimate (and ground truth, aligned) plus the per-scan timing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    est = np.array([r.p for r in results]).reshape(-1, 3)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.3, 1]})
    ax = axes[0]
    if gt_path:
        from loglio2_ros.io.trajectory import align_umeyama, interpolate, read_tum

        gt = read_tum(gt_path)
        ok, gt_at, _ = interpolate(gt, np.array([r.stamp for r in results]))
        R, t = align_umeyama(gt_at[ok], est[ok])
        gt_local = (gt.xyz - t) @ R  # ground truth brought into the estimate's frame
        ax.plot(gt_local[:, 0], gt_local[:, 1], "k--", lw=1.5, label="ground truth")
    ax.plot(est[:, 0], est[:, 1], "C0-", lw=1.5, label="loglio2_ros")
    if len(est):
        ax.plot(est[0, 0], est[0, 1], "go", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "trajectory (top view)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    ax = axes[1]
    src = timings or {s: [r.timings_ms.get(s, np.nan) for r in results] for s in STAGES}
    for stage in ("preprocess", "undistort", "downsample", "ieskf", "map_update", "total"):
        vals = src.get(stage, [])
        if len(vals):
            ax.plot(vals, lw=1.0 if stage != "total" else 1.8, label=stage)
    ax.set_xlabel("scan")
    ax.set_ylabel("ms")
    ax.set_title("per-scan time")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_NO_POINTS = np.empty((0, 3), dtype=np.float32)
_NO_INTENSITY = np.empty(0, dtype=np.float32)


def _pose_only(r: ScanResult) -> ScanResult:
    """Drop the registered clouds of a result the runner only keeps for its outputs (poses, timings, flags):
    a full-resolution hdl32 scan is ~240 kB, 1.4 GB per 10 minutes of bag."""
    r.points_world = r.points_world_dense = _NO_POINTS
    r.intensity_world = r.intensity_world_dense = _NO_INTENSITY
    return r


def run_pipeline_on_bag(bag: str, cfg: Config, progress: bool = True, on_result=None):
    """Feed a bag to a fresh pipeline; returns (pipeline, results, wall_s, duration_s, skipped).
    `on_result(result)` sees each result with its points (the returned ones are pose-only)."""
    from loglio2_ros.io.bags import open_bag

    keep = _pose_only if on_result is None else (lambda r: (on_result(r), _pose_only(r))[1])

    pipeline = Pipeline(cfg)
    results: List[ScanResult] = []
    with open_bag(bag) as reader:
        duration = reader.duration_s
        records = reader.records(cfg.common.lid_topic, cfg.common.imu_topic,
                                 time_offset=cfg.common.lidar_time_offset, lidar_type=cfg.preprocess.lidar_type,
                                 time_unit=cfg.time_unit)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(duration, 1), unit="s", desc="replay", leave=False, mininterval=0.5,
                       bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
        t0 = time.perf_counter()
        start = reader.start_s
        for kind, rec in records:
            if kind == "imu":
                pipeline.add_imu(*rec)
                results.extend(map(keep, pipeline.poll()))
            else:
                results.extend(map(keep, pipeline.add_scan(rec)))
                if bar is not None:
                    bar.update(round(min(max(rec.stamp - start, 0.0), duration) - bar.n, 1))  # honours mininterval
        results.extend(map(keep, pipeline.flush()))
        wall = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        skipped = getattr(reader, "skipped", 0)
    if skipped:
        pipeline.counters["bag_messages_skipped"] += int(skipped)
    return pipeline, results, wall, duration


def scan_end(scan) -> float:
    """Sweep end on the recording clock: stamp + last per-point offset (the stamp without a time field)."""
    if scan.time is not None and len(scan.time):
        return float(scan.stamp + np.nanmax(scan.time))
    return float(scan.stamp)


def arrival_order(rec) -> Iterator[Tuple[str, int]]:
    """('imu', j) / ('scan', k) events of an in-memory recording as a driver delivers them: a scan when its
    sweep ends (`scan_end`), after every IMU sample stamped at or before that instant."""
    imu_t = rec.imu.t
    upto = np.searchsorted(imu_t, np.array([scan_end(s) for s in rec.scans]), side="right")
    j = 0
    for k, u in enumerate(upto):
        while j < u:
            yield "imu", j
            j += 1
        yield "scan", k
    while j < len(imu_t):
        yield "imu", j
        j += 1


def run_pipeline_on_recording(rec, cfg: Config, on_result=None):
    """Feed an in-memory `sim.Recording` (or anything with .scans and .imu) in `arrival_order`.

    Returns (pipeline, results, wall_s).
    """
    pipeline = Pipeline(cfg)
    results: List[ScanResult] = []
    imu = rec.imu
    last_scan = len(rec.scans) - 1
    scans_in = 0
    t0 = time.perf_counter()
    for kind, i in arrival_order(rec):
        if kind == "imu":
            pipeline.add_imu(imu.t[i], imu.gyro[i], imu.acc[i])
            if scans_in <= last_scan:   # between scans the results are collected when the next scan arrives
                continue
            new = pipeline.poll()
        else:
            scans_in += 1
            new = pipeline.poll() + pipeline.add_scan(rec.scans[i])
        if on_result is not None:
            for r in new:
                on_result(r)
        results.extend(new)
    results.extend(pipeline.flush())
    return pipeline, results, time.perf_counter() - t0


def ate_of(results: List[ScanResult], gt) -> dict:
    """ATE metrics of results against a ground-truth `(t, xyz, quat)` tuple or Trajectory."""
    from loglio2_ros.io.trajectory import Trajectory, evaluate

    if not isinstance(gt, Trajectory):
        gt = Trajectory(*gt)
    est = Trajectory(np.array([r.stamp for r in results]), np.array([r.p for r in results]).reshape(-1, 3),
                     np.array([r.quat for r in results]).reshape(-1, 4))
    return evaluate(gt, est)


def run_offline(args) -> int:
    cfg = config_from_args(args)
    if not Path(args.bag).exists():
        from loglio2_ros.io.bags import BagError

        raise BagError(f"no such bag: {args.bag}")
    from loglio2_ros.ros.map_output import MapCloud  # ROS-free

    map_cloud = MapCloud(cfg.publish.map_voxel_size) if getattr(args, "save_map", None) else None
    pipeline, results, wall, duration = run_pipeline_on_bag(args.bag, cfg, progress=not args.no_progress,
                                                            on_result=None if map_cloud is None else map_cloud.add_result)
    if map_cloud is not None:
        print("map: %d points written to %s" % map_cloud.save(args.save_map, cfg.publish.odom_frame)[::-1])
    return finish_run(args, pipeline, results, wall, duration)


def finish_run(args, pipeline: Pipeline, results: List[ScanResult], wall: float, duration: float,
               extra: Optional[dict] = None) -> int:
    """Write TUM / JSON / plot and print the summary (shared by the offline and the node replay)."""
    summary = build_summary(pipeline, results, wall, duration, gt_path=getattr(args, "gt", None), extra=extra)
    if getattr(args, "out_tum", None):
        write_tum_results(args.out_tum, results)
    if getattr(args, "json", None):
        Path(args.json).write_text(json.dumps(summary, indent=2))
    if getattr(args, "plot", None):
        title = getattr(args, "title", None) or f"{Path(args.bag).name} ({pipeline.mode})"
        plot_run(args.plot, results, getattr(args, "gt", None), title=title)
    print_summary(summary)
    if not results:
        log.error("no scan was processed: check the topics (common.lid_topic / common.imu_topic) and the IMU stream")
        return 1
    return 0


def print_summary(summary: dict) -> None:
    t = summary["timing_ms"]

    def fmt(stage):
        s = t.get(stage) or {}
        return "n/a" if s.get("mean") is None else f"{s['mean']:.1f} ms (p95 {s['p95']:.1f})"

    lines = [f"scans: {summary['scans_processed']}/{summary['scans']} processed, mode {summary['mode']}, "
             f"wall {summary['wall_s']:.1f} s for {summary['duration_s']:.1f} s of data"]
    lines += [f"  {stage:<11} {fmt(stage)}" for stage in STAGES]
    if summary.get("ate_rmse_m") is not None:
        lines.append(f"ATE RMSE {summary['ate_rmse_m']:.3f} m (max {summary['ate_max_m']:.3f} m)")
    nz = {k: v for k, v in summary["counters"].items() if v}
    if nz:
        lines.append("counters: " + ", ".join(f"{k}={v}" for k, v in nz.items()))
    print("\n".join(lines))


def run_demo(args) -> int:
    """Simulate a short street recording, run the odometry on it, print ATE and timing, plot."""
    from loglio2_ros.sim import generate, write_recording

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rec = generate(args.scene, seed=args.seed, duration=args.duration, lidar=args.lidar, imu_in_g=args.imu_in_g)
    paths = write_recording(rec, out, storage="mcap", overwrite=True)
    print(f"simulated {args.scene} ({args.lidar}, {args.duration:.0f} s, seed {args.seed}) in "
          f"{time.perf_counter() - t0:.1f} s -> {paths['bag']}")
    cfg = Config.from_yaml(paths["params"], overrides={"odometry.mode": args.mode})
    pipeline, results, wall, duration = run_pipeline_on_bag(str(paths["bag"]), cfg, progress=True)

    a = SimpleNamespace(  # the replay outputs, under the demo directory
        gt=str(paths["groundtruth"]), bag=str(paths["bag"]), out_tum=str(out / "estimate.tum"),
        json=str(out / "summary.json"), plot=str(out / "trajectory.png"))
    a.title = f"simulated {args.scene}, {args.lidar}, {args.duration:.0f} s ({pipeline.mode})"
    rc = finish_run(a, pipeline, results, wall, duration)
    print(f"wrote {a.out_tum}, {a.json}, {a.plot}")
    return rc
