"""`loglio2 bench accuracy`: our ATE per recording and mode, and the robustness-of-accuracy matrix.

Part `modes`: the built-in recordings (`bench.peers.RUNS`: every scene on hdl32, the street on vlp16 and
os1-64), each run in the three modes of the paper's ablation (§VII-C) — `loglio2` (full point model +
LUFA), `log2i` (full model, rigorous plane covariance), `pvlio` (range + bearing only) — against the
per-recording ATE targets, and the paper's ordering (averaged over the recordings, `loglio2` and `log2i`
at least as accurate as `pvlio`).

Part `matrix`: scene x variation (`VARIATIONS`: name -> `sim.generate` keyword arguments: nominal,
generator noise 0.5x / 2x what a configuration assumes, a moving start, no time field, no ring field, an
already-deskewed 64-beam head, a LiDAR-IMU clock offset), with our ATE and every installed peer's on the
same recording, and each peer's ATE as a ratio to ours. A variation the installed simulator does not
implement is listed as unsupported with the missing keyword, never dropped.

Every run uses the default configuration plus the recording's sensor keys (`bench.peers.SENSOR_KEYS`),
never the generator's noise. Scored with `io.trajectory.evaluate` (ATE RMSE after SE(3) alignment, body
frame). Prints tables and writes JSON.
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

from loglio2_ros.bench import BenchError
from loglio2_ros.bench.peers import DIVERGED_M, RUNS, machine_info, parse_peers, parse_runs, peers_report
from loglio2_ros.core.config import DEFAULT_MODE, MODES
from loglio2_ros.sim import SCENES

log = logging.getLogger(__name__)

# ATE RMSE bounds per recording (m, for 60 s); the tunnel is judged on divergence instead
TARGETS_M: Dict[str, float] = {"street/hdl32": 0.15, "indoor/hdl32": 0.05, "campus/hdl32": 0.20,
                               "street/vlp16": 0.25, "street/os1-64": 0.15}
TUNNEL_MAX_M = DIVERGED_M

# the robustness-of-accuracy matrix: variation name -> `sim.generate` keyword arguments (over the defaults)
VARIATIONS: Dict[str, dict] = {
    "defaults": {},
    "noise 0.5x": {"lidar_noise_scale": 0.5, "imu_noise_scale": 0.5},
    "noise 2x": {"lidar_noise_scale": 2.0, "imu_noise_scale": 2.0},
    "moving start": {"t_rest": 0.0, "initial_speed": 8.0},
    "no time": {"drop_fields": ("time",)},
    "no ring": {"drop_fields": ("ring",)},
    "deskewed 64-beam": {"lidar": "hdl64", "deskewed": True, "drop_fields": ("ring",)},
    "time offset 10 ms": {"time_offset": 0.010},
}
MATRIX_SCENES = SCENES

__all__ = ["VARIATIONS", "MATRIX_SCENES", "TARGETS_M", "supported", "run_matrix", "matrix_ratios", "format_matrix",
           "evaluate_recording", "check_targets", "check_ordering", "format_table", "run_cli", "main"]


def supported(kwargs: dict, generate=None) -> Optional[str]:
    """None when the simulator in use takes these `generate` kwargs (and knows their LiDAR), else why not."""
    import inspect

    from loglio2_ros import sim

    generate = generate or sim.generate
    params = inspect.signature(generate).parameters
    missing = [k for k in kwargs if k not in params]
    if missing:
        return "the installed simulator has no generate(" + ", ".join(f"{k}=" for k in missing) + ")"
    lidar = kwargs.get("lidar")
    if lidar is not None and lidar not in sim.LIDAR_MODELS:
        return f"the installed simulator has no LiDAR model {lidar!r} (has {', '.join(sim.LIDAR_MODELS)})"
    return None


def run_matrix(scenes: Sequence[str], variations: Dict[str, dict], duration: float, seed: int,
               peers: Sequence[str], mode: str = DEFAULT_MODE, generate=None) -> Dict[str, Dict[str, dict]]:
    """{scene: {variation: {"kwargs", "unsupported" | "rows" (ours first, then each peer)}}}."""
    from loglio2_ros import sim
    from loglio2_ros.bench.peers import compare_on

    generate = generate or sim.generate
    out: Dict[str, Dict[str, dict]] = {}
    for scene in scenes:
        out[scene] = {}
        for name, kw in variations.items():
            cell = {"kwargs": {k: (list(v) if isinstance(v, tuple) else v) for k, v in kw.items()}}
            why = supported(kw, generate)
            if why:
                cell["unsupported"] = why
                print(f"{scene:<8} {name:<18} UNSUPPORTED: {why}", flush=True)
                out[scene][name] = cell
                continue
            kwargs = {"lidar": "hdl32", **kw}
            t0 = time.perf_counter()
            rec = generate(scene, seed=seed, duration=duration, **kwargs)
            cell["scans"] = len(rec.scans)
            cell["sim_s"] = time.perf_counter() - t0
            cell["rows"] = compare_on(rec, peers=peers, ours_modes=(mode,))
            del rec
            ours = cell["rows"][0]["ate_rmse_m"]
            peers_txt = ", ".join(f"{r['system']} {_f(r['ate_rmse_m'])}" for r in cell["rows"][1:])
            print(f"{scene:<8} {name:<18} ours {_f(ours)} m | {peers_txt}", flush=True)
            out[scene][name] = cell
    return out


def matrix_ratios(matrix: Dict[str, Dict[str, dict]]) -> Dict[str, dict]:
    """Per peer: ATE ratio peer / ours on every cell where both scored, its median and the cells it won.

    A peer without a score where ours has one (diverged beyond alignment, crashed) counts as a loss of
    the peer and is listed in `no_score`; its ratio is not invented."""
    per: Dict[str, dict] = {}
    for scene, cells in matrix.items():
        for name, cell in cells.items():
            rows = cell.get("rows")
            if not rows:
                continue
            ours = rows[0]["ate_rmse_m"]
            for r in rows[1:]:
                if r.get("skipped_reason") and not r.get("errors"):
                    continue   # not installed
                d = per.setdefault(r["system"], {"ratios": {}, "no_score": []})
                if r["ate_rmse_m"] is None or ours is None:
                    d["no_score"].append(f"{scene}/{name}")
                else:
                    d["ratios"][f"{scene}/{name}"] = r["ate_rmse_m"] / max(ours, 1e-12)
    for d in per.values():
        v = list(d["ratios"].values())
        d["median_ratio"] = float(np.median(v)) if v else None
        d["peer_better"] = sorted(k for k, x in d["ratios"].items() if x < 1.0)
    return per


def format_matrix(matrix: Dict[str, Dict[str, dict]], ratios: Dict[str, dict]) -> str:
    """Rows scene/variation; columns our ATE, then each peer's ATE and (ratio to ours)."""
    systems: List[str] = []
    for cells in matrix.values():
        for cell in cells.values():
            for r in (cell.get("rows") or [])[1:]:
                if r["system"] not in systems:
                    systems.append(r["system"])
    head = f"{'scene / variation':<28} {'ours':>8}" + "".join(f" {s:>17}" for s in systems)
    lines = [head, "-" * len(head)]
    for scene, cells in matrix.items():
        for name, cell in cells.items():
            label = f"{scene} / {name}"
            if "unsupported" in cell:
                lines.append(f"{label:<28} UNSUPPORTED: {cell['unsupported']}")
                continue
            rows = cell["rows"]
            ours = rows[0]["ate_rmse_m"]
            by = {r["system"]: r for r in rows[1:]}
            cells_txt = ""
            for sname in systems:
                r = by.get(sname)
                if r is None or r["ate_rmse_m"] is None:
                    note = "-" if r is None else ("crash" if "crashed" in (r.get("skipped_reason") or "")
                                                  else ("n/a" if r.get("skipped_reason") else "fail"))
                    cells_txt += f" {note:>17}"
                else:
                    ratio = f"({r['ate_rmse_m'] / ours:.1f}x)" if ours else ""
                    cells_txt += f" {_f(r['ate_rmse_m']):>9} {ratio:>7}"
            lines.append(f"{label:<28} {_f(ours):>8}{cells_txt}")
    lines.append("-" * len(head))
    lines.append(f"{'median peer / ours':<28} {'':>8}" + "".join(
        f" {(_f((ratios.get(sname) or {}).get('median_ratio'), '.2f') + 'x'):>17}" for sname in systems))
    return "\n".join(lines)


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
    """Per mode: the ATE target of this recording and whether it holds (None: no target)."""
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


def run_modes(runs, modes, duration, seed) -> Tuple[dict, dict, dict]:
    """Part `modes`: every mode on every recording; (table, checks, ordering), printed as it goes."""
    from loglio2_ros.sim import generate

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
        del rec
    return table, checks, check_ordering(table, modes)


def run_cli(args) -> int:
    """Part `modes` and/or `matrix` (`args.parts`), tables printed, JSON written to `args.json`."""
    duration = float(getattr(args, "duration", None) or 20.0)
    seed = int(getattr(args, "seed", None) or 0)
    parts = [p.strip() for p in str(getattr(args, "parts", None) or "modes,matrix").split(",") if p.strip()]
    for p in parts:
        if p not in ("modes", "matrix"):
            raise BenchError(f"unknown part {p!r}; choose from modes, matrix")
    modes = [m.strip() for m in str(getattr(args, "modes", None) or ",".join(MODES)).split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise BenchError(f"unknown mode {m!r}; choose from {', '.join(MODES)}")
    report = {"machine": machine_info(), "duration_s": duration, "seed": seed,
              "config": "defaults + sensor keys of each recording", "parts": parts}
    text = []
    if "modes" in parts:
        table, checks, ordering = run_modes(parse_runs(getattr(args, "runs", None)), modes, duration, seed)
        report["modes"] = modes
        report["recordings"] = {k: {"modes": table[k], "targets": checks[k]} for k in table}
        report["ordering"] = ordering
        text.append(format_table(table, checks, ordering, modes))
    if "matrix" in parts:
        scenes = [x.strip() for x in str(getattr(args, "scenes", None) or ",".join(MATRIX_SCENES)).split(",") if x.strip()]
        names = getattr(args, "variations", None)
        names = list(VARIATIONS) if not names else [n.strip() for n in str(names).split(",") if n.strip()]
        for n in names:
            if n not in VARIATIONS:
                raise BenchError(f"unknown variation {n!r}; choose from {', '.join(VARIATIONS)}")
        peers = parse_peers(getattr(args, "peers", None))
        report["peers"] = peers_report(peers)
        matrix = run_matrix(scenes, {n: VARIATIONS[n] for n in names}, duration, seed, peers,
                            mode=DEFAULT_MODE if DEFAULT_MODE in modes else modes[0])
        ratios = matrix_ratios(matrix)
        report["matrix"] = matrix
        report["matrix_ratios"] = ratios
        report["matrix_unsupported"] = sorted({f"{n}: {c['unsupported']}" for cells in matrix.values()
                                               for n, c in cells.items() if "unsupported" in c})
        text.append(format_matrix(matrix, ratios))
        if report["matrix_unsupported"]:
            text.append("variations the installed simulator does not support:\n  "
                        + "\n  ".join(report["matrix_unsupported"]))
    report["machine"]["load_avg_end"] = list(os.getloadavg())
    print()
    print("\n\n".join(text))
    print(f"machine: {report['machine']}")
    if getattr(args, "json", None):
        from loglio2_ros.bench.peers import _json_default

        Path(args.json).write_text(json.dumps(report, indent=2, default=_json_default))
        print(f"wrote {args.json}")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """`python -m loglio2_ros.bench.accuracy ...` is `loglio2 bench accuracy ...`."""
    from loglio2_ros.cli import main as cli_main

    return cli_main(["bench", "accuracy", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
