"""Point uncertainty model (paper §IV): eq. (5) against an independent transcription, the S^2 form
(eqs. (24)-(26)) against finite differences, and the world-frame propagation against finite differences."""
import numpy as np
import pytest

from loglio2_ros.core import so3
from loglio2_ros.core.uncertainty import (COS_INCIDENT_MIN, point_covariance, point_covariance_s2,
                                          world_covariance)

SD, SW = 0.04, np.deg2rad(0.1)


def _rand_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _eq5_slow(p, sd, sw, n_v, n_r, eta, kappa, inc_max):
    """Eq. (3)-(5) written out with explicit angles, one point at a time."""
    d = np.linalg.norm(p)
    v = p / d
    s_in = 0.0
    s_o2 = 0.0
    if n_v is not None:
        alpha = np.arccos(min(1.0, abs(v @ n_v) / np.linalg.norm(n_v)))
        alpha = min(alpha, np.deg2rad(75.0))
        s_in = min(inc_max, kappa * (d * sw * np.tan(alpha)) ** 2)  # eq. (3)
        if n_r is not None:
            beta = np.arccos(np.clip(abs(n_r @ n_v) / np.linalg.norm(n_r) / np.linalg.norm(n_v), -1, 1))
            s_o2 = eta * np.sin(beta) ** 2  # eq. (4) in the variance convention
    sr2 = sd ** 2 + s_in
    sphi2 = (d * sw) ** 2
    P = np.outer(v, v)
    return sr2 * P + sphi2 * (np.eye(3) - P) + s_o2 * np.eye(3)  # eq. (5)


def test_eq5_matches_slow_form():
    rng = np.random.default_rng(11)
    n = 400
    pts = rng.normal(size=(n, 3)) * rng.uniform(1, 80, size=(n, 1))
    n_v = _rand_unit(rng, n) * rng.uniform(0.5, 2, size=(n, 1))  # not unit: must be normalised
    n_r = _rand_unit(rng, n)
    # some near-grazing rows to exercise the 75 deg clamp, some near-normal incidence
    rays = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    n_v[:40] = np.cross(rays[:40], _rand_unit(rng, 40))
    n_v[40:80] = -rays[40:80]
    for eta, kappa, inc_max in [(0.005, 0.5, 0.005), (0.01, 1.0, np.inf), (0.0, 0.8, 1e-4)]:
        got = point_covariance(pts, SD, SW, n_v, n_r, eta, kappa, inc_max)
        ref = np.stack([_eq5_slow(pts[i], SD, SW, n_v[i], n_r[i], eta, kappa, inc_max) for i in range(n)])
        scale = np.linalg.norm(ref, axis=(1, 2))
        assert np.max(np.linalg.norm(got - ref, axis=(1, 2)) / scale) < 1e-12
    # without point normals: no roughness; without plane normals: range and bearing only
    got = point_covariance(pts, SD, SW, n_v, None, 0.005, 0.5, 0.005)
    ref = np.stack([_eq5_slow(pts[i], SD, SW, n_v[i], None, 0, 0.5, 0.005) for i in range(n)])
    assert np.allclose(got, ref, rtol=1e-12, atol=0)
    got = point_covariance(pts, SD, SW)
    ref = np.stack([_eq5_slow(pts[i], SD, SW, None, None, 0, 0, 0) for i in range(n)])
    assert np.max(np.abs(got - ref) / np.abs(ref).max(axis=(1, 2))[:, None, None]) < 1e-12


def test_reference_magnitudes_and_clamps():
    # worked magnitudes of the reference code with the M2DGR defaults
    ray = np.array([1.0, 0.0, 0.0])
    n45 = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2)
    c = point_covariance(10 * ray[None], SD, SW, n45[None], None, 0.005, 0.5, 0.005)[0]
    assert c[0, 0] - SD ** 2 == pytest.approx(0.5 * (10 * SW) ** 2, rel=1e-9)  # 1.5e-4 m^2 along the ray
    assert c[1, 1] == pytest.approx((10 * SW) ** 2, rel=1e-12) and c[2, 2] == pytest.approx(c[1, 1])
    grazing = np.array([0.0, 1.0, 0.0])  # alpha = 90 deg -> clamped to 75 deg, then to incident_max
    c = point_covariance(20 * ray[None], SD, SW, grazing[None], None, 0, 0.5, 0.005)[0]
    assert c[0, 0] - SD ** 2 == pytest.approx(0.005, rel=1e-12)
    c = point_covariance(20 * ray[None], SD, SW, grazing[None], None, 0, 1.0, np.inf)[0]
    tan2_75 = (1 - COS_INCIDENT_MIN ** 2) / COS_INCIDENT_MIN ** 2
    assert c[0, 0] - SD ** 2 == pytest.approx((20 * SW) ** 2 * tan2_75, rel=1e-12)
    # roughness: isotropic eta sin^2(beta), sign-insensitive, NaN normals disable the terms
    nv = np.array([[-1.0, 0, 0]])
    nr = np.array([[-np.cos(0.3), np.sin(0.3), 0.0]])
    base = point_covariance(5 * ray[None], SD, SW, nv, None, 0.005)
    rough = point_covariance(5 * ray[None], SD, SW, nv, nr, 0.005)
    assert np.allclose(rough - base, 0.005 * np.sin(0.3) ** 2 * np.eye(3), rtol=1e-12, atol=1e-18)
    assert np.allclose(point_covariance(5 * ray[None], SD, SW, -nv, nr, 0.005), rough, rtol=1e-14)
    assert np.allclose(point_covariance(5 * ray[None], SD, SW, nv, np.full((1, 3), np.nan), 0.005), base)
    assert np.allclose(point_covariance(5 * ray[None], SD, SW, np.full((1, 3), np.nan), nr, 0.005),
                       point_covariance(5 * ray[None], SD, SW))
    with pytest.raises(ValueError):
        point_covariance(np.array([[np.nan, 0, 0]]), SD, SW)
    with pytest.raises(ValueError):
        point_covariance(np.ones((3, 3)), SD, SW, plane_normals=np.ones((2, 3)))


def test_projection_form_equals_s2_form_and_finite_differences():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(300, 3)) * rng.uniform(0.5, 120, size=(300, 1))
    proj = point_covariance(pts, SD, SW)
    s2 = point_covariance_s2(pts, SD, SW)
    scale = np.linalg.norm(s2, axis=(1, 2))
    assert np.max(np.linalg.norm(proj - s2, axis=(1, 2)) / scale) < 1e-12  # eq. (26)
    # the S^2 Jacobian itself, by central differences of p = (d + dd) (omega boxplus dw), eq. (24)
    for p in pts[:10]:
        d = np.linalg.norm(p)
        w = p / d
        helper = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 1.0, 0])
        n1 = np.cross(w, helper)
        n1 /= np.linalg.norm(n1)
        N = np.stack([n1, np.cross(w, n1)], axis=1)

        def f(x):
            return (d + x[0]) * (so3.exp(N @ x[1:]) @ w)

        h = 1e-6
        J = np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        C = J @ np.diag([SD ** 2, SW ** 2, SW ** 2]) @ J.T
        assert np.allclose(C, point_covariance(p[None], SD, SW)[0], rtol=1e-6, atol=1e-12)


def _world_fd(pl, cov_l, R, p, R_LI, t_LI, P):
    """Linear propagation by central differences of p_w(p_L + e, theta, t, theta_LI, t_LI)."""

    def f(x):
        Rli = R_LI @ so3.exp(x[9:12])
        Rw = R @ so3.exp(x[3:6])
        return Rw @ (Rli @ (pl + x[12:15]) + t_LI + x[6:9]) + p + x[0:3]

    h = 1e-6
    J = np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(15)], axis=1)
    S = np.zeros((15, 15))
    S[:12, :12] = P
    S[12:, 12:] = cov_l
    return J @ S @ J.T


def test_world_covariance_matches_finite_differences():
    rng = np.random.default_rng(2)
    n = 20
    pl = rng.normal(size=(n, 3)) * 15
    covs = point_covariance(pl, SD, SW)
    R = so3.exp(rng.normal(size=3))
    p = np.array([120.0, -80.0, 5.0])  # far from the origin: the lever arm is the LiDAR-frame point, not p
    R_LI = so3.exp(0.1 * rng.normal(size=3))
    t_LI = np.array([0.27, -0.001, 0.18])
    L = rng.normal(size=(12, 12)) * 1e-3
    P = L @ L.T  # blocks: pos 0:3, rot 3:6, t_LI 6:9, R_LI 9:12 (in the order of _world_fd)
    P[0:3, 3:] = P[3:, 0:3] = 0.0  # world_covariance assumes the blocks uncorrelated
    P[3:6, 6:] = P[6:, 3:6] = 0.0
    P[6:9, 9:] = P[9:, 6:9] = 0.0
    got = world_covariance(pl, covs, R, p, R_LI, t_LI, P[3:6, 3:6], P[0:3, 0:3], P[9:12, 9:12], P[6:9, 6:9])
    for i in range(n):
        ref = _world_fd(pl[i], covs[i], R, p, R_LI, t_LI, P)
        assert np.allclose(got[i], ref, rtol=1e-6, atol=1e-12)

