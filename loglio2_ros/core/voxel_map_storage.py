"""Storage of the adaptive voxel map (paper §VI-B, §VI-C; the VoxelMap root hash + octree): named arrays numba reads.

`MapStore` is a namedtuple (numba compiles it as a struct whose fields are read by name) of:

- ``nodes`` (`Nodes`, capacity NC): layer, voxel centre (``vcenter``, the origin of the node's moments),
  8 ``child`` indices, ``state`` (LEAF / PLANE / SPLIT), points ``stored``, ``head``/``tail`` chunk of the point
  list, ``uid``, root ``key``, ``view_sum`` (sum of the view vectors: Ring-FALS normals or unit rays to the
  sensor), a uint8 ``flags`` matrix (alive, fitted, frozen, dirty, changed, exported), and the stacks ``free`` (released nodes),
  ``dirty`` (nodes awaiting a rigorous recompute) and ``removed`` (uids of exported planes gone);
- ``planes`` (`plane.PlaneStates`, row = node): each node's plane statistics, moments and §VI-C policy counters;
- ``pool`` (`Pool`): chunk links ``next``, per-slot point ``pts``, covariance ``cov``, view vector ``views``, and
  the stack ``free`` of released chunks, CHUNK slots a chunk;
- ``meta`` int64 counters (slots M_*), ``ip`` / ``fp`` int / float parameters (slots I_* / P_*), ``lps`` the
  points a voxel buffers per layer before its first fit.

The root hash is a numba typed Dict packed root key -> root node index, passed beside the store.
Kernels never allocate storage: they stop and return when the free capacity falls below a safe margin; the
Python side (`grow_store`) grows every array geometrically and calls again.
"""
import collections

import numpy as np
from numba import njit

from loglio2_ros.core.plane import new_plane_states
from loglio2_ros.core.plane_rigorous import plane_moments_add_nb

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
I_REFIT = 5         # rigorous refit once more than this many points are pending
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

Nodes = collections.namedtuple("Nodes", ("layer", "vcenter", "child", "state", "stored", "head", "tail", "uid",
                                         "key", "view_sum", "flags", "free", "dirty", "removed"))
Pool = collections.namedtuple("Pool", ("next", "pts", "cov", "views", "free"))
MapStore = collections.namedtuple("MapStore", ("nodes", "planes", "pool", "meta", "ip", "fp", "lps"))

_NODE_FIELDS = {  # field: (trailing shape, dtype, fill)
    "layer": ((), np.int64, 0), "vcenter": ((3,), np.float64, 0.0), "child": ((8,), np.int64, -1),
    "state": ((), np.int64, 0), "stored": ((), np.int64, 0), "head": ((), np.int64, -1),
    "tail": ((), np.int64, -1), "uid": ((), np.int64, 0), "key": ((), np.int64, -1),
    "view_sum": ((3,), np.float64, 0.0), "flags": ((N_FLAGS,), np.uint8, 0), "free": ((), np.int64, 0),
    "dirty": ((), np.int64, 0), "removed": ((), np.int64, 0)}
_POOL_FIELDS = {  # field: (slots per chunk, trailing shape, dtype, fill)
    "next": (1, (), np.int64, -1), "pts": (CHUNK, (3,), np.float64, 0.0), "cov": (CHUNK, (3, 3), np.float64, 0.0),
    "views": (CHUNK, (3,), np.float64, 0.0), "free": (1, (), np.int64, 0)}


def _filled(n, shape, dtype, fill, old):
    # zero fill through calloc: pages of unused capacity are never touched (no RSS, no cost)
    a = np.zeros((n,) + shape, dtype=dtype) if fill == 0 else np.full((n,) + shape, fill, dtype=dtype)
    if old is not None:
        a[:old.shape[0]] = old
    return a


def new_nodes(capacity, old=None):
    """Nodes and their PlaneStates for `capacity` nodes (the rows of `old` = (Nodes, PlaneStates) copied in)."""
    nodes = Nodes(**{name: _filled(capacity, *_NODE_FIELDS[name], None if old is None else getattr(old[0], name))
                     for name in Nodes._fields})
    return nodes, new_plane_states(capacity, None if old is None else old[1])


def new_pool(capacity, old=None):
    """A point pool of `capacity` chunks (the chunks of `old` copied in)."""
    return Pool(**{name: _filled(capacity * _POOL_FIELDS[name][0], *_POOL_FIELDS[name][1:],
                                 None if old is None else getattr(old, name)) for name in Pool._fields})


def store_nbytes(store):
    """Bytes of the store's node and chunk arrays in use (up to the high-water marks)."""
    m = store.meta
    per_node = sum(a.nbytes for a in store.nodes) + sum(a.nbytes for a in store.planes)
    per_chunk = sum(a.nbytes for a in store.pool)
    return (per_node * int(m[M_NODE_HWM]) // store.nodes.layer.shape[0]
            + per_chunk * int(m[M_CHUNK_HWM]) // store.pool.next.shape[0])


def grow_store(store, node_margin, chunk_margin):
    """The store with at least node_margin free nodes and chunk_margin free chunks (capacity doubled as needed)."""
    m = store.meta
    node_cap = store.nodes.layer.shape[0]
    chunk_cap = store.pool.next.shape[0]
    if m[M_NODE_FREE] + node_cap - m[M_NODE_HWM] < node_margin:
        nodes, planes = new_nodes(max(2 * node_cap, node_cap + node_margin), (store.nodes, store.planes))
        store = store._replace(nodes=nodes, planes=planes)
    if m[M_CHUNK_FREE] + chunk_cap - m[M_CHUNK_HWM] < chunk_margin:
        store = store._replace(pool=new_pool(max(2 * chunk_cap, chunk_cap + chunk_margin), store.pool))
    return store


# --------------------------------------------------------------------------------------------
# keys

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
# nodes and point chunks

@njit(cache=True, nogil=True)
def alloc_node(nd, pl, meta, layer, cx, cy, cz):
    """A fresh alive LEAF node of the given layer and voxel centre (from the free stack, else the high-water mark).
    The store's parts are passed apart here and below (nodes, planes, pool, meta): a call passes every array of the
    structs it takes."""
    if meta[M_NODE_FREE] > 0:
        meta[M_NODE_FREE] -= 1
        i = nd.free[meta[M_NODE_FREE]]
    else:
        i = meta[M_NODE_HWM]
        meta[M_NODE_HWM] += 1
    nd.layer[i] = layer
    nd.vcenter[i, 0] = cx
    nd.vcenter[i, 1] = cy
    nd.vcenter[i, 2] = cz
    for c in range(8):
        nd.child[i, c] = -1
    nd.state[i] = LEAF
    pl.count[i] = 0
    nd.stored[i] = 0
    nd.head[i] = -1
    nd.tail[i] = -1
    pl.lufa_run[i] = 0
    pl.pending[i] = 0
    nd.uid[i] = meta[M_UID]
    meta[M_UID] += 1
    nd.key[i] = -1
    nd.view_sum[i, :] = 0.0
    pl.center[i, :] = 0.0
    pl.A[i, :, :] = 0.0
    pl.evals[i, :] = 0.0
    pl.evecs[i, :, :] = 0.0      # all-zero evecs: first fit takes the eigen-solver's signs
    pl.cov6[i, :, :] = 0.0
    pl.eigvar[i, :] = 0.0
    pl.mom[i, :] = 0.0
    for f in range(N_FLAGS):
        nd.flags[i, f] = 0
    nd.flags[i, F_ALIVE] = 1
    return i


@njit(cache=True, nogil=True)
def release_points(nd, pool, meta, node):
    """Give a node's point chunks back to the pool."""
    c = nd.head[node]
    while c >= 0:
        nxt = pool.next[c]
        pool.free[meta[M_CHUNK_FREE]] = c
        meta[M_CHUNK_FREE] += 1
        c = nxt
    nd.head[node] = -1
    nd.tail[node] = -1
    nd.stored[node] = 0


@njit(cache=True, nogil=True, inline="always")
def append_point(stored, head, tail, c_next, c_pts, c_cov, c_views, c_free, meta, count, mom, vcenter, node,
                 src_p, src_c, src_v, j):
    """Store point j of (src_p, src_c, src_v) (point, covariance, view vector rows) at the end of a node's chunk
    list, count it in the node's plane and add it to the plane's moments about the voxel centre (the rigorous fit
    reads those; the stored points serve splits).

    Runs once per point, so it takes the arrays it writes (Nodes.stored/head/tail, Pool.next/pts/cov/views/free,
    meta, PlaneStates.count/mom, Nodes.vcenter), unpacked by name in the calling kernel, and rows by index: reading
    a field of the store, or a view of an array, costs an atomic reference count each time."""
    s = stored[node]
    if tail[node] < 0 or s % CHUNK == 0:
        if meta[M_CHUNK_FREE] > 0:
            meta[M_CHUNK_FREE] -= 1
            c = c_free[meta[M_CHUNK_FREE]]
        else:
            c = meta[M_CHUNK_HWM]
            meta[M_CHUNK_HWM] += 1
        c_next[c] = -1
        if tail[node] < 0:
            head[node] = c
        else:
            c_next[tail[node]] = c
        tail[node] = c
    slot = tail[node] * CHUNK + s % CHUNK
    for a in range(3):
        c_pts[slot, a] = src_p[j, a]
        c_views[slot, a] = src_v[j, a]
        for b in range(3):
            c_cov[slot, a, b] = src_c[j, a, b]
    stored[node] = s + 1
    count[node] += 1
    plane_moments_add_nb(mom, node, src_p[j, 0] - vcenter[node, 0], src_p[j, 1] - vcenter[node, 1],
                         src_p[j, 2] - vcenter[node, 2], src_c[j, 0, 0], 0.5 * (src_c[j, 0, 1] + src_c[j, 1, 0]),
                         0.5 * (src_c[j, 0, 2] + src_c[j, 2, 0]), src_c[j, 1, 1],
                         0.5 * (src_c[j, 1, 2] + src_c[j, 2, 1]), src_c[j, 2, 2])


@njit(cache=True, nogil=True, inline="always")
def mark_dirty(flags, dirty, meta, node):
    """Queue a node for the rigorous recompute of this update, once (Nodes.flags, Nodes.dirty, meta)."""
    if flags[node, F_DIRTY] == 0:
        flags[node, F_DIRTY] = 1
        dirty[meta[M_DIRTY_N]] = node
        meta[M_DIRTY_N] += 1


@njit(cache=True, nogil=True)
def remove_plane_event(nd, meta, node):
    """Record that an exported plane disappeared (split, no longer planar, or pruned)."""
    if nd.flags[node, F_EXPORTED] == 1:
        nd.removed[meta[M_REMOVED_N]] = nd.uid[node]
        meta[M_REMOVED_N] += 1
        nd.flags[node, F_EXPORTED] = 0


# --------------------------------------------------------------------------------------------
# pruning

@njit(cache=True, nogil=True)
def prune_kernel(M, D, px, py, pz, radius):
    """Drop every root voxel whose centre is farther than radius from (px, py, pz), with its subtree.
    Returns (roots dropped, nodes freed)."""
    nd = M.nodes
    meta = M.meta
    max_layer = M.ip[I_MAX_LAYER]
    r2 = radius * radius
    far = np.empty(len(D), dtype=np.int64)
    nf = 0
    for key, node in D.items():
        dx = nd.vcenter[node, 0] - px
        dy = nd.vcenter[node, 1] - py
        dz = nd.vcenter[node, 2] - pz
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
            n = stack[top]
            if nd.state[n] == SPLIT:
                for ci in range(8):
                    ch = nd.child[n, ci]
                    if ch >= 0:
                        stack[top] = ch
                        top += 1
            remove_plane_event(nd, meta, n)
            release_points(nd, M.pool, meta, n)
            nd.flags[n, F_ALIVE] = 0
            nd.free[meta[M_NODE_FREE]] = n
            meta[M_NODE_FREE] += 1
            freed += 1
    meta[M_PRUNED_ROOTS] += nf
    return nf, freed
