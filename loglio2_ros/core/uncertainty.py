"""Point uncertainty model of LOG-LIO2 (paper §IV, eqs. (3)-(5); Appendix I-A, eqs. (24)-(26)).

Range/bearing covariance by the projection operator, incidence along the ray, isotropic roughness,
and the world-frame propagation with pose and extrinsic uncertainty used for association and map insertion
(the PV-LIO / VoxelMap form).

Units and the YAML `cov_scale.*` keys (variances, as in the reference implementation)
---------------------------------------------------------------------------------
- ``sigma_d``      = ``noise_model.ranging_cov`` (a standard deviation in metres, squared here).
- ``sigma_omega``  = ``DEG2RAD(noise_model.angle_cov)`` (a standard deviation in radians).
- ``roughness_eta``  = ``cov_scale.roughness_cov_scale`` = **eta, a variance scale in m^2** (0.005 in
  m2dgr.yaml). The roughness variance is ``sigma_o^2 = eta * sin^2(beta)``. This is eq. (4),
  ``sigma_o = eta' sin(beta)``, with the paper's eta' = sqrt(eta) in metres; we take the reference's
  variance convention so that the YAML value is used unchanged.
- ``incident_scale`` = ``cov_scale.incident_cov_scale`` (kappa, dimensionless, 0.5 in m2dgr.yaml) and
  ``incident_max`` = ``cov_scale.incident_cov_max`` (a clamp in m^2, 0.005): the incidence variance
  added along the ray is ``min(incident_max, kappa * sigma_in^2)`` with ``sigma_in = d sigma_omega tan(alpha)``
  (eq. (3)), alpha clamped at 75 deg. The paper's plain eq. (3)/(5) is kappa = 1, no clamp (the defaults).

So the total is eq. (5):
    Sigma = sigma_r^2 v v^T + sigma_phi^2 (I - v v^T) + sigma_o^2 I,
    sigma_r^2 = sigma_d^2 + min(incident_max, kappa sigma_in^2),  sigma_phi = d sigma_omega.

Angles are sign-insensitive (|cos|): normals from Ring FALS face the sensor, voxel normals may have
either sign. Rows of ``plane_normals`` / ``point_normals`` holding NaN mean "no normal" for that point.
"""
import logging

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from .so3 import skew

log = logging.getLogger(__name__)

COS_INCIDENT_MIN = np.cos(np.deg2rad(75.0))  # the reference's incident_cos_min (alpha clamped at 75 deg)
# The per-point kernels run serially: parallel=True gains nothing at a scan's size and adds cold JIT compile
# time.


@njit(cache=True, nogil=True)
def _surface_variances(r0, r1, r2, d, sigma_omega, n0, n1, n2, m0, m1, m2, roughness_eta, incident_scale,
                       incident_max):
    """(s_in, s_o): the incidence variance along the unit ray r (eq. (3), scaled and clamped) and the roughness
    variance (eq. (4)) for the plane normal n and the point normal m (NaN components: that term is 0)."""
    if not (np.isfinite(n0) and np.isfinite(n1) and np.isfinite(n2)):
        return 0.0, 0.0
    nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if nn == 0.0:
        return 0.0, 0.0
    c = abs(r0 * n0 + r1 * n1 + r2 * n2) / nn
    c = min(1.0, max(c, COS_INCIDENT_MIN))
    tan2 = (1.0 - c * c) / (c * c)
    s_in = min(incident_max, incident_scale * d * d * sigma_omega * sigma_omega * tan2)  # eq. (3) squared
    s_o = 0.0
    if roughness_eta > 0.0 and np.isfinite(m0) and np.isfinite(m1) and np.isfinite(m2):
        pn = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        if pn > 0.0:
            cb = (m0 * n0 + m1 * n1 + m2 * n2) / (pn * nn)
            s_o = roughness_eta * max(0.0, 1.0 - cb * cb)  # eq. (4): sigma_o^2 = eta sin^2(beta)
    return s_in, s_o


@njit(cache=True, nogil=True)
def surface_covariance_nb(ray, d, sigma_omega, plane_normal, point_normal, roughness_eta, incident_scale,
                          incident_max, out):
    """Add the surface terms of eq. (5) for one point to ``out`` (3, 3), in place.

    ray: unit ray (3,) in the frame of ``out``; d: range (m); plane_normal: the voxel normal n_v (3,)
    (NaN -> no incidence and no roughness); point_normal: the Ring-FALS normal n_r (3,) (NaN -> no roughness).
    Adds  min(incident_max, kappa (d sigma_omega tan alpha)^2) v v^T   (eq. (3), along the ray)
    and   eta sin^2(beta) I                                             (eq. (4), variance convention).
    For the voxel map: the reference adds these against the current plane normal once n >= n_min.
    """
    s_in, s_o = _surface_variances(ray[0], ray[1], ray[2], d, sigma_omega, plane_normal[0], plane_normal[1],
                                   plane_normal[2], point_normal[0], point_normal[1], point_normal[2],
                                   roughness_eta, incident_scale, incident_max)
    for a in range(3):
        for b in range(3):
            out[a, b] += s_in * ray[a] * ray[b]
        out[a, a] += s_o


@njit(cache=True, nogil=True)
def _point_covariance_nb(points, sigma_d, sigma_omega, plane_normals, point_normals, roughness_eta,
                         incident_scale, incident_max):
    n = points.shape[0]
    out = np.empty((n, 3, 3))
    has_plane = plane_normals.shape[0] > 0
    has_pn = point_normals.shape[0] > 0
    sd2 = sigma_d * sigma_d
    sw2 = sigma_omega * sigma_omega
    ray = np.empty(3)
    for i in range(n):
        d = np.sqrt(points[i, 0] ** 2 + points[i, 1] ** 2 + points[i, 2] ** 2)
        if d == 0.0:  # no ray: isotropic range noise only
            for a in range(3):
                for b in range(3):
                    out[i, a, b] = sd2 if a == b else 0.0
            continue
        for a in range(3):
            ray[a] = points[i, a] / d
        sphi2 = d * d * sw2  # sigma_phi = d sigma_omega
        s_in = 0.0
        s_o = 0.0
        if has_plane:
            m0 = m1 = m2 = np.nan
            if has_pn:
                m0, m1, m2 = point_normals[i, 0], point_normals[i, 1], point_normals[i, 2]
            s_in, s_o = _surface_variances(ray[0], ray[1], ray[2], d, sigma_omega, plane_normals[i, 0],
                                           plane_normals[i, 1], plane_normals[i, 2], m0, m1, m2, roughness_eta,
                                           incident_scale, incident_max)
        # eq. (5): (sigma_d^2 + s_in) v v^T + sigma_phi^2 (I - v v^T) + sigma_o^2 I
        ar = sd2 + s_in - sphi2
        di = sphi2 + s_o
        for a in range(3):
            for b in range(3):
                out[i, a, b] = ar * ray[a] * ray[b] + (di if a == b else 0.0)
    return out


def _normals_arg(x, n, name):
    if x is None:
        return np.zeros((0, 3))
    x = np.asarray(x, dtype=np.float64)
    if x.shape == (3,):
        x = np.broadcast_to(x, (n, 3))
    if x.shape != (n, 3):
        raise ValueError(f"{name} must be (N, 3) or (3,) like points (N={n}), got {x.shape}")
    return np.ascontiguousarray(x)


def point_covariance(points, sigma_d, sigma_omega, plane_normals=None, point_normals=None,
                     roughness_eta=0.0, incident_scale=1.0, incident_max=np.inf):
    """Covariance (N, 3, 3) of sensor-frame points by eq. (5) (see the module docstring for units).

    points: (N, 3) in the sensor frame; sigma_d (m); sigma_omega (rad);
    plane_normals: (N, 3) or (3,) voxel normals n_v (incidence, eq. (3); roughness, eq. (4)) or None;
    point_normals: (N, 3) Ring-FALS normals n_r or None (no roughness term);
    roughness_eta: eta in m^2 (sigma_o^2 = eta sin^2 beta); incident_scale: kappa; incident_max: clamp (m^2).
    A point at the origin gets sigma_d^2 I (no ray).
    """
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN/inf; drop them before computing covariances")
    if sigma_d < 0 or sigma_omega < 0 or roughness_eta < 0 or incident_scale < 0 or incident_max < 0:
        raise ValueError("noise parameters must be non-negative")
    n = pts.shape[0]
    pl = _normals_arg(plane_normals, n, "plane_normals")
    pn = _normals_arg(point_normals, n, "point_normals")
    if pl.shape[0] == 0 and pn.shape[0] > 0 and roughness_eta > 0:
        log.debug("point_normals given without plane_normals: no roughness term")
    return _point_covariance_nb(pts, float(sigma_d), float(sigma_omega), pl, pn, float(roughness_eta),
                                float(incident_scale), float(incident_max))


def tangent_basis(rays):
    """An orthonormal basis N(omega) = [N1 N2] (N, 3, 2) of the tangent plane of each unit ray."""
    rays = np.asarray(rays, dtype=np.float64)
    helper = np.where(np.abs(rays[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    n1 = np.cross(rays, helper)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(rays, n1)
    return np.stack([n1, n2], axis=2)


def point_covariance_s2(points, sigma_d, sigma_omega):
    """Range/bearing covariance in the explicit S^2 form (eqs. (24)-(25)), for checks.

    J = [omega, -d [omega]x N(omega)], Sigma = J diag(sigma_d^2, sigma_omega^2, sigma_omega^2) J^T.
    Equals the projection-operator form of eq. (26) (the first two terms of eq. (5)).
    """
    pts = np.asarray(points, dtype=np.float64)
    d = np.linalg.norm(pts, axis=1)
    if np.any(d == 0):
        raise ValueError("points at the origin have no bearing")
    w = pts / d[:, None]
    N = tangent_basis(w)
    K = np.zeros((len(pts), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    J = np.empty((len(pts), 3, 3))
    J[:, :, 0] = w
    J[:, :, 1:] = -d[:, None, None] * (K @ N)  # eq. (24): d omega boxplus sigma_omega
    S = np.diag([sigma_d ** 2, sigma_omega ** 2, sigma_omega ** 2])
    return J @ S @ J.transpose(0, 2, 1)  # eq. (25)


@njit(cache=True, nogil=True)
def _sandwich_add(A, S, out):
    """out += A S A^T for 3x3 A, S (explicit loops: no BLAS call per point)."""
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                ark = A[r, k]
                if ark != 0.0:
                    t = 0.0
                    for m in range(3):
                        t += S[k, m] * A[c, m]
                    acc += ark * t
            out[r, c] += acc


@njit(cache=True, nogil=True)
def _skew_into(v, K):
    K[0, 0] = 0.0
    K[0, 1] = -v[2]
    K[0, 2] = v[1]
    K[1, 0] = v[2]
    K[1, 1] = 0.0
    K[1, 2] = -v[0]
    K[2, 0] = -v[1]
    K[2, 1] = v[0]
    K[2, 2] = 0.0


@njit(cache=True, nogil=True)
def _sym_sandwich(A, S, o):
    """o (6,) pairs 00 01 02 11 12 22 += upper triangle of A S A^T for a 3x3 A and a symmetric 3x3 S."""
    t00 = A[0, 0] * S[0, 0] + A[0, 1] * S[1, 0] + A[0, 2] * S[2, 0]
    t01 = A[0, 0] * S[0, 1] + A[0, 1] * S[1, 1] + A[0, 2] * S[2, 1]
    t02 = A[0, 0] * S[0, 2] + A[0, 1] * S[1, 2] + A[0, 2] * S[2, 2]
    t10 = A[1, 0] * S[0, 0] + A[1, 1] * S[1, 0] + A[1, 2] * S[2, 0]
    t11 = A[1, 0] * S[0, 1] + A[1, 1] * S[1, 1] + A[1, 2] * S[2, 1]
    t12 = A[1, 0] * S[0, 2] + A[1, 1] * S[1, 2] + A[1, 2] * S[2, 2]
    t20 = A[2, 0] * S[0, 0] + A[2, 1] * S[1, 0] + A[2, 2] * S[2, 0]
    t21 = A[2, 0] * S[0, 1] + A[2, 1] * S[1, 1] + A[2, 2] * S[2, 1]
    t22 = A[2, 0] * S[0, 2] + A[2, 1] * S[1, 2] + A[2, 2] * S[2, 2]
    o[0] += t00 * A[0, 0] + t01 * A[0, 1] + t02 * A[0, 2]
    o[1] += t00 * A[1, 0] + t01 * A[1, 1] + t02 * A[1, 2]
    o[2] += t00 * A[2, 0] + t01 * A[2, 1] + t02 * A[2, 2]
    o[3] += t10 * A[1, 0] + t11 * A[1, 1] + t12 * A[1, 2]
    o[4] += t10 * A[2, 0] + t11 * A[2, 1] + t12 * A[2, 2]
    o[5] += t20 * A[2, 0] + t21 * A[2, 1] + t22 * A[2, 2]


@njit(cache=True, nogil=True)
def _world_cov_nb(points_l, covs_l, R_wl, Rt, M, base, P_rot_LI, has_ext):
    # Sigma_b = R_LI Sigma_L R_LI^T + R_LI [p_L]x P_RLI [p_L]x^T R_LI^T + P_tLI
    # Sigma_w = R Sigma_b R^T + R [p_b]x P_R [p_b]x^T R^T + P_p
    # computed as R_wl (Sigma_L + [p_L]x P_RLI [p_L]x^T) R_wl^T + R P_tLI R^T + [R p_b]x (R P_R R^T) [R p_b]x^T + P_p
    # with the pose products R_wl = R R_LI, Rt = R t_LI, M = R P_R R^T, base = R P_tLI R^T + P_p given
    # (symmetric: the upper triangle, mirrored; no matrix products in here: they are costly to compile)
    n = points_l.shape[0]
    out = np.empty((n, 3, 3))
    K = np.empty((3, 3))
    S = np.empty((3, 3))
    pl = np.empty(3)
    o = np.empty(6)
    m00, m01, m02, m11, m12, m22 = M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2]
    for i in range(n):
        for a in range(3):
            pl[a] = points_l[i, a]
        # w = R p_b = R_wl p_L + R t_LI
        w0 = R_wl[0, 0] * pl[0] + R_wl[0, 1] * pl[1] + R_wl[0, 2] * pl[2] + Rt[0]
        w1 = R_wl[1, 0] * pl[0] + R_wl[1, 1] * pl[1] + R_wl[1, 2] * pl[2] + Rt[1]
        w2 = R_wl[2, 0] * pl[0] + R_wl[2, 1] * pl[1] + R_wl[2, 2] * pl[2] + Rt[2]
        for a in range(3):
            for b in range(3):
                S[a, b] = 0.5 * (covs_l[i, a, b] + covs_l[i, b, a])
        if has_ext:
            _skew_into(pl, K)
            _sandwich_add(K, P_rot_LI, S)
        o[0] = base[0, 0]
        o[1] = base[0, 1]
        o[2] = base[0, 2]
        o[3] = base[1, 1]
        o[4] = base[1, 2]
        o[5] = base[2, 2]
        _sym_sandwich(R_wl, S, o)
        # [w]x M [w]x^T, rows of [w]x: (0, -w2, w1), (w2, 0, -w0), (-w1, w0, 0)
        r00 = -w2 * m01 + w1 * m02
        r01 = -w2 * m11 + w1 * m12
        r02 = -w2 * m12 + w1 * m22
        r10 = w2 * m00 - w0 * m02
        r11 = w2 * m01 - w0 * m12
        r12 = w2 * m02 - w0 * m22
        r20 = -w1 * m00 + w0 * m01
        r21 = -w1 * m01 + w0 * m11
        o[0] += -r01 * w2 + r02 * w1
        o[1] += r00 * w2 - r02 * w0
        o[2] += -r00 * w1 + r01 * w0
        o[3] += r10 * w2 - r12 * w0
        o[4] += -r10 * w1 + r11 * w0
        o[5] += -r20 * w1 + r21 * w0
        out[i, 0, 0] = o[0]
        out[i, 0, 1] = o[1]
        out[i, 1, 0] = o[1]
        out[i, 0, 2] = o[2]
        out[i, 2, 0] = o[2]
        out[i, 1, 1] = o[3]
        out[i, 1, 2] = o[4]
        out[i, 2, 1] = o[4]
        out[i, 2, 2] = o[5]
    return out


def world_covariance(points_l, covs_l, R, p, R_LI, t_LI, P_rot, P_pos, P_rot_LI=None, P_pos_LI=None):
    """World-frame covariance of LiDAR-frame points (PV-LIO form, pose uncertainty in eq. (23)), (N, 3, 3).

    points_l (N, 3) LiDAR frame; covs_l (N, 3, 3) LiDAR-frame covariances (e.g. `point_covariance`);
    pose: body->world R (3, 3), p (3,); extrinsic LiDAR->body R_LI, t_LI;
    P_rot, P_pos: (3, 3) blocks of the state covariance for the attitude (right perturbation,
    R_true = R Exp(dtheta)) and the position; P_rot_LI, P_pos_LI: extrinsic blocks (default zero).
        Sigma_b = R_LI Sigma_L R_LI^T + R_LI [p_L]x P_RLI [p_L]x^T R_LI^T + P_tLI
        Sigma_w = R Sigma_b R^T + R [p_b]x P_R [p_b]x^T R^T + P_p,   p_b = R_LI p_L + t_LI.
    """
    pts = np.ascontiguousarray(np.asarray(points_l, dtype=np.float64))
    covs = np.ascontiguousarray(np.asarray(covs_l, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3 or covs.shape != (pts.shape[0], 3, 3):
        raise ValueError(f"points_l (N, 3) and covs_l (N, 3, 3) expected, got {pts.shape}, {covs.shape}")
    z = np.zeros((3, 3))
    f = lambda a, shape: np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(shape))  # noqa: E731
    R, p, R_LI, t_LI = f(R, (3, 3)), f(p, (3,)), f(R_LI, (3, 3)), f(t_LI, (3,))
    P_rot_LI = z if P_rot_LI is None else f(P_rot_LI, (3, 3))
    P_pos_LI = z if P_pos_LI is None else f(P_pos_LI, (3, 3))
    base = R @ P_pos_LI @ R.T + f(P_pos, (3, 3))
    return _world_cov_nb(pts, covs, np.ascontiguousarray(R @ R_LI), R @ t_LI, R @ f(P_rot, (3, 3)) @ R.T, base,
                         P_rot_LI, bool(np.any(P_rot_LI != 0.0)))
