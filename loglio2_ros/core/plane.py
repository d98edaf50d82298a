"""The plane-update policy of the map (paper §VI-C) and the public plane API.

One implementation of the policy, run by every voxel of `voxel_map.VoxelMap` and by `IncrementalPlane`: Welford
always; the rigorous recompute from moments (`plane_rigorous`, eqs. (11), (13), exact and O(1)) below n_min,
after n_ctn consecutive LUFA steps, when LUFA's increment test trips and at n_max; LUFA (`plane_lufa`,
eqs. (12), (14)-(20)) otherwise. `rigorous_plane_covariance` is the O(n) rigorous form of a point set.
"""
import collections

import numpy as np
from numba import njit

from loglio2_ros.core.plane_lufa import ROT_MAX, plane_lufa_step_nb
from loglio2_ros.core.plane_rigorous import (MOM_SIZE, MOM_WS, plane_apply_rigorous_moments_nb, plane_moments_add_nb,
                                             plane_rigorous_nb)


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
