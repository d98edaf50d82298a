"""Iterated error-state Kalman filter on the manifold (paper §VI-B, eqs. (21)-(23); FAST-LIO2 / IKFoM form).

State, eq. (21): x = (R, p, v, b_g, b_a, g) -- IMU orientation, position and velocity in the world
(`camera_init`), gyroscope and accelerometer biases, gravity in the world.

Error state (18, fixed order, the rest of the package relies on it)::

    p 0:3 | theta 3:6 | v 6:9 | b_g 9:12 | b_a 12:15 | g 15:18

- Rotation uses the *right* perturbation ``R <- R Exp(dtheta)`` (dtheta in the body frame); every other
  block is additive. ``P[0:6, 0:6]`` is therefore the pose covariance in [x y z rx ry rz] order, with the
  rotation part expressed in the body frame (``R P_theta R^T`` gives it in world axes).
- Gravity is carried as a plain R^3 vector (3 DoF, not S^2). Its magnitude is fixed by the initialiser;
  it has no process noise and a small prior variance, and the lidar measurements never touch it directly,
  so it only moves through its (small) correlations. It is not re-normalised after an update (that would
  make the filter inconsistent).

Measurement convention (for the pipeline that builds ``measure_fn``), for a point j with body-frame
coordinates p_b, world point p_w = R p_b + p, and a plane (unit normal n, point q on it)::

    h_j(x)  = n^T p_w - n^T q                      signed point-to-plane distance, eq. (22)
    z_j     = -h_j(x)                              residual passed to the filter
    H_j     = d h_j(x [+] delta) / d[delta_p, delta_theta]
            = [ n^T ,  ([p_b]x R^T n)^T ]          (1 x 6), see `point_to_plane_jacobian`
    r_inv_j = 1 / sigma_j^2                        inverse variance of h_j, eq. (23)

so that h_j(x [+] delta) ~= -z_j + H_j delta and the update solves H delta ~= z.

Degeneracy: `iterated_update` reports the eigenvalues of the 6x6 information H^T R^-1 H and flags a weak
position block; by default it also leaves directions with almost no information to the prior
(`suppress_ratio`), so P keeps a large variance there instead of trusting a weak, biased constraint.
"""
import logging
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Optional

import numpy as np
from numba import njit

from loglio2_ros.core import so3

log = logging.getLogger(__name__)

DIM = 18
GRAVITY = 9.81
# with rows aligned with a weak direction, that direction is frozen only if it has (lever-arm normalised) less
# than this fraction of the strongest information: the aligned rows' information is used, however small
ALIGNED_FREE_RATIO = 1e-7
# hysteresis of the weak-axis decision: a translation-type direction along an axis the previous update found weak
# stays weak until its (lever-arm normalised) information exceeds this many times the ratio that made it weak (an
# information just above the threshold while driving into a tunnel must not hand the axis to the plain update).
# An axis whose information stays between 1x and 3x the ratio is held for as long as that lasts (its P grows under
# the freeze until the geometry constrains it); the pipeline keeps the hold through skipped updates.
WEAK_HOLD_FACTOR = 3.0
P_SL = slice(0, 3)
THETA_SL = slice(3, 6)
V_SL = slice(6, 9)
BG_SL = slice(9, 12)
BA_SL = slice(12, 15)
G_SL = slice(15, 18)


def _vec3(x, name):
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"State.{name} must have 3 entries, got shape {np.shape(x)}")
    return a.copy()


@dataclass
class State:
    """Filter state of eq. (21). Arrays are float64; `R` is a 3x3 rotation (world <- body/IMU)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ba: np.ndarray = field(default_factory=lambda: np.zeros(3))
    g: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY]))

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"State.R must be 3x3, got shape {R.shape}")
        self.R = R.copy()
        for name in ("p", "v", "bg", "ba", "g"):
            setattr(self, name, _vec3(getattr(self, name), name))

    def copy(self) -> "State":
        return State(self.R, self.p, self.v, self.bg, self.ba, self.g)

    def boxplus(self, dx) -> "State":
        """x [+] dx with the error order p, theta, v, b_g, b_a, g (right perturbation on R)."""
        dx = np.asarray(dx, dtype=np.float64)
        if dx.shape != (DIM,):
            raise ValueError(f"boxplus needs an ({DIM},) error vector, got {dx.shape}")
        return State(self.R @ so3.exp(np.ascontiguousarray(dx[THETA_SL])), self.p + dx[P_SL],
                     self.v + dx[V_SL], self.bg + dx[BG_SL], self.ba + dx[BA_SL], self.g + dx[G_SL])

    def boxminus(self, other: "State") -> np.ndarray:
        """self [-] other: the error dx with other [+] dx == self."""
        dx = np.empty(DIM)
        dx[P_SL] = self.p - other.p
        dx[THETA_SL] = so3.log(np.ascontiguousarray(other.R.T @ self.R))
        dx[V_SL] = self.v - other.v
        dx[BG_SL] = self.bg - other.bg
        dx[BA_SL] = self.ba - other.ba
        dx[G_SL] = self.g - other.g
        return dx

    def is_finite(self) -> bool:
        return all(np.isfinite(a).all() for a in (self.R, self.p, self.v, self.bg, self.ba, self.g))


# ---------------------------------------------------------------------------------------------------------
# point-to-plane measurement helpers (the pipeline builds measure_fn from these)

@njit(cache=True, nogil=True)
def _p2p_jacobian_nb(R, points_body, normals):
    m = points_body.shape[0]
    H = np.empty((m, 6))
    for j in range(m):
        n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
        # u = R^T n
        u0 = R[0, 0] * n0 + R[1, 0] * n1 + R[2, 0] * n2
        u1 = R[0, 1] * n0 + R[1, 1] * n1 + R[2, 1] * n2
        u2 = R[0, 2] * n0 + R[1, 2] * n1 + R[2, 2] * n2
        b0, b1, b2 = points_body[j, 0], points_body[j, 1], points_body[j, 2]
        H[j, 0] = n0
        H[j, 1] = n1
        H[j, 2] = n2
        # [p_b]x R^T n = p_b x u
        H[j, 3] = b1 * u2 - b2 * u1
        H[j, 4] = b2 * u0 - b0 * u2
        H[j, 5] = b0 * u1 - b1 * u0
    return H


def _f64c(a, shape_tail, name):
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (m, {', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


def point_to_plane_jacobian(R, points_body, normals) -> np.ndarray:
    """H (m, 6) = d(n^T p_w)/d[delta_p, delta_theta] with p_w = R p_b + p and R <- R Exp(delta_theta).

    Rows are [n^T, ([p_b]x R^T n)^T] (p does not enter H). Pair H with the residual z = -(n^T p_w - n^T q) of
    the association (module docstring); the tests compute that residual independently.
    """
    R = np.ascontiguousarray(R, dtype=np.float64).reshape(3, 3)
    return _p2p_jacobian_nb(R, _f64c(points_body, (3,), "points_body"), _f64c(normals, (3,), "normals"))


# ---------------------------------------------------------------------------------------------------------
# iterated update

class Measurement(NamedTuple):
    """What ``measure_fn(x)`` returns at one iterate x: the rows of eq. (22) with the weights of eq. (23).

    H (m, 6) over [p, theta], z (m,) = -h(x), r_inv (m,) = 1 / sigma^2; aligned (m,) bool, optional: rows the
    caller chose for facing a weak axis (see `iterated_update`); extra: anything the caller's association
    produced and wants back (the update returns the last Measurement in info['measurement']; not read here).
    """

    H: np.ndarray
    z: np.ndarray
    r_inv: np.ndarray
    aligned: Optional[np.ndarray] = None
    extra: Any = None


def _checked_measurement(out):
    if not isinstance(out, Measurement):
        raise TypeError(f"measure_fn must return an ieskf.Measurement, got {type(out).__name__}")
    H, z, r_inv, aligned = out.H, out.z, out.r_inv, out.aligned
    H = np.asarray(H, dtype=np.float64)
    if H.size == 0:
        H = np.empty((0, 6))
    elif H.ndim != 2 or H.shape[1] != 6:
        raise ValueError(f"measure_fn must return H of shape (m, 6) over [p, theta], got {H.shape}")
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    r_inv = np.asarray(r_inv, dtype=np.float64).reshape(-1)
    if not (H.shape[0] == z.shape[0] == r_inv.shape[0]):
        raise ValueError(f"measure_fn returned inconsistent sizes: H {H.shape}, z {z.shape}, r_inv {r_inv.shape}")
    ok = np.isfinite(z) & np.isfinite(r_inv) & (r_inv > 0) & np.isfinite(H).all(axis=1)
    if aligned is not None:
        aligned = np.asarray(aligned, dtype=bool).reshape(-1)
        if aligned.shape[0] != z.shape[0]:
            raise ValueError(f"measure_fn returned {aligned.shape[0]} aligned flags for {z.shape[0]} rows")
    n_bad = int(z.shape[0] - np.count_nonzero(ok))
    if n_bad:
        H, z, r_inv = H[ok], z[ok], r_inv[ok]
        aligned = None if aligned is None else aligned[ok]
    return H, z, r_inv, n_bad, aligned


def _eigs(A):
    return {"full": np.linalg.eigvalsh(A), "pos": np.linalg.eigvalsh(A[:3, :3]),
            "rot": np.linalg.eigvalsh(A[3:6, 3:6])}


def _is_degenerate(eigs, ratio):
    e = eigs
    return bool(e[0] <= ratio * max(e[-1], 1e-300))


def _lever_scale(A):
    """d (6,) with At = D A D comparable across [p, theta]: rotation scaled by 1/L, L = sqrt(tr A_rr / tr A_pp)."""
    tp = np.trace(A[:3, :3])
    tr = np.trace(A[3:6, 3:6])
    L = np.sqrt(tr / tp) if tp > 0 and tr > 0 else 1.0
    return np.r_[np.ones(3), np.full(3, 1.0 / L)]


def _weak_subspace(A, ratio, hold_axes=None, hold_factor=WEAK_HOLD_FACTOR):
    """The weak directions of a 6x6 information A over [p, theta], shared by the suppression, the frozen basis
    and the reported weak axes: d = `_lever_scale(A)`, (lam ascending, V) = eig(D A D), and
    weak = lam <= ratio x the largest (the largest floored at 1e-300 so a zero A makes every direction weak).

    hold_axes (k, 3) unit world axes found weak before (hysteresis): an eigenvector whose translation part lies
    along one of them, (a . V_p)^2 >= 1/2 (the translation-type test of `_frozen_basis`; the p block is not
    scaled), is also weak while lam <= hold_factor x ratio x the largest.
    -> (d (6,), lam (6,), V (6, 6) columns, weak (6,) bool)."""
    d = _lever_scale(A)
    lam, V = np.linalg.eigh(A * d[:, None] * d[None, :])
    top = max(lam[-1], 1e-300)
    weak = lam <= ratio * top
    if hold_axes is not None and len(hold_axes):
        held = (np.asarray(hold_axes, dtype=np.float64).reshape(-1, 3) @ V[:3, :]) ** 2  # (k, 6)
        weak |= (lam <= hold_factor * ratio * top) & (held.max(axis=0) >= 0.5)
    return d, lam, V, weak


def _suppress_weak_directions(A, b, ratio, H=None, z=None, r_inv=None, keep=None, A_ref=None, hold_axes=None):
    """Degeneracy-aware information: along weak directions only the kept rows keep their information.

    The 6x6 information mixes 1/m^2 and 1/rad^2; it is first scaled by the RMS lever arm (`_lever_scale`) so
    the eigenvalues are comparable. Weak directions W: eigenvalues below `ratio` x the largest. Without `keep`
    W is removed altogether (plain "solution remapping").

    keep (m,) bool, given with H, z, r_inv: the rows that keep their information along W (the caller knows
    them, e.g. points selected for their normal along the weak axis and associated with a plane facing it); the
    others keep theirs in every direction but W. A_ref, given: W are the weak directions of A_ref instead of A
    (the information without the kept rows, which would otherwise hide the weakness they are there to cure).
    hold_axes: see `_weak_subspace`.

    -> (A', b', number of weak directions, number of rows that kept their information along W).
    """
    Aw = A if A_ref is None else A_ref
    d, lam, V, weak = _weak_subspace(Aw, ratio, hold_axes)
    n_weak = int(np.count_nonzero(weak))
    if n_weak == 0:
        return A, b, 0, 0
    W = V[:, weak]
    if keep is None or H is None:
        Vk = V[:, ~weak]
        At_k = (Vk * lam[~weak]) @ Vk.T
        bt_k = Vk @ (Vk.T @ (d * b))
        return At_k / d[:, None] / d[None, :], bt_k / d, n_weak, 0
    Ht = H * d[None, :]
    S = Ht @ W  # (m, k): each row's component in the weak subspace
    graz = ~np.asarray(keep, dtype=bool)
    Ht[graz] -= S[graz] @ W.T  # drop only the weak-subspace part of the grazing rows
    At_k = Ht.T @ (r_inv[:, None] * Ht)
    bt_k = Ht.T @ (r_inv * z)
    return At_k / d[:, None] / d[None, :], bt_k / d, n_weak, int(graz.shape[0] - np.count_nonzero(graz))


def weak_position_axes(A, ratio, hold_axes=None):
    """Unit world axes (k, 3) of the translation-type weak directions of a 6x6 information A over [p, theta]
    (lever-arm normalised eigenvalues below `ratio` x the largest, translation part |W_p|^2 >= 1/2), as
    `_frozen_basis` classifies them; (0, 3) when there is none. hold_axes: axes found weak before, held up to
    WEAK_HOLD_FACTOR x ratio (`_weak_subspace`)."""
    A = np.asarray(A, dtype=np.float64)
    if not np.isfinite(A).all() or np.trace(A) <= 0:
        return np.zeros((0, 3))
    _, _, V, weak = _weak_subspace(A, ratio, hold_axes)
    if not weak.any():
        return np.zeros((0, 3))
    U, sv, _ = np.linalg.svd(V[:3, weak], full_matrices=False)
    return np.ascontiguousarray(U[:, sv ** 2 >= 0.5].T)


def _frozen_basis(A, ratio, R, hold_axes=None):
    """N (18, k), orthonormal: the error-state components left exactly at the prediction (Schmidt/"consider" update).

    The weak directions W of the lever-arm-normalised 6x6 information (as in `_suppress_weak_directions`) are
    classified by their dominant part. A translation-type weak direction (|W_p|^2 >= 1/2) with unit world
    axis a freezes p, v along a and b_a along R^T a (the accelerometer bias that integrates into a); a
    rotation-type one with unit body axis c freezes theta and b_g along c. Removing W from A alone is not
    enough: the strong directions left in A still hold a small component along the weak axis (W is not
    exactly block-aligned), and with the large prior variance along the axis the update
    resolves mm residuals of those strong combinations by moving p (and v through Cov(p, v)) by decimetres.
    """
    _, _, V, weak = _weak_subspace(A, ratio, hold_axes)
    if not weak.any():
        return np.zeros((DIM, 0))
    W = V[:, weak]
    cols = []
    for blk, targets in ((slice(0, 3), ((P_SL, None), (V_SL, None), (BA_SL, R.T))),
                         (slice(3, 6), ((THETA_SL, None), (BG_SL, None)))):
        U, sv, _ = np.linalg.svd(W[blk], full_matrices=False)
        keep = sv ** 2 >= 0.5 if blk.start == 0 else sv ** 2 > 0.5
        for a in U[:, keep].T:
            for sl, rot in targets:
                c = np.zeros(DIM)
                c[sl] = a if rot is None else rot @ a
                cols.append(c)
    return np.array(cols).T if cols else np.zeros((DIM, 0))


def iterated_update(state: State, P: np.ndarray, measure_fn, max_iter: int = 4, eps: float = 1e-3,
                    min_effective: int = 5, degenerate_ratio: float = 1e-2, suppress_ratio: float = 1e-2,
                    min_aligned: int = 3, hold_axes=None):
    """IKFoM/FAST-LIO2 iterated update (MAP of eq. (23)); returns (state, P, info). One function of ~100 lines of
    code: the iterations, the degeneracy handling and the final covariance share the last linearisation.

    P is the propagated (prior) covariance of `state`. Each iteration calls ``measure_fn(x) -> Measurement`` at
    the current iterate (re-association belongs inside it), then with dx = x [-] x_prop and
    J = diag(I, J_r(dx_theta), I..) (the prior expressed in the tangent space of the iterate, P_J = J P J^T)::

        K     = (H^T R^-1 H + P_J^-1)^-1 H^T R^-1
        delta = K z + (K H - I) J dx,        x <- x [+] delta

    H touches only [p, theta], so everything is done with the 6x6 A = H^T R^-1 H (no m x m, no P^-1):
    K H = P_J[:, :6] (I + A P_J[:6,:6])^-1 A. Converged when every |delta_i| < eps. Final covariance
    P = T (I - K H) P_J T^T with T = diag(I, J_r(delta_theta), I..) moving it to the tangent at the returned
    state. Rows with non-finite H/z/r_inv or r_inv <= 0 are dropped (info['n_invalid']).

    info: iterations, converged, effective (m of the last used linearisation), skipped, n_invalid,
    hessian_eigs {'full': 6, 'pos': 3, 'rot': 3} (ascending eigenvalues of A and of its position / rotation
    blocks), degenerate (smallest position eigenvalue <= degenerate_ratio * largest), degenerate_rot (same
    test on the rotation block), delta_norm (last |delta|), measurement (the last Measurement measure_fn
    returned, e.g. for the caller's association results).

    suppress_ratio > 0 (degeneracy-aware update, "solution remapping"): directions of the lever-arm-normalised
    6x6 information below suppress_ratio x its largest eigenvalue are removed from A and b before the gain,
    so the state follows the prediction there and P keeps its prior variance instead of trusting a weak,
    easily biased constraint (a tunnel's axis); info['n_suppressed'] counts them (last iteration). The update is
    then a Schmidt ("consider") update: the error-state components only reachable through the weak directions
    (`_frozen_basis`: p, v along a weak world axis a and b_a along R^T a; theta, b_g along a weak rotation axis)
    get no gain, K' = (I - N N^T) K, so they stay exactly at the prediction even through P's cross-covariances,
    and the covariance is the Joseph form of that gain, P_J - X + N N^T X N N^T with X = K H P_J
    (info['n_frozen']). suppress_ratio=0 gives the plain IKFoM update.

    Aligned rows (degeneracy-aware point selection): Measurement.aligned (m,) bool flags rows the caller chose
    for facing a weak axis (points whose normal lies along it, associated with a plane that does). With at
    least `min_aligned` of them, the weak directions W are those of the information *without* them; the other
    rows lose their W component, the flagged rows keep everything, and only what then still has (lever-arm
    normalised) less than ALIGNED_FREE_RATIO of the strongest information is frozen. Fewer flagged rows: the
    update is the one without flags. info['weak_axes'] (k, 3): world axes of the translation-type weak
    directions of the information without flagged rows (the caller's selection axis for the next scan);
    info['n_aligned_rows']; 'degenerate' is also judged without flagged rows (the geometry is degenerate; the
    flagged rows are the remedy).

    hold_axes (k, 3), optional: the world axes the previous update reported weak (its info['weak_axes']). A
    translation-type direction along one of them stays weak until its information exceeds WEAK_HOLD_FACTOR x
    suppress_ratio x the largest (hysteresis; `_weak_subspace`), for the suppression, the freeze and the weak axes
    reported: a marginal crossing of the threshold does not hand the axis to the plain update, whose weak,
    biased constraint would move it with a P that then understates the error.

    Fewer than `min_effective` rows at the first iteration: nothing is changed (copies of state and P are
    returned, info['skipped'] = True, info['degenerate'] = True). If the rows fall below `min_effective`
    at a later iteration, the iteration stops and the last valid linearisation is used.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (DIM, DIM):
        raise ValueError(f"P must be {DIM}x{DIM}, got {P.shape}")
    if max_iter < 1:
        raise ValueError("max_iter must be >= 1")
    x_prop = state
    x = state.copy()
    info = {"iterations": 0, "converged": False, "effective": 0, "skipped": False, "n_invalid": 0,
            "hessian_eigs": {"full": np.zeros(6), "pos": np.zeros(3), "rot": np.zeros(3)},
            "degenerate": True, "degenerate_rot": True, "delta_norm": 0.0, "n_suppressed": 0,
            "n_aligned": 0, "n_frozen": 0, "n_aligned_rows": 0, "weak_axes": np.zeros((0, 3))}
    last = None
    I6 = np.eye(6)
    for it in range(max_iter):
        out = measure_fn(x)
        info["measurement"] = out
        H, z, r_inv, n_bad, aligned = _checked_measurement(out)
        info["n_invalid"] += n_bad
        m = z.shape[0]
        if m < min_effective:
            if last is None:
                info["effective"] = m
                info["skipped"] = True
                log.debug("no effective points (%d < %d): update skipped", m, min_effective)
                return state.copy(), P.copy(), info
            log.debug("effective points fell to %d at iteration %d: keeping the previous linearisation", m, it)
            break
        dx = x.boxminus(x_prop)
        Jinv = np.eye(DIM)
        Jinv[THETA_SL, THETA_SL] = so3.right_jacobian(np.ascontiguousarray(dx[THETA_SL]))
        P_J = Jinv @ P @ Jinv.T
        mu = Jinv @ dx  # == dx on every block (J_r(v) v = v); kept explicit for the form of the equation
        A = H.T @ (r_inv[:, None] * H)
        b = H.T @ (r_inv * z)
        A_raw = A
        if aligned is not None and aligned.any():
            # degeneracy (and the weak axes reported) of the geometry without the rows aligned with it
            Ha = H[aligned]
            A_raw = A - Ha.T @ (r_inv[aligned, None] * Ha)
        N = None
        if suppress_ratio > 0:
            n_al = 0 if aligned is None else int(np.count_nonzero(aligned))
            if n_al >= min_aligned:
                # rows flagged as aligned with the weak directions keep their information there, the others
                # lose their weak-direction part; only what is then still without information is frozen
                A, b, info["n_suppressed"], info["n_aligned"] = _suppress_weak_directions(
                    A, b, suppress_ratio, H, z, r_inv, keep=aligned, A_ref=A_raw, hold_axes=hold_axes)
                if info["n_suppressed"]:
                    N = _frozen_basis(A, ALIGNED_FREE_RATIO, x_prop.R)
            else:
                N = _frozen_basis(A, suppress_ratio, x_prop.R, hold_axes)
                A, b, info["n_suppressed"], info["n_aligned"] = _suppress_weak_directions(
                    A, b, suppress_ratio, hold_axes=hold_axes)
            if N is not None and N.shape[1] == 0:
                N = None
        Pc = P_J[:, :6]
        S = I6 + A @ Pc[:6, :]
        WA = np.linalg.solve(S, A)  # (I + A P11)^-1 A  (symmetric)
        Wb = np.linalg.solve(S, b)
        if N is not None:
            Pc = Pc - N @ (N.T @ Pc)  # Schmidt gain K' = (I - N N^T) K: no gain into the frozen components
        KH6 = Pc @ WA  # K H = [KH6, 0]
        delta = Pc @ Wb + KH6 @ mu[:6] - mu  # eq. (23): the Gauss-Newton step of the MAP, in Kalman form
        if N is not None:
            # x_prop [+] mu stays on the prediction along N exactly (mu's own N-part comes from an earlier
            # iteration with a slightly different N)
            delta -= N @ (N.T @ (delta + mu))
        if not np.isfinite(delta).all():
            log.warning("iEKF update produced a non-finite increment: update skipped, state kept")
            info.update(skipped=True, effective=m)
            return state.copy(), P.copy(), info
        x = x.boxplus(delta)
        last = (P_J, P_J[:, :6], WA, A_raw, delta, m, N)
        info["n_aligned_rows"] = 0 if aligned is None else int(np.count_nonzero(aligned))
        info["iterations"] = it + 1
        if np.all(np.abs(delta) < eps):
            info["converged"] = True
            break
    P_J, Pc, WA, A, delta, m, N = last
    X = Pc @ WA @ Pc.T
    P_post = P_J - X  # (I - K H) P_J
    if N is not None:
        # Joseph form of the Schmidt gain K' = (I - N N^T) K:
        # (I - K'H) P_J (I - K'H)^T + K' R K'^T = P_J - X + N N^T X N N^T (X = K H P_J), so the frozen
        # block keeps its prior variance and its cross-covariances are those of the optimal update
        NX = N.T @ X @ N
        P_post = P_post + N @ NX @ N.T
    info["n_frozen"] = 0 if N is None else int(N.shape[1])
    T = np.eye(DIM)
    T[THETA_SL, THETA_SL] = so3.right_jacobian(np.ascontiguousarray(delta[THETA_SL]))
    P_post = T @ P_post @ T.T
    P_post = 0.5 * (P_post + P_post.T)
    x.R = so3.project_to_so3(x.R)
    eigs = _eigs(A)
    info.update(effective=m, hessian_eigs=eigs, degenerate=_is_degenerate(eigs["pos"], degenerate_ratio),
                weak_axes=(weak_position_axes(A, suppress_ratio, hold_axes) if suppress_ratio > 0
                           else np.zeros((0, 3))),
                degenerate_rot=_is_degenerate(eigs["rot"], degenerate_ratio),
                delta_norm=float(np.linalg.norm(delta)))
    return x, P_post, info


# ---------------------------------------------------------------------------------------------------------

def implausibility(state: State, max_velocity: float = 50.0, max_acc_bias: float = 2.0,
                   max_gyro_bias: float = 0.5, gravity_tolerance: float = 1.0, P=None):
    """Why a state is physically implausible (a short string), or None when it is fine."""
    if not state.is_finite():
        return "non-finite state"
    if P is not None and not np.isfinite(P).all():
        return "non-finite covariance"
    if abs(np.linalg.det(state.R) - 1.0) > 1e-3:
        return "R is not a rotation"
    sp = float(np.linalg.norm(state.v))
    if sp > max_velocity:
        return f"|v| = {sp:.1f} m/s > {max_velocity:g}"
    ba = float(np.linalg.norm(state.ba))
    if ba > max_acc_bias:
        return f"|b_a| = {ba:.2f} m/s^2 > {max_acc_bias:g}"
    bg = float(np.linalg.norm(state.bg))
    if bg > max_gyro_bias:
        return f"|b_g| = {bg:.3f} rad/s > {max_gyro_bias:g}"
    gn = float(np.linalg.norm(state.g))
    if abs(gn - GRAVITY) > gravity_tolerance:
        return f"|g| = {gn:.2f} m/s^2 is more than {gravity_tolerance:g} from {GRAVITY}"
    return None


# ---------------------------------------------------------------------------------------------------------

def zero_velocity_update(state: State, P: np.ndarray, sigma_v: float):
    """Zero-velocity pseudo-measurement v = 0 (ZUPT) with per-axis standard deviation sigma_v (m/s).

    Linear in the error state (H = [0 0 I 0 0 0] on the v block), so one Kalman step is exact:
    K = P H^T (H P H^T + sigma_v^2 I)^-1, dx = K (0 - v), P = (I - K H) P (I - K H)^T + K R K^T (Joseph form).
    At rest the IMU's own integration error (initial tilt, accelerometer bias) shows up as velocity, and the
    ZUPT hands it, through P's cross-covariances, to g and b_a -- the along-axis part of which no LiDAR
    measurement reaches in a tunnel. -> (state, P).
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (DIM, DIM):
        raise ValueError(f"P must be {DIM}x{DIM}, got {P.shape}")
    if not (sigma_v > 0.0):
        raise ValueError(f"sigma_v must be > 0, got {sigma_v}")
    R = np.eye(3) * sigma_v ** 2
    PHt = P[:, V_SL]  # P H^T
    S = P[V_SL, V_SL] + R
    K = np.linalg.solve(S, PHt.T).T  # (18, 3); S symmetric
    dx = K @ (-state.v)
    IKH = np.eye(DIM)
    IKH[:, V_SL] -= K
    P_post = IKH @ P @ IKH.T + K @ R @ K.T
    P_post = 0.5 * (P_post + P_post.T)
    return state.boxplus(dx), P_post
