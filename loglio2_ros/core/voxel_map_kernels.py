"""Numba kernels of the adaptive voxel map (paper §VI-B association, §VI-C map update; VoxelMap octree).

Structure-of-arrays storage, held by `voxel_map.VoxelMap` and passed in as tuples:

- ``S`` (nodes, capacity NC): layer, voxel centre, 8 child indices, state (LEAF / PLANE / SPLIT),
  points absorbed, points stored, head/tail chunk of the point list, consecutive LUFA steps, uid,
  root key, sum of view vectors (Ring-FALS normals or unit rays to the sensor), plane statistics
  (centre, A, eigenvalues, eigenvectors, 6x6 covariance over [n; q], eigenvalue variances), a
  uint8 flag matrix (alive, fitted, frozen, dirty, changed, exported), and the moments of the node's points
  about its voxel centre (``plane.MOM_SIZE``), from which every rigorous refit is computed in O(1).
- ``C`` (point pool): chunk links and per-slot point, covariance and view vector, CHUNK slots a chunk.
- ``meta`` int64 counters (high-water marks, free-stack tops, uid counter, statistics).
- ``D`` typed Dict packed root key -> root node index.

Kernels never allocate pool/node storage themselves: they stop and return when the free capacity
falls below a safe margin, the Python side grows every array geometrically and calls again.
The plane statistics are computed only by the plane kernels of ``core/plane.py``.
"""
import glob
import logging
import os

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from loglio2_ros.core import plane as _plane
from loglio2_ros.core.plane import (MOM_SIZE, MOM_WS, moments_reliable, plane_apply_rigorous_moments_nb,
                                    plane_flip_normal_nb, plane_lufa_step_nb, plane_moments_add_nb)

log = logging.getLogger(__name__)


def _drop_stale_cache():
    """Numba's on-disk cache of this file does not notice edits of core/plane.py, whose kernels are
    compiled into ours; drop our cache entries when plane.py is newer than them."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return 0
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        dep = max(os.path.getmtime(_plane.__file__), os.path.getmtime(__file__))
    except OSError:
        return 0
    dropped = 0
    for idx in glob.glob(os.path.join(here, "__pycache__", "voxel_map_kernels.*.nbi")):
        try:
            if os.path.getmtime(idx) < dep:
                stem = idx[:-4]
                for f in [idx] + glob.glob(stem + ".*.nbc"):
                    os.remove(f)
                dropped += 1
        except OSError:
            pass
    if dropped:
        log.info("dropped %d stale numba cache entries of voxel_map_kernels (plane.py changed)", dropped)
    return dropped


_drop_stale_cache()

CHUNK = 16

# node states
LEAF = 0      # buffering, or fitted but not planar at max layer
PLANE = 1
SPLIT = 2

# flag columns
F_ALIVE = 0
F_FITTED = 1
F_FROZEN = 2
F_DIRTY = 3
F_CHANGED = 4
F_EXPORTED = 5
N_FLAGS = 6

# meta slots
M_NODE_HWM = 0
M_NODE_FREE = 1
M_CHUNK_HWM = 2
M_CHUNK_FREE = 3
M_UID = 4
M_ABSORBED = 5
M_FROZEN_DROP = 6
M_RANGE_DROP = 7
M_REMOVED_N = 8
M_RIGOROUS = 9
M_LUFA = 10
M_SPLITS = 11
M_DIRTY_N = 12
M_DIRTY_POS = 13
M_LUFA_FAIL = 14
M_NEW_ROOTS = 15
M_PRUNED_ROOTS = 16
M_CTN_FORCED = 17
M_FIT_POS = 18       # dirty[M_DIRTY_POS:M_FIT_POS] already refitted (process_dirty, phase A)
N_META = 19

# int params
I_MAX_LAYER = 0
I_N_MAX = 1
I_N_MIN = 2
I_N_CTN = 3
I_MODE = 4          # 0 lufa, 1 rigorous
I_REFIT = 5         # rigorous refit once more than this many points are pending (reference: 5)
N_IP = 6
# float params
P_VOXEL = 0
P_PLANAR = 1
P_LAMBDA_THR = 2
P_NORMAL_THR = 3
P_SIGMA_NUM = 4
P_INPLANE_K = 5
N_FP = 6

KEY_BITS = 21
KEY_OFF = 1 << 20


@njit(cache=True, nogil=True)
def root_index(x, voxel_size):
    """Floor-based integer root index of one coordinate (metres -> voxel index)."""
    return np.int64(np.floor(x / voxel_size))


@njit(cache=True, nogil=True)
def pack_key(kx, ky, kz):
    """Pack three root indices (|k| < 2^20) into one int64; -1 when out of range."""
    if kx < -KEY_OFF or kx >= KEY_OFF or ky < -KEY_OFF or ky >= KEY_OFF or kz < -KEY_OFF or kz >= KEY_OFF:
        return np.int64(-1)
    return ((kx + KEY_OFF) << (2 * KEY_BITS)) | ((ky + KEY_OFF) << KEY_BITS) | (kz + KEY_OFF)


@njit(cache=True, nogil=True)
def unpack_key(key):
    m = (np.int64(1) << KEY_BITS) - 1
    kx = ((key >> (2 * KEY_BITS)) & m) - KEY_OFF
    ky = ((key >> KEY_BITS) & m) - KEY_OFF
    kz = (key & m) - KEY_OFF
    return kx, ky, kz


# --------------------------------------------------------------------------------------------
# allocation

@njit(cache=True, nogil=True)
def _alloc_node(S, meta, free_nodes, layer, cx, cy, cz):
    (n_layer, n_center, n_child, n_state, n_count, n_stored, n_head, n_tail, n_lufa, n_uid,
     n_key, n_view, p_center, p_A, p_evals, p_evecs, p_cov, p_eigvar, n_flags, n_pending, n_mom) = S
    if meta[M_NODE_FREE] > 0:
        meta[M_NODE_FREE] -= 1
        i = free_nodes[meta[M_NODE_FREE]]
    else:
        i = meta[M_NODE_HWM]
        meta[M_NODE_HWM] += 1
    n_layer[i] = layer
    n_center[i, 0] = cx
    n_center[i, 1] = cy
    n_center[i, 2] = cz
    for c in range(8):
        n_child[i, c] = -1
    n_state[i] = LEAF
    n_count[i] = 0
    n_stored[i] = 0
    n_head[i] = -1
    n_tail[i] = -1
    n_lufa[i] = 0
    n_pending[i] = 0
    n_uid[i] = meta[M_UID]
    meta[M_UID] += 1
    n_key[i] = -1
    n_view[i, :] = 0.0
    p_center[i, :] = 0.0
    p_A[i, :, :] = 0.0
    p_evals[i, :] = 0.0
    p_evecs[i, :, :] = 0.0      # all-zero evecs: first fit takes the eigen-solver's signs
    p_cov[i, :, :] = 0.0
    p_eigvar[i, :] = 0.0
    n_mom[i, :] = 0.0
    for f in range(N_FLAGS):
        n_flags[i, f] = 0
    n_flags[i, F_ALIVE] = 1
    return i


@njit(cache=True, nogil=True)
def _alloc_chunk(C, meta, free_chunks):
    c_next = C[0]
    if meta[M_CHUNK_FREE] > 0:
        meta[M_CHUNK_FREE] -= 1
        c = free_chunks[meta[M_CHUNK_FREE]]
    else:
        c = meta[M_CHUNK_HWM]
        meta[M_CHUNK_HWM] += 1
    c_next[c] = -1
    return c


@njit(cache=True, nogil=True)
def _release_points(S, C, meta, free_chunks, node):
    """Give a node's point chunks back to the pool."""
    n_stored = S[5]
    n_head = S[6]
    n_tail = S[7]
    c_next = C[0]
    c = n_head[node]
    while c >= 0:
        nxt = c_next[c]
        free_chunks[meta[M_CHUNK_FREE]] = c
        meta[M_CHUNK_FREE] += 1
        c = nxt
    n_head[node] = -1
    n_tail[node] = -1
    n_stored[node] = 0


@njit(cache=True, nogil=True, inline="always")
def _append_point(n_stored, n_head, n_tail, n_mom, n_center, c_next, c_pts, c_cov, c_view, meta, free_chunks,
                  node, src_p, src_c, src_v, j):
    """Store point j of (src_p, src_c, src_v) (point, covariance, view vector rows) at the end of a node's chunk
    list and add it to the node's moments (the rigorous fit reads those; the stored points serve splits).
    Rows by index, not views: array views cost atomic reference counts on this per-point path."""
    s = n_stored[node]
    if n_tail[node] < 0 or s % CHUNK == 0:
        if meta[M_CHUNK_FREE] > 0:
            meta[M_CHUNK_FREE] -= 1
            c = free_chunks[meta[M_CHUNK_FREE]]
        else:
            c = meta[M_CHUNK_HWM]
            meta[M_CHUNK_HWM] += 1
        c_next[c] = -1
        if n_tail[node] < 0:
            n_head[node] = c
        else:
            c_next[n_tail[node]] = c
        n_tail[node] = c
    slot = n_tail[node] * CHUNK + s % CHUNK
    for a in range(3):
        c_pts[slot, a] = src_p[j, a]
        c_view[slot, a] = src_v[j, a]
        for b in range(3):
            c_cov[slot, a, b] = src_c[j, a, b]
    n_stored[node] = s + 1
    plane_moments_add_nb(n_mom, node, src_p[j, 0] - n_center[node, 0], src_p[j, 1] - n_center[node, 1],
                         src_p[j, 2] - n_center[node, 2], src_c[j, 0, 0], 0.5 * (src_c[j, 0, 1] + src_c[j, 1, 0]),
                         0.5 * (src_c[j, 0, 2] + src_c[j, 2, 0]), src_c[j, 1, 1],
                         0.5 * (src_c[j, 1, 2] + src_c[j, 2, 1]), src_c[j, 2, 2])


@njit(cache=True, nogil=True)
def _mark_dirty(n_flags, meta, dirty, node):
    if n_flags[node, F_DIRTY] == 0:
        n_flags[node, F_DIRTY] = 1
        dirty[meta[M_DIRTY_N]] = node
        meta[M_DIRTY_N] += 1


@njit(cache=True, nogil=True)
def _remove_plane_event(S, meta, removed, node):
    """Record that an exported plane disappeared (split, no longer planar, or pruned)."""
    n_flags = S[18]
    if n_flags[node, F_EXPORTED] == 1:
        removed[meta[M_REMOVED_N]] = S[9][node]
        meta[M_REMOVED_N] += 1
        n_flags[node, F_EXPORTED] = 0


@njit(cache=True, nogil=True)
def _orient_plane(n_view, p_evecs, p_cov, node):
    """Orient the normal towards the mean view vector (Ring-FALS normals or rays to the sensor);
    the flip negates the n-q blocks of the 6x6 covariance with it (anchors §2.2, §7.2)."""
    d = (p_evecs[node, 0, 0] * n_view[node, 0] + p_evecs[node, 1, 0] * n_view[node, 1]
         + p_evecs[node, 2, 0] * n_view[node, 2])
    if d < 0.0:
        plane_flip_normal_nb(p_evecs[node], p_cov[node])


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
        # (kind="mergesort"), which costs ~1 s more numba compile time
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
def insert_points(S, C, meta, free_nodes, free_chunks, dirty, D, ip, fp, lps,
                  points, covs, views, order, start, node_margin, chunk_margin):
    """Insert points[order[start:]]; returns the position reached (== len(order) when done).

    Stops early when fewer than node_margin free nodes or chunk_margin free chunks remain,
    so that the caller can grow the storage and resume.
    """
    (n_layer, n_center, n_child, n_state, n_count, n_stored, n_head, n_tail, n_lufa, n_uid,
     n_key, n_view, p_center, p_A, p_evals, p_evecs, p_cov, p_eigvar, n_flags, n_pending, n_mom) = S
    c_next, c_pts, c_cov, c_view = C
    NC = n_layer.shape[0]
    CC = c_next.shape[0]
    vs = fp[P_VOXEL]
    max_layer = ip[I_MAX_LAYER]
    n_max = ip[I_N_MAX]
    n_min = ip[I_N_MIN]
    n_ctn = ip[I_N_CTN]
    rigorous_mode = ip[I_MODE] == 1
    refit = ip[I_REFIT]
    planar_thr = fp[P_PLANAR]
    N = order.shape[0]
    last_key = np.int64(-1)
    last_root = np.int64(-1)
    for t in range(start, N):
        free_n = meta[M_NODE_FREE] + NC - meta[M_NODE_HWM]
        free_c = meta[M_CHUNK_FREE] + CC - meta[M_CHUNK_HWM]
        if free_n < node_margin or free_c < chunk_margin:
            return t
        i = order[t]
        px = points[i, 0]      # finite (prepare_batch); scalars, not a view (see _append_point)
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
            node = _alloc_node(S, meta, free_nodes, np.int64(0), (kx + 0.5) * vs, (ky + 0.5) * vs, (kz + 0.5) * vs)
            n_key[node] = key
            D[key] = node
            meta[M_NEW_ROOTS] += 1
        last_key = key
        last_root = node
        while n_state[node] == SPLIT:
            ci = 0
            if px > n_center[node, 0]:
                ci += 4
            if py > n_center[node, 1]:
                ci += 2
            if pz > n_center[node, 2]:
                ci += 1
            ch = n_child[node, ci]
            if ch < 0:
                lay = n_layer[node] + 1
                q = vs / (2.0 ** lay) / 2.0   # half the child edge = parent quarter length
                ch = _alloc_node(S, meta, free_nodes, lay,
                                 n_center[node, 0] + (q if ci & 4 else -q),
                                 n_center[node, 1] + (q if ci & 2 else -q),
                                 n_center[node, 2] + (q if ci & 1 else -q))
                n_child[node, ci] = ch
            node = ch
        if n_flags[node, F_FROZEN] == 1 or n_count[node] >= n_max:
            meta[M_FROZEN_DROP] += 1          # frozen at n_max (or freezing at the end of this batch)
            continue
        meta[M_ABSORBED] += 1
        n_count[node] += 1
        for a in range(3):
            n_view[node, a] += views[i, a]
        _append_point(n_stored, n_head, n_tail, n_mom, n_center, c_next, c_pts, c_cov, c_view, meta,
                      free_chunks, node, points, covs, views, i)
        k = n_count[node]
        if n_flags[node, F_DIRTY] == 1:
            continue                          # a rigorous recompute is pending: it will include p
        if n_flags[node, F_FITTED] == 0:
            if k > lps[n_layer[node]]:
                _mark_dirty(n_flags, meta, dirty, node)   # first plane fit
            continue
        n_pending[node] += 1
        if k >= n_max:
            _mark_dirty(n_flags, meta, dirty, node)       # n_max: last rigorous update, then frozen
            continue
        if rigorous_mode or k <= n_min:
            if n_pending[node] > refit:             # rigorous below n_min / rigorous mode
                _mark_dirty(n_flags, meta, dirty, node)
            continue
        if n_pending[node] > 1:
            _mark_dirty(n_flags, meta, dirty, node)       # statistics lack earlier points: rigorous first
            continue
        if n_state[node] == PLANE and n_lufa[node] >= n_ctn:
            meta[M_CTN_FORCED] += 1
            _mark_dirty(n_flags, meta, dirty, node)       # error accumulation bound (§VI-C 2)
            continue
        n_pending[node] = 0
        ok = plane_lufa_step_nb(k, p_center[node], p_A[node], p_evals[node], p_evecs[node],
                                p_cov[node], p_eigvar[node], points[i], covs[i],
                                fp[P_LAMBDA_THR], fp[P_NORMAL_THR])
        meta[M_LUFA] += 1
        if n_state[node] == PLANE:
            n_lufa[node] += 1
            n_flags[node, F_CHANGED] = 1
            if not ok:
                meta[M_LUFA_FAIL] += 1
                _mark_dirty(n_flags, meta, dirty, node)
            elif p_evals[node, 0] >= planar_thr:
                _mark_dirty(n_flags, meta, dirty, node)   # may stop being planar: confirm rigorously
            else:
                _orient_plane(n_view, p_evecs, p_cov, node)
        elif p_evals[node, 0] < planar_thr:
            # non-planar leaf at max layer tracked by Welford only; it may have become planar
            _mark_dirty(n_flags, meta, dirty, node)
    return N


# --------------------------------------------------------------------------------------------
# update phase 2: rigorous fits, planarity decisions, splits, freezing

@njit(cache=True, nogil=True)
def _split(S, C, meta, free_nodes, free_chunks, dirty, removed, ip, fp, lps, node):
    """Cut a non-planar voxel into its 8 children, routing every buffered point (anchors §7.11)."""
    (n_layer, n_center, n_child, n_state, n_count, n_stored, n_head, n_tail, n_lufa, n_uid,
     n_key, n_view, p_center, p_A, p_evals, p_evecs, p_cov, p_eigvar, n_flags, n_pending, n_mom) = S
    c_next, c_pts, c_cov, c_view = C
    vs = fp[P_VOXEL]
    n_max = ip[I_N_MAX]
    lay = n_layer[node] + 1
    q = vs / (2.0 ** lay) / 2.0
    _remove_plane_event(S, meta, removed, node)
    n_state[node] = SPLIT
    n = n_stored[node]
    c = n_head[node]
    j = 0
    while c >= 0 and j < n:
        base = c * CHUNK
        m = min(CHUNK, n - j)
        for s in range(m):
            slot = base + s
            ci = 0
            if c_pts[slot, 0] > n_center[node, 0]:
                ci += 4
            if c_pts[slot, 1] > n_center[node, 1]:
                ci += 2
            if c_pts[slot, 2] > n_center[node, 2]:
                ci += 1
            ch = n_child[node, ci]
            if ch < 0:
                ch = _alloc_node(S, meta, free_nodes, lay,
                                 n_center[node, 0] + (q if ci & 4 else -q),
                                 n_center[node, 1] + (q if ci & 2 else -q),
                                 n_center[node, 2] + (q if ci & 1 else -q))
                n_child[node, ci] = ch
            n_count[ch] += 1
            for a in range(3):
                n_view[ch, a] += c_view[slot, a]
            _append_point(n_stored, n_head, n_tail, n_mom, n_center, c_next, c_pts, c_cov, c_view, meta,
                          free_chunks, ch, c_pts, c_cov, c_view, slot)
            j += 1
        c = c_next[c]
    _release_points(S, C, meta, free_chunks, node)
    meta[M_SPLITS] += 1
    for ci in range(8):
        ch = n_child[node, ci]
        if ch >= 0 and (n_count[ch] > lps[lay] or n_count[ch] >= n_max):
            _mark_dirty(n_flags, meta, dirty, ch)


@njit(cache=True, nogil=True)
def _fit_dirty(S, dirty, lo, hi):
    """Phase A of `process_dirty`: rigorous fit (eqs. (1), (11), (13)) of every live, unsplit dirty node in
    dirty[lo:hi] with at least 3 points, from the node's moments (O(1) per node, no point read). Decisions
    stay in phase B."""
    n_center = S[1]
    n_state = S[3]
    n_count = S[4]
    p_center = S[12]
    p_A = S[13]
    p_evals = S[14]
    p_evecs = S[15]
    p_cov = S[16]
    p_eigvar = S[17]
    n_flags = S[18]
    n_mom = S[20]
    ws = np.empty(MOM_WS)
    for t in range(lo, hi):
        node = dirty[t]
        if n_flags[node, F_ALIVE] == 0 or n_state[node] == SPLIT or n_count[node] < 3:
            continue
        # eigenvector signs kept continuous with the previous fit
        plane_apply_rigorous_moments_nb(n_mom[node], n_count[node], n_center[node], p_center[node], p_A[node],
                                        p_evals[node], p_evecs[node], p_cov[node], p_eigvar[node], ws)


@njit(cache=True, nogil=True)
def process_dirty(S, C, meta, free_nodes, free_chunks, dirty, removed, ip, fp, lps,
                  node_margin, chunk_margin):
    """Rigorous recompute of every dirty voxel (eqs. (11), (13)); returns True when the list is empty.

    The fits of the pending entries run first (`_fit_dirty`); the planarity decisions,
    splits (which append the children to the list) and freezing then run in list order, exactly
    as a one-by-one loop would. Returns False (resumable) when the free capacity falls below the
    margin needed by one split.
    """
    (n_layer, n_center, n_child, n_state, n_count, n_stored, n_head, n_tail, n_lufa, n_uid,
     n_key, n_view, p_center, p_A, p_evals, p_evecs, p_cov, p_eigvar, n_flags, n_pending, n_mom) = S
    NC = n_layer.shape[0]
    CC = C[0].shape[0]
    max_layer = ip[I_MAX_LAYER]
    n_max = ip[I_N_MAX]
    planar_thr = fp[P_PLANAR]
    if meta[M_FIT_POS] < meta[M_DIRTY_POS]:
        meta[M_FIT_POS] = meta[M_DIRTY_POS]
    while meta[M_DIRTY_POS] < meta[M_DIRTY_N]:
        if meta[M_FIT_POS] < meta[M_DIRTY_N]:
            # splits below appended children after the last fitted entry: fit those now
            _fit_dirty(S, dirty, meta[M_FIT_POS], meta[M_DIRTY_N])
            meta[M_FIT_POS] = meta[M_DIRTY_N]
        free_n = meta[M_NODE_FREE] + NC - meta[M_NODE_HWM]
        free_c = meta[M_CHUNK_FREE] + CC - meta[M_CHUNK_HWM]
        if free_n < node_margin or free_c < chunk_margin:
            return False
        node = dirty[meta[M_DIRTY_POS]]
        meta[M_DIRTY_POS] += 1
        n_flags[node, F_DIRTY] = 0
        if n_flags[node, F_ALIVE] == 0 or n_state[node] == SPLIT:
            continue
        if n_count[node] < 3:
            continue
        meta[M_RIGOROUS] += 1
        n_flags[node, F_FITTED] = 1
        n_lufa[node] = 0
        n_pending[node] = 0
        # planar: lambda_min below the threshold, and not points on a line (no plane through them is determined;
        # the moments form would also divide its rounding by the vanishing gap, `plane.moments_reliable`)
        if p_evals[node, 0] < planar_thr and moments_reliable(p_evals[node], p_center[node], n_center[node]):
            n_state[node] = PLANE
            _orient_plane(n_view, p_evecs, p_cov, node)
            n_flags[node, F_CHANGED] = 1
        elif n_layer[node] < max_layer:
            _split(S, C, meta, free_nodes, free_chunks, dirty, removed, ip, fp, lps, node)
            continue
        else:
            if n_state[node] == PLANE:
                _remove_plane_event(S, meta, removed, node)
            n_state[node] = LEAF
        if n_count[node] >= n_max:
            n_flags[node, F_FROZEN] = 1       # n_max: fixed after a last rigorous update
            _release_points(S, C, meta, free_chunks, node)
    meta[M_DIRTY_POS] = 0
    meta[M_DIRTY_N] = 0
    meta[M_FIT_POS] = 0
    return True


# --------------------------------------------------------------------------------------------
# association (§VI-B, eq. (22); VoxelMap build_single_residual with metric neighbour lookup)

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
        # sigma^2 = J Sigma_nq J^T + n^T Sigma_p n, J = [(p - q)^T, -n^T]  (anchors §2.1)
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
def associate_kernel(S, D, fp, ip, points, covs, use_sensor, sensor,
                     valid, normal, center, residual, sigma2, plane_var, plane_cov, want_cov):
    """Per point: own root voxel, then (if nothing matched) one neighbouring root in metric coordinates.

    plane_var: the plane's share J Sigma_nq J^T of sigma2 (J = [(p - q)^T, -n^T]); plane_cov (rows written only
    when want_cov) the plane's 6x6 covariance.

    The hash lookups run serially; the subtree searches run in parallel over blocks of points, each
    block with its own scratch buffers (every point writes only its own outputs: bit-identical to
    the serial form).
    """
    n_child = S[2]
    n_state = S[3]
    n_view = S[11]
    p_center = S[12]
    p_evals = S[14]
    p_evecs = S[15]
    p_cov = S[16]
    n_flags = S[18]
    vs = fp[P_VOXEL]
    max_layer = ip[I_MAX_LAYER]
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
                pv = 0.0  # J Sigma_nq J^T, J = [(p - q)^T, -n^T] over [n; q] (anchors §2.1)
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


# --------------------------------------------------------------------------------------------
# pruning, statistics, export

@njit(cache=True, nogil=True)
def prune_kernel(S, C, meta, free_nodes, free_chunks, removed, D, fp, ip, px, py, pz, radius):
    """Drop every root voxel whose centre is farther than radius from (px, py, pz)."""
    n_child = S[2]
    n_state = S[3]
    n_center = S[1]
    n_flags = S[18]
    max_layer = ip[I_MAX_LAYER]
    r2 = radius * radius
    far = np.empty(len(D), dtype=np.int64)
    nf = 0
    for key, node in D.items():
        dx = n_center[node, 0] - px
        dy = n_center[node, 1] - py
        dz = n_center[node, 2] - pz
        if dx * dx + dy * dy + dz * dz > r2:
            far[nf] = key
            nf += 1
    stack = np.empty(8 * (max_layer + 2) + 8, dtype=np.int64)
    freed = 0
    for t in range(nf):
        root = D.pop(far[t])
        top = 0
        stack[top] = root
        top += 1
        while top > 0:
            top -= 1
            nd = stack[top]
            if n_state[nd] == SPLIT:
                for ci in range(8):
                    ch = n_child[nd, ci]
                    if ch >= 0:
                        stack[top] = ch
                        top += 1
            _remove_plane_event(S, meta, removed, nd)
            _release_points(S, C, meta, free_chunks, nd)
            n_flags[nd, F_ALIVE] = 0
            free_nodes[meta[M_NODE_FREE]] = nd
            meta[M_NODE_FREE] += 1
            freed += 1
    meta[M_PRUNED_ROOTS] += nf
    return nf, freed


@njit(cache=True, nogil=True)
def stats_kernel(S, meta, max_layer):
    """Alive nodes / planes / points per layer."""
    n_layer = S[0]
    n_state = S[3]
    n_count = S[4]
    n_stored = S[5]
    n_flags = S[18]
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
def export_kernel(S, meta, changed_only):
    """Planes (changed since the last export when changed_only) for visualisation; clears the flags."""
    n_layer = S[0]
    n_state = S[3]
    n_uid = S[9]
    p_center = S[12]
    p_evals = S[14]
    p_evecs = S[15]
    p_cov = S[16]
    n_flags = S[18]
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
