"""Plane statistics and plane uncertainty (paper §V, LUFA, and §VI-C update policy).

Welford centre/covariance (eqs. (6)-(8)); the rigorous BALM / VoxelMap propagation of point covariances
to the eigenvalues (eq. (11)) and to [normal; centre] (eq. (13)); LUFA, the O(1) per-point update of
those covariances (eqs. (12), (14)-(20)), applied once per added point with signed dot products; and the same
rigorous sums evaluated exactly from five moments of the points in O(1) (`plane_apply_rigorous_moments_nb`).

State of one plane (held by the caller in arrays, so the voxel map can keep many in numba):
    count k, center (3,), A (3, 3) normalised covariance, evals (3,) ascending, evecs (3, 3) columns
    [u1 = normal, u2, u3], cov6 (6, 6) over [n; q], eigvar (3,) variances of the eigenvalues.
The sign of u1 matters for cov6 (the n-q blocks change sign with it): flip both with `plane_flip_normal_nb`.
"""
import collections
import logging

import numpy as np
from numba import njit

log = logging.getLogger(__name__)

# Eigenbasis rotation guard (dimensionless): eqs. (10), (15), (17) assume theta_j ~ 0 between steps. When
# lambda_2 ~ lambda_3 the in-plane eigenvectors turn by up to ~0.1 rad per point at n ~ 250 and the eigenvalue
# variances of eq. (17) drift by ~4 theta per step; a LUFA step whose eigenbasis turned by more than
# asin(ROT_MAX) is refused (rigorous instead). 1.0 disables the guard (the paper's plain LUFA).
ROT_MAX = 0.03
_GAP_REL = 1e-12  # eigen-gaps below this (relative to lambda_max) are clamped: near-infinite normal covariance


# ---------------------------------------------------------------------------------------------------
# small numba helpers
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _inv_gap(l1, lm, l3):
    """1 / (lambda_1 - lambda_m), clamped away from 0 (lambda_1 <= lambda_m)."""
    g = l1 - lm
    tiny = _GAP_REL * max(abs(l3), 1e-100)  # a floor that keeps 1/gap^2 finite (no inf * 0 = NaN)
    if g > -tiny:
        g = -tiny
    return 1.0 / g


@njit(cache=True, nogil=True)
def _welford_into(k, center, A, p, d):
    """Welford step in place for the k-th point p (k = new count): eqs. (6) and (8); d <- Delta = p - m^{k-1}."""
    for a in range(3):
        d[a] = p[a] - center[a]
    kf = float(k)
    for a in range(3):
        center[a] += d[a] / kf  # eq. (6)
    s1 = (kf - 1.0) / kf
    s2 = (kf - 1.0) / (kf * kf)
    for a in range(3):
        for b in range(3):
            A[a, b] = s1 * A[a, b] + s2 * d[a] * d[b]  # eq. (8)


@njit(cache=True, nogil=True)
def plane_welford_nb(k, center, A, p):
    """Welford step in place for the k-th point p (k = new count): eqs. (6) and (8). Returns Delta = p - m^{k-1}."""
    d = np.empty(3)
    _welford_into(k, center, A, p, d)
    return d


@njit(cache=True, nogil=True)
def _jacobi3(B, V):
    """Cyclic Jacobi on the symmetric 3x3 B in place (B <- P^T B P, diagonal on return), V <- V P."""
    for _sweep in range(50):
        off = B[0, 1] * B[0, 1] + B[0, 2] * B[0, 2] + B[1, 2] * B[1, 2]
        dg = B[0, 0] * B[0, 0] + B[1, 1] * B[1, 1] + B[2, 2] * B[2, 2]
        if off <= 1e-34 * dg or off == 0.0:
            return
        for pq in range(3):
            p = 0 if pq < 2 else 1
            q = 1 if pq == 0 else 2
            apq = B[p, q]
            if apq == 0.0:
                continue
            theta = (B[q, q] - B[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for r in range(3):
                bp = B[r, p]
                bq = B[r, q]
                B[r, p] = c * bp - s * bq
                B[r, q] = s * bp + c * bq
            for r in range(3):
                bp = B[p, r]
                bq = B[q, r]
                B[p, r] = c * bp - s * bq
                B[q, r] = s * bp + c * bq
            for r in range(3):
                vp = V[r, p]
                vq = V[r, q]
                V[r, p] = c * vp - s * vq
                V[r, q] = s * vp + c * vq


@njit(cache=True, nogil=True)
def plane_eigen_nb(A, evals, evecs):
    """Eigen-decomposition of the symmetric A in place: evals ascending, evecs columns.

    Jacobi sweeps warm-started from the evecs passed in (orthonormal, or all zero for a first fit), so a
    LUFA step costs one or two sweeps; each column's sign is kept continuous with the previous evecs
    (u_j^k . u_j^{k-1} >= 0)."""
    _eigen_ws_nb(A, evals, evecs, np.empty((4, 3, 3)))


@njit(cache=True, nogil=True)
def _eigen_ws_nb(A, evals, evecs, ws):
    """`plane_eigen_nb` with caller-provided scratch ws (4, 3, 3) (no allocation)."""
    prev_set = False
    for a in range(3):
        for b in range(3):
            if evecs[a, b] != 0.0:
                prev_set = True
    U0 = ws[0]
    if prev_set:
        for a in range(3):
            for b in range(3):
                U0[a, b] = evecs[a, b]
    else:
        for a in range(3):
            for b in range(3):
                U0[a, b] = 1.0 if a == b else 0.0
    # B = U0^T A U0
    T = ws[1]
    B = ws[2]
    for a in range(3):
        for b in range(3):
            T[a, b] = A[a, 0] * U0[0, b] + A[a, 1] * U0[1, b] + A[a, 2] * U0[2, b]
    for a in range(3):
        for b in range(3):
            B[a, b] = U0[0, a] * T[0, b] + U0[1, a] * T[1, b] + U0[2, a] * T[2, b]
    V = ws[3]
    for a in range(3):
        for b in range(3):
            V[a, b] = 1.0 if a == b else 0.0
    _jacobi3(B, V)
    # sort ascending
    o0, o1, o2 = 0, 1, 2
    if B[o0, o0] > B[o1, o1]:
        o0, o1 = o1, o0
    if B[o1, o1] > B[o2, o2]:
        o1, o2 = o2, o1
    if B[o0, o0] > B[o1, o1]:
        o0, o1 = o1, o0
    order = (o0, o1, o2)
    for j in range(3):
        oj = order[j]
        evals[j] = B[oj, oj]
        dot = 0.0
        for a in range(3):
            T[a, j] = U0[a, 0] * V[0, oj] + U0[a, 1] * V[1, oj] + U0[a, 2] * V[2, oj]
            dot += T[a, j] * U0[a, j]
        sg = -1.0 if (prev_set and dot < 0.0) else 1.0
        for a in range(3):
            evecs[a, j] = sg * T[a, j]


@njit(cache=True, nogil=True)
def plane_flip_normal_nb(evecs, cov6):
    """Flip the normal u1 in place, and with it the n-q blocks of cov6 (Sigma_nn, Sigma_qq do not change)."""
    for a in range(3):
        evecs[a, 0] = -evecs[a, 0]
    for a in range(3):
        for b in range(3, 6):
            cov6[a, b] = -cov6[a, b]
            cov6[b, a] = -cov6[b, a]


# ---------------------------------------------------------------------------------------------------
# rigorous form, eqs. (11) and (13): O(n)
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _rigorous_from_center_nb(points, covs, idx, n, center, evals, evecs, cov6, eigvar):
    """Accumulate eq. (11) and eq. (13) over the points points[idx[:n]] (covariances covs[idx[:n]]) for the
    given decomposition into cov6, eigvar (overwritten); the O(n) form the moments recompute is tested
    against.

    Allocation-free: every accumulator and per-point temporary is a scalar (kept in registers), in the
    same order of floating-point operations as the array form it replaced (bit-identical)."""
    nf = float(n)
    U00, U01, U02 = evecs[0, 0], evecs[0, 1], evecs[0, 2]
    U10, U11, U12 = evecs[1, 0], evecs[1, 1], evecs[1, 2]
    U20, U21, U22 = evecs[2, 0], evecs[2, 1], evecs[2, 2]
    q0, q1, q2 = center[0], center[1], center[2]
    l1, l2, l3 = evals[0], evals[1], evals[2]
    ig2 = _inv_gap(l1, l2, l3) / nf
    ig3 = _inv_gap(l1, l3, l3) / nf
    # accumulators, in the eigenbasis for the normal (rows m = 2, 3) and world frame for q
    M22 = 0.0
    M23 = 0.0
    M33 = 0.0
    N20 = N21 = N22 = 0.0  # sum_i g_2^T Sigma_i  (world row)
    N30 = N31 = N32 = 0.0
    S00 = S01 = S02 = S10 = S11 = S12 = S20 = S21 = S22 = 0.0  # sum_i Sigma_i
    ev0 = ev1 = ev2 = 0.0
    for t in range(n):
        i = idx[t]
        d0 = points[i, 0] - q0
        d1 = points[i, 1] - q1
        d2 = points[i, 2] - q2
        c1 = d0 * U00 + d1 * U10 + d2 * U20
        c2 = d0 * U01 + d1 * U11 + d2 * U21
        c3 = d0 * U02 + d1 * U12 + d2 * U22
        s00, s01, s02 = covs[i, 0, 0], covs[i, 0, 1], covs[i, 0, 2]
        s10, s11, s12 = covs[i, 1, 0], covs[i, 1, 1], covs[i, 1, 2]
        s20, s21, s22 = covs[i, 2, 0], covs[i, 2, 1], covs[i, 2, 2]
        # H = U^T S (rows u_j^T S), G = U^T S U (upper triangle)
        H00 = U00 * s00 + U10 * s10 + U20 * s20
        H01 = U00 * s01 + U10 * s11 + U20 * s21
        H02 = U00 * s02 + U10 * s12 + U20 * s22
        H10 = U01 * s00 + U11 * s10 + U21 * s20
        H11 = U01 * s01 + U11 * s11 + U21 * s21
        H12 = U01 * s02 + U11 * s12 + U21 * s22
        H20 = U02 * s00 + U12 * s10 + U22 * s20
        H21 = U02 * s01 + U12 * s11 + U22 * s21
        H22 = U02 * s02 + U12 * s12 + U22 * s22
        G00 = H00 * U00 + H01 * U10 + H02 * U20
        G01 = H00 * U01 + H01 * U11 + H02 * U21
        G02 = H00 * U02 + H01 * U12 + H02 * U22
        G11 = H10 * U01 + H11 * U11 + H12 * U21
        G12 = H10 * U02 + H11 * U12 + H12 * U22
        G22 = H20 * U02 + H21 * U12 + H22 * U22
        # eq. (11): d lambda_j / d p_i = (2/n) c_j u_j^T
        ev0 += c1 * c1 * G00
        ev1 += c2 * c2 * G11
        ev2 += c3 * c3 * G22
        # eq. (13): d n / d p_i = sum_m u_m g_m^T, g_m = (c1 u_m + c_m u1) / (n (lambda_1 - lambda_m))
        # g_m^T S g_l = [c1^2 G_ml + c1 c_l G_m1 + c_m c1 G_1l + c_m c_l G_11] / (n^2 gap_m gap_l)
        M22 += (c1 * c1 * G11 + 2.0 * c1 * c2 * G01 + c2 * c2 * G00) * ig2 * ig2
        M33 += (c1 * c1 * G22 + 2.0 * c1 * c3 * G02 + c3 * c3 * G00) * ig3 * ig3
        M23 += (c1 * c1 * G12 + c1 * c3 * G01 + c2 * c1 * G02 + c2 * c3 * G00) * ig2 * ig3
        N20 += (c1 * H10 + c2 * H00) * ig2
        N21 += (c1 * H11 + c2 * H01) * ig2
        N22 += (c1 * H12 + c2 * H02) * ig2
        N30 += (c1 * H20 + c3 * H00) * ig3
        N31 += (c1 * H21 + c3 * H01) * ig3
        N32 += (c1 * H22 + c3 * H02) * ig3
        S00 += s00
        S01 += s01
        S02 += s02
        S10 += s10
        S11 += s11
        S12 += s12
        S20 += s20
        S21 += s21
        S22 += s22
    f = 4.0 / (nf * nf)
    eigvar[0] = f * ev0
    eigvar[1] = f * ev1
    eigvar[2] = f * ev2
    N2 = (N20, N21, N22)
    N3 = (N30, N31, N32)
    Sq = ((S00, S01, S02), (S10, S11, S12), (S20, S21, S22))
    for a in range(3):
        for b in range(3):
            u2a, u3a, u2b, u3b = evecs[a, 1], evecs[a, 2], evecs[b, 1], evecs[b, 2]
            cov6[a, b] = M22 * u2a * u2b + M23 * (u2a * u3b + u3a * u2b) + M33 * u3a * u3b  # Sigma_nn
            cov6[a, 3 + b] = (u2a * N2[b] + u3a * N3[b]) / nf  # Sigma_nq = sum_i J_i S_i / n
            cov6[3 + b, a] = cov6[a, 3 + b]
            cov6[3 + a, 3 + b] = Sq[a][b] / (nf * nf)  # Sigma_qq


@njit(cache=True, nogil=True)
def _center_scatter_nb(points, idx, n, center, A):
    """Centre and normalised covariance A = (1/n) sum (p - q)(p - q)^T (eq. (1)) of points[idx[:n]]."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for t in range(n):
        i = idx[t]
        s0 += points[i, 0]
        s1 += points[i, 1]
        s2 += points[i, 2]
    q0 = s0 / n
    q1 = s1 / n
    q2 = s2 / n
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for t in range(n):
        i = idx[t]
        d0 = points[i, 0] - q0
        d1 = points[i, 1] - q1
        d2 = points[i, 2] - q2
        a00 += d0 * d0
        a01 += d0 * d1
        a02 += d0 * d2
        a11 += d1 * d1
        a12 += d1 * d2
        a22 += d2 * d2
    center[0] = q0
    center[1] = q1
    center[2] = q2
    A[0, 0] = a00 / n
    A[0, 1] = a01 / n
    A[0, 2] = a02 / n
    A[1, 0] = a01 / n
    A[1, 1] = a11 / n
    A[1, 2] = a12 / n
    A[2, 0] = a02 / n
    A[2, 1] = a12 / n
    A[2, 2] = a22 / n


@njit(cache=True, nogil=True)
def _rigorous_into_nb(points, covs, idx, n, center, A, evals, evecs, cov6, eigvar):
    """Rigorous statistics of points[idx[:n]] written into the given arrays; evecs must be all zero on entry
    (the eigen-solver then starts from the identity, signs as returned by it)."""
    _center_scatter_nb(points, idx, n, center, A)
    plane_eigen_nb(A, evals, evecs)
    _rigorous_from_center_nb(points, covs, idx, n, center, evals, evecs, cov6, eigvar)


@njit(cache=True, nogil=True)
def plane_rigorous_nb(points, covs):
    """Rigorous plane statistics, O(n): (center, A, evals asc, evecs cols, cov6 over [n; q], eigvar).

    centre and normalised covariance A = (1/n) sum (p - q)(p - q)^T (eq. (1)), eigen-decomposition,
    eq. (11) for the eigenvalue variances and eq. (13) (BALM / VoxelMap) for the 6x6 covariance.
    """
    center = np.zeros(3)
    A = np.zeros((3, 3))
    evals = np.zeros(3)
    evecs = np.zeros((3, 3))
    cov6 = np.zeros((6, 6))
    eigvar = np.zeros(3)
    n = points.shape[0]
    _rigorous_into_nb(points, covs, np.arange(n), n, center, A, evals, evecs, cov6, eigvar)
    return center, A, evals, evecs, cov6, eigvar


@njit(cache=True, nogil=True)
def _clear_keeping(evecs, prev):
    """prev <- evecs, evecs <- 0 (the eigen-solver then starts from the identity); True when evecs was set."""
    had = False
    for a in range(3):
        for b in range(3):
            prev[a, b] = evecs[a, b]
            if evecs[a, b] != 0.0:
                had = True
            evecs[a, b] = 0.0
    return had


@njit(cache=True, nogil=True)
def _signs_continuous(evecs, cov6, prev):
    """Flip the columns of a fresh decomposition whose sign disagrees with the previous evecs (the normal with
    the n-q blocks of cov6)."""
    for j in (1, 2):
        if evecs[0, j] * prev[0, j] + evecs[1, j] * prev[1, j] + evecs[2, j] * prev[2, j] < 0.0:
            for a in range(3):
                evecs[a, j] = -evecs[a, j]
    if evecs[0, 0] * prev[0, 0] + evecs[1, 0] * prev[1, 0] + evecs[2, 0] * prev[2, 0] < 0.0:
        plane_flip_normal_nb(evecs, cov6)


@njit(cache=True, nogil=True)
def plane_apply_rigorous_nb(points, covs, center, A, evals, evecs, cov6, eigvar):
    """Rigorous recompute into a plane state in place, keeping the eigenvector signs continuous with the
    evecs already in the state (all-zero evecs: first fit, signs as returned by eigh)."""
    n = points.shape[0]
    prev = np.empty((3, 3))
    had_prev = _clear_keeping(evecs, prev)
    _rigorous_into_nb(points, covs, np.arange(n), n, center, A, evals, evecs, cov6, eigvar)
    if had_prev:
        _signs_continuous(evecs, cov6, prev)


# ---------------------------------------------------------------------------------------------------
# rigorous form from moments, eqs. (11) and (13): O(1) per added point and per recompute, exact
# ---------------------------------------------------------------------------------------------------
# For the current (q, U, Lambda) every term of the sums (11) and (13) is quadratic in d_i = p_i - q and linear
# in Sigma_i (J_i of (13) is linear in d_i). The sums are therefore exact linear functions of five moments of
# the points x_i = p_i - o about a fixed origin o (the voxel centre):
#   sum x, sum x x^T, sum Sigma, sum x_a Sigma, sum x_a x_b Sigma
# which a voxel accumulates in O(1) per point. The recompute then costs the same for 6 or 1000 points and
# never reads the points; it equals the traversal of `_rigorous_from_center_nb` to rounding.
# Layout of one moment vector (MOM_SIZE,), symmetric 3x3 as 6 pairs (00, 01, 02, 11, 12, 22):
#   [0:3] sum x, [3:9] sum x x^T, [9:15] sum Sigma, [15 + 6a + c] sum x_a Sigma_c, [33 + 6p + c] sum (x x^T)_p Sigma_c
MOM_SIZE = 69
_M_X, _M_XX, _M_S, _M_XS, _M_XXS = 0, 3, 9, 15, 33
# scratch of the recompute: q, C1, C2, P, F, N2|N3
_W_Q, _W_C1, _W_C2, _W_P, _W_F, _W_N = 0, 3, 21, 57, 93, 111
MOM_WS = 117  # scratch length of `plane_apply_rigorous_moments_nb`
# The moments form carries a cancellation error of ~eps |x|^2 |Sigma| in the centred sums, which the normal's
# Jacobian divides by the eigen-gaps: when lambda_2 - lambda_1 <= MOM_GAP_MIN (lambda_3 + |q - o|^2) (points on a
# line, to rounding) it is no longer negligible (`moments_reliable`). No plane is determined by such points: the
# voxel map does not take them for one.
MOM_GAP_MIN = 1e-9


@njit(cache=True, nogil=True)
def _pair(a, b):
    """Index of the symmetric pair (a, b) in (00, 01, 02, 11, 12, 22)."""
    if a > b:
        a, b = b, a
    return 3 * a - (a * (a + 1)) // 2 + b


@njit(cache=True, nogil=True, inline="always")
def plane_moments_add_nb(moms, row, x0, x1, x2, s00, s01, s02, s11, s12, s22):
    """Add the point x = p - origin with the symmetric covariance (s00, s01, s02, s11, s12, s22) to the moment
    vector moms[row] (moms: (M, MOM_SIZE)) in place. Scalars and a row index, no array views: this runs once per
    point inserted in the map."""
    x0, x1, x2 = float(x0), float(x1), float(x2)
    xx = (x0 * x0, x0 * x1, x0 * x2, x1 * x1, x1 * x2, x2 * x2)
    sv = (float(s00), float(s01), float(s02), float(s11), float(s12), float(s22))
    moms[row, _M_X] += x0
    moms[row, _M_X + 1] += x1
    moms[row, _M_X + 2] += x2
    for c in range(6):
        moms[row, _M_XX + c] += xx[c]
        moms[row, _M_S + c] += sv[c]
        moms[row, _M_XS + c] += x0 * sv[c]
        moms[row, _M_XS + 6 + c] += x1 * sv[c]
        moms[row, _M_XS + 12 + c] += x2 * sv[c]
    for q in range(6):
        for c in range(6):
            moms[row, _M_XXS + 6 * q + c] += xx[q] * sv[c]


@njit(cache=True, nogil=True)
def _uSu(ws, o, U, l, m):
    """u_l^T S u_m for the symmetric S stored as 6 pairs at ws[o:o + 6]."""
    v = 0.0
    for c in range(3):
        for d in range(3):
            v += U[c, l] * ws[o + _pair(c, d)] * U[d, m]
    return v


@njit(cache=True, nogil=True)
def _rigorous_from_moments_nb(mom, n, origin, center, A, evals, evecs, cov6, eigvar, ws):
    """Rigorous statistics (eqs. (1), (11), (13)) of the n points summarised by mom, about origin; evecs must
    be all zero on entry (as in `_rigorous_into_nb`). ws: scratch (MOM_WS,)."""
    nf = float(n)
    for a in range(3):
        ws[_W_Q + a] = mom[_M_X + a] / nf
    for a in range(3):
        center[a] = origin[a] + ws[_W_Q + a]
        for b in range(3):
            A[a, b] = mom[_M_XX + _pair(a, b)] / nf - ws[_W_Q + a] * ws[_W_Q + b]  # eq. (1)
    plane_eigen_nb(A, evals, evecs)
    U = evecs
    # centred moments, d = x - q: C1 = sum d_a Sigma (3 x 6), C2 = sum d_a d_b Sigma (6 pairs x 6)
    for a in range(3):
        qa = ws[_W_Q + a]
        for c in range(6):
            ws[_W_C1 + 6 * a + c] = mom[_M_XS + 6 * a + c] - qa * mom[_M_S + c]
        for b in range(a, 3):
            qb = ws[_W_Q + b]
            p = _pair(a, b)
            for c in range(6):
                ws[_W_C2 + 6 * p + c] = (mom[_M_XXS + 6 * p + c] - qa * mom[_M_XS + 6 * b + c]
                                         - qb * mom[_M_XS + 6 * a + c] + qa * qb * mom[_M_S + c])
    # into the eigenbasis, c_j = d . u_j: P_jk = sum c_j c_k Sigma (6 pairs jk), F_j = sum c_j Sigma
    for j in range(3):
        for k in range(j, 3):
            pj = _pair(j, k)
            for c in range(6):
                v = 0.0
                for a in range(3):
                    for b in range(3):
                        v += U[a, j] * U[b, k] * ws[_W_C2 + 6 * _pair(a, b) + c]
                ws[_W_P + 6 * pj + c] = v
        for c in range(6):
            v = 0.0
            for a in range(3):
                v += U[a, j] * ws[_W_C1 + 6 * a + c]
            ws[_W_F + 6 * j + c] = v
    ig2 = _inv_gap(evals[0], evals[1], evals[2]) / nf
    ig3 = _inv_gap(evals[0], evals[2], evals[2]) / nf
    # E(jk; l, m) = sum_i c_j c_k u_l^T Sigma_i u_m = _uSu(ws, _W_P + 6 * pair(j, k), U, l, m)
    P00, P01, P02, P11, P12, P22 = _W_P, _W_P + 6, _W_P + 12, _W_P + 18, _W_P + 24, _W_P + 30
    f = 4.0 / (nf * nf)
    eigvar[0] = max(0.0, f * _uSu(ws, P00, U, 0, 0))  # eq. (11); >= 0 also under cancellation
    eigvar[1] = max(0.0, f * _uSu(ws, P11, U, 1, 1))
    eigvar[2] = max(0.0, f * _uSu(ws, P22, U, 2, 2))
    # eq. (13), the same sums as `_rigorous_from_center_nb`
    M22 = (_uSu(ws, P00, U, 1, 1) + 2.0 * _uSu(ws, P01, U, 0, 1) + _uSu(ws, P11, U, 0, 0)) * ig2 * ig2
    M33 = (_uSu(ws, P00, U, 2, 2) + 2.0 * _uSu(ws, P02, U, 0, 2) + _uSu(ws, P22, U, 0, 0)) * ig3 * ig3
    M23 = (_uSu(ws, P00, U, 1, 2) + _uSu(ws, P02, U, 0, 1) + _uSu(ws, P01, U, 0, 2)
           + _uSu(ws, P12, U, 0, 0)) * ig2 * ig3
    for b in range(3):
        h1 = 0.0  # sum_i c1 (U^T Sigma)_{2b} + c2 (U^T Sigma)_{1b}, and the same with u3 / c3
        h2 = 0.0
        for c in range(3):
            h1 += U[c, 1] * ws[_W_F + _pair(c, b)] + U[c, 0] * ws[_W_F + 6 + _pair(c, b)]
            h2 += U[c, 2] * ws[_W_F + _pair(c, b)] + U[c, 0] * ws[_W_F + 12 + _pair(c, b)]
        ws[_W_N + b] = h1 * ig2
        ws[_W_N + 3 + b] = h2 * ig3
    for a in range(3):
        for b in range(3):
            u2a, u3a, u2b, u3b = U[a, 1], U[a, 2], U[b, 1], U[b, 2]
            cov6[a, b] = M22 * u2a * u2b + M23 * (u2a * u3b + u3a * u2b) + M33 * u3a * u3b  # Sigma_nn
            cov6[a, 3 + b] = (u2a * ws[_W_N + b] + u3a * ws[_W_N + 3 + b]) / nf  # Sigma_nq
            cov6[3 + b, a] = cov6[a, 3 + b]
            cov6[3 + a, 3 + b] = mom[_M_S + _pair(a, b)] / (nf * nf)  # Sigma_qq





@njit(cache=True, nogil=True)
def moments_reliable(evals, center, origin):
    """Whether a recompute from moments is accurate for this decomposition (see MOM_GAP_MIN)."""
    d2 = 0.0
    for a in range(3):
        d2 += (center[a] - origin[a]) ** 2
    return evals[1] - evals[0] > MOM_GAP_MIN * (evals[2] + d2)


@njit(cache=True, nogil=True)
def plane_apply_rigorous_moments_nb(mom, n, origin, center, A, evals, evecs, cov6, eigvar, ws):
    """Rigorous recompute (eqs. (1), (11), (13)) from the moments of the plane's n points (see MOM_SIZE) into a
    plane state in place, eigenvector signs continuous with the evecs already there; ws scratch (MOM_WS,)."""
    prev = np.empty((3, 3))
    had_prev = _clear_keeping(evecs, prev)
    _rigorous_from_moments_nb(mom, n, origin, center, A, evals, evecs, cov6, eigvar, ws)
    if had_prev:
        _signs_continuous(evecs, cov6, prev)


# ---------------------------------------------------------------------------------------------------
# LUFA, eqs. (12), (14)-(20): O(1) per point
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _mm(X, Y, out):
    for a in range(3):
        for b in range(3):
            out[a, b] = X[a, 0] * Y[0, b] + X[a, 1] * Y[1, b] + X[a, 2] * Y[2, b]


@njit(cache=True, nogil=True)
def _mmt(X, Y, out):
    """out = X Y^T"""
    for a in range(3):
        for b in range(3):
            out[a, b] = X[a, 0] * Y[b, 0] + X[a, 1] * Y[b, 1] + X[a, 2] * Y[b, 2]


@njit(cache=True, nogil=True)
def _lufa_step(k, center, A, evals, evecs, cov6, eigvar, p, cov_p, lambda_threshold, normal_threshold,
               full_rotation, increment_terms, rot_max):
    kf = float(k)
    ws = np.empty((18, 3, 3))  # the step's only allocation: every 3x3 / 3-vector temporary, eigen scratch
    U0, U1, R, Jn, Q, X1, X2, Snn, Snq, Sqq, T, W = (ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7],
                                                     ws[8], ws[9], ws[10], ws[11])
    L0, d, c, c0, jl = ws[16, 0], ws[16, 1], ws[16, 2], ws[17, 0], ws[17, 1]
    for a in range(3):
        L0[a] = evals[a]
        for b in range(3):
            U0[a, b] = evecs[a, b]
    _welford_into(k, center, A, p, d)  # eqs. (6), (8); d = p_k - m^{k-1}, into the caller's scratch
    _eigen_ws_nb(A, evals, evecs, ws[12:16])  # signs continuous with U0
    for a in range(3):
        for b in range(3):
            U1[a, b] = evecs[a, b]
    l1, l2, l3 = evals[0], evals[1], evals[2]
    for a in range(3):
        for j in range(3):
            R[a, j] = U0[0, a] * U1[0, j] + U0[1, a] * U1[1, j] + U0[2, a] * U1[2, j]  # u_a^{k-1} . u_j^k
    for j in range(3):
        c[j] = U1[0, j] * d[0] + U1[1, j] * d[1] + U1[2, j] * d[2]  # Delta . u_j^k = d cos(phi_j^k)
        c0[j] = U0[0, j] * d[0] + U0[1, j] * d[1] + U0[2, j] * d[2]  # Delta . u_j^{k-1}
    ig2 = _inv_gap(l1, l2, l3)
    ig3 = _inv_gap(l1, l3, l3)
    k2 = kf * kf
    # ---- increment-magnitude tests: second terms of eq. (14) (normal, m = 2, 3) and eq. (9) (lambda_1)
    cos1 = R[0, 0]
    if abs(cos1) < 1e-12:
        return False
    t2 = 0.0
    t3 = 0.0
    tl = 0.0
    for a in range(3):
        x2 = (c[1] * U1[a, 0] + c[0] * U1[a, 1]) * ig2 / k2
        x3 = (c[2] * U1[a, 0] + c[0] * U1[a, 2]) * ig3 / k2
        xl = c0[0] * U1[a, 0] + c[0] * U0[a, 0]
        t2 += x2 * x2
        t3 += x3 * x3
        tl += xl * xl
    tl = np.sqrt(tl) / (k2 * abs(cos1))
    if np.sqrt(t2) + np.sqrt(t3) > normal_threshold or tl > lambda_threshold:
        return False
    # eigenbasis rotation guard (see ROT_MAX): eqs. (10), (15), (17) assume theta_j ~ 0 between steps
    if max(abs(R[1, 2]), abs(R[2, 1]), abs(R[0, 1]), abs(R[0, 2])) > rot_max:
        return False
    # ---- new-point Jacobian of the normal, eq. (16): J_new = sum_m u_m a_m^T,
    #      a_m = (k-1)/k^2 (c_m u_1 + c_1 u_m) / (lambda_1 - lambda_m)   (signed c)
    s = (kf - 1.0) / k2
    for a in range(3):
        for b in range(3):
            Jn[a, b] = s * (U1[a, 1] * (c[1] * U1[b, 0] + c[0] * U1[b, 1]) * ig2
                            + U1[a, 2] * (c[2] * U1[b, 0] + c[0] * U1[b, 2]) * ig3)
    # ---- rescaling of the old Jacobians, eq. (15): J^k_i ~= Q J^{k-1}_i, Q = V^k W (V^{k-1})^T, W of eq. (38):
    #      W_m = (k-1)/k (lambda_1^{k-1} - lambda_m^{k-1}) / (lambda_1^k - lambda_m^k) (u_m^k.u_m^{k-1})(u_1^{k-1}.u_1^k)
    #      full_rotation keeps the signed in-plane block of R instead of its diagonal (exact to first order
    #      when u2, u3 turn in the plane, as they do when lambda_2 ~ lambda_3).
    g0_2 = L0[0] - L0[1]
    g0_3 = L0[0] - L0[2]
    sc = (kf - 1.0) / kf * cos1
    for a in range(3):
        for b in range(3):
            W[a, b] = 0.0
    if full_rotation:
        W[1, 1] = sc * R[1, 1] * g0_2 * ig2
        W[1, 2] = sc * R[2, 1] * g0_3 * ig2
        W[2, 1] = sc * R[1, 2] * g0_2 * ig3
        W[2, 2] = sc * R[2, 2] * g0_3 * ig3
    else:
        W[1, 1] = sc * R[1, 1] * g0_2 * ig2
        W[2, 2] = sc * R[2, 2] * g0_3 * ig3
    for a in range(3):
        for b in range(3):
            Q[a, b] = (U1[a, 1] * (W[1, 1] * U0[b, 1] + W[1, 2] * U0[b, 2])
                       + U1[a, 2] * (W[2, 1] * U0[b, 1] + W[2, 2] * U0[b, 2]))
            Snn[a, b] = cov6[a, b]
            Snq[a, b] = cov6[a, 3 + b]
            Sqq[a, b] = cov6[3 + a, 3 + b]
    km1 = kf - 1.0
    # eq. (18)/(20): Sigma_nn = Q Snn Q^T + J_new S_p J_new^T ; Sigma_nq = (k-1)/k Q Snq + J_new S_p / k
    _mm(Q, Snn, X1)
    _mmt(X1, Q, X2)  # Q Snn Q^T
    _mm(Jn, cov_p, X1)  # J_new S_p
    _mmt(X1, Jn, W)  # J_new S_p J_new^T   (W reused)
    for a in range(3):
        for b in range(3):
            cov6[a, b] = X2[a, b] + W[a, b]
            cov6[a, 3 + b] = X1[a, b] / kf
    _mm(Q, Snq, X2)  # Q Snq
    for a in range(3):
        for b in range(3):
            cov6[a, 3 + b] += (km1 / kf) * X2[a, b]
    if increment_terms:
        # second term of eq. (14) for the old points, the same for all i < k: T = -J_new / (k-1);
        # sum_i J^{k-1}_i S_i = (k-1) Sigma_nq and sum_i S_i = (k-1)^2 Sigma_qq give, in closed form,
        # Sigma_nn += (k-1) (Q Snq T^T + T Snq^T Q^T) + (k-1)^2 T Sqq T^T ; Sigma_nq += (k-1)^2/k T Sqq
        for a in range(3):
            for b in range(3):
                T[a, b] = -Jn[a, b] / km1
        _mmt(X2, T, X1)  # Q Snq T^T
        _mm(T, Sqq, W)  # T Sqq
        _mmt(W, T, Q)  # T Sqq T^T  (Q reused)
        for a in range(3):
            for b in range(3):
                cov6[a, b] += km1 * (X1[a, b] + X1[b, a]) + km1 * km1 * Q[a, b]
                cov6[a, 3 + b] += (km1 * km1 / kf) * W[a, b]
    f = (km1 / kf) ** 2
    for a in range(3):
        for b in range(3):
            cov6[3 + b, a] = cov6[a, 3 + b]
            cov6[3 + a, 3 + b] = f * Sqq[a, b] + cov_p[a, b] / k2  # eqs. (19), (20)
    for a in range(3):
        for b in range(a + 1, 3):
            m_ = 0.5 * (cov6[a, b] + cov6[b, a])
            cov6[a, b] = m_
            cov6[b, a] = m_
    # ---- eigenvalues, eq. (17) with the new-point Jacobian of eq. (12) (signed):
    #      J_lambda_j = (k-1) / (k^2 cos theta_j) [ (Delta.u_j^{k-1}) u_j^k + (Delta.u_j^k) u_j^{k-1} ]
    for j in range(3):
        cj = R[j, j]
        if abs(cj) > 0.5:
            for a in range(3):
                jl[a] = s / cj * (c0[j] * U1[a, j] + c[j] * U0[a, j])
        else:  # u_j swapped within a (near-)degenerate pair: the v-constant derivation of (12) breaks down;
            for a in range(3):  # use its limit u^{k-1} = u^k
                jl[a] = 2.0 * s * c[j] * U1[a, j]
        v = 0.0
        for a in range(3):
            v += jl[a] * (cov_p[a, 0] * jl[0] + cov_p[a, 1] * jl[1] + cov_p[a, 2] * jl[2])
        eigvar[j] = f * eigvar[j] + v  # eq. (17)
    return True


@njit(cache=True, nogil=True)
def plane_lufa_step_nb(k, center, A, evals, evecs, cov6, eigvar, p, cov_p, lambda_threshold, normal_threshold,
                       rotation_threshold=ROT_MAX):
    """One LUFA step in place for the k-th point p (k = count after adding p) with covariance cov_p.

    Always applies Welford (eqs. (6), (8)) and the eigen-decomposition (signs continuous). Returns False,
    leaving cov6/eigvar untouched, when the increment test trips (|second term of eq. (14)| summed over
    m = 2, 3 > normal_threshold, or |second term of eq. (9)| for lambda_1 > lambda_threshold): the caller
    must then recompute rigorously. Otherwise updates cov6 (eqs. (15), (16), (18)-(20)) and eigvar
    (eqs. (12), (17)) and returns True. Also refuses (False) a step whose eigenbasis turned by more than
    asin(rotation_threshold) (optional argument, default ROT_MAX; 1.0 disables it).
    """
    return _lufa_step(k, center, A, evals, evecs, cov6, eigvar, p, cov_p, lambda_threshold, normal_threshold,
                      True, True, rotation_threshold)


# ---------------------------------------------------------------------------------------------------
# update policy (§VI-C): the one implementation, run by the voxel map per voxel and by IncrementalPlane
# ---------------------------------------------------------------------------------------------------
PlaneStates = collections.namedtuple("PlaneStates", ("count", "center", "A", "evals", "evecs", "cov6", "eigvar",
                                                     "mom", "pending", "lufa_run"))
PlaneStates.__doc__ = """Per-plane state arrays (row i = plane i), a struct numba reads by field name:
count (P,) int64 points k; center (P, 3); A (P, 3, 3); evals (P, 3); evecs (P, 3, 3); cov6 (P, 6, 6) over [n; q];
eigvar (P, 3); mom (P, MOM_SIZE) moments of the points about the plane's origin; pending (P,) int64 points not yet
in the statistics; lufa_run (P,) int64 LUFA steps since the last rigorous recompute."""

_PLANE_FIELDS = {  # field: (trailing shape, dtype)
    "count": ((), np.int64), "center": ((3,), np.float64), "A": ((3, 3), np.float64),
    "evals": ((3,), np.float64), "evecs": ((3, 3), np.float64), "cov6": ((6, 6), np.float64),
    "eigvar": ((3,), np.float64), "mom": ((MOM_SIZE,), np.float64), "pending": ((), np.int64),
    "lufa_run": ((), np.int64)}


def new_plane_states(capacity, old=None):
    """Zeroed PlaneStates for `capacity` planes; the rows of `old` (if given) copied in front."""
    out = {}
    for name in PlaneStates._fields:
        shape, dtype = _PLANE_FIELDS[name]
        a = np.zeros((capacity,) + shape, dtype=dtype)
        if old is not None:
            src = getattr(old, name)
            a[:src.shape[0]] = src
        out[name] = a
    return PlaneStates(**out)


# actions of `plane_policy_nb`
POLICY_WAIT = 0  # the point waits in the moments for the next rigorous recompute
POLICY_LUFA = 1  # one LUFA step (`plane_lufa_step_nb`); a refused step (increment test) makes a recompute due
POLICY_RECOMPUTE = 2  # rigorous recompute due: k <= n_min / rigorous-only (more than `refit` pending), k = n_max,
#                       or statistics that lack earlier points
POLICY_CTN = 3  # rigorous recompute forced after n_ctn consecutive LUFA steps (error accumulation bound)


@njit(cache=True, nogil=True, inline="always")
def plane_policy_nb(k, pending, lufa_run, rigorous_only, n_min, n_ctn, n_max, refit):
    """The §VI-C update policy: what the k-th point of a fitted plane does (POLICY_*), given the points pending
    (not yet in the statistics, this one included) and the LUFA steps since the last rigorous recompute.

    k = n_max -> RECOMPUTE (the last one; the plane is then frozen); k <= n_min or rigorous_only -> RECOMPUTE once
    more than `refit` points are pending, else WAIT; earlier points pending -> RECOMPUTE; lufa_run >= n_ctn -> CTN;
    otherwise LUFA. On LUFA the caller resets pending and runs `plane_lufa_step_nb`, which may refuse (increment
    test): then, as on RECOMPUTE / CTN, a rigorous recompute from the moments is due (`plane_recompute_nb`, at once
    or at the end of the batch; until then the plane's later points only go into the moments)."""
    if k >= n_max:
        return POLICY_RECOMPUTE
    if rigorous_only or k <= n_min:
        return POLICY_RECOMPUTE if pending > refit else POLICY_WAIT
    if pending > 1:
        return POLICY_RECOMPUTE
    if lufa_run >= n_ctn:
        return POLICY_CTN
    return POLICY_LUFA


@njit(cache=True, nogil=True)
def plane_recompute_nb(P, i, origins, ws):
    """Rigorous recompute of plane i of P (P.count[i] >= 3) from its moments about origins[i] (eqs. (1), (11), (13),
    `plane_apply_rigorous_moments_nb`, eigenvector signs continuous); pending and lufa_run reset. ws: (MOM_WS,)."""
    plane_apply_rigorous_moments_nb(P.mom[i], P.count[i], origins[i], P.center[i], P.A[i], P.evals[i], P.evecs[i],
                                    P.cov6[i], P.eigvar[i], ws)
    P.pending[i] = 0
    P.lufa_run[i] = 0


STATUS_FROZEN = 0  # point ignored: plane already holds n_max points
STATUS_LUFA = 1  # covariance updated by LUFA
STATUS_RIGOROUS = 2  # the point is in the next rigorous recompute


@njit(cache=True, nogil=True)
def plane_add_batch_nb(P, i, origins, points, covs, n_min, n_ctn, n_max, lambda_threshold, normal_threshold,
                       rotation_threshold, status):
    """Add points (M, 3) with covariances (M, 3, 3) to plane i of P in order by the §VI-C policy (`plane_policy_nb`,
    a recompute after every point below n_min), O(1) per point, moments about origins[i]; status (M,) out
    (STATUS_*). A plane holding n_max points ignores further points. Returns True when a rigorous recompute is due
    (`plane_recompute_nb`, once, after the batch)."""
    count, pending, lufa_run, mom = P.count, P.pending, P.lufa_run, P.mom
    due = False
    for j in range(points.shape[0]):
        if count[i] >= n_max:
            status[j] = STATUS_FROZEN
            continue
        count[i] += 1
        plane_moments_add_nb(mom, i, points[j, 0] - origins[i, 0], points[j, 1] - origins[i, 1],
                             points[j, 2] - origins[i, 2], covs[j, 0, 0], 0.5 * (covs[j, 0, 1] + covs[j, 1, 0]),
                             0.5 * (covs[j, 0, 2] + covs[j, 2, 0]), covs[j, 1, 1],
                             0.5 * (covs[j, 1, 2] + covs[j, 2, 1]), covs[j, 2, 2])
        status[j] = STATUS_RIGOROUS
        if due:
            continue
        pending[i] += 1
        act = plane_policy_nb(count[i], pending[i], lufa_run[i], False, n_min, n_ctn, n_max, 0)
        if act == POLICY_LUFA:
            pending[i] = 0
            if plane_lufa_step_nb(count[i], P.center[i], P.A[i], P.evals[i], P.evecs[i], P.cov6[i], P.eigvar[i],
                                  points[j], covs[j], lambda_threshold, normal_threshold, rotation_threshold):
                lufa_run[i] += 1
                status[j] = STATUS_LUFA
                continue
        due = True
    return due


# ---------------------------------------------------------------------------------------------------
# public Python API
# ---------------------------------------------------------------------------------------------------
def rigorous_plane_covariance(points, covs):
    """(normal, center, eigenvalues asc, cov (6, 6) over [normal; center], eigenvalue_var (3,)) by eqs. (11), (13).

    points (n, 3), covs (n, 3, 3); O(n). The normal is the eigenvector of the smallest eigenvalue, with
    the sign returned by the eigen-solver (the n-q blocks of cov follow that sign).
    """
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    cv = np.ascontiguousarray(np.asarray(covs, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
        raise ValueError(f"points must be (n >= 3, 3), got {pts.shape}")
    if cv.shape != (pts.shape[0], 3, 3):
        raise ValueError(f"covs must be ({pts.shape[0]}, 3, 3), got {cv.shape}")
    center, _A, evals, evecs, cov6, eigvar = plane_rigorous_nb(pts, cv)
    return evecs[:, 0].copy(), center, evals, cov6, eigvar


class IncrementalPlane:
    """One plane, updated point by point by the voxel map's §VI-C policy: the same `plane_policy_nb` (rigorous while
    count <= n_min, after n_ctn consecutive LUFA steps, when the increment test trips and at n_max; LUFA otherwise),
    the same LUFA step (`plane_lufa_step_nb`: Welford and eqs. (12), (14)-(20) with its increment tests) and the
    same rigorous recompute from moments in O(1) (`plane_recompute_nb`, moments about the first point) as each voxel
    of `voxel_map.VoxelMap`; frozen at n_max. Each batch's recompute (if any) runs
    once at its end, as the map's does once per scan.

    Attributes: count, center, A, eigenvalues, normal, evecs, cov (6x6 over [n; q]), eigenvalue_var,
    rigorous_updates, lufa_updates, ignored (points refused once frozen).
    """

    def __init__(self, n_min=200, n_ctn=100, n_max=1000, lambda_threshold=1e-3, normal_threshold=1e-3,
                 rotation_threshold=ROT_MAX):
        if not (0 < n_min < n_max) or n_ctn < 1:
            raise ValueError(f"need 0 < n_min < n_max and n_ctn >= 1 (got {n_min}, {n_max}, {n_ctn})")
        self.n_min, self.n_ctn, self.n_max = int(n_min), int(n_ctn), int(n_max)
        self.lambda_threshold, self.normal_threshold = float(lambda_threshold), float(normal_threshold)
        self.rotation_threshold = float(rotation_threshold)
        self._P = new_plane_states(1)
        self._origin = None  # (1, 3): the first point, origin of the moments
        self._ws = np.zeros(MOM_WS)
        self._pts = np.zeros((self.n_max, 3))
        self._covs = np.zeros((self.n_max, 3, 3))
        self.rigorous_updates = 0
        self.lufa_updates = 0
        self.ignored = 0
        self.last_status = None

    # state views
    count = property(lambda self: int(self._P.count[0]))
    center = property(lambda self: self._P.center[0])
    A = property(lambda self: self._P.A[0])  # normalised covariance (1/n) sum (p - q)(p - q)^T, eq. (1)
    eigenvalues = property(lambda self: self._P.evals[0])
    evecs = property(lambda self: self._P.evecs[0])
    normal = property(lambda self: self._P.evecs[0][:, 0])
    cov = property(lambda self: self._P.cov6[0])
    eigenvalue_var = property(lambda self: self._P.eigvar[0])
    frozen = property(lambda self: self.count >= self.n_max)

    def add(self, point, cov):
        """Add one point (3,) with covariance (3, 3). Returns 'lufa', 'rigorous' or 'frozen'."""
        st = self.add_batch(np.asarray(point, dtype=np.float64).reshape(1, 3),
                            np.asarray(cov, dtype=np.float64).reshape(1, 3, 3))
        return st[0]

    def add_batch(self, points, covs):
        """Add many points; the rigorous recompute (if any) runs once at the end. Returns statuses."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        cv = np.ascontiguousarray(np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3))
        if cv.shape[0] != pts.shape[0]:
            raise ValueError("points and covs differ in length")
        if not np.all(np.isfinite(pts)) or not np.all(np.isfinite(cv)):
            raise ValueError("non-finite point or covariance")
        m = pts.shape[0]
        if self._origin is None and m:
            self._origin = pts[:1].copy()
        k0 = self.count
        status = np.zeros(m, np.int64)
        due = m > 0 and plane_add_batch_nb(self._P, 0, self._origin, pts, cv, self.n_min, self.n_ctn, self.n_max,
                                           self.lambda_threshold, self.normal_threshold, self.rotation_threshold,
                                           status)
        taken = status != STATUS_FROZEN
        nt = int(taken.sum())
        self.ignored += m - nt
        self._pts[k0:k0 + nt] = pts[taken]
        self._covs[k0:k0 + nt] = cv[taken]
        self.lufa_updates += int((status == STATUS_LUFA).sum())
        if due and self.count >= 3:
            plane_recompute_nb(self._P, 0, self._origin, self._ws)
            self.rigorous_updates += 1
        names = np.array(["frozen", "lufa", "rigorous"])
        self.last_status = names[status]
        return self.last_status

    def points(self):
        """The stored points (count, 3) and covariances (count, 3, 3)."""
        return self._pts[:self.count], self._covs[:self.count]
