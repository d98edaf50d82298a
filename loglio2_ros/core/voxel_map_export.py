"""Read-out of the adaptive voxel map: statistics per layer and the planes for visualisation."""
import numpy as np
from numba import njit

from loglio2_ros.core.voxel_map_storage import (F_ALIVE, F_CHANGED, F_EXPORTED, F_FITTED, F_FROZEN, I_MAX_LAYER,
                                                M_NODE_HWM, PLANE, SPLIT)


@njit(cache=True, nogil=True)
def stats_kernel(M):
    """Alive nodes, planes per layer; frozen nodes, points in leaves, points stored."""
    meta = M.meta
    max_layer = M.ip[I_MAX_LAYER]
    n_layer = M.nodes.layer
    n_state = M.nodes.state
    n_count = M.planes.count
    n_stored = M.nodes.stored
    n_flags = M.nodes.flags
    nodes = np.zeros(max_layer + 1, dtype=np.int64)
    planes = np.zeros(max_layer + 1, dtype=np.int64)
    frozen = 0
    pts_leaves = 0
    pts_stored = 0
    for i in range(meta[M_NODE_HWM]):
        if n_flags[i, F_ALIVE] == 0:
            continue
        nodes[n_layer[i]] += 1
        if n_state[i] == PLANE:
            planes[n_layer[i]] += 1
        if n_state[i] != SPLIT:
            pts_leaves += n_count[i]
        pts_stored += n_stored[i]
        if n_flags[i, F_FROZEN] == 1:
            frozen += 1
    return nodes, planes, frozen, pts_leaves, pts_stored


@njit(cache=True, nogil=True)
def export_kernel(M, changed_only):
    """Planes (changed since the last export when changed_only) for visualisation; clears the changed flags."""
    meta = M.meta
    n_layer = M.nodes.layer
    n_state = M.nodes.state
    n_uid = M.nodes.uid
    n_flags = M.nodes.flags
    p_center = M.planes.center
    p_evals = M.planes.evals
    p_evecs = M.planes.evecs
    p_cov = M.planes.cov6
    hwm = meta[M_NODE_HWM]
    m = 0
    for i in range(hwm):
        if (n_flags[i, F_ALIVE] == 1 and n_state[i] == PLANE and n_flags[i, F_FITTED] == 1
                and (n_flags[i, F_CHANGED] == 1 or not changed_only)):
            m += 1
    ids = np.empty(m, dtype=np.int64)
    centers = np.empty((m, 3))
    basis = np.empty((m, 3, 3))
    extents = np.empty((m, 3))
    trace_nn = np.empty(m)
    layers = np.empty(m, dtype=np.int64)
    changed = np.empty(m, dtype=np.bool_)
    j = 0
    for i in range(hwm):
        if not (n_flags[i, F_ALIVE] == 1 and n_state[i] == PLANE and n_flags[i, F_FITTED] == 1
                and (n_flags[i, F_CHANGED] == 1 or not changed_only)):
            continue
        ids[j] = n_uid[i]
        centers[j] = p_center[i]
        u1 = p_evecs[i, :, 0]
        u2 = p_evecs[i, :, 1]
        u3 = p_evecs[i, :, 2]
        # columns [u3 (max), u2, u1 = normal]; right-handed: det = u3 . (u2 x u1) = +1
        cx = u2[1] * u1[2] - u2[2] * u1[1]
        cy = u2[2] * u1[0] - u2[0] * u1[2]
        cz = u2[0] * u1[1] - u2[1] * u1[0]
        sgn = 1.0 if (u3[0] * cx + u3[1] * cy + u3[2] * cz) > 0.0 else -1.0
        for a in range(3):
            basis[j, a, 0] = sgn * u3[a]
            basis[j, a, 1] = u2[a]
            basis[j, a, 2] = u1[a]
        extents[j, 0] = 3.0 * np.sqrt(max(p_evals[i, 2], 0.0))
        extents[j, 1] = 3.0 * np.sqrt(max(p_evals[i, 1], 0.0))
        extents[j, 2] = 3.0 * np.sqrt(max(p_evals[i, 0], 0.0))
        trace_nn[j] = p_cov[i, 0, 0] + p_cov[i, 1, 1] + p_cov[i, 2, 2]
        layers[j] = n_layer[i]
        changed[j] = n_flags[i, F_CHANGED] == 1
        n_flags[i, F_CHANGED] = 0
        n_flags[i, F_EXPORTED] = 1
        j += 1
    return ids, centers, basis, extents, trace_nn, layers, changed
