"""`loglio2 bench pipeline`: where every millisecond of a scan goes, and how the cost grows.

Prints (and writes as JSON): per-stage mean/p95 ms, scans per second, real-time factor, peak RSS; the JIT
warm-up of a fresh process with a cold and with a warm numba cache (measured in subprocesses, so it is not
hidden in the first scans); per-scan time vs points per scan (downsampling leaf 0.2-1.0 m) and vs elapsed time;
the map update of each `odometry.mode` on one recording (LUFA vs the rigorous plane covariance).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba.core import event as numba_event

from loglio2_ros.core.config import MODES, Config
from loglio2_ros.bench.peers import sensor_params
from loglio2_ros.core.odometry import STAGES

_WARMUP_SNIPPET = """
import json
from loglio2_ros import prepare_process
prepare_process()  # as the entry points do: the background warm-up helper on a cold cache
from loglio2_ros.bench.pipeline import warmup_seconds
seconds, kernels = warmup_seconds(per_kernel=True)
print(json.dumps({"seconds": seconds, "kernels": kernels}))
"""


class _CompileTimer(numba_event.Listener):
    """Seconds of numba compilation per top-level kernel (module.qualname), callees included.

    Listens to numba's "numba:compile" events; a kernel loaded from the cache raises none, so with a warm
    cache the table is (nearly) empty. Nested compiles (callees, overloads) are charged to the outermost
    kernel whose first call triggered them. Use as a context manager."""

    def __init__(self):
        self._stack: list = []
        self.seconds: dict = {}

    def on_start(self, event):
        self._stack.append(time.perf_counter())

    def on_end(self, event):
        t = time.perf_counter() - self._stack.pop()
        if not self._stack:
            f = event.data["dispatcher"].py_func
            key = f"{f.__module__}.{f.__qualname__}"
            self.seconds[key] = self.seconds.get(key, 0.0) + t

    def __enter__(self):
        numba_event.register("numba:compile", self)
        return self

    def __exit__(self, *exc):
        numba_event.unregister("numba:compile", self)
        return False


def warmup_seconds(per_kernel: bool = False):
    """Time to run a fresh pipeline on a tiny recording (all kernels compiled or loaded from the cache).

    per_kernel=True -> (seconds, {kernel: compile seconds}) with the compile time of each top-level kernel."""
    from loglio2_ros.offline import run_pipeline_on_recording
    from loglio2_ros.sim import generate

    rec = generate("street", seed=123, duration=2.6, lidar="hdl32")  # the simulator's own JIT is not counted
    cfg = Config.from_flat(sensor_params(rec.params))
    timer = _CompileTimer()
    with timer:
        t0 = time.perf_counter()
        run_pipeline_on_recording(rec, cfg)
        seconds = time.perf_counter() - t0
    return (seconds, timer.seconds) if per_kernel else seconds


def _by_module(kernels: dict) -> dict:
    out: dict = {}
    for k, v in kernels.items():
        mod = k.rsplit(".", 1)[0] if k.startswith("loglio2_ros.") else "other"
        out[mod] = out.get(mod, 0.0) + v
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def measure_jit(cache_dir: str | None = None) -> dict:
    """Warm-up of fresh processes: cold cache (a new NUMBA_CACHE_DIR) then warm (the same dir again).

    Besides cold_cache_s / warm_cache_s (pipeline wall time) and the process wall times: cold_compile_s /
    warm_compile_s (numba compile seconds per top-level kernel, largest first) and cold_by_module_s (the
    same summed per module), so a regression in the warm-up names its kernel."""
    tmp = cache_dir or tempfile.mkdtemp(prefix="loglio2-numba-")
    env = dict(os.environ, NUMBA_CACHE_DIR=tmp)
    out = {}
    for label in ("cold_cache_s", "warm_cache_s"):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", _WARMUP_SNIPPET], env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            out[label] = None
            out[label + "_error"] = r.stderr.strip().splitlines()[-1:] or ["failed"]
            continue
        res = json.loads(r.stdout.strip().splitlines()[-1])
        out[label] = float(res["seconds"])
        out[label.replace("_s", "_process_wall_s")] = wall
        kernels = dict(sorted(res["kernels"].items(), key=lambda kv: -kv[1]))
        out[label.replace("_cache_s", "_compile_s")] = kernels
        if label == "cold_cache_s":
            out["cold_by_module_s"] = _by_module(kernels)
    return out


def _stage_stats(timings) -> dict:
    out = {}
    for s in STAGES:
        v = np.asarray(timings.get(s, []), dtype=float)
        out[s] = {"mean": float(v.mean()) if v.size else None, "p95": float(np.percentile(v, 95)) if v.size else None}
    return out


def run_once(rec, cfg: Config, skip: int = 3) -> dict:
    from loglio2_ros.offline import ate_of, peak_rss_mb, run_pipeline_on_recording

    pipeline, results, wall = run_pipeline_on_recording(rec, cfg, on_result=None)
    for k in pipeline.timings:
        pipeline.timings[k] = list(pipeline.timings[k])[skip:]
    total = np.asarray(pipeline.timings["total"])
    duration = rec.scans[-1].stamp - rec.scans[0].stamp + 0.1
    return {
        "scans": len(rec.scans),
        "scans_processed": pipeline.scans_processed,
        "timing_ms": _stage_stats(pipeline.timings),
        "scans_per_s": float(1000.0 / total.mean()) if total.size else None,
        "realtime_factor": float((1000.0 / cfg.preprocess.scan_rate) / total.mean()) if total.size else None,
        "wall_s": wall,
        "duration_s": duration,
        "ate_rmse_m": ate_of(results, rec.gt)["ate_rmse_m"] if results else None,
        "peak_rss_mb": peak_rss_mb(),
        "map": pipeline.voxel_map.stats(),
        "total_per_scan_ms": total.tolist(),
        "points_per_scan": [len(r.points_world) for r in results][skip:],
        "_pipeline": pipeline,
    }


# the paper's Table II, map update, single thread (ms): LOG-LIO2 19.13, LOG2-i 28.67, PV-LIO 37.98
PAPER_MAP_UPDATE_MS = {"loglio2": 19.13, "log2i": 28.67, "pvlio": 37.98}


def map_update_by_mode(rec, cfg: Config, modes=MODES, repeats: int = 2) -> dict:
    """Map-update cost of each odometry mode on the same recording, the runs interleaved (mode order
    repeated `repeats` times) so the machine's drift hits all modes alike.

    -> {mode: {map_update_ms (mean over the runs of the per-scan mean), map_update_ms_runs, total_ms,
    ate_rmse_m, lufa_steps, rigorous_updates}, "ratios": {"loglio2/log2i", "loglio2/pvlio"} (ours) and
    "paper_ratios" (the same from Table II)}."""
    runs: dict = {m: [] for m in modes}
    for _ in range(repeats):
        for m in modes:
            runs[m].append(run_once(rec, cfg.replace(**{"odometry.mode": m})))
    out: dict = {}
    for m, rs in runs.items():
        mu = [r["timing_ms"]["map_update"]["mean"] for r in rs]
        out[m] = {"map_update_ms": float(np.mean(mu)), "map_update_ms_runs": mu,
                  "total_ms": float(np.mean([r["timing_ms"]["total"]["mean"] for r in rs])),
                  "ate_rmse_m": rs[-1]["ate_rmse_m"], "lufa_steps": rs[-1]["map"]["lufa_steps"],
                  "rigorous_updates": rs[-1]["map"]["rigorous_updates"]}
    pairs = [("loglio2", d) for d in ("log2i", "pvlio") if "loglio2" in out and d in out]
    out["ratios"] = {f"{a}/{b}": out[a]["map_update_ms"] / out[b]["map_update_ms"] for a, b in pairs}
    out["paper_ratios"] = {f"{a}/{b}": PAPER_MAP_UPDATE_MS[a] / PAPER_MAP_UPDATE_MS[b] for a, b in pairs}
    return out


def run_cli(args) -> int:
    from loglio2_ros.sim import generate

    quick = getattr(args, "quick", False)
    duration = 8.0 if quick else args.duration
    report: dict = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}}

    print("JIT warm-up in fresh processes (cold, then warm numba cache) ...", flush=True)
    report["jit"] = measure_jit()
    print(f"  cold cache {report['jit'].get('cold_cache_s')} s, warm cache {report['jit'].get('warm_cache_s')} s")
    for mod, sec in (report['jit'].get('cold_by_module_s') or {}).items():
        print(f"    cold compile {sec:6.2f} s  {mod}")

    if args.bag:  # a given recording: timing of that bag only
        from loglio2_ros.offline import run_pipeline_on_bag

        cfg = Config.from_yaml(args.params) if args.params else Config()
        pipeline, results, wall, duration = run_pipeline_on_bag(args.bag, cfg, progress=False)
        report["main"] = {"scans_processed": pipeline.scans_processed, "timing_ms": _stage_stats(pipeline.timings),
                          "wall_s": wall, "duration_s": duration}
        print(json.dumps(report, indent=2))
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=2))
        return 0
    t0 = time.perf_counter()
    rec = generate("street", seed=0, duration=duration, lidar="hdl32")
    report["sim_s"] = time.perf_counter() - t0
    cfg = Config.from_yaml(args.params) if args.params else Config.from_flat(sensor_params(rec.params))
    warm = generate("street", seed=1, duration=3.0, lidar="hdl32")
    run_once(warm, cfg)  # in-process warm-up so the measured run has no compilation

    print(f"main run: hdl32 street, {duration:.0f} s, default config ...", flush=True)
    main = run_once(rec, cfg)
    main.pop("_pipeline")
    report["main"] = {k: v for k, v in main.items() if k not in ("total_per_scan_ms", "points_per_scan")}
    tot = np.asarray(main["total_per_scan_ms"])
    # cost vs elapsed time: buckets of 10 s (use `loglio2 bench longrun` for minute buckets over 10 min)
    bucket = int(10 * cfg.preprocess.scan_rate)
    report["per_bucket_total_ms"] = [float(tot[i:i + bucket].mean()) for i in range(0, len(tot), bucket)
                                     if len(tot[i:i + bucket]) >= bucket // 2]

    scaling = []
    short = generate("street", seed=2, duration=4.0 if quick else 15.0, lidar="hdl32")
    for leaf in (0.2, 0.4, 0.6, 0.8, 1.0):
        r = run_once(short, cfg.replace(**{"mapping.down_sample_size": leaf}))
        scaling.append({"leaf_m": leaf, "points_per_scan": float(np.mean(r["points_per_scan"])),
                        "total_ms": r["timing_ms"]["total"]["mean"], "ate_rmse_m": r["ate_rmse_m"]})
    report["scaling_downsample"] = scaling

    modes_s = 4.0 if quick else min(30.0, duration)
    print(f"map update by mode: hdl32 street, {modes_s:.0f} s, each mode twice, interleaved ...", flush=True)
    report["map_update_by_mode"] = map_update_by_mode(rec if modes_s == duration else
                                                      generate("street", seed=0, duration=modes_s, lidar="hdl32"),
                                                      cfg)
    report["map_update_by_mode"]["duration_s"] = modes_s

    _print(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    if args.plot:
        _plot(args.plot, tot, scaling)
    return 0


def _print(report: dict) -> None:
    m = report["main"]
    print(f"\nper-stage ms (mean / p95), {m['scans_processed']} scans, ATE {m['ate_rmse_m']:.3f} m")
    for s, v in m["timing_ms"].items():
        if v["mean"] is not None:
            print(f"  {s:<11} {v['mean']:7.2f} / {v['p95']:7.2f}")
    print(f"scans/s {m['scans_per_s']:.1f}, real-time factor {m['realtime_factor']:.2f}, "
          f"peak RSS {m['peak_rss_mb']:.0f} MB")
    print("total ms per 10 s bucket: " + ", ".join(f"{x:.1f}" for x in report["per_bucket_total_ms"]))
    print("downsampling leaf -> points/scan, total ms, ATE:")
    for s in report["scaling_downsample"]:
        print(f"  {s['leaf_m']:.1f} m  {s['points_per_scan']:7.0f}  {s['total_ms']:6.1f} ms  {s['ate_rmse_m']:.3f} m")
    bm = report["map_update_by_mode"]
    print(f"map update by mode ({bm['duration_s']:.0f} s street), mean ms (runs), LUFA steps, rigorous refits, ATE:")
    for mode in MODES:
        v = bm.get(mode)
        if v:
            runs = ", ".join(f"{x:.2f}" for x in v["map_update_ms_runs"])
            print(f"  {mode:<8} {v['map_update_ms']:6.2f} ({runs})  {v['lufa_steps']:9d}  {v['rigorous_updates']:8d}"
                  f"  {v['ate_rmse_m']:.3f} m")
    for k, r in bm["ratios"].items():
        print(f"  {k}: {r:.2f} (paper Table II, single thread: {bm['paper_ratios'][k]:.2f})")
    j = report["jit"]
    print(f"JIT warm-up: cold cache {j.get('cold_cache_s')}, warm cache {j.get('warm_cache_s')} s")


def _plot(path, total, scaling) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(total)
    ax[0].set_xlabel("scan")
    ax[0].set_ylabel("total ms")
    ax[1].plot([s["points_per_scan"] for s in scaling], [s["total_ms"] for s in scaling], "o-")
    ax[1].set_xlabel("points per scan")
    ax[1].set_ylabel("mean total ms")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
