"""IMU initialisation, propagation (state and covariance) and undistortion against independent forms."""
import logging

import numpy as np
import pytest

from loglio2_ros.core import imu, so3
from loglio2_ros.core.ieskf import State
from loglio2_ros.core.measurements import ImuSamples

G = 9.81
G_W = np.array([0.0, 0.0, -G])
Q_REF = imu.process_noise(2.3417543020438883e-03, 3.7686306102624571e-02, 1.4428407712885209e-05,
                          1.1416642385952368e-03)


# ------------------------------------------------------------------ analytic motion
class Motion:
    """R(t) = R0 Exp(phi(t)), phi = w0 t + wa sin(wf t); p(t) sinusoids + constant velocity; exact IMU readings.

    The body rate of R0 Exp(phi) is J_r(phi) dphi/dt (d/dt Exp(phi) = Exp(phi) [J_r(phi) phi']x).
    """

    def __init__(self, w0=(0.3, -0.2, 0.5), amp=(2.0, 1.0, 0.3), freq=(1.3, 0.7, 2.1), vel=(1.0, 0.5, 0.0),
                 R0=None, bg=(0.01, -0.02, 0.005), ba=(0.05, -0.03, 0.08), wa=(0.0, 0.0, 0.0), wf=(1.0, 1.0, 1.0)):
        self.w0 = np.array(w0, float)
        self.wa = np.array(wa, float)
        self.wf = np.array(wf, float)
        self.amp = np.array(amp, float)
        self.freq = np.array(freq, float)
        self.vel = np.array(vel, float)
        self.R0 = so3.exp(np.array([0.05, -0.04, 0.3])) if R0 is None else R0
        self.bg = np.array(bg, float)
        self.ba = np.array(ba, float)

    def phi(self, t):
        return self.w0 * t + self.wa * np.sin(self.wf * t)

    def omega(self, t):
        return so3.right_jacobian(self.phi(t)) @ (self.w0 + self.wa * self.wf * np.cos(self.wf * t))

    def R(self, t):
        return self.R0 @ so3.exp(self.phi(t))

    def p(self, t):
        return self.amp * np.sin(self.freq * t) + self.vel * t

    def v(self, t):
        return self.amp * self.freq * np.cos(self.freq * t) + self.vel

    def a(self, t):
        return -self.amp * self.freq ** 2 * np.sin(self.freq * t)

    def imu(self, t):
        t = np.asarray(t, float)
        gyro = np.array([self.omega(ti) for ti in t]) + self.bg
        acc = np.array([self.R(ti).T @ (self.a(ti) - G_W) for ti in t]) + self.ba
        return ImuSamples(t, gyro, acc)

    def state(self, t):
        return State(self.R(t), self.p(t), self.v(t), self.bg, self.ba, G_W)


def rot_err_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(so3.log(np.ascontiguousarray(Ra.T @ Rb))))


def _slice(samples, lo, hi):
    m = (samples.t > lo) & (samples.t <= hi)
    return ImuSamples(samples.t[m], samples.gyro[m], samples.acc[m])


# ------------------------------------------------------------------ propagation
@pytest.mark.parametrize("in_g", [False, True])
def test_noiseless_propagation_reproduces_pose_over_5s(in_g):
    mo = Motion(wa=(0.4, 0.3, 0.6), wf=(1.1, 0.9, 1.7))
    t_imu = -0.0025 + 0.005 * np.arange(1002)  # 200 Hz, stamps not aligned with the scan ends
    samples = mo.imu(t_imu)
    scale = 1.0
    if in_g:
        samples = ImuSamples(samples.t, samples.gyro, samples.acc / G)
        scale = G
    state, P = mo.state(0.0), np.eye(18) * 1e-4
    head = (samples.t[0], samples.gyro[0], samples.acc[0])
    t0 = 0.0
    for k in range(50):  # 10 Hz scans, ends at 0.1 k + 0.0013
        t1 = min(0.1 * (k + 1) + 0.0013, 5.0)
        batch = _slice(samples, t0, t1)
        state, P, traj = imu.propagate(state, P, batch, t0, t1, Q_REF, scale, last_sample=head)
        head = traj.last_sample
        assert traj.t[0] == t0 and traj.t[-1] == t1 and traj.gap_s == 0.0
        t0 = t1
    assert t0 == 5.0
    pos_err = np.linalg.norm(state.p - mo.p(5.0))
    assert pos_err < 4e-4, pos_err  # spec: 1 cm; midpoint integration at 200 Hz: measured 0.2 mm
    assert rot_err_deg(state.R, mo.R(5.0)) < 0.001  # spec: 0.1 deg; measured 0.0005 deg
    assert np.linalg.norm(state.v - mo.v(5.0)) < 4e-4
    assert rot_err_deg(mo.R(0.0), mo.R(5.0)) > 60.0
    # the motion is not trivial: dead-reckoning without the quadratic/midpoint terms would fail
    assert np.linalg.norm(mo.p(5.0) - mo.p(0.0)) > 3.0
    assert np.all(np.isfinite(P)) and np.all(np.linalg.eigvalsh(P) > 0)


def _random_state(rng):
    return State(so3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3), 0.05 * rng.normal(size=3),
                 0.1 * rng.normal(size=3), G_W + 0.1 * rng.normal(size=3))


def _step_state(x, wm, am, dt):
    R, p, v, _, _ = imu.imu_step(x.R, x.p, x.v, x.bg, x.ba, x.g, wm, am, dt)
    return State(R, p, v, x.bg, x.ba, x.g)


def _numeric_F_G(x, wm, am, dt, h=1e-6):
    x1 = _step_state(x, wm, am, dt)
    F = np.zeros((18, 18))
    for i in range(18):
        e = np.zeros(18)
        e[i] = h
        F[:, i] = (_step_state(x.boxplus(e), wm, am, dt).boxminus(x1)
                   - _step_state(x.boxplus(-e), wm, am, dt).boxminus(x1)) / (2 * h)
    Gm = np.zeros((18, 12))
    for i in range(3):  # n_g, n_a enter as omega_m - n_g, a_m - n_a
        e = np.zeros(3)
        e[i] = h
        Gm[:, i] = -(_step_state(x, wm + e, am, dt).boxminus(x1) - _step_state(x, wm - e, am, dt).boxminus(x1)) / (2 * h)
        Gm[:, 3 + i] = -(_step_state(x, wm, am + e, dt).boxminus(x1)
                         - _step_state(x, wm, am - e, dt).boxminus(x1)) / (2 * h)
    Gm[9:12, 6:9] = np.eye(3) * dt  # bias random walks: b' = b + n dt
    Gm[12:15, 9:12] = np.eye(3) * dt
    return F, Gm


@pytest.mark.parametrize("dt", [0.005, 0.08])
def test_step_jacobians_match_finite_differences(dt):
    rng = np.random.default_rng(3)
    x = _random_state(rng)
    wm, am = rng.normal(size=3) * 2.0, rng.normal(size=3) * 5 + np.array([0, 0, 9.81])
    F_num, G_num = _numeric_F_G(x, wm, am, dt)
    F, Gm = imu.step_jacobians(x.R, x.bg, x.ba, wm, am, dt)
    assert np.abs(F - F_num).max() < 1e-6
    assert np.abs(Gm - G_num).max() < 1e-6
    assert np.abs(F - np.eye(18)).max() > 1e-3  # non-trivial


def test_covariance_propagation_matches_numeric_linearisation():
    rng = np.random.default_rng(5)
    x = _random_state(rng)
    A = rng.normal(size=(18, 18))
    P = A @ A.T * 1e-2 + np.eye(18) * 1e-3
    t0, t1 = 10.0, 10.006
    head = (t0 - 0.002, rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.0])
    tail_g, tail_a = rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.5]
    scale = 1.02
    batch = ImuSamples(np.array([t1]), tail_g[None], tail_a[None])
    x1, P1, traj = imu.propagate(x, P, batch, t0, t1, Q_REF, scale, last_sample=head)
    # the single step uses the measurement interpolated at the middle of [t0, t1]
    f = (0.5 * (t0 + t1) - head[0]) / (t1 - head[0])
    wm = head[1] + f * (tail_g - head[1])
    am = (head[2] + f * (tail_a - head[2])) * scale
    dt = t1 - t0
    F, Gm = _numeric_F_G(x, wm, am, dt)
    P_expect = F @ P @ F.T + Gm @ Q_REF @ Gm.T
    assert np.abs(P1 - P_expect).max() < 1e-6 * np.abs(P_expect).max()
    assert np.abs(x1.boxminus(_step_state(x, wm, am, dt))).max() < 1e-12
    assert traj.info["n_steps"] == 1 and traj.last_sample[0] == t1


def test_gap_propagates_and_inflates_covariance():
    st = State()
    acc_rest = np.array([0.0, 0.0, G])
    P0 = np.eye(18) * 1e-4
    t_dense = 0.005 * np.arange(1, 121)  # (0, 0.6]
    dense = ImuSamples(t_dense, np.zeros((120, 3)), np.tile(acc_rest, (120, 1)))
    keep = (t_dense <= 0.05) | (t_dense > 0.5525)  # a 0.505 s hole: 0.05 -> 0.555
    gappy = ImuSamples(t_dense[keep], dense.gyro[keep], dense.acc[keep])
    head = (0.0, np.zeros(3), acc_rest)
    s_d, P_d, tr_d = imu.propagate(st, P0, dense, 0.0, 0.6, Q_REF, 1.0, last_sample=head)
    s_g, P_g, tr_g = imu.propagate(st, P0, gappy, 0.0, 0.6, Q_REF, 1.0, last_sample=head)
    assert tr_d.gap_s == 0.0 and tr_d.info["n_gaps"] == 0
    assert tr_g.gap_s == pytest.approx(0.505, abs=1e-9) and tr_g.info["n_gaps"] == 1
    assert np.all(np.isfinite(P_g)) and s_g.is_finite()
    assert np.linalg.norm(s_g.p) < 1e-9  # held measurement at rest: still at rest
    for sl in (slice(0, 3), slice(3, 6), slice(6, 9)):
        assert np.trace(P_g[sl, sl]) > 15.0 * np.trace(P_d[sl, sl])
    # a trailing gap (IMU stops before the scan end) is also reported
    _, _, tr_e = imu.propagate(st, P0, _slice(dense, 0.0, 0.1), 0.0, 0.4, Q_REF, 1.0, last_sample=head)
    assert tr_e.gap_s == pytest.approx(0.3, abs=1e-9)
    assert np.all(np.diff(tr_g.t) > 0) and np.diff(tr_g.t).max() <= 0.05 + 1e-12


def test_propagate_bookkeeping_and_errors():
    st, P0 = State(), np.eye(18) * 1e-4
    t = np.array([0.01, 0.02, 0.02, np.nan, 0.03, 0.2])
    g = np.zeros((6, 3))
    a = np.tile([0.0, 0.0, G], (6, 1))
    _, _, tr = imu.propagate(st, P0, ImuSamples(t, g, a), 0.0, 0.1, Q_REF, 1.0)
    assert tr.info["n_dropped"] == 2 and tr.info["n_future"] == 1 and tr.info["n_used"] == 3
    assert tr.last_sample[0] == 0.03
    # samples at or before t_start: the newest is the head of the first step, older ones are stale
    t2 = np.array([-0.03, -0.02, -0.01, 0.01, 0.02])
    _, _, tr2 = imu.propagate(st, P0, ImuSamples(t2, g[:5], a[:5]), 0.0, 0.02, Q_REF, 1.0)
    assert tr2.info["n_stale"] == 2 and tr2.info["n_used"] == 2 and tr2.info["n_steps"] == 2
    with pytest.raises(ValueError):
        imu.propagate(st, P0, ImuSamples(t, g, a), 0.1, 0.0, Q_REF, 1.0)
    with pytest.raises(imu.ImuError):
        imu.propagate(st, P0, ImuSamples.empty(), 0.0, 0.1, Q_REF, 1.0)


# ------------------------------------------------------------------ initialisation
def _static_batch(rng, R_true, bg, n=200, unit=1.0, noise=(0.002, 0.02)):
    t = 0.005 * np.arange(n)
    gyro = bg + noise[0] * rng.normal(size=(n, 3))
    acc = R_true.T @ np.array([0, 0, G]) + noise[1] * rng.normal(size=(n, 3))
    return ImuSamples(t, gyro, acc * unit)


@pytest.mark.parametrize("unit", [1.0, 1.0 / G])
def test_static_initialisation_m_s2_and_g(unit, caplog):
    rng = np.random.default_rng(11)
    R_true = so3.exp(np.radians([5.0, -3.0, 40.0]))
    bg = np.array([0.01, -0.02, 0.004])
    batch = _static_batch(rng, R_true, bg, unit=unit)
    init = imu.ImuInitializer(min_samples=20)
    init.add(ImuSamples(batch.t[:10], batch.gyro[:10], batch.acc[:10]))
    assert not init.ready
    with pytest.raises(imu.ImuError):
        init.initialise()
    init.add(ImuSamples(batch.t[10:], batch.gyro[10:], batch.acc[10:]))
    assert init.ready
    with caplog.at_level(logging.WARNING, logger="loglio2_ros.core.imu"):
        state, P, scale = init.initialise()
    assert "not at rest" not in caplog.text
    res = init.result
    assert res.static and res.acc_in_g == (unit != 1.0)
    assert scale * np.linalg.norm(batch.acc.mean(0)) == pytest.approx(G, rel=1e-12)
    assert scale == pytest.approx(1.0 / unit, rel=2e-3)
    np.testing.assert_allclose(state.bg, bg, atol=1e-3)
    np.testing.assert_allclose(state.g, [0, 0, -G], atol=1e-12)
    # gravity-aligned world: the initial R maps the body's up direction to +z (roll/pitch recovered)
    up_body_true = R_true.T @ [0, 0, 1.0]
    assert np.degrees(np.arccos(np.clip(state.R @ up_body_true @ [0, 0, 1.0], -1, 1))) < 0.004  # deg
    assert abs(np.linalg.det(state.R) - 1) < 1e-12
    assert init.last_sample[0] == batch.t[-1]
    assert P.shape == (18, 18) and np.all(np.linalg.eigvalsh(P) > 0)
    assert P[6, 6] >= 1.0  # a static-looking IMU does not prove v = 0 (constant velocity looks the same)


def test_moving_start_warns_and_stays_finite(caplog):
    mo = Motion(w0=(0.5, 0.3, 1.2), amp=(3.0, 2.0, 0.5), freq=(3.0, 2.5, 4.0))
    batch = mo.imu(0.005 * np.arange(40))
    nan_row = ImuSamples(np.array([0.3]), np.full((1, 3), np.nan), np.zeros((1, 3)))
    init = imu.ImuInitializer(min_samples=20)
    init.add(batch)
    init.add(nan_row)
    with caplog.at_level(logging.WARNING, logger="loglio2_ros.core.imu"):
        state, P, scale = init.initialise()
    assert "IMU not at rest during initialisation" in caplog.text
    assert not init.result.static and init.result.n_dropped == 1
    assert state.is_finite() and np.all(np.isfinite(P)) and np.isfinite(scale)
    assert scale == 1.0  # snapped to m/s^2: the mean is polluted by motion
    np.testing.assert_allclose(state.bg, 0.0)  # |mean gyro| ~ 1.3 rad/s is rotation, not bias
    assert P[6, 6] >= 1.0  # velocity unknown


# ------------------------------------------------------------------ undistortion
def test_undistortion_matches_exact_per_point_transform():
    rng = np.random.default_rng(21)
    mo = Motion(w0=(0.1, -0.15, 1.0), amp=(0.5, 0.3, 0.1), freq=(2.0, 3.0, 1.0), vel=(8.0, 1.0, 0.0))
    R_LI = so3.exp(np.array([0.02, -0.01, 0.5]))
    t_LI = np.array([0.27, -0.01, 0.18])
    t_start, t_end = 1.0, 1.1
    t_imu = 0.9975 + 0.005 * np.arange(25)  # ... 1.1175: head before t_start, some after t_end
    samples = mo.imu(t_imu)
    head = (samples.t[0], samples.gyro[0], samples.acc[0])
    state, P, traj = imu.propagate(mo.state(t_start), np.eye(18) * 1e-4, _slice(samples, t_start, t_end),
                                   t_start, t_end, Q_REF, 1.0, last_sample=head)
    # points on two static world planes, seen at random times (unsorted), a few just past the scan end
    n = 4000
    pw = np.empty((n, 3))
    pw[: n // 2] = np.c_[np.full(n // 2, 25.0), rng.uniform(-20, 20, n // 2), rng.uniform(-2, 6, n // 2)]
    pw[n // 2:] = np.c_[rng.uniform(-30, 30, n // 2), rng.uniform(-30, 30, n // 2), np.full(n // 2, -1.7)]
    offs = rng.uniform(0.0, 0.103, n)

    def T_WL(t):
        R = mo.R(t)
        return R @ R_LI, R @ t_LI + mo.p(t)

    pl = np.empty((n, 3))
    for i in range(n):
        Rw, tw = T_WL(t_start + offs[i])
        pl[i] = Rw.T @ (pw[i] - tw)
    Re, te = T_WL(t_end)
    expect = (pw - te) @ Re  # Re^T (pw - te), row-wise
    out = imu.undistort(pl, offs, t_start, traj, R_LI, t_LI)
    err = np.linalg.norm(out - expect, axis=1)
    assert err.max() < 5e-6, err.max()
    assert np.linalg.norm(pl - expect, axis=1).max() > 2.4  # without compensation it is far off
    with pytest.raises(ValueError):
        imu.undistort(pl[:3], np.array([0.0, np.nan, 0.1]), t_start, traj, R_LI, t_LI)
