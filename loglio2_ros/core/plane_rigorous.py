"""Plane statistics and their rigorous uncertainty (paper §V): centre and scatter (eq. (1)), Welford (eqs. (6)-(8)),
the eigen-decomposition, and the BALM / VoxelMap propagation of the point covariances to the eigenvalues (eq. (11))
and to [normal; centre] (eq. (13)), both as the O(n) traversal of the points and evaluated exactly in O(1) from
five moments of the points (`plane_apply_rigorous_moments_nb`).

State of one plane (held by the caller in arrays, so the voxel map can keep many in numba):
    count k, center (3,), A (3, 3) normalised covariance, evals (3,) ascending, evecs (3, 3) columns
    [u1 = normal, u2, u3], cov6 (6, 6) over [n; q], eigvar (3,) variances of the eigenvalues.
The sign of u1 matters for cov6 (the n-q blocks change sign with it): flip both with `plane_flip_normal_nb`.
"""
import numpy as np
from numba import njit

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
    """Eigen-decomposition of the symmetric A in place (eq. (2)): evals ascending, evecs columns.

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

    Allocation-free: every accumulator and per-point temporary is a scalar (kept in registers)."""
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
# line, to rounding) it is not negligible (`moments_reliable`). No plane is determined by such points: the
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
