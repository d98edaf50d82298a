"""Point-to-plane association in the adaptive voxel map (paper §VI-B, eq. (22); VoxelMap's build_single_residual
with a metric neighbour lookup): per point the most likely plane of its root voxel's subtree, else of the one
neighbouring root its position points to, with the residual and its variance."""
import numpy as np
from numba import njit, prange

from loglio2_ros.core.voxel_map_storage import (F_FITTED, I_MAX_LAYER, P_INPLANE_K, P_SIGMA_NUM, P_VOXEL, PLANE,
                                                SPLIT, pack_key, root_index)


@njit(cache=True, nogil=True, inline="always")
def _best_plane_in_tree(n_state, n_child, p_center, p_evals, p_evecs, p_cov, n_view, n_flags,
                        root, points, covs, i, fp, use_sensor, sensor, stack, av, nv):
    """Best plane of one root's subtree for point i: (node, residual, sigma2, score) or node -1.
    Inlined, and the point by row index: no array views or call boundary per point (atomic reference counts)."""
    sig_num = fp[P_SIGMA_NUM]
    kin = fp[P_INPLANE_K]
    best = -1
    best_r = 0.0
    best_s2 = 0.0
    best_score = -1.0
    top = 0
    stack[top] = root
    top += 1
    while top > 0:
        top -= 1
        nd = stack[top]
        st = n_state[nd]
        if st == SPLIT:
            for ci in range(8):
                ch = n_child[nd, ci]
                if ch >= 0:
                    stack[top] = ch
                    top += 1
            continue
        if st != PLANE or n_flags[nd, F_FITTED] == 0:
            continue
        n0 = p_evecs[nd, 0, 0]
        n1 = p_evecs[nd, 1, 0]
        n2 = p_evecs[nd, 2, 0]
        a0 = points[i, 0] - p_center[nd, 0]
        a1 = points[i, 1] - p_center[nd, 1]
        a2 = points[i, 2] - p_center[nd, 2]
        has_view = n_view[nd, 0] != 0.0 or n_view[nd, 1] != 0.0 or n_view[nd, 2] != 0.0
        if use_sensor and has_view:
            # the oriented normal faces the sensors that saw the plane (check_normal)
            if ((points[i, 0] - sensor[0]) * n0 + (points[i, 1] - sensor[1]) * n1
                    + (points[i, 2] - sensor[2]) * n2 > 0.0):
                continue
        r = n0 * a0 + n1 * a1 + n2 * a2                          # eq. (22)
        d2 = a0 * a0 + a1 * a1 + a2 * a2 - r * r
        lmax = p_evals[nd, 2]
        if d2 > kin * kin * lmax:                                 # in-plane gate 3 sqrt(lambda_max)
            continue
        # sigma^2 = J Sigma_nq J^T + n^T Sigma_p n, J = [(p - q)^T, -n^T] 
        av[0] = a0
        av[1] = a1
        av[2] = a2
        nv[0] = n0
        nv[1] = n1
        nv[2] = n2
        s2 = 0.0
        for u in range(3):
            for w in range(3):
                s2 += (av[u] * p_cov[nd, u, w] * av[w]
                       - 2.0 * av[u] * p_cov[nd, u, 3 + w] * nv[w]
                       + nv[u] * (p_cov[nd, 3 + u, 3 + w] + covs[i, u, w]) * nv[w])
        if not (s2 > 0.0):
            continue
        sig = np.sqrt(s2)
        if abs(r) >= sig_num * sig:                               # 3-sigma gate
            continue
        score = np.exp(-0.5 * r * r / s2) / sig
        if score > best_score:
            best_score = score
            best = nd
            best_r = r
            best_s2 = s2
    return best, best_r, best_s2, best_score


_ASSOC_BLOCK = 256


@njit(cache=True, nogil=True)
def _neighbour_key(points, i, vs, k):
    """Packed key of the one neighbouring root to search: the face nearest to point i among those beyond
    the quarter length of its own root k (modified in place); -1 when the point is in the central part."""
    q = vs / 4.0
    axis = -1
    step = 0
    margin = 1e300
    for a in range(3):
        d = points[i, a] - (k[a] + 0.5) * vs
        if d > q and 0.5 * vs - d < margin:
            margin = 0.5 * vs - d
            axis = a
            step = 1
        elif d < -q and 0.5 * vs + d < margin:
            margin = 0.5 * vs + d
            axis = a
            step = -1
    if axis < 0:
        return np.int64(-1)
    k[axis] += step
    return pack_key(k[0], k[1], k[2])


@njit(cache=True, nogil=True, parallel=True)
def associate_kernel(M, D, points, covs, use_sensor, sensor,
                     valid, normal, center, residual, sigma2, plane_var, plane_cov, want_cov):
    """Best plane per point in the map M (root hash D): own root voxel, then (if nothing matched) one neighbouring root in metric coordinates.

    plane_var: the plane's share J Sigma_nq J^T of sigma2 (J = [(p - q)^T, -n^T]); plane_cov (rows written only
    when want_cov) the plane's 6x6 covariance.

    The hash lookups run serially; the subtree searches run in parallel over blocks of points, each
    block with its own scratch buffers (every point writes only its own outputs: bit-identical to
    the serial form). Kept as one kernel (about 130 lines): the four phases share the per-point arrays, and
    numba's parallel loops are scheduled per kernel.
    """
    n_child = M.nodes.child
    n_state = M.nodes.state
    n_view = M.nodes.view_sum
    n_flags = M.nodes.flags
    p_center = M.planes.center
    p_evals = M.planes.evals
    p_evecs = M.planes.evecs
    p_cov = M.planes.cov6
    fp = M.fp
    vs = fp[P_VOXEL]
    max_layer = M.ip[I_MAX_LAYER]
    N = points.shape[0]
    roots = np.empty(N, dtype=np.int64)     # own root node, -1 none; -2 no key (non-finite / range)
    best = np.empty(N, dtype=np.int64)
    keys2 = np.empty(N, dtype=np.int64)     # neighbour root key to look up, -1 none
    # phase 1 (serial): own root of every point
    k = np.empty(3, dtype=np.int64)
    last_key = np.int64(-2)
    last_root = np.int64(-1)
    for i in range(N):
        key = np.int64(-1)
        if np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2]):
            for a in range(3):
                k[a] = root_index(points[i, a], vs)
            key = pack_key(k[0], k[1], k[2])
        if key < 0:
            roots[i] = -2
            continue
        root = np.int64(-1)
        if key == last_key:
            root = last_root
        elif key in D:
            root = D[key]
        last_key = key
        last_root = root
        roots[i] = root
    # phase 2 (parallel): own subtree; points without a match get a neighbour key (keys2)
    n_blocks = (N + _ASSOC_BLOCK - 1) // _ASSOC_BLOCK
    for blk in prange(n_blocks):
        stack = np.empty(8 * (max_layer + 2) + 8, dtype=np.int64)
        av = np.empty(3)
        nv = np.empty(3)
        kb = np.empty(3, dtype=np.int64)
        for i in range(blk * _ASSOC_BLOCK, min(N, (blk + 1) * _ASSOC_BLOCK)):
            best[i] = -1
            keys2[i] = -1
            residual[i] = 0.0
            sigma2[i] = 0.0
            root = roots[i]
            if root == -2:
                continue
            if root >= 0:
                b, r, s2, sc = _best_plane_in_tree(n_state, n_child, p_center, p_evals, p_evecs,
                                                   p_cov, n_view, n_flags, root, points, covs, i, fp,
                                                   use_sensor, sensor, stack, av, nv)
                best[i] = b
                residual[i] = r
                sigma2[i] = s2
            roots[i] = -2
            if best[i] < 0:
                for a in range(3):
                    kb[a] = root_index(points[i, a], vs)
                keys2[i] = _neighbour_key(points, i, vs, kb)
    # phase 3 (serial): neighbour roots
    for i in range(N):
        key2 = keys2[i]
        if key2 >= 0:
            if key2 in D:
                roots[i] = D[key2]
    # phase 4 (parallel): neighbour subtrees, then the outputs
    for blk in prange(n_blocks):
        stack = np.empty(8 * (max_layer + 2) + 8, dtype=np.int64)
        av = np.empty(3)
        nv = np.empty(3)
        for i in range(blk * _ASSOC_BLOCK, min(N, (blk + 1) * _ASSOC_BLOCK)):
            if roots[i] >= 0:
                b, r, s2, sc = _best_plane_in_tree(n_state, n_child, p_center, p_evals, p_evecs,
                                                   p_cov, n_view, n_flags, roots[i], points, covs, i, fp,
                                                   use_sensor, sensor, stack, av, nv)
                best[i] = b
                residual[i] = r
                sigma2[i] = s2
            bi = best[i]
            if bi >= 0:
                valid[i] = True
                for a in range(3):
                    normal[i, a] = p_evecs[bi, a, 0]
                    center[i, a] = p_center[bi, a]
                    av[a] = points[i, a] - p_center[bi, a]
                    nv[a] = -p_evecs[bi, a, 0]
                pv = 0.0  # J Sigma_nq J^T, J = [(p - q)^T, -n^T] over [n; q]
                for a in range(3):
                    for c in range(3):
                        pv += (av[a] * p_cov[bi, a, c] * av[c] + 2.0 * av[a] * p_cov[bi, a, 3 + c] * nv[c]
                               + nv[a] * p_cov[bi, 3 + a, 3 + c] * nv[c])
                plane_var[i] = pv
                if want_cov:
                    for a in range(6):
                        for c in range(6):
                            plane_cov[i, a, c] = p_cov[bi, a, c]
            else:
                valid[i] = False
                residual[i] = 0.0
                sigma2[i] = 0.0
                plane_var[i] = 0.0
                for a in range(3):
                    normal[i, a] = 0.0
                    center[i, a] = 0.0
                if want_cov:
                    for a in range(6):
                        for c in range(6):
                            plane_cov[i, a, c] = 0.0
    n_valid = 0
    for i in range(N):
        if best[i] >= 0:
            n_valid += 1
    return n_valid
