"""The peers harness (`loglio2 bench peers`) and the accuracy matrix: event order, frame conversion, scoring,
our side (default config + sensor keys), each peer, crash isolation, the matrix and its ratios.

A peer that is not installed is skipped with the reason (pip install '.[bench]'); everything else runs
on a tiny simulated street (3 s, 900 columns) so the file stays fast.
"""
import json
import types

import numpy as np
import pytest

from loglio2_ros.bench import accuracy as A
from loglio2_ros.bench import peers as P
from loglio2_ros.core import so3
from loglio2_ros.core.config import DEFAULT_MODE, Config as _Config
from loglio2_ros.sim import generate


@pytest.fixture(scope="module")
def tiny():
    # 1 s at rest (IMU initialisation), then ~2 m of driving; 900 columns keep every system fast
    return generate("street", seed=0, duration=3.0, lidar="hdl32", n_cols=900, t_rest=1.0)


def _helix_gt(duration=10.0, rate=200.0):
    t = np.arange(int(duration * rate) + 1) / rate
    xyz = np.stack([5 * np.cos(0.4 * t), 5 * np.sin(0.4 * t), 0.3 * t], axis=1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1))
    return t, xyz, quat


def test_arrival_order_is_driver_order(tiny):
    events = list(P.arrival_order(tiny))
    imu_seen = [i for k, i in events if k == "imu"]
    scans_seen = [i for k, i in events if k == "scan"]
    assert imu_seen == list(range(len(tiny.imu.t)))
    assert scans_seen == list(range(len(tiny.scans)))
    # brute force: before scan k exactly the IMU samples stamped at or before its sweep end were delivered
    delivered = 0
    for kind, i in events:
        if kind == "imu":
            delivered += 1
            continue
        end = tiny.scans[i].stamp + tiny.scans[i].time.max()
        assert delivered == int(np.sum(tiny.imu.t <= end))
        assert P.scan_end(tiny.scans[i]) == pytest.approx(end, abs=1e-12)


def test_body_from_lidar_poses_recovers_the_exact_body_pose(tiny):
    t = np.array([P.scan_end(s) for s in tiny.scans])
    R_WL, p_WL = tiny.lidar_pose(t)
    T_WL = np.tile(np.eye(4), (t.size, 1, 1))
    T_WL[:, :3, :3], T_WL[:, :3, 3] = R_WL, p_WL
    body = P.body_from_lidar_poses(T_WL, tiny.extrinsic)
    st = tiny.trajectory.evaluate(t)
    np.testing.assert_allclose(body[:, :3, 3], st.p, atol=1e-9)
    np.testing.assert_allclose(body[:, :3, :3], st.R, atol=1e-9)
    # the lever arm is not negligible: LiDAR positions are |t_LI| away from the body positions
    assert np.allclose(np.linalg.norm(p_WL - st.p, axis=1), np.linalg.norm(tiny.extrinsic[1]))


def test_score_against_closed_forms():
    gt = _helix_gt()
    t_est = np.arange(0.05, 9.9, 0.1)
    k = np.searchsorted(gt[0], t_est)
    # exact positions at the estimate stamps (linear interpolation of the helix samples is < 1e-5 m off)
    xyz = np.stack([5 * np.cos(0.4 * t_est), 5 * np.sin(0.4 * t_est), 0.3 * t_est], axis=1)
    R0, t0 = so3.exp(np.array([0.1, -0.3, 1.2])), np.array([3.0, -2.0, 0.5])
    poses = [P._T(R0, R0 @ p + t0) for p in xyz]

    run = P.SystemRun(name="rigid", scans_in=len(t_est), scan_ms=[1.0, 3.0])
    P._poses_to_arrays(run, list(t_est), poses)
    row = P.score(run, gt)
    assert row["ate_rmse_m"] < 1e-4 and row["end_err_m"] < 1e-4 and row["diverged"] is False
    assert row["ms_per_scan"]["mean"] == pytest.approx(2.0)
    assert row["poses"] == len(t_est) == k.size

    d = 0.2   # alternating +-d along z (zero mean, uncorrelated with the path): ATE RMSE = d
    bumped = [P._T(R0, R0 @ (p + d * (-1) ** i * np.array([0, 0, 1.0])) + t0) for i, p in enumerate(xyz)]
    run = P.SystemRun(name="bumped", scans_in=len(t_est))
    P._poses_to_arrays(run, list(t_est), bumped)
    row = P.score(run, gt)
    assert row["ate_rmse_m"] == pytest.approx(d, rel=0.03)

    far = [P._T(R0, R0 @ (p + (3.0 * np.array([1.0, 0, 0]) if i > 80 else 0)) + t0) for i, p in enumerate(xyz)]
    far[5] = np.full((4, 4), np.nan)  # a NaN pose is counted and dropped, not scored
    run = P.SystemRun(name="jump", scans_in=len(t_est))
    P._poses_to_arrays(run, list(t_est), far)
    row = P.score(run, gt)
    assert row["nonfinite"] == 1 and row["failures"] == 1 and row["poses"] == len(t_est) - 1
    assert row["ate_max_m"] > P.DIVERGED_M and row["diverged"] is True

    run = P.SystemRun(name="late", scans_in=3)     # stamps outside the ground truth: a failure, not a crash
    P._poses_to_arrays(run, [100.0, 100.1, 100.2], poses[:3])
    row = P.score(run, gt)
    assert row["ate_rmse_m"] is None and "failure" in row and row["diverged"] is True


def test_our_side_of_the_harness(tiny):
    run = P.run_ours(tiny)
    row = P.score(run, tiny.gt)
    ends = np.array([P.scan_end(s) for s in tiny.scans])
    init_window = round(_Config().odometry.init_time * 10)  # static initialisation: those scans have no pose
    assert row["poses"] >= len(tiny.scans) - init_window - 2 and row["failures"] == 0
    assert np.abs(run.t[:, None] - ends[None, :]).min(axis=1).max() < 1e-9   # stamps are sweep ends
    assert row["ate_rmse_m"] is not None and row["ate_rmse_m"] < 0.05
    ms = np.asarray(run.scan_ms)
    assert np.all(np.isfinite(ms)) and np.all(ms > 0)
    from loglio2_ros.offline import ate_of, run_pipeline_on_recording
    from loglio2_ros.core.config import Config

    # honest defaults: the default Config with the recording's sensor keys, none of its noise keys
    flat = P.sensor_params(dict(tiny.params, **{"noise_model.ranging_cov": 0.01, "common.lidar_time_offset": 0.01}))
    assert set(flat) == set(P.SENSOR_KEYS) - {"preprocess.deskewed"} and not any(k.startswith("noise_model.") for k in flat)
    _, results, _ = run_pipeline_on_recording(tiny, Config.from_flat(flat))
    assert row["ate_rmse_m"] == pytest.approx(ate_of(results, tiny.gt)["ate_rmse_m"], rel=1e-6)


# ATE RMSE bound per peer on `tiny`, about 2x what each measures there (DLIO calibrates its IMU for 3 s
# and `tiny` rests for 1 s, so its start dominates; a wrong frame or time base shows up as metres)
TINY_ATE_BOUND_M = {"dlio": 0.9, "lio-sam": 0.36, "se3-lio": 0.01, "genz-lio": 0.37, "rko-lio": 0.23,
                    "kiss-icp": 0.54}


@pytest.mark.parametrize("peer", P.PEERS)
def test_peer_plumbing(tiny, peer):
    ok, why = P.peer_status(peer)
    if not ok:
        print(f"skipping {peer}: {why}")
        pytest.skip(why)
    run = P.run_peer(peer, tiny)
    row = P.score(run, tiny.gt)
    n = len(tiny.scans)
    assert run.skipped_reason is None and run.errors == 0 and run.nonfinite == 0, row
    assert row["poses"] >= 0.8 * n, row
    # every pose is stamped inside a sweep of the sim clock (epoch shift undone, no off-by-a-scan)
    starts = np.array([s.stamp for s in tiny.scans])
    ends = np.array([P.scan_end(s) for s in tiny.scans])
    k = np.searchsorted(starts, run.t + 1e-6, side="right") - 1
    assert np.all(k >= 0) and np.all(run.t <= ends[k] + 1e-5), (run.t, starts)
    print(f"{peer}: ATE {row['ate_rmse_m']:.4f} m, {row['poses']} poses")
    assert row["ate_rmse_m"] is not None and np.isfinite(row["ate_rmse_m"])
    assert row["ate_rmse_m"] < TINY_ATE_BOUND_M[peer], row
    assert row["ms_per_scan"]["mean"] > 0
    assert row["config"].get("source")


def test_a_crashing_peer_becomes_a_failed_row(tiny, monkeypatch):
    import os
    import signal

    ok, why = P.peer_status("kiss-icp")
    if not ok:
        pytest.skip(why)

    def crash(rec):
        os.kill(os.getpid(), signal.SIGSEGV)   # as a native segfault inside a peer

    monkeypatch.setitem(P.RUNNERS, "kiss-icp", crash)
    run = P.run_peer("kiss-icp", tiny)
    row = P.score(run, tiny.gt)
    assert run.errors == 1 and "crashed (signal 11)" in run.skipped_reason
    assert row["ate_rmse_m"] is None and row["failures"] == 1


def test_organised_cloud_for_evalio(tiny):
    scan = tiny.scans[5]
    sensor = P._sensor(tiny)
    a = P._organised_cloud(scan, sensor)
    rows, cols = sensor["rows"], sensor["cols"]
    assert a.shape == (rows * cols,) and (rows, cols) == (32, 900)
    xyz = np.stack([a["x"], a["y"], a["z"]], 1).astype(float)
    hit = np.abs(xyz).sum(1) > 0
    ok = np.isfinite(scan.points).all(1)
    assert hit.sum() == ok.sum()                      # one cell per return, none lost or doubled
    # cell (ring r, column c) holds the return of ring r fired at c / cols of the sweep, time in ns
    r, c = np.divmod(np.flatnonzero(hit), cols)
    np.testing.assert_array_equal(a["ring"][hit], r)
    np.testing.assert_allclose(a["t"][hit] * 1e-9, c / cols / sensor["rate"], atol=1e-6)
    order = np.lexsort((np.round(scan.time[ok] * sensor["rate"] * cols), scan.ring[ok]))
    np.testing.assert_allclose(xyz[hit], scan.points[ok][order], atol=1e-5)


def test_unknown_peer_is_refused(tiny):
    with pytest.raises(ValueError, match="unknown peer"):
        P.peer_status("loam")
    with pytest.raises(ValueError, match="unknown peer"):
        P.compare_on(tiny, peers=["loam"], ours_modes=())
    with pytest.raises(ValueError, match="unknown peer"):
        P.parse_peers("dlio,loam")
    assert P.parse_peers("none") == [] and P.parse_peers(None) == list(P.PEERS)


def test_cli_writes_table_and_json_with_ours_only(tmp_path, capsys):
    out = tmp_path / "peers.json"
    args = types.SimpleNamespace(json=str(out), runs="street", duration=2.0, peers="none", seed=0)
    assert P.run_cli(args) == 0
    rep = json.loads(out.read_text())
    (key, recd), = rep["recordings"].items()
    assert key == "street/hdl32/2s" and len(recd["systems"]) == 1
    row = recd["systems"][0]
    assert row["system"].startswith("loglio2_ros") and row["ate_rmse_m"] is not None and row["ate_rmse_m"] < 0.1
    assert f"loglio2_ros ({DEFAULT_MODE})" in capsys.readouterr().out


def test_accuracy_targets_and_ordering_logic():
    def row(ate, mx=None, deg=0):
        return {"ate_rmse_m": ate, "ate_max_m": mx if mx is not None else ate, "poses": 10, "nan_poses": 0,
                "ms_per_scan": {"mean": 1.0}, "extra": {"degenerate_scans": deg}}

    table = {"street/hdl32": {"loglio2": row(0.10), "log2i": row(0.12), "pvlio": row(0.20)},
             "tunnel/hdl32": {"loglio2": row(0.5, 1.5, 7), "log2i": row(0.6, 2.5), "pvlio": row(0.4, 1.0)}}
    ck = A.check_targets("street/hdl32", table["street/hdl32"])
    assert ck["loglio2"]["ok"] and ck["log2i"]["ok"] and not ck["pvlio"]["ok"]
    ck = A.check_targets("tunnel/hdl32", table["tunnel/hdl32"])
    assert ck["loglio2"]["ok"] and not ck["log2i"]["ok"] and ck["loglio2"]["degenerate_scans"] == 7
    order = A.check_ordering(table)
    assert order["mean_ate_rmse_m"]["loglio2"] == pytest.approx(0.30)
    assert order["mean_ate_rmse_m"]["pvlio"] == pytest.approx(0.30)
    assert order["loglio2_le_pvlio"] is True and order["log2i_le_pvlio"] is False
    assert order["per_recording_wins_vs_pvlio"] == {"loglio2": "1/2", "log2i": "1/2"}
    assert order["recordings_not_diverged"] == ["street/hdl32"]          # log2i went 2.5 m off in the tunnel
    assert order["mean_ate_rmse_m_not_diverged"]["log2i"] == pytest.approx(0.12)
    assert order["log2i_le_pvlio_not_diverged"] is True
    assert "street/hdl32" in A.format_table(table, {k: A.check_targets(k, v) for k, v in table.items()}, order)


def test_missing_peer_row_and_units():
    row = P.score(P.SystemRun(name="GenZ-LIO", skipped_reason="genz-lio is not installed (pip install genz-lio)"),
                  _helix_gt())
    assert row["ate_rmse_m"] is None and row["poses"] == 0
    text = P.format_table({"street/hdl32/30s": [row]})
    assert "genz-lio is not installed" in text
    rec = types.SimpleNamespace(imu=types.SimpleNamespace(acc=np.array([[0.0, 0.0, 1.0]])), meta={"imu_in_g": True})
    np.testing.assert_allclose(P._acc_mps2(rec), [[0.0, 0.0, 9.80665]])
    rec.meta = {"imu_in_g": False}
    np.testing.assert_allclose(P._acc_mps2(rec), [[0.0, 0.0, 1.0]])


def test_matrix_runs_what_the_sim_supports_and_names_what_it_does_not(tiny, capsys):
    from loglio2_ros.sim import generate

    def small(scene, seed, duration, lidar="hdl32", **kw):
        return generate(scene, seed=seed, duration=duration, lidar=lidar, n_cols=900, t_rest=1.0, **kw)

    variations = {"defaults": {}, "warp": {"warp_drive": 1.0}, "alien head": {"lidar": "xyz-999"}}
    assert A.supported({}, small) is None
    assert "generate(warp_drive=)" in A.supported({"warp_drive": 1.0}, generate)
    assert "xyz-999" in A.supported({"lidar": "xyz-999"}, small)
    m = A.run_matrix(["street"], variations, duration=3.0, seed=0, peers=[], generate=small)
    cells = m["street"]
    assert "generate(warp_drive=)" in cells["warp"]["unsupported"] and "rows" not in cells["warp"]
    assert "xyz-999" in cells["alien head"]["unsupported"]
    ours = cells["defaults"]["rows"][0]
    assert ours["system"] == f"loglio2_ros ({DEFAULT_MODE})" and ours["ate_rmse_m"] < 0.05
    assert "UNSUPPORTED" in capsys.readouterr().out
    text = A.format_matrix(m, A.matrix_ratios(m))
    assert "street / warp" in text and "UNSUPPORTED" in text
    # every variation of the matrix is a set of generate() keywords of the agreed simulator API
    api = {"lidar", "t_rest", "initial_speed", "drop_fields", "deskewed", "lidar_noise_scale", "imu_noise_scale",
           "time_offset"}
    assert set().union(*[set(kw) for kw in A.VARIATIONS.values()]) <= api


def test_matrix_ratios_closed_form():
    def row(system, ate, reason=None, errors=0):
        return {"system": system, "ate_rmse_m": ate, "skipped_reason": reason, "errors": errors}

    m = {"street": {"defaults": {"rows": [row("ours", 0.01), row("DLIO", 0.02), row("SE3-LIO", 0.005),
                                          row("RKO-LIO", None, "rko-lio is not installed")]},
                    "no time": {"rows": [row("ours", 0.02), row("DLIO", 0.08), row("SE3-LIO", None, "crashed", 1)]},
                    "warp": {"unsupported": "no"}}}
    r = A.matrix_ratios(m)
    assert r["DLIO"]["ratios"] == {"street/defaults": pytest.approx(2.0), "street/no time": pytest.approx(4.0)}
    assert r["DLIO"]["median_ratio"] == pytest.approx(3.0) and r["DLIO"]["peer_better"] == []
    assert r["SE3-LIO"]["median_ratio"] == pytest.approx(0.5) and r["SE3-LIO"]["no_score"] == ["street/no time"]
    assert r["SE3-LIO"]["peer_better"] == ["street/defaults"]
    assert "RKO-LIO" not in r                     # not installed: no row, no ratio


def test_accuracy_cli_matrix_part_writes_json(tmp_path, capsys):
    out = tmp_path / "acc.json"
    args = types.SimpleNamespace(json=str(out), parts="matrix", scenes="street", variations="defaults",
                                 duration=2.0, peers="none", seed=0, modes=None, runs=None)
    assert A.run_cli(args) == 0
    rep = json.loads(out.read_text())
    cell = rep["matrix"]["street"]["defaults"]
    assert cell["rows"][0]["ate_rmse_m"] < 0.1 and cell["scans"] == 20
    assert rep["config"] == "defaults + sensor keys of each recording" and "load_avg_1_5_15" in rep["machine"]
    assert "street / defaults" in capsys.readouterr().out
    with pytest.raises(ValueError, match="unknown variation"):
        A.run_cli(types.SimpleNamespace(json=None, parts="matrix", variations="warp", peers="none"))
    with pytest.raises(ValueError, match="unknown part"):
        A.run_cli(types.SimpleNamespace(json=None, parts="everything"))
