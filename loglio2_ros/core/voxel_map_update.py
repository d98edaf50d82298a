"""Map update of the adaptive voxel map (paper §VI-C): insertion, the plane-update policy per voxel, rigorous
refits, planarity decisions, splits and freezing, on the named storage of `voxel_map_storage`.

One update batch: `prepare_batch` (finite points, view vectors, insertion order by root voxel), `insert_points`
(route each point to its leaf, O(1) per point; a fitted voxel runs the §VI-C policy `plane.plane_policy_nb` and the
LUFA step, the code `plane.IncrementalPlane` runs), then `process_dirty` (one rigorous recompute from moments per queued
voxel, then its planarity decision, split or freeze).
"""
import numpy as np
from numba import njit

from loglio2_ros.core.plane import POLICY_CTN, POLICY_LUFA, POLICY_WAIT, plane_policy_nb, plane_recompute_nb
from loglio2_ros.core.plane_lufa import plane_lufa_step_nb
from loglio2_ros.core.plane_rigorous import MOM_WS, moments_reliable, plane_flip_normal_nb
from loglio2_ros.core.voxel_map_storage import (CHUNK, F_ALIVE, F_CHANGED, F_DIRTY, F_FITTED, F_FROZEN, I_MAX_LAYER,
                                                I_MODE, I_N_CTN, I_N_MAX, I_N_MIN, I_REFIT, LEAF, M_ABSORBED,
                                                M_CHUNK_FREE, M_CHUNK_HWM, M_CTN_FORCED, M_DIRTY_N, M_DIRTY_POS,
                                                M_FIT_POS, M_FROZEN_DROP, M_LUFA, M_LUFA_FAIL, M_NEW_ROOTS,
                                                M_NODE_FREE, M_NODE_HWM, M_RANGE_DROP, M_RIGOROUS, M_SPLITS,
                                                P_LAMBDA_THR, P_NORMAL_THR, P_PLANAR, P_VOXEL, PLANE, SPLIT,
                                                alloc_node, append_point, mark_dirty, pack_key, release_points,
                                                remove_plane_event, root_index)


@njit(cache=True, nogil=True)
def orient_plane(view_sum, evecs, cov6, node):
    """Orient the normal towards the mean view vector (Ring-FALS normals or rays to the sensor); the flip negates
    the n-q blocks of the 6x6 covariance with it (Nodes.view_sum, PlaneStates.evecs / cov6)."""
    d = evecs[node, 0, 0] * view_sum[node, 0] + evecs[node, 1, 0] * view_sum[node, 1] + evecs[node, 2, 0] * view_sum[node, 2]
    if d < 0.0:
        plane_flip_normal_nb(evecs[node], cov6[node])


# --------------------------------------------------------------------------------------------
# update phase 0: validity, orientation hints, insertion order

@njit(cache=True, nogil=True)
def prepare_batch(points, covs, normals, use_normals, sensor, use_sensor, voxel_size, views, order):
    """Finite points only; view vector = unit Ring-FALS normal where given, else unit ray to the
    sensor, else 0. Insertion order: grouped by root voxel (memory locality), in scan order within a voxel.
    Returns the number of points kept (their indices in order[:n])."""
    N = points.shape[0]
    keys = np.empty(N, dtype=np.int64)
    n = 0
    for i in range(N):
        ok = True
        for a in range(3):
            if not np.isfinite(points[i, a]):
                ok = False
            for b in range(3):
                if not np.isfinite(covs[i, a, b]):
                    ok = False
        if not ok:
            continue
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        got = False
        if use_normals:
            v0 = normals[i, 0]
            v1 = normals[i, 1]
            v2 = normals[i, 2]
            nn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if np.isfinite(nn) and nn > 1e-9:
                v0 /= nn
                v1 /= nn
                v2 /= nn
                got = True
        if not got:
            v0 = 0.0
            v1 = 0.0
            v2 = 0.0
            if use_sensor:
                v0 = sensor[0] - points[i, 0]
                v1 = sensor[1] - points[i, 1]
                v2 = sensor[2] - points[i, 2]
                nn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
                if nn > 1e-9:
                    v0 /= nn
                    v1 /= nn
                    v2 /= nn
        views[i, 0] = v0
        views[i, 1] = v1
        views[i, 2] = v2
        order[n] = i
        keys[n] = pack_key(root_index(points[i, 0], voxel_size), root_index(points[i, 1], voxel_size),
                           root_index(points[i, 2], voxel_size))
        n += 1
    if n > 1:
        # stable merge sort of the kept points by root key; written out here rather than np.argsort
        # (kind="mergesort"), whose numba implementation is costly to compile
        _merge_sort_by(keys, order, n)
    return n


@njit(cache=True, nogil=True)
def _merge_sort_by(key, order, n):
    """Sort order[:n] in place, stably, by key, where key[j] belongs to order[j] on entry."""
    a_i = order[:n].copy()
    a_k = key[:n].copy()
    b_i = np.empty(n, dtype=np.int64)
    b_k = np.empty(n, dtype=np.int64)
    width = 32  # insertion sort of 32-runs first (the scan order leaves keys in short runs), then merges
    for lo in range(0, n, width):
        for j in range(lo + 1, min(lo + width, n)):
            ti, tk = a_i[j], a_k[j]
            m = j - 1
            while m >= lo and tk < a_k[m]:
                a_i[m + 1] = a_i[m]
                a_k[m + 1] = a_k[m]
                m -= 1
            a_i[m + 1] = ti
            a_k[m + 1] = tk
    while width < n:
        lo = 0
        while lo < n:
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i, j = lo, mid
            for o in range(lo, hi):
                # the right run's head only when strictly smaller: ties keep their order (stable)
                if j < hi and (i >= mid or a_k[j] < a_k[i]):
                    src = j
                    j += 1
                else:
                    src = i
                    i += 1
                b_i[o] = a_i[src]
                b_k[o] = a_k[src]
            lo = hi
        a_i, b_i = b_i, a_i
        a_k, b_k = b_k, a_k
        width *= 2
    for j in range(n):
        order[j] = a_i[j]
    return n


# --------------------------------------------------------------------------------------------
# update phase 1: route points to leaves (O(1) per point; rigorous fits deferred to phase 2)

@njit(cache=True, nogil=True)
def insert_points(M, D, points, covs, views, order, start, node_margin, chunk_margin):
    """Insert points[order[start:]] into the map M (root hash D); returns the position reached (== len(order) when
    done). Stops early when fewer than node_margin free nodes or chunk_margin free chunks remain, so that the caller
    can grow the storage and resume.

    Per point: a frozen voxel (n_max reached) drops it; a voxel not yet fitted queues its first fit once it holds
    more than lps[layer] points; a fitted voxel follows `plane_policy_nb` (a plane also counts its LUFA steps,
    re-orients its normal and is queued when it may have stopped being planar; a non-planar leaf at the last layer
    is tracked by Welford / LUFA and queued when it may have become planar). Queued voxels take later points into
    their moments only, until `process_dirty`. The arrays are unpacked by name once (see `append_point`).
    """
    nd, pl, pool, meta = M.nodes, M.planes, M.pool, M.meta
    layer, vcenter, child, state, flags, view_sum = nd.layer, nd.vcenter, nd.child, nd.state, nd.flags, nd.view_sum
    stored, head, tail, key_of, dirty = nd.stored, nd.head, nd.tail, nd.key, nd.dirty
    count, pending, lufa_run, mom = pl.count, pl.pending, pl.lufa_run, pl.mom
    p_center, p_A, p_evals, p_evecs, p_cov, p_eigvar = pl.center, pl.A, pl.evals, pl.evecs, pl.cov6, pl.eigvar
    c_next, c_pts, c_cov, c_views, c_free = pool.next, pool.pts, pool.cov, pool.views, pool.free
    lps = M.lps
    NC = layer.shape[0]
    CC = c_next.shape[0]
    vs = M.fp[P_VOXEL]
    n_max = M.ip[I_N_MAX]
    n_min = M.ip[I_N_MIN]
    n_ctn = M.ip[I_N_CTN]
    rigorous_mode = M.ip[I_MODE] == 1
    refit = M.ip[I_REFIT]
    planar_thr = M.fp[P_PLANAR]
    lambda_thr = M.fp[P_LAMBDA_THR]
    normal_thr = M.fp[P_NORMAL_THR]
    N = order.shape[0]
    last_key = np.int64(-1)
    last_root = np.int64(-1)
    for t in range(start, N):
        free_n = meta[M_NODE_FREE] + NC - meta[M_NODE_HWM]
        free_c = meta[M_CHUNK_FREE] + CC - meta[M_CHUNK_HWM]
        if free_n < node_margin or free_c < chunk_margin:
            return t
        i = order[t]
        px = points[i, 0]      # finite (prepare_batch); scalars, not a view (see append_point)
        py = points[i, 1]
        pz = points[i, 2]
        kx = root_index(px, vs)
        ky = root_index(py, vs)
        kz = root_index(pz, vs)
        key = pack_key(kx, ky, kz)
        if key < 0:
            meta[M_RANGE_DROP] += 1
            continue
        if key == last_key:
            node = last_root             # points arrive grouped by root voxel (prepare_batch)
        elif key in D:
            node = D[key]
        else:
            node = alloc_node(nd, pl, meta, np.int64(0), (kx + 0.5) * vs, (ky + 0.5) * vs, (kz + 0.5) * vs)
            key_of[node] = key
            D[key] = node
            meta[M_NEW_ROOTS] += 1
        last_key = key
        last_root = node
        while state[node] == SPLIT:
            ci = 0
            if px > vcenter[node, 0]:
                ci += 4
            if py > vcenter[node, 1]:
                ci += 2
            if pz > vcenter[node, 2]:
                ci += 1
            ch = child[node, ci]
            if ch < 0:
                lay = layer[node] + 1
                q = vs / (2.0 ** lay) / 2.0   # half the child edge = parent quarter length
                ch = alloc_node(nd, pl, meta, lay,
                                vcenter[node, 0] + (q if ci & 4 else -q),
                                vcenter[node, 1] + (q if ci & 2 else -q),
                                vcenter[node, 2] + (q if ci & 1 else -q))
                child[node, ci] = ch
            node = ch
        if flags[node, F_FROZEN] == 1 or count[node] >= n_max:
            meta[M_FROZEN_DROP] += 1          # frozen at n_max (or freezing at the end of this batch)
            continue
        meta[M_ABSORBED] += 1
        for a in range(3):
            view_sum[node, a] += views[i, a]
        append_point(stored, head, tail, c_next, c_pts, c_cov, c_views, c_free, meta, count, mom, vcenter, node,
                     points, covs, views, i)
        k = count[node]
        if flags[node, F_DIRTY] == 1:
            continue                          # a rigorous recompute is pending: it will include p
        if flags[node, F_FITTED] == 0:
            if k > lps[layer[node]]:
                mark_dirty(flags, dirty, meta, node)      # first plane fit
            continue
        pending[node] += 1
        act = plane_policy_nb(k, pending[node], lufa_run[node], rigorous_mode, n_min, n_ctn, n_max, refit)
        if act == POLICY_WAIT:
            continue
        if act == POLICY_CTN:
            meta[M_CTN_FORCED] += 1
        if act != POLICY_LUFA:
            mark_dirty(flags, dirty, meta, node)
            continue
        pending[node] = 0
        ok = plane_lufa_step_nb(k, p_center[node], p_A[node], p_evals[node], p_evecs[node], p_cov[node],
                                p_eigvar[node], points[i], covs[i], lambda_thr, normal_thr)
        meta[M_LUFA] += 1
        if state[node] == PLANE:
            lufa_run[node] += 1
            flags[node, F_CHANGED] = 1
            if not ok:
                meta[M_LUFA_FAIL] += 1
                mark_dirty(flags, dirty, meta, node)
            elif p_evals[node, 0] >= planar_thr:
                mark_dirty(flags, dirty, meta, node)  # may stop being planar: confirm rigorously
            else:
                orient_plane(view_sum, p_evecs, p_cov, node)
        elif p_evals[node, 0] < planar_thr:
            mark_dirty(flags, dirty, meta, node)      # a non-planar leaf at max layer may have become planar
    return N


# --------------------------------------------------------------------------------------------
# update phase 2: rigorous fits, planarity decisions, splits, freezing

@njit(cache=True, nogil=True)
def split_node(M, node):
    """Cut a non-planar voxel into its 8 children, routing every buffered point; queues the children that hold
    enough points for a first fit."""
    nd, pl, pool, meta = M.nodes, M.planes, M.pool, M.meta
    vcenter, child, stored, head, tail, view_sum = nd.vcenter, nd.child, nd.stored, nd.head, nd.tail, nd.view_sum
    count, mom = pl.count, pl.mom
    c_next, c_pts, c_cov, c_views, c_free = pool.next, pool.pts, pool.cov, pool.views, pool.free
    vs = M.fp[P_VOXEL]
    n_max = M.ip[I_N_MAX]
    lay = nd.layer[node] + 1
    q = vs / (2.0 ** lay) / 2.0
    remove_plane_event(nd, meta, node)
    nd.state[node] = SPLIT
    n = stored[node]
    c = head[node]
    j = 0
    while c >= 0 and j < n:
        base = c * CHUNK
        m = min(CHUNK, n - j)
        for s in range(m):
            slot = base + s
            ci = 0
            if c_pts[slot, 0] > vcenter[node, 0]:
                ci += 4
            if c_pts[slot, 1] > vcenter[node, 1]:
                ci += 2
            if c_pts[slot, 2] > vcenter[node, 2]:
                ci += 1
            ch = child[node, ci]
            if ch < 0:
                ch = alloc_node(nd, pl, meta, lay,
                                vcenter[node, 0] + (q if ci & 4 else -q),
                                vcenter[node, 1] + (q if ci & 2 else -q),
                                vcenter[node, 2] + (q if ci & 1 else -q))
                child[node, ci] = ch
            for a in range(3):
                view_sum[ch, a] += c_views[slot, a]
            append_point(stored, head, tail, c_next, c_pts, c_cov, c_views, c_free, meta, count, mom, vcenter, ch,
                         c_pts, c_cov, c_views, slot)
            j += 1
        c = c_next[c]
    release_points(nd, pool, meta, node)
    meta[M_SPLITS] += 1
    for ci in range(8):
        ch = child[node, ci]
        if ch >= 0 and (count[ch] > M.lps[lay] or count[ch] >= n_max):
            mark_dirty(nd.flags, nd.dirty, meta, ch)


@njit(cache=True, nogil=True)
def _fit_dirty(M, lo, hi):
    """Phase A of `process_dirty`: rigorous recompute (eqs. (1), (11), (13)) of every live, unsplit queued node in
    dirty[lo:hi] with at least 3 points, from the node's moments (`plane_recompute_nb`, O(1) per node, no point
    read). Decisions stay in phase B."""
    nd, pl = M.nodes, M.planes
    dirty, flags, state, vcenter, count = nd.dirty, nd.flags, nd.state, nd.vcenter, pl.count
    ws = np.empty(MOM_WS)
    for t in range(lo, hi):
        node = dirty[t]
        if flags[node, F_ALIVE] == 0 or state[node] == SPLIT or count[node] < 3:
            continue
        plane_recompute_nb(pl, node, vcenter, ws)


@njit(cache=True, nogil=True)
def process_dirty(M, node_margin, chunk_margin):
    """Rigorous recompute of every queued voxel (eqs. (11), (13)); returns True when the queue is empty.

    The fits of the pending entries run first (`_fit_dirty`); the planarity decisions, splits (which append the
    children to the queue) and freezing then run in queue order, exactly as a one-by-one loop would. Returns False
    (resumable) when the free capacity falls below the margin needed by one split.
    """
    nd, pl, meta = M.nodes, M.planes, M.meta
    flags, state, layer, vcenter, dirty = nd.flags, nd.state, nd.layer, nd.vcenter, nd.dirty
    count, p_evals, p_center = pl.count, pl.evals, pl.center
    NC = layer.shape[0]
    CC = M.pool.next.shape[0]
    max_layer = M.ip[I_MAX_LAYER]
    n_max = M.ip[I_N_MAX]
    planar_thr = M.fp[P_PLANAR]
    if meta[M_FIT_POS] < meta[M_DIRTY_POS]:
        meta[M_FIT_POS] = meta[M_DIRTY_POS]
    while meta[M_DIRTY_POS] < meta[M_DIRTY_N]:
        if meta[M_FIT_POS] < meta[M_DIRTY_N]:
            # splits below appended children after the last fitted entry: fit those now
            _fit_dirty(M, meta[M_FIT_POS], meta[M_DIRTY_N])
            meta[M_FIT_POS] = meta[M_DIRTY_N]
        free_n = meta[M_NODE_FREE] + NC - meta[M_NODE_HWM]
        free_c = meta[M_CHUNK_FREE] + CC - meta[M_CHUNK_HWM]
        if free_n < node_margin or free_c < chunk_margin:
            return False
        node = dirty[meta[M_DIRTY_POS]]
        meta[M_DIRTY_POS] += 1
        flags[node, F_DIRTY] = 0
        if flags[node, F_ALIVE] == 0 or state[node] == SPLIT:
            continue
        if count[node] < 3:
            continue
        meta[M_RIGOROUS] += 1
        flags[node, F_FITTED] = 1
        # planar: lambda_min below the threshold, and not points on a line (no plane through them is determined;
        # the moments form would also divide its rounding by the vanishing gap, `plane.moments_reliable`)
        if p_evals[node, 0] < planar_thr and moments_reliable(p_evals[node], p_center[node], vcenter[node]):
            state[node] = PLANE
            orient_plane(nd.view_sum, pl.evecs, pl.cov6, node)
            flags[node, F_CHANGED] = 1
        elif layer[node] < max_layer:
            split_node(M, node)
            continue
        else:
            if state[node] == PLANE:
                remove_plane_event(nd, meta, node)
            state[node] = LEAF
        if count[node] >= n_max:
            flags[node, F_FROZEN] = 1       # n_max: fixed after a last rigorous update
            release_points(nd, M.pool, meta, node)
    meta[M_DIRTY_POS] = 0
    meta[M_DIRTY_N] = 0
    meta[M_FIT_POS] = 0
    return True
