"""Our ATE per scene / LiDAR / mode against the targets of issue 5 and the paper's ablation ordering (§VII-C).

Recordings from `loglio2_ros.sim.generate` (street, indoor, campus, tunnel on hdl32; street on vlp16 and
os1-64), each run through the pipeline in the three modes of the paper's ablation — `loglio2` (full point
model + LUFA), `log2i` (full model, rigorous plane covariance), `pvlio` (range + bearing only) — with the
recording's own params (`loglio2 sim` writes the same YAML). Scored with `io.trajectory.evaluate` (ATE RMSE
after SE(3) alignment, body frame). Prints a table and writes JSON; the run is
`python -m loglio2_ros.bench.accuracy [--json F] [--duration 60] [--runs street/hdl32,...] [--modes ...]`.

The paper's ordering is checked as issue 5 states it: averaged over the recordings, `loglio2` and `log2i`
at least as accurate as `pvlio`.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

log = logging.getLogger(__name__)

MODES = ("loglio2", "log2i", "pvlio")
RUNS: Tuple[Tuple[str, str], ...] = (("street", "hdl32"), ("indoor", "hdl32"), ("campus", "hdl32"),
                                     ("tunnel", "hdl32"), ("street", "vlp16"), ("street", "os1-64"))
# issue 5 targets (60 s recordings): ATE RMSE bound in m; the tunnel is judged on divergence instead
TARGETS_M: Dict[str, float] = {"street/hdl32": 0.15, "indoor/hdl32": 0.05, "campus/hdl32": 0.20,
                               "street/vlp16": 0.25, "street/os1-64": 0.15}
TUNNEL_MAX_M = 2.0

__all__ = ["MODES", "RUNS", "TARGETS_M", "evaluate_recording", "check_targets", "check_ordering",
           "format_table", "run_cli", "main"]


def _parse_runs(text: Optional[str]) -> List[Tuple[str, str]]:
    if not text:
        return list(RUNS)
    out = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        scene, _, lidar = item.partition("/")
        out.append((scene, lidar or "hdl32"))
    return out


def evaluate_recording(rec, modes: Sequence[str] = MODES) -> Dict[str, dict]:
    """Every mode on one recording -> {mode: score row of `bench.peers.score`}."""
    from loglio2_ros.bench.peers import run_ours, score

    out = {}
    for mode in modes:
        run = run_ours(rec, mode=mode)
        row = score(run, rec.gt)
        row["nan_poses"] = int(run.nonfinite)
        out[mode] = row
    return out


def check_targets(key: str, rows: Dict[str, dict]) -> Dict[str, dict]:
    """Per mode: the target of issue 5 for this recording and whether it holds (None: no target)."""
    res = {}
    scene = key.split("/")[0]
    for mode, r in rows.items():
        if scene == "tunnel":
            ok = (r["ate_max_m"] is not None and r["ate_max_m"] <= TUNNEL_MAX_M and r.get("nan_poses", 0) == 0
                  and r["poses"] > 0)
            deg = (r.get("extra") or {}).get("degenerate_scans")
            res[mode] = {"target": f"no NaN, ATE max <= {TUNNEL_MAX_M:g} m", "ok": bool(ok),
                         "degenerate_scans": deg}
        elif key in TARGETS_M:
            bound = TARGETS_M[key]
            res[mode] = {"target": f"ATE RMSE <= {bound} m",
                         "ok": bool(r["ate_rmse_m"] is not None and r["ate_rmse_m"] <= bound)}
        else:
            res[mode] = {"target": None, "ok": None}
    return res


def check_ordering(table: Dict[str, Dict[str, dict]], modes: Sequence[str] = MODES) -> dict:
    """Mean ATE RMSE per mode over the recordings where every mode produced a score, and the paper's ordering."""
    keys = [k for k, rows in table.items() if all(rows.get(m, {}).get("ate_rmse_m") is not None for m in modes)]
    means = {m: (float(np.mean([table[k][m]["ate_rmse_m"] for k in keys])) if keys else None) for m in modes}
    out = {"recordings": keys, "mean_ate_rmse_m": means}
    if "pvlio" in means and means["pvlio"] is not None:
        for m in ("loglio2", "log2i"):
            if m in means and means[m] is not None:
                out[f"{m}_le_pvlio"] = bool(means[m] <= means["pvlio"])
        wins = {m: sum(table[k][m]["ate_rmse_m"] <= table[k]["pvlio"]["ate_rmse_m"] for k in keys)
                for m in modes if m != "pvlio"}
        out["per_recording_wins_vs_pvlio"] = {m: f"{w}/{len(keys)}" for m, w in wins.items()}
    # a diverged recording (ATE max > 2 m in any mode) swamps the mean: the ordering without them as well
    calm = [k for k in keys if all((table[k][m].get("ate_max_m") or 0.0) <= TUNNEL_MAX_M for m in modes)]
    out["recordings_not_diverged"] = calm
    out["mean_ate_rmse_m_not_diverged"] = {
        m: (float(np.mean([table[k][m]["ate_rmse_m"] for k in calm])) if calm else None) for m in modes}
    cm = out["mean_ate_rmse_m_not_diverged"]
    if cm.get("pvlio") is not None:
        for m in ("loglio2", "log2i"):
            if cm.get(m) is not None:
                out[f"{m}_le_pvlio_not_diverged"] = bool(cm[m] <= cm["pvlio"])
    return out


def _f(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def format_table(table: Dict[str, Dict[str, dict]], checks: Dict[str, Dict[str, dict]], ordering: dict,
                 modes: Sequence[str] = MODES) -> str:
    cols = "".join(f" {m + ' ATE':>12} {'ms':>6}" for m in modes)
    head = f"{'recording':<16}{cols}  {'target':<28} pass"
    lines = [head, "-" * len(head)]
    for key, rows in table.items():
        cells = "".join(f" {_f(rows[m]['ate_rmse_m']):>12} {_f((rows[m]['ms_per_scan'] or {}).get('mean'), '.1f'):>6}"
                        for m in modes)
        ck = checks.get(key, {})
        tgt = next((c["target"] for c in ck.values() if c.get("target")), None) or "-"
        passes = " ".join(f"{m}:{'ok' if c['ok'] else ('-' if c['ok'] is None else 'FAIL')}" for m, c in ck.items())
        if key.startswith("tunnel"):
            mx = " ".join(f"max {_f(rows[m]['ate_max_m'], '.2f')}" for m in modes)
            deg = (rows[modes[0]].get("extra") or {}).get("degenerate_scans")
            passes += f"  ({mx}; degenerate scans {deg})"
        lines.append(f"{key:<16}{cells}  {tgt:<28} {passes}")
    means = ordering.get("mean_ate_rmse_m", {})
    lines.append("-" * len(head))
    lines.append(f"{'mean':<16}" + "".join(f" {_f(means.get(m)):>12} {'':>6}" for m in modes))
    calm = ordering.get("mean_ate_rmse_m_not_diverged") or {}
    n_calm = len(ordering.get("recordings_not_diverged") or [])
    lines.append(f"{'mean, no div.':<16}" + "".join(f" {_f(calm.get(m), '.4f'):>12} {'':>6}" for m in modes)
                 + f"  ({n_calm} recordings where no mode diverged)")
    lines.append("paper ordering (loglio2, log2i <= pvlio on average): "
                 + ", ".join(f"{k}={v}" for k, v in ordering.items() if "_le_pvlio" in k)
                 + f"; per-recording wins vs pvlio {ordering.get('per_recording_wins_vs_pvlio')}")
    return "\n".join(lines)


def run_cli(args) -> int:
    """Simulate each recording once, run every mode on it, print the table, write JSON (`args.json`)."""
    from loglio2_ros.sim import generate

    duration = float(getattr(args, "duration", None) or 60.0)
    seed = int(getattr(args, "seed", None) or 0)
    runs = _parse_runs(getattr(args, "runs", None))
    modes = [m.strip() for m in str(getattr(args, "modes", None) or ",".join(MODES)).split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise ValueError(f"unknown mode {m!r}; choose from {', '.join(MODES)}")
    report = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}, "duration_s": duration,
              "seed": seed, "modes": modes, "recordings": {}}
    table, checks = {}, {}
    for scene, lidar in runs:
        key = f"{scene}/{lidar}"
        t0 = time.perf_counter()
        rec = generate(scene, seed=seed, duration=duration, lidar=lidar)
        print(f"{key}: {len(rec.scans)} scans, path {rec.meta.get('path_length_m', float('nan')):.0f} m "
              f"(simulated in {time.perf_counter() - t0:.1f} s)", flush=True)
        rows = evaluate_recording(rec, modes)
        for m, r in rows.items():
            print(f"  {m:<8} ATE {_f(r['ate_rmse_m'])} m (max {_f(r['ate_max_m'])}), "
                  f"{_f((r['ms_per_scan'] or {}).get('mean'), '.1f')} ms/scan", flush=True)
        table[key] = rows
        checks[key] = check_targets(key, rows)
        report["recordings"][key] = {"scene": scene, "lidar": lidar, "path_length_m": rec.meta.get("path_length_m"),
                                     "modes": rows, "targets": checks[key]}
        del rec
    ordering = check_ordering(table, modes)
    report["ordering"] = ordering
    print()
    print(format_table(table, checks, ordering, modes))
    if getattr(args, "json", None):
        from loglio2_ros.bench.peers import _json_default

        Path(args.json).write_text(json.dumps(report, indent=2, default=_json_default))
        print(f"wrote {args.json}")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m loglio2_ros.bench.accuracy",
                                description="ATE per scene / LiDAR / mode vs the issue-5 targets and the paper's ordering")
    p.add_argument("--json", help="write the report here")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per recording (targets are for 60 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", help="comma list of scene/lidar (default: %s)" % ",".join(f"{s}/{l}" for s, l in RUNS))
    p.add_argument("--modes", default=",".join(MODES))
    logging.basicConfig(level=logging.WARNING, format="[%(levelname)s] %(name)s: %(message)s")
    return run_cli(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
