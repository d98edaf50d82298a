"""iEKF update against closed forms: dense Kalman/MAP step, a nonlinear least-squares MAP, finite differences."""
import numpy as np
import pytest
from scipy.optimize import least_squares

from loglio2_ros.core import ieskf, so3
from loglio2_ros.core.ieskf import State


def _planes_scene(rng, n_per=120, planes=None):
    """World points on known planes -> (points_world, normals, centers)."""
    if planes is None:
        planes = [(np.array([1.0, 0, 0]), np.array([6.0, 0, 0])),
                  (np.array([0, 1.0, 0]), np.array([0, -5.0, 0])),
                  (np.array([0, 0, 1.0]), np.array([0, 0, -1.5]))]
    pw, nn, qq = [], [], []
    for n, q in planes:
        # two in-plane directions
        a = np.cross(n, [0.3, 0.5, 0.8])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        u = rng.uniform(-8, 8, (n_per, 2))
        pw.append(q + u[:, :1] * a + u[:, 1:] * b)
        nn.append(np.tile(n, (n_per, 1)))
        qq.append(np.tile(q, (n_per, 1)))
    return np.vstack(pw), np.vstack(nn), np.vstack(qq)


def _truth_and_prior(rng):
    true = State(so3.exp(np.array([0.05, -0.03, 0.8])), np.array([1.0, 2.0, 0.3]), np.array([3.0, 0.1, 0.0]),
                 np.array([0.01, 0.0, -0.01]), np.array([0.02, 0.05, 0.0]), np.array([0.0, 0.0, -9.81]))
    err = np.zeros(18)
    err[0:3] = [0.3, -0.2, 0.1]
    err[3:6] = np.radians([2.0, -1.5, 3.0])
    err[6:] = 0.01 * rng.normal(size=12)
    prior = true.boxplus(err)
    A = rng.normal(size=(18, 18))
    P = 1e-3 * (A @ A.T) / 18 + np.diag(np.r_[np.full(3, 0.1), np.full(3, 0.01), np.full(12, 0.01)])
    return true, prior, P


def _h(R, p, points_body, normals, centers):
    """Signed point-to-plane distance n^T (R p_b + p) - n^T q of eq. (22) (the pipeline takes it from the
    voxel map's association; written out here as the tests' own measurement)."""
    return np.einsum("ij,ij->i", normals, points_body @ R.T + p - centers)


def _measure(points_body, normals, centers, sigma=0.02):
    def fn(x):
        H = ieskf.point_to_plane_jacobian(x.R, points_body, normals)
        z = -_h(x.R, x.p, points_body, normals, centers)
        return ieskf.Measurement(H, z, np.full(z.shape[0], 1.0 / sigma ** 2))
    return fn


def _scene(rng, **kw):
    true, prior, P = _truth_and_prior(rng)
    pw, nn, qq = _planes_scene(rng, **kw)
    pb = (pw - true.p) @ true.R  # R^T (p_w - p)
    return true, prior, P, pb, nn, qq


def test_point_to_plane_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    R, p = so3.exp(rng.normal(size=3)), rng.normal(size=3)
    pb = rng.normal(size=(7, 3)) * 10
    n = rng.normal(size=(7, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = rng.normal(size=(7, 3))
    H = ieskf.point_to_plane_jacobian(R, pb, n)
    x = State(R, p)

    def h(dx6):
        d = np.zeros(18)
        d[:6] = dx6
        y = x.boxplus(d)
        return np.sum(n * ((pb @ y.R.T + y.p) - q), axis=1)  # n^T p_w - n^T q

    eps = 1e-6
    H_num = np.stack([(h(e) - h(-e)) / (2 * eps) for e in np.eye(6) * eps], axis=1)
    assert np.abs(H - H_num).max() < 1e-6


def test_converges_to_true_pose_on_three_planes():
    rng = np.random.default_rng(2)
    true, prior, P, pb, nn, qq = _scene(rng)
    x, P_post, info = ieskf.iterated_update(prior, P, _measure(pb, nn, qq), max_iter=10, eps=1e-9)
    assert info["converged"] and not info["skipped"] and not info["degenerate"]
    assert info["effective"] == pb.shape[0]
    assert np.linalg.norm(x.p - true.p) < 3e-5
    assert np.degrees(np.linalg.norm(so3.log(x.R.T @ true.R))) < 8e-5
    assert np.linalg.norm(prior.p - true.p) > 0.3  # it did move
    assert np.all(np.linalg.eigvalsh(P_post) > 0)
    assert np.all(np.diag(P_post)[:6] < 0.05 * np.diag(P)[:6])


def _dense_step(x, x_prop, P, H6, z, r_inv):
    """Textbook iEKF step with the full m x 18 H and explicit inverses (no structure exploited)."""
    dx = x.boxminus(x_prop)
    J = np.eye(18)
    J[3:6, 3:6] = so3.right_jacobian(dx[3:6])
    PJ = J @ P @ J.T
    H = np.zeros((H6.shape[0], 18))
    H[:, :6] = H6
    Rinv = np.diag(r_inv)
    K = np.linalg.inv(H.T @ Rinv @ H + np.linalg.inv(PJ)) @ H.T @ Rinv
    delta = K @ z + (K @ H - np.eye(18)) @ J @ dx
    T = np.eye(18)
    T[3:6, 3:6] = so3.right_jacobian(delta[3:6])
    return x.boxplus(delta), T @ (np.eye(18) - K @ H) @ PJ @ T.T


def test_update_equals_dense_kalman_map_step():
    rng = np.random.default_rng(3)
    true, prior, P, pb, nn, qq = _scene(rng, n_per=40)
    fn = _measure(pb, nn, qq)
    # one iteration from the prior
    x1, P1, info = ieskf.iterated_update(prior, P, fn, max_iter=1)
    assert info["n_suppressed"] == 0  # well-conditioned: the default degeneracy handling is inactive
    xd, Pd = _dense_step(prior, prior, P, *fn(prior)[:3])
    assert np.abs(x1.boxminus(xd)).max() < 1e-8
    assert np.abs(P1 - Pd).max() < 1e-8 * np.abs(Pd).max()
    # two iterations: the second linearises away from the prior (dx != 0, J != I)
    x2, P2, _ = ieskf.iterated_update(prior, P, fn, max_iter=2, eps=0.0)
    xd2, Pd2 = _dense_step(xd, prior, P, *fn(xd)[:3])
    assert np.abs(x2.boxminus(xd2)).max() < 1e-8
    assert np.abs(P2 - Pd2).max() < 1e-8 * np.abs(Pd2).max()


def test_converged_update_is_the_map_of_eq_23():
    """Fixed point of the iteration == minimiser of |x [-] x_prop|^2_P + sum r_inv h(x)^2 (nonlinear)."""
    rng = np.random.default_rng(4)
    true, prior, P, pb, nn, qq = _scene(rng, n_per=30)
    sigma = 0.5  # weak measurements so that the prior matters
    fn = _measure(pb, nn, qq, sigma=sigma)
    x, P_post, info = ieskf.iterated_update(prior, P, fn, max_iter=60, eps=1e-13, suppress_ratio=0.0)
    assert info["converged"]
    L_inv = np.linalg.inv(np.linalg.cholesky(P))

    def res(xi):
        y = prior.boxplus(xi)
        h = _h(y.R, y.p, pb, nn, qq)
        return np.r_[L_inv @ xi, h / sigma]

    sol = least_squares(res, np.zeros(18), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    x_map = prior.boxplus(sol.x)
    assert np.abs(x.boxminus(x_map)).max() < 1e-8
    assert np.abs(x.boxminus(true)[:3]).max() > 1e-3  # the prior really pulls (not just the truth)
    # posterior covariance = inverse Gauss-Newton Hessian at the MAP, in the tangent space of x
    xi = x.boxminus(prior)
    Jxi = np.eye(18)
    Jxi[3:6, 3:6] = so3.right_jacobian_inv(xi[3:6])
    H = np.zeros((pb.shape[0], 18))
    H[:, :6] = fn(x)[0]
    info_mat = Jxi.T @ np.linalg.inv(P) @ Jxi + H.T @ H / sigma ** 2
    P_gn = np.linalg.inv(info_mat)
    assert np.abs(P_post - P_gn).max() < 1e-8 * np.abs(P_gn).max()


def test_no_effective_points_leaves_state_and_P_untouched():
    rng = np.random.default_rng(5)
    true, prior, P, pb, nn, qq = _scene(rng)
    calls = []

    def few(x):
        calls.append(1)
        return _measure(pb[:3], nn[:3], qq[:3])(x)

    x, P2, info = ieskf.iterated_update(prior, P, few, min_effective=5)
    assert info["skipped"] and info["effective"] == 3 and info["iterations"] == 0
    assert x is not prior and P2 is not P
    for name in ("R", "p", "v", "bg", "ba", "g"):
        assert np.array_equal(getattr(x, name), getattr(prior, name))
    assert np.array_equal(P2, P) and len(calls) == 1


def test_points_vanishing_mid_iteration_keep_last_linearisation():
    rng = np.random.default_rng(6)
    true, prior, P, pb, nn, qq = _scene(rng)
    full = _measure(pb, nn, qq)
    n = [0]

    def fading(x):
        n[0] += 1
        return full(x) if n[0] == 1 else ieskf.Measurement(np.empty((0, 6)), np.empty(0), np.empty(0))

    x, P2, info = ieskf.iterated_update(prior, P, fading, max_iter=4, eps=1e-12)
    x1, P1, _ = ieskf.iterated_update(prior, P, full, max_iter=1)
    assert info["iterations"] == 1 and not info["skipped"]
    assert np.abs(x.boxminus(x1)).max() < 1e-14 and np.abs(P2 - P1).max() < 1e-14


def test_invalid_rows_are_dropped_and_counted():
    rng = np.random.default_rng(7)
    true, prior, P, pb, nn, qq = _scene(rng, n_per=30)
    fn = _measure(pb, nn, qq)

    def dirty(x):
        H, z, r, _, _ = fn(x)
        H, z, r = H.copy(), z.copy(), r.copy()
        z[0] = np.nan
        r[1] = 0.0
        H[2, 4] = np.inf
        return ieskf.Measurement(H, z, r)

    def clean(x):
        H, z, r, _, _ = fn(x)
        return ieskf.Measurement(H[3:], z[3:], r[3:])

    with pytest.raises(ValueError):
        ieskf.iterated_update(prior, P, lambda x: ieskf.Measurement(np.zeros((10, 18)), np.zeros(10), np.ones(10)))
    with pytest.raises(TypeError):  # one typed value, not a tuple
        ieskf.iterated_update(prior, P, lambda x: tuple(fn(x))[:3])
    xa, Pa, ia = ieskf.iterated_update(prior, P, dirty, max_iter=3)
    xb, Pb, _ = ieskf.iterated_update(prior, P, clean, max_iter=3)
    assert ia["n_invalid"] == 3 * ia["iterations"] and ia["effective"] == pb.shape[0] - 3
    assert np.abs(xa.boxminus(xb)).max() < 1e-12 and np.abs(Pa - Pb).max() < 1e-12


def test_single_ground_plane_is_degenerate_with_large_xy_variance():
    rng = np.random.default_rng(8)
    true, prior, _, _, _, _ = _scene(rng)
    P = np.diag(np.r_[np.full(3, 0.04), np.full(3, 0.01), np.full(12, 0.01)])
    pw, nn, qq = _planes_scene(rng, n_per=400, planes=[(np.array([0, 0, 1.0]), np.array([0, 0, -1.5]))])
    pb = (pw - true.p) @ true.R
    x, P_post, info = ieskf.iterated_update(prior, P, _measure(pb, nn, qq), max_iter=5)
    assert info["degenerate"] and info["degenerate_rot"]
    e = info["hessian_eigs"]["pos"]
    assert e[0] < 1e-6 * e[-1] and e.shape == (3,) and info["hessian_eigs"]["full"].shape == (6,)
    assert P_post[0, 0] > 0.99 * P[0, 0] and P_post[1, 1] > 0.99 * P[1, 1]  # x, y unobserved
    assert P_post[2, 2] < 1e-4 * P[2, 2]  # z observed
    assert abs(x.p[2] - true.p[2]) < 1e-5
    # the same filter with three planes is not degenerate
    true3, prior3, P3, pb3, nn3, qq3 = _scene(rng)
    _, _, info3 = ieskf.iterated_update(prior3, P3, _measure(pb3, nn3, qq3))
    assert not info3["degenerate"] and not info3["degenerate_rot"]


def test_state_boxplus_boxminus_roundtrip():
    rng = np.random.default_rng(9)
    x = State(so3.exp(rng.normal(size=3)), *rng.normal(size=(5, 3)))
    d = rng.normal(size=18) * 0.3
    np.testing.assert_allclose(x.boxplus(d).boxminus(x), d, atol=1e-12)
    with pytest.raises(ValueError):
        State(R=np.eye(2))


def test_state_plausibility_guard():
    ok = State()
    assert ieskf.implausibility(ok) is None
    bad = [(State(v=[60.0, 0, 0]), "|v|"), (State(ba=[0, 2.5, 0]), "|b_a|"), (State(bg=[0, 0, 0.6]), "|b_g|"),
           (State(p=[np.nan, 0, 0]), "finite"), (State(g=[0, 0, -5.0]), "|g|")]
    for s, what in bad:
        why = ieskf.implausibility(s)
        assert isinstance(why, str) and what in why, why
    assert ieskf.implausibility(State(v=[60.0, 0, 0]), max_velocity=100.0) is None
    assert "covariance" in ieskf.implausibility(ok, P=np.full((18, 18), np.nan))


def test_weak_biased_direction_is_suppressed():
    """A corridor (walls, floor, ceiling) with a few points on a wrongly mapped end wall: the axis is weak and
    biased. The default update leaves the axis to the prior (and its variance); suppress_ratio=0 is pulled."""
    rng = np.random.default_rng(10)
    true, prior, _, _, _, _ = _scene(rng)
    P = np.diag(np.r_[np.full(3, 0.04), np.full(3, 0.01), np.full(12, 0.01)])
    walls = [(np.array([0, 1.0, 0]), np.array([0, 5.0, 0])), (np.array([0, -1.0, 0]), np.array([0, -5.0, 0])),
             (np.array([0, 0, 1.0]), np.array([0, 0, -1.5])), (np.array([0, 0, -1.0]), np.array([0, 0, 3.0]))]
    pw, nn, qq = _planes_scene(rng, n_per=300, planes=walls)
    end_w, end_n, end_q = _planes_scene(rng, n_per=3, planes=[(np.array([-1.0, 0, 0]), np.array([30.0, 0, 0]))])
    end_w[:, 1:] = np.clip(end_w[:, 1:], -1, 1)
    pb = np.vstack([(pw - true.p) @ true.R, (end_w - true.p) @ true.R])
    nn = np.vstack([nn, end_n])
    qq = np.vstack([qq, end_q + [0.5, 0, 0]])  # the end wall sits 0.5 m off in the map
    fn = _measure(pb, nn, qq)
    x_s, P_s, i_s = ieskf.iterated_update(prior, P, fn, max_iter=6)
    x_k, P_k, i_k = ieskf.iterated_update(prior, P, fn, max_iter=6, suppress_ratio=0.0)
    assert i_s["n_suppressed"] == 1 and i_k["n_suppressed"] == 0 and i_s["degenerate"] and i_k["degenerate"]
    assert abs(x_s.p[0] - prior.p[0]) < 1.5e-4 and P_s[0, 0] > 0.99 * P[0, 0]
    assert abs(x_k.p[0] - prior.p[0]) > 0.1 and P_k[0, 0] < 0.01 * P[0, 0]
    for x in (x_s, x_k):  # the observed directions converge either way
        assert np.abs(x.p[1:] - true.p[1:]).max() < 1.5e-4
        assert np.degrees(np.linalg.norm(so3.log(x.R.T @ true.R))) < 0.012


def _degenerate_linear_problem(rng, mix=0.0):
    """A linear measurement of [p, theta] that carries (almost) nothing along world x, and a prior whose
    p_x, v_x, b_a are strongly correlated with the observed p_y, p_z, theta -> (prior, P, H, fn)."""
    prior = State(so3.exp(np.array([0.1, -0.2, 0.9])), np.array([1.0, 2.0, 0.3]), np.array([0.4, 0.1, 0.0]),
                  np.array([0.01, 0.0, -0.01]), np.array([0.02, 0.05, 0.0]), np.array([0.0, 0.0, -9.81]))
    L = rng.normal(size=(18, 18))
    s = np.r_[np.full(3, 0.1), np.full(3, 0.01), np.full(3, 0.3), np.full(3, 0.003), np.full(3, 0.03),
              np.full(3, 0.01)]
    P = s[:, None] * (L @ L.T / 18 + 0.05 * np.eye(18)) * s[None, :]
    P[0, 0] += 1.0  # a large variance along the axis, as after seconds of IMU-only prediction
    m = 300
    H = rng.normal(size=(m, 6))
    H[:, 0] = mix * H[:, 1] + (1e-4 * rng.normal(size=m) if mix else 0.0)
    r_inv = np.full(m, 1.0 / 0.02 ** 2)
    z0 = 0.02 * rng.normal(size=m) + 0.01  # noisy and biased

    def fn(x):
        return ieskf.Measurement(H, z0 - H @ x.boxminus(prior)[:6], r_inv)
    return prior, P, H, r_inv, z0, fn


def _axis_components(x, a, R):
    """p, v along the world axis a and b_a along R^T a (the bias that integrates into a; R of the prediction)."""
    return np.array([x.p @ a, x.v @ a, x.ba @ (R.T @ a)])


def test_suppressed_update_leaves_the_unobservable_subspace_at_the_prior():
    """Weak axis exactly world x: p_x, v_x and b_a along R^T x are only reachable through the prior's
    cross-covariances. The suppressed update leaves them at the prediction (the plain update moves them),
    and its covariance is the Joseph form of the Schmidt gain, computed here with dense m x m matrices."""
    rng = np.random.default_rng(21)
    prior, P, H, r_inv, z0, fn = _degenerate_linear_problem(rng)
    a = np.array([1.0, 0.0, 0.0])
    c0 = _axis_components(prior, a, prior.R)
    x_s, P_s, i_s = ieskf.iterated_update(prior, P, fn, max_iter=4, eps=0.0)
    x_k, _, i_k = ieskf.iterated_update(prior, P, fn, max_iter=4, eps=0.0, suppress_ratio=0.0)
    assert i_s["n_suppressed"] == 1 and i_s["n_frozen"] == 3 and i_k["n_frozen"] == 0
    assert np.abs(_axis_components(x_s, a, prior.R) - c0).max() < 1e-10
    assert np.abs(_axis_components(x_k, a, prior.R) - c0).min() > 2e-3  # the leak the suppression must stop
    # the observed directions still converge to the least-squares answer of the measurement
    assert np.abs(x_s.boxminus(x_k)[1:6]).max() < 0.05 * np.abs(x_k.boxminus(prior)[1:6]).max()
    # dense Schmidt-Kalman step (one iteration from the prior): K' = (I - N N^T) K, Joseph form
    N = np.zeros((18, 3))
    N[0, 0] = N[6, 1] = 1.0
    N[12:15, 2] = prior.R.T @ a
    H18 = np.zeros((H.shape[0], 18))
    H18[:, :6] = H
    K = P @ H18.T @ np.linalg.inv(H18 @ P @ H18.T + np.diag(1.0 / r_inv))
    Kp = (np.eye(18) - N @ N.T) @ K
    IKH = np.eye(18) - Kp @ H18
    P_d = IKH @ P @ IKH.T + Kp @ np.diag(1.0 / r_inv) @ Kp.T
    x_d = prior.boxplus(Kp @ z0)
    x_1, P_1, _ = ieskf.iterated_update(prior, P, fn, max_iter=1)
    T = np.eye(18)
    T[3:6, 3:6] = so3.right_jacobian(x_1.boxminus(prior)[3:6])
    assert np.abs(x_1.boxminus(x_d)).max() < 1e-9
    assert np.abs(P_1 - T @ P_d @ T.T).max() < 1e-9 * np.abs(P).max()
    assert np.abs(N.T @ P_s @ N - N.T @ P @ N).max() < 1e-12  # the frozen block keeps its prior covariance
    assert np.linalg.eigvalsh(P_s).min() > 0


def test_suppressed_update_ignores_the_axis_in_strong_combinations():
    """Tunnel-like: the weak direction is not block-aligned (p_x mixed into the p_y columns), so the strong
    directions left after removing it still touch p_x; with a large variance along the axis a plain
    suppression of A would resolve their residuals by moving p_x. p, v, b_a along the weak axis (the
    position part of the weakest eigenvector of the lever-scaled information) stay at the prediction."""
    rng = np.random.default_rng(22)
    prior, P, H, r_inv, z0, fn = _degenerate_linear_problem(rng, mix=0.02)
    A = H.T @ (r_inv[:, None] * H)
    d = ieskf._lever_scale(A)
    w = np.linalg.eigh(A * d[:, None] * d[None, :])[1][:, 0]
    a = w[:3] / np.linalg.norm(w[:3])
    assert abs(a[1]) > 0.01  # really not block-aligned
    c0 = _axis_components(prior, a, prior.R)
    x_s, P_s, i_s = ieskf.iterated_update(prior, P, fn, max_iter=4, eps=0.0)
    x_k, _, _ = ieskf.iterated_update(prior, P, fn, max_iter=4, eps=0.0, suppress_ratio=0.0)
    assert i_s["n_suppressed"] == 1 and i_s["n_frozen"] == 3
    assert np.abs(_axis_components(x_s, a, prior.R) - c0).max() < 1e-10
    assert np.abs(_axis_components(x_k, a, prior.R) - c0).min() > 2e-3
    assert P_s[0, 0] > 0.99 * P[0, 0] and np.linalg.eigvalsh(P_s).min() > 0
