"""TUM I/O, Umeyama alignment, ATE and relative drift against closed forms and brute force."""
import json
import types

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from loglio2_ros.io.trajectory import (
    Trajectory,
    TrajectoryError,
    align_umeyama,
    evaluate,
    interpolate,
    read_tum,
    run_cli,
    write_tum,
)


def gt_trajectory(duration=60.0, rate=200.0):
    """A smooth 3-D loop with turning heading, at `rate` Hz."""
    t = np.arange(0.0, duration, 1.0 / rate) + 1000.0
    s = (t - t[0]) / duration * 2 * np.pi
    xyz = np.column_stack([30 * np.sin(s), 20 * np.sin(2 * s), 2 * np.cos(3 * s)])
    yaw = np.unwrap(np.arctan2(np.gradient(xyz[:, 1]), np.gradient(xyz[:, 0])))
    quat = Rotation.from_euler("zyx", np.column_stack([yaw, 0.1 * np.sin(s), 0.05 * np.cos(s)])).as_quat()
    return Trajectory(t, xyz, quat)


def test_tum_round_trip_and_comments(tmp_path):
    gt = gt_trajectory(5.0, 50.0)
    p = tmp_path / "a.tum"
    write_tum(p, gt.t, gt.xyz, gt.quat)
    text = p.read_text().splitlines()
    assert text[0].startswith("#")
    assert len(text[1].split()[1].split(".")[1]) == 9  # 9 decimals
    p.write_text("# header\n\n" + "\n".join(text[1:]) + "  # trailing comment\n")
    back = read_tum(p)
    np.testing.assert_allclose(back.t, gt.t, atol=1e-9)
    np.testing.assert_allclose(back.xyz, gt.xyz, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(back.quat * gt.quat, 1)), 1.0, atol=1e-8)


@pytest.mark.parametrize(
    "content, expect",
    [
        ("", "no poses"),
        ("# only a comment\n\n", "no poses"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", ":2: expected 8 numbers"),
        ("0 0 0 0 0 0 0 1\n\n1 0 0 x 0 0 0 1\n", ":3: not a number"),
        ("0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n", ":2: timestamp"),
        ("0 0 0 0 0 0 0 0\n", ":1: zero quaternion"),
        ("0 nan 0 0 0 0 0 1\n", ":1: non-finite"),
    ],
)
def test_tum_errors_have_line_numbers(tmp_path, content, expect):
    p = tmp_path / "bad.tum"
    p.write_text(content)
    with pytest.raises(TrajectoryError, match=expect):
        read_tum(p)


def test_umeyama_recovers_known_transform_and_matches_scipy():
    rng = np.random.default_rng(1)
    est = rng.normal(size=(200, 3)) * 10
    R_true = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    t_true = np.array([5.0, -3.0, 1.5])
    gt = est @ R_true.T + t_true
    R, t = align_umeyama(gt, est)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    # noisy: compare with scipy's Kabsch on the centred sets (independent implementation)
    gt_n = gt + rng.normal(scale=0.5, size=gt.shape)
    R, t = align_umeyama(gt_n, est)
    R_sp, _ = Rotation.align_vectors(gt_n - gt_n.mean(0), est - est.mean(0))
    np.testing.assert_allclose(R, R_sp.as_matrix(), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ate_zero_for_rigidly_transformed_ground_truth():
    gt = gt_trajectory()
    idx = np.arange(0, len(gt), 20)  # 10 Hz estimate
    T = Rotation.from_rotvec([0.2, 0.1, -2.5])
    est_xyz = T.apply(gt.xyz[idx]) + [100.0, -50.0, 3.0]
    est_q = (T * Rotation.from_quat(gt.quat[idx])).as_quat()
    m = evaluate(gt, Trajectory(gt.t[idx] + 0.002, est_xyz, est_q))  # stamps between GT samples
    # interpolated GT at +2 ms differs from the sample by v*2ms: compare with the shifted truth
    ok, g_at, _ = interpolate(gt, gt.t[idx] + 0.002)
    assert ok.all()
    m2 = evaluate(gt, Trajectory(gt.t[idx] + 0.002, T.apply(g_at) + [100.0, -50.0, 3.0], est_q))
    assert m2["ate_rmse_m"] < 1e-9 and m2["ate_max_m"] < 1e-9
    assert m2["coverage"] == 1.0 and m2["n_matched"] == idx.size
    assert m2["rel_drift_pct"] < 1e-8
    assert 0.0 < m["ate_rmse_m"] < 0.015  # 2 ms shift at < 10 m/s: measured 0.0075 m


def test_ate_half_offset_matches_analytic_and_brute_force():
    gt = gt_trajectory()
    idx = np.arange(0, len(gt), 20)
    est_xyz = gt.xyz[idx].copy()
    est_xyz[::2, 0] += 0.1  # every other pose offset 0.1 m along x
    m = evaluate(gt, Trajectory(gt.t[idx], est_xyz, gt.quat[idx]))
    # translation alone by the mean offset (0.05) leaves |0.05| on every pose -> RMSE 0.05;
    # the offset pattern is nearly uncorrelated with position, so rotation barely helps
    assert m["ate_rmse_m"] == pytest.approx(0.05, abs=5e-4)
    assert m["ate_max_m"] == pytest.approx(0.05, abs=2e-3)

    # brute force: minimise the RMSE over a rotation vector and a translation
    g = gt.xyz[idx]

    def rmse(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return np.sqrt(np.mean(np.sum((est_xyz @ R.T + x[3:] - g) ** 2, 1)))

    best = minimize(rmse, np.zeros(6), method="BFGS", options={"gtol": 1e-12}).fun
    assert m["ate_rmse_m"] == pytest.approx(best, abs=1e-7)


def test_matching_drops_outside_range_and_gaps():
    gt = gt_trajectory(20.0)
    keep = (gt.t < 1005.0) | (gt.t > 1006.0)  # a 1 s hole in the GT
    gt_hole = Trajectory(gt.t[keep], gt.xyz[keep], gt.quat[keep])
    t_est = np.arange(998.0, 1022.0, 0.1)  # starts before and ends after the GT
    ok, xyz, q = interpolate(gt_hole, t_est)  # poses as the GT (linear across the hole)
    est = Trajectory(t_est, np.where(ok[:, None], xyz, 0.0), np.where(ok[:, None], q, [0, 0, 0, 1.0]))
    m = evaluate(gt_hole, est, max_dt=0.02)
    inside = (t_est >= gt.t[0]) & (t_est <= gt.t[-1])
    in_hole = (t_est > 1005.0 + 0.02) & (t_est < 1006.0 - 0.02)
    expected = int(np.sum(inside & ~in_hole))
    assert m["n_matched"] == expected
    assert m["coverage"] == pytest.approx(expected / t_est.size)
    assert m["ate_rmse_m"] < 1e-9


def test_interpolation_matches_closed_form():
    t = np.array([0.0, 1.0])
    q0 = Rotation.from_rotvec([0, 0, 0.0])
    q1 = Rotation.from_rotvec([0, 0, 1.0])
    tr = Trajectory(t, np.array([[0, 0, 0], [2.0, 4.0, -2.0]]), np.vstack([q0.as_quat(), -q1.as_quat()]))
    ok, xyz, q = interpolate(tr, [0.25])
    assert ok[0]
    np.testing.assert_allclose(xyz[0], [0.5, 1.0, -0.5])
    np.testing.assert_allclose(Rotation.from_quat(q[0]).as_rotvec(), [0, 0, 0.25], atol=1e-12)


def test_relative_drift_linear_scale():
    s = 0.02  # 2 % scale error -> 2 % drift on a straight line
    t = np.arange(0, 150.0, 0.1)
    gt_xyz = np.column_stack([t * 1.0, 0.5 * t, np.zeros_like(t)])  # straight, 1.118 m/s
    q = np.tile([0, 0, 0, 1.0], (t.size, 1))
    gt = Trajectory(t, gt_xyz, q)
    est = Trajectory(t, gt_xyz * (1 + s), q)
    m = evaluate(gt, est)
    lengths = [int(k) for k in m["rel_drift_by_length_pct"]]
    assert lengths == list(range(10, 101, 10))  # 167 m path covers all lengths
    # each segment's chord is >= L by less than one 0.11 m step
    for L, v in m["rel_drift_by_length_pct"].items():
        assert v == pytest.approx(100 * s, rel=0.112 / float(L) + 1e-9)
    assert m["rel_drift_pct"] == pytest.approx(2.0, rel=0.012)

    # curved path: brute force over every start with a Python loop
    gtc = gt_trajectory(120.0, 10.0)
    mu = gtc.xyz.mean(0)
    estc = Trajectory(gtc.t, mu + (gtc.xyz - mu) * (1 + s), gtc.quat)
    mc = evaluate(gtc, estc)
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(gtc.xyz, axis=0), axis=1))])
    for L in (10, 50, 100):
        errs = []
        for i in range(len(d)):
            js = [j for j in range(i, len(d)) if d[j] - d[i] >= L]
            if js:
                j = js[0]
                errs.append(s * np.linalg.norm(gtc.xyz[j] - gtc.xyz[i]) / L * 100)
        assert mc["rel_drift_by_length_pct"][str(L)] == pytest.approx(np.mean(errs), rel=1e-9)


def test_evaluate_too_few_matches():
    gt = gt_trajectory(5.0)
    est = Trajectory(np.array([0.0, 1.0, 2.0]), np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)))
    with pytest.raises(TrajectoryError, match="only 0 of 3"):
        evaluate(gt, est)


def test_run_cli(tmp_path, capsys):
    gt = gt_trajectory(10.0)
    write_tum(tmp_path / "gt.tum", gt.t, gt.xyz, gt.quat)
    idx = np.arange(0, len(gt), 20)
    xyz = gt.xyz[idx].copy()
    xyz[::2, 2] += 0.1
    write_tum(tmp_path / "est.tum", gt.t[idx], xyz, gt.quat[idx])
    args = types.SimpleNamespace(gt=str(tmp_path / "gt.tum"), est=str(tmp_path / "est.tum"), json=str(tmp_path / "m.json"))
    assert run_cli(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ate_rmse_m"] == pytest.approx(0.05, abs=1e-3)
    assert json.loads((tmp_path / "m.json").read_text()) == out

    (tmp_path / "empty.tum").write_text("")
    args = types.SimpleNamespace(gt=str(tmp_path / "gt.tum"), est=str(tmp_path / "empty.tum"), json=None)
    assert run_cli(args) == 2
    err = capsys.readouterr().err
    assert "no poses" in err and err.count("\n") == 1
    args = types.SimpleNamespace(gt=str(tmp_path / "missing.tum"), est=str(tmp_path / "est.tum"), json=None)
    assert run_cli(args) == 2
    assert "cannot read" in capsys.readouterr().err
