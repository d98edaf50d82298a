"""Near-degenerate tunnel: degeneracy handling of the iEKF and the pipeline.

Pinned here: the Schmidt freeze of the weak axis, the zero-velocity updates of the initial rest, the rows
aligned with a weak axis (degeneracy-aware point selection) that keep their information there, the feature
map's local planes, and a tunnel ATE bound.
"""
import dataclasses

import numpy as np
import pytest

from loglio2_ros.core import ieskf, so3
from loglio2_ros.core.ieskf import State


def _rows(rng, m=400):
    H = rng.normal(size=(m, 6))
    H[:, 0] *= 1e-3  # x barely observed, as along a tunnel's axis
    H[:5, 0] = 1.0   # a few rows aligned with x (an end face)
    return H, rng.normal(size=m), rng.uniform(1.0, 2.0, m)


def test_suppression_is_the_eigen_truncation():
    """Without kept rows the suppression is the eigen truncation: the weak direction carries nothing; rows kept
    (flagged) keep their information along it."""
    rng = np.random.default_rng(3)
    H, z, r = _rows(rng)
    H[:5, 0] = 1e-3
    A = H.T @ (r[:, None] * H)
    b = H.T @ (r * z)
    A1, b1, n1, k1 = ieskf._suppress_weak_directions(A, b, 1e-2, H, z, r)
    d = ieskf._lever_scale(A)
    lam, V = np.linalg.eigh(A * d[:, None] * d[None, :])
    w = V[:, 0] * d  # the weak direction as a perturbation in the original coordinates
    assert n1 == 1 and k1 == 0
    assert abs(w @ A1 @ w) < 1e-9 * np.abs(A).max() and abs(w @ b1) < 1e-9 * np.abs(b).max()
    keep = np.zeros(H.shape[0], dtype=bool)
    keep[:5] = True
    Ak, _, nk, kk = ieskf._suppress_weak_directions(A, b, 1e-2, H, z, r, keep=keep)
    Hk = H[:5]
    w_kept = w @ (Hk.T @ (r[:5, None] * Hk)) @ w  # the kept rows' information along w, and only theirs
    assert nk == 1 and kk == 5 and w_kept > 0 and abs(w @ Ak @ w - w_kept) < 1e-9 * w_kept


def _prior(rng):
    prior = State(so3.exp(np.array([0.1, -0.2, 0.9])), np.array([1.0, 2.0, 0.3]), np.array([4.0, 0.1, 0.0]),
                  np.array([0.01, 0.0, -0.01]), np.array([0.02, 0.05, 0.0]), np.array([0.05, -0.02, -9.81]))
    L = rng.normal(size=(18, 18))
    s = np.r_[np.full(3, 0.1), np.full(3, 0.01), np.full(3, 0.3), np.full(3, 0.003), np.full(3, 0.03),
              np.full(3, 0.01)]
    P = s[:, None] * (L @ L.T / 18 + 0.05 * np.eye(18)) * s[None, :]
    P[0, 0] += 1.0  # a large variance along the axis, as after seconds of IMU-only prediction
    return prior, P


def test_zero_velocity_update_is_the_dense_kalman_step():
    """ZUPT = one linear Kalman step with H = [0 0 I 0 0 0]: state and Joseph-form covariance from dense
    matrices; the correction reaches g and b_a through the cross-covariances."""
    rng = np.random.default_rng(5)
    prior, P = _prior(rng)
    sigma = 0.01
    x, P1 = ieskf.zero_velocity_update(prior, P, sigma)
    H = np.zeros((3, 18))
    H[:, 6:9] = np.eye(3)
    Rm = sigma ** 2 * np.eye(3)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm)
    dx = K @ (np.zeros(3) - prior.v)
    I_KH = np.eye(18) - K @ H
    P_d = I_KH @ P @ I_KH.T + K @ Rm @ K.T
    assert np.abs(x.boxminus(prior) - dx).max() < 1e-12
    assert np.abs(P1 - P_d).max() < 1e-12 * np.abs(P).max()
    assert np.abs(x.v).max() < 0.01 and np.abs(x.g - prior.g).max() > 0.015  # v pulled to 0, g corrected
    assert np.linalg.eigvalsh(P1).min() > 0
    with pytest.raises(ValueError):
        ieskf.zero_velocity_update(prior, P, 0.0)


def _axis_problem(rng, n_aligned):
    """Grazing rows with nothing along world x (biased), plus n_aligned rows along x (an end face)."""
    prior, P = _prior(rng)
    m = 300
    H = rng.normal(size=(m + n_aligned, 6))
    H[:m, 0] = 0.0
    H[m:, 0] = 1.0
    H[m:, 1:3] = 0.1 * rng.normal(size=(n_aligned, 2))
    r_inv = np.full(m + n_aligned, 1.0 / 0.02 ** 2)
    z0 = 0.02 * rng.normal(size=m + n_aligned)
    z0[m:] += 0.3  # the end face says: 0.3 m further along x than the prediction
    aligned = np.zeros(m + n_aligned, dtype=bool)
    aligned[m:] = True

    def fn(x, flag=True):
        z = z0 - H @ x.boxminus(prior)[:6]
        return ieskf.Measurement(H, z, r_inv, aligned if flag else None)
    return prior, P, H, r_inv, z0, aligned, fn


def test_aligned_rows_keep_their_information_along_the_weak_axis():
    """Rows flagged as aligned with the weak axis constrain it: the update is the dense Kalman step of all
    rows (grazing rows carry nothing along x here), nothing is frozen. Unflagged, the same rows are part of
    the weak information and the axis is frozen at the prediction."""
    rng = np.random.default_rng(7)
    prior, P, H, r_inv, z0, aligned, fn = _axis_problem(rng, n_aligned=8)
    x1, P1, info = ieskf.iterated_update(prior, P, fn, max_iter=1, suppress_ratio=0.05)
    assert info["n_aligned_rows"] == 8 and info["n_frozen"] == 0 and info["n_suppressed"] == 1
    assert info["degenerate"] and np.allclose(np.abs(info["weak_axes"]), [[1.0, 0.0, 0.0]], atol=1e-9)
    H18 = np.zeros((H.shape[0], 18))
    H18[:, :6] = H
    K = P @ H18.T @ np.linalg.inv(H18 @ P @ H18.T + np.diag(1.0 / r_inv))
    x_d = prior.boxplus(K @ z0)
    assert np.abs(x1.boxminus(x_d)).max() < 1e-9
    assert abs((x1.p[0] - prior.p[0]) - 0.3) < 0.03  # the end face moved the axis
    assert P1[0, 0] < 1e-4 * P[0, 0]  # measured 5e-5
    # the same rows without the flag: the axis (p_x, v_x, b_a along R^T x) stays at the prediction
    x0, P0, info0 = ieskf.iterated_update(prior, P, lambda x: fn(x, flag=False), max_iter=1, suppress_ratio=0.05)
    a = info0["weak_axes"][0]
    assert info0["n_frozen"] == 3 and abs(abs(a[0]) - 1.0) < 1e-3
    assert abs((x0.p - prior.p) @ a) < 1e-10 and abs((x0.v - prior.v) @ a) < 1e-10 and abs(x0.p[0] - prior.p[0]) < 1e-6


def test_too_few_aligned_rows_freeze_the_axis():
    """Below min_aligned flagged rows the update is that without the flags (the axis frozen)."""
    rng = np.random.default_rng(8)
    prior, P, _, _, _, _, fn = _axis_problem(rng, n_aligned=2)
    x, _, info = ieskf.iterated_update(prior, P, fn, max_iter=2, suppress_ratio=0.01, min_aligned=3)
    xu, _, _ = ieskf.iterated_update(prior, P, lambda x: fn(x, flag=False), max_iter=2, suppress_ratio=0.01)
    assert info["n_frozen"] == 3 and np.abs(x.boxminus(xu)).max() < 1e-12 and abs(x.p[0] - prior.p[0]) < 1e-4
    x3, _, info3 = ieskf.iterated_update(prior, P, fn, max_iter=2, suppress_ratio=0.01, min_aligned=2)
    assert info3["n_frozen"] == 0 and x3.p[0] - prior.p[0] > 0.14  # two rows are enough when allowed


def test_weak_position_axes_of_a_corridor():
    rng = np.random.default_rng(9)
    H, _, r = _rows(rng)
    H[:5, 0] = 1e-3
    A = H.T @ (r[:, None] * H)
    ax = ieskf.weak_position_axes(A, 1e-2)
    assert ax.shape == (1, 3) and abs(abs(ax[0, 0]) - 1.0) < 1e-3
    assert ieskf.weak_position_axes(np.eye(6), 1e-2).shape == (0, 3)


def test_weak_axis_hysteresis_holds_a_marginal_axis():
    """A direction along an axis found weak before stays weak up to WEAK_HOLD_FACTOR x the ratio (and only along
    that axis); in the update the held axis is frozen at the prediction, while without the hold the same biased
    rows move it as the dense Kalman step does."""
    rng = np.random.default_rng(13)
    prior, P = _prior(rng)
    m = 400
    H = rng.normal(size=(m, 6))
    H[:, 0] *= 0.05  # x weakly observed
    r_inv = np.full(m, 1.0 / 0.02 ** 2)
    A = H.T @ (r_inv[:, None] * H)
    L = np.sqrt(np.trace(A[3:, 3:]) / np.trace(A[:3, :3]))  # lever arm, rotation columns scaled by 1/L
    D = np.diag([1.0, 1.0, 1.0, 1.0 / L, 1.0 / L, 1.0 / L])
    lam, V = np.linalg.eigh(D @ A @ D)
    r = lam[0] / lam[-1]
    assert V[0, 0] ** 2 > 0.9 and lam[1] / lam[-1] > 10 * r  # one weak direction, along x
    x_ax = np.array([[1.0, 0.0, 0.0]])
    ratio = r / 2.0  # the x direction is just above the threshold
    assert ieskf.weak_position_axes(A, ratio).shape == (0, 3)
    held = ieskf.weak_position_axes(A, ratio, hold_axes=x_ax)
    assert held.shape == (1, 3) and abs(abs(held[0, 0]) - 1.0) < 1e-3
    assert ieskf.weak_position_axes(A, ratio, hold_axes=np.array([[0.0, 1.0, 0.0]])).shape == (0, 3)
    assert ieskf.weak_position_axes(A, r / (1.2 * ieskf.WEAK_HOLD_FACTOR), hold_axes=x_ax).shape == (0, 3)
    assert ieskf.weak_position_axes(A, r / (0.8 * ieskf.WEAK_HOLD_FACTOR), hold_axes=x_ax).shape == (1, 3)
    z0 = 0.02 * rng.normal(size=m) + 0.3 * H[:, 0]  # the rows say: 0.3 m further along x

    def fn(x):
        return ieskf.Measurement(H, z0 - H @ x.boxminus(prior)[:6], r_inv)
    x0, _, i0 = ieskf.iterated_update(prior, P, fn, max_iter=1, suppress_ratio=ratio)
    x1, P1, i1 = ieskf.iterated_update(prior, P, fn, max_iter=1, suppress_ratio=ratio, hold_axes=x_ax)
    H18 = np.zeros((m, 18))
    H18[:, :6] = H
    K = P @ H18.T @ np.linalg.inv(H18 @ P @ H18.T + np.diag(1.0 / r_inv))
    assert i0["n_frozen"] == 0 and np.abs(x0.boxminus(prior.boxplus(K @ z0))).max() < 1e-9
    assert x0.p[0] - prior.p[0] > 0.2  # the weak rows moved the axis
    a = i1["weak_axes"][0]
    assert i1["n_frozen"] == 3 and abs(abs(a[0]) - 1.0) < 1e-3
    assert abs((x1.p - prior.p) @ a) < 1e-10 and abs((x1.v - prior.v) @ a) < 1e-10
    assert P1[0, 0] > 0.5 * P[0, 0]  # the held axis keeps its prior variance


def test_axis_feature_planes_against_brute_force():
    """Local planes of the feature map: an end face (thin, along the axis' normal) gives the plane of a
    brute-force PCA of its neighbours, and the residual of a point off it; a query whose normal disagrees
    (a wall) gets none."""
    from loglio2_ros.core.axis_features import AxisFeatureMap
    from loglio2_ros.core.config import AxisFeaturesConfig

    rng = np.random.default_rng(11)
    n = 400
    face = np.c_[12.0 + 0.005 * rng.normal(size=n), rng.uniform(3.85, 4.0, n), rng.uniform(0.6, 2.2, n)]
    nrm = np.tile([-1.0, 0.0, 0.0], (n, 1)) + 0.05 * rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    cfg = AxisFeaturesConfig()
    fm = AxisFeatureMap(cfg)
    fm.add(face, nrm, np.zeros(3), 100.0)
    q = np.array([[12.07, 3.92, 1.4], [12.0, 3.9, 1.0], [12.0, 3.95, 1.8]])
    nq = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    valid, normal, center, var = fm.associate(q, nq)
    assert valid.tolist() == [True, True, False]
    for i in (0, 1):
        d = np.linalg.norm(face - q[i], axis=1)
        nb = np.argsort(d)[:20]
        nb = nb[d[nb] <= cfg.radius]
        c = face[nb].mean(axis=0)
        u = np.linalg.eigh(np.cov((face[nb] - c).T, bias=True))[1][:, 0]
        u *= np.sign(u @ nq[i])
        assert np.abs(center[i] - c).max() < 1e-9 and np.abs(normal[i] - u).max() < 1e-6
        assert 0.0 < var[i] < 1e-4
    assert abs(normal[0] @ (q[0] - center[0]) + 0.07) < 0.0025  # 7 cm behind the face (normal -x)
    fm.add(np.zeros((0, 3)), np.zeros((0, 3)), np.array([200.0, 0.0, 0.0]), 100.0)  # out of range: pruned
    assert len(fm) == 0


def test_static_identical_scans_do_not_drift():
    """A static sensor seeing the same tunnel scan 15 times stays put: with the weak axis left to the prediction
    (Schmidt update) nothing moves p/v along it."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import run_pipeline_on_recording
    from loglio2_ros.sim import generate

    rec = generate("tunnel", seed=0, duration=3.0, lidar="hdl32", n_cols=900)
    params = dict(rec.params)
    params["preprocess.Horizon_SCAN"] = 900
    s0 = rec.scans[0]
    rec.scans = [dataclasses.replace(s0, stamp=rec.scans[i].stamp) for i in range(15)]
    pipe, res, _ = run_pipeline_on_recording(rec, Config.from_flat(params))
    p = np.array([r.p for r in res])
    assert np.isfinite(p).all() and pipe.counters["degenerate_scans"] > 0
    assert np.abs(p - p[0]).max() < 0.005  # measured 2.2 mm


def test_a_skipped_update_keeps_the_weak_axis_hold(monkeypatch):
    """The hysteresis hold outlives a scan without an update (no effective points): the next update still sees
    the axis the last real update found weak; a real update replaces it as before."""
    from loglio2_ros.core import estimator, odometry
    from loglio2_ros.core.config import Config
    from loglio2_ros.sim import generate

    rec = generate("tunnel", seed=0, duration=3.0, lidar="hdl32", n_cols=900)
    params = dict(rec.params)
    params["preprocess.Horizon_SCAN"] = 900
    pipe = odometry.Pipeline(Config.from_flat(params))
    events = sorted([(float(t), 0, j) for j, t in enumerate(rec.imu.t)]
                    + [(s.stamp + float(s.time.max()), 1, k) for k, s in enumerate(rec.scans)])
    real_update = ieskf.iterated_update
    seen_holds, mode = [], {"skip": False}

    def update(*args, **kwargs):
        seen_holds.append(np.array(kwargs.get("hold_axes")))
        state, P, info = real_update(*args, **kwargs)
        if mode["skip"]:
            return args[0], args[1], {**info, "skipped": True, "weak_axes": np.zeros((0, 3))}
        return state, P, info

    monkeypatch.setattr(estimator.ieskf, "iterated_update", update)
    n_scans = 0
    for _, kind, j in events:
        if kind == 0:
            pipe.add_imu(rec.imu.t[j], rec.imu.gyro[j], rec.imu.acc[j])
            continue
        before = len(seen_holds)
        pipe.add_scan(rec.scans[j])
        if len(seen_holds) > before:
            n_scans += 1
            if mode["skip"]:
                break
            if pipe.estimator.weak_axes.shape[0] and n_scans > 5:
                held = pipe.estimator.weak_axes.copy()
                mode["skip"] = True  # the next update reports skipped
    assert mode["skip"], "the tunnel never reported a weak axis"
    np.testing.assert_array_equal(pipe.estimator.weak_axes, held)  # kept through the skipped update
    np.testing.assert_array_equal(seen_holds[-1], held)  # and it was the hold the skipped update was given
    assert abs(abs(held[0, 0]) - 1.0) < 5e-4  # the tunnel axis (x)


def test_tunnel_20s_stays_on_the_axis():
    """20 s in the simulated tunnel (seed 3, unseen by the tuning; hdl32): the axis is pinned by the end faces
    of the wall cabinets (rows aligned with the weak axis) and the initial rest (zero-velocity updates)."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import ate_of, run_pipeline_on_recording
    from loglio2_ros.sim import generate

    rec = generate("tunnel", seed=3, duration=20.0, lidar="hdl32")
    pipe, res, _ = run_pipeline_on_recording(rec, Config.from_flat(rec.params))
    m = ate_of(res, rec.gt)
    print("tunnel 20 s ATE", m["ate_rmse_m"], "max", m["ate_max_m"], dict(pipe.counters))
    p = np.array([r.p for r in res])
    assert np.isfinite(p).all() and pipe.counters["resets"] == 0 and m["coverage"] > 0.95
    assert pipe.counters["degenerate_scans"] > 0.8 * len(res)  # reported: it is a degenerate recording
    assert pipe.counters["axis_feature_rows"] > 400 and pipe.counters["zero_velocity_updates"] > 10
    assert np.linalg.norm(p[-1] - p[0]) > 50.0  # it really drives
    assert m["ate_rmse_m"] < 0.035  # measured 0.017 m


def test_tunnel_20s_pvlio_keeps_the_axis():
    """pvlio (range + bearing only) in the simulated tunnel (seed 0, 20 s, hdl32): without the incidence term its
    along-axis information ratio sits just above the weak-axis threshold in the first seconds of driving; the
    hysteresis (ieskf.WEAK_HOLD_FACTOR) keeps the axis held, so the plain update does not drag it with a
    shrinking P and the end faces' rows stay in."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import ate_of, run_pipeline_on_recording
    from loglio2_ros.sim import generate

    rec = generate("tunnel", seed=0, duration=20.0, lidar="hdl32")
    params = dict(rec.params)
    params["odometry.mode"] = "pvlio"
    pipe, res, _ = run_pipeline_on_recording(rec, Config.from_flat(params))
    m = ate_of(res, rec.gt)
    print("pvlio tunnel 20 s ATE", m["ate_rmse_m"], "max", m["ate_max_m"], dict(pipe.counters))
    assert pipe.mode == "pvlio" and pipe.counters["resets"] == 0 and m["coverage"] > 0.95
    assert pipe.counters["axis_feature_rows"] > 200
    assert m["ate_rmse_m"] < 0.12 and m["ate_max_m"] < 0.18  # measured 0.057 m, max 0.089 m
