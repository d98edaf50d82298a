"""LUFA (paper §V-B): the O(1) per-point update of a plane's uncertainty, eqs. (12), (14)-(20), with the increment
tests of eqs. (9), (14) and an eigenbasis-rotation guard, on the plane state of `plane_rigorous`."""
import numpy as np
from numba import njit

from loglio2_ros.core.plane_rigorous import _eigen_ws_nb, _inv_gap, _welford_into

# Eigenbasis rotation guard (dimensionless): eqs. (10), (15), (17) assume theta_j ~ 0 between steps. When
# lambda_2 ~ lambda_3 the in-plane eigenvectors can turn by a large angle per added point, and the eigenvalue
# variances of eq. (17) drift in proportion to that angle; a LUFA step whose eigenbasis turned by more than
# asin(ROT_MAX) is refused (rigorous instead). 1.0 disables the guard (the paper's plain LUFA).
ROT_MAX = 0.03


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
    """`plane_lufa_step_nb` with its switches (full_rotation: the signed in-plane block of eq. (15)'s rotation;
    increment_terms: eq. (14)'s second term for the old points). Kept as one kernel (about 130 lines): the step's
    temporaries live in one scratch allocation and its stages share them."""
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
