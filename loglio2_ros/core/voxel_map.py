"""Adaptive voxel map with plane uncertainty (paper §VI-B association, §VI-C map update with LUFA).

Hash of root voxels (floor keys in metres) with an octree below each root (VoxelMap / PV-LIO),
plane statistics per voxel from the kernels of ``core/plane.py``: rigorous (eqs. (11), (13), evaluated in O(1)
from moments the voxel accumulates, so a refit never reads the stored points) below
``n_min``, after ``n_ctn`` consecutive LUFA steps, when the increment test fails and at ``n_max``;
LUFA (eqs. (12), (15)-(20)) once per added point otherwise. Association returns, per point, the
best plane by likelihood with the residual of eq. (22) and its variance.
All per-point / per-voxel work runs in the numba kernels of ``voxel_map_kernels``.
"""
import logging
from typing import NamedTuple

import numpy as np
from numba import types
from numba.typed import Dict

from loglio2_ros.core import voxel_map_kernels as K

log = logging.getLogger(__name__)

_NODE_FIELDS = (
    # name, trailing shape, dtype, fill
    ("layer", (), np.int64, 0),
    ("vcenter", (3,), np.float64, 0.0),
    ("child", (8,), np.int64, -1),
    ("state", (), np.int64, 0),
    ("count", (), np.int64, 0),
    ("stored", (), np.int64, 0),
    ("head", (), np.int64, -1),
    ("tail", (), np.int64, -1),
    ("lufa", (), np.int64, 0),
    ("uid", (), np.int64, 0),
    ("key", (), np.int64, -1),
    ("view", (3,), np.float64, 0.0),
    ("center", (3,), np.float64, 0.0),
    ("A", (3, 3), np.float64, 0.0),
    ("evals", (3,), np.float64, 0.0),
    ("evecs", (3, 3), np.float64, 0.0),
    ("cov6", (6, 6), np.float64, 0.0),
    ("eigvar", (3,), np.float64, 0.0),
    ("flags", (K.N_FLAGS,), np.uint8, 0),
    ("pending", (), np.int64, 0),
    ("mom", (K.MOM_SIZE,), np.float64, 0.0),     # moments of the points about vcenter (plane.MOM_SIZE)
)


class Association(NamedTuple):
    """Per point: valid, plane normal (oriented), plane centre, residual n^T (p - q) (eq. (22)),
    its variance sigma^2 = J Sigma_plane J^T + n^T Sigma_p n, the plane's share J Sigma_plane J^T of it
    (J = [(p - q)^T, -n^T]), and the plane 6x6 covariance over [n; q] ((0, 6, 6) when not requested)."""
    valid: np.ndarray
    normal: np.ndarray
    center: np.ndarray
    residual: np.ndarray
    sigma2: np.ndarray
    plane_var: np.ndarray
    plane_cov: np.ndarray


class VoxelMap:
    """Probabilistic adaptive voxel map (root hash + octree) with LUFA-driven plane updates.

    mode: "lufa" (LOG-LIO2 policy of §VI-C) or "rigorous" (rigorous recompute of every voxel that
    received points, once per update batch, like PV-LIO / LOG2-i).
    update_size_threshold: wherever the rigorous form applies (below n_min, rigorous mode) a fitted
    voxel is recomputed once more than this many points are pending (reference: 5, i.e. every 6th
    point, at most once per batch); 0 recomputes after every batch that brought a point.
    check_normal: in `associate`, reject planes whose oriented normal faces away from `sensor_pos`.
    """

    def __init__(self, voxel_size=1.6, max_layer=3, layer_point_size=(5, 5, 5, 5, 5),
                 plannar_threshold=0.01, max_points_size=1000, n_min=200, n_ctn=100,
                 lambda_threshold=1e-3, normal_threshold=1e-3, det_range=100.0, mode="lufa",
                 check_normal=True, sigma_num=3.0, inplane_k=3.0,
                 update_size_threshold=5,
                 prune_step=None, initial_nodes=32768, initial_chunks=65536):
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        if not 0 <= int(max_layer) <= 8:
            raise ValueError(f"max_layer must be in 0..8, got {max_layer}")
        lps = np.asarray(layer_point_size, dtype=np.int64).ravel()
        if lps.size < max_layer + 1:
            if lps.size == 0:
                raise ValueError("layer_point_size must not be empty")
            lps = np.concatenate([lps, np.full(max_layer + 1 - lps.size, lps[-1], dtype=np.int64)])
        if np.any(lps < 3):
            raise ValueError(f"layer_point_size entries must be >= 3, got {layer_point_size}")
        if mode not in ("lufa", "rigorous"):
            raise ValueError(f"mode must be 'lufa' or 'rigorous', got {mode!r}")
        if max_points_size <= int(lps.max()):
            raise ValueError("max_points_size must exceed every layer_point_size")
        if n_ctn < 1 or n_min < 0:
            raise ValueError("n_ctn must be >= 1 and n_min >= 0")
        self.voxel_size = float(voxel_size)
        self.max_layer = int(max_layer)
        self.layer_point_size = lps
        self.plannar_threshold = float(plannar_threshold)
        self.max_points_size = int(max_points_size)
        self.n_min = int(n_min)
        self.n_ctn = int(n_ctn)
        self.det_range = float(det_range)
        self.mode = mode
        self.check_normal = bool(check_normal)
        self.prune_step = 0.05 * self.det_range if prune_step is None else float(prune_step)
        self._ip = np.zeros(K.N_IP, dtype=np.int64)
        self._ip[K.I_MAX_LAYER] = self.max_layer
        self._ip[K.I_N_MAX] = self.max_points_size
        self._ip[K.I_N_MIN] = self.n_min
        self._ip[K.I_N_CTN] = self.n_ctn
        self._ip[K.I_MODE] = 0 if mode == "lufa" else 1
        if update_size_threshold < 0:
            raise ValueError("update_size_threshold must be >= 0")
        self.update_size_threshold = int(update_size_threshold)
        self._ip[K.I_REFIT] = self.update_size_threshold
        self._fp = np.zeros(K.N_FP)
        self._fp[K.P_VOXEL] = self.voxel_size
        self._fp[K.P_PLANAR] = self.plannar_threshold
        self._fp[K.P_LAMBDA_THR] = float(lambda_threshold)
        self._fp[K.P_NORMAL_THR] = float(normal_threshold)
        self._fp[K.P_SIGMA_NUM] = float(sigma_num)
        self._fp[K.P_INPLANE_K] = float(inplane_k)
        # margins that make one kernel step safe without reallocating
        self._ins_node_margin = self.max_layer + 2
        self._ins_chunk_margin = 2
        self._dirty_node_margin = 9
        self._dirty_chunk_margin = self.max_points_size // K.CHUNK + 10

        self._meta = np.zeros(K.N_META, dtype=np.int64)
        self._nodes = {}
        self._alloc_nodes(max(int(initial_nodes), 16))
        self._alloc_chunks(max(int(initial_chunks), self._dirty_chunk_margin + 8))
        self._dict = Dict.empty(key_type=types.int64, value_type=types.int64)
        self._views_buf = np.empty((0, 3))
        self._order_buf = np.empty(0, dtype=np.int64)
        self._no_normals = np.zeros((1, 3))
        self._no_sensor = np.zeros(3)
        self._last_prune = None
        self._n_inserted = 0
        self._n_nonfinite = 0
        self._n_updates = 0

    # ------------------------------------------------------------------ storage
    def _alloc_nodes(self, cap):
        old = self._nodes
        new = {}
        for name, shape, dtype, fill in _NODE_FIELDS:
            # zero fill through calloc: pages of unused capacity are never touched (no RSS, no cost)
            a = np.zeros((cap,) + shape, dtype=dtype) if fill == 0 else np.full((cap,) + shape, fill, dtype=dtype)
            if name in old:
                n = old[name].shape[0]
                a[:n] = old[name]
            new[name] = a
        for name in ("free_nodes", "dirty", "removed"):
            a = np.zeros(cap, dtype=np.int64)
            if name in old:
                a[:old[name].shape[0]] = old[name]
            new[name] = a
        self._nodes = new
        self._S = tuple(new[f[0]] for f in _NODE_FIELDS)
        self._node_cap = cap

    def _alloc_chunks(self, cap):
        old = getattr(self, "_chunks", None)
        nxt = np.full(cap, -1, dtype=np.int64)
        pts = np.zeros((cap * K.CHUNK, 3))
        cov = np.zeros((cap * K.CHUNK, 3, 3))
        view = np.zeros((cap * K.CHUNK, 3))
        free = np.zeros(cap, dtype=np.int64)
        if old is not None:
            n = old[0].shape[0]
            nxt[:n] = old[0]
            pts[:n * K.CHUNK] = old[1]
            cov[:n * K.CHUNK] = old[2]
            view[:n * K.CHUNK] = old[3]
            free[:n] = self._free_chunks
        self._chunks = (nxt, pts, cov, view)
        self._free_chunks = free
        self._chunk_cap = cap

    def _grow(self, node_margin, chunk_margin):
        m = self._meta
        free_n = m[K.M_NODE_FREE] + self._node_cap - m[K.M_NODE_HWM]
        free_c = m[K.M_CHUNK_FREE] + self._chunk_cap - m[K.M_CHUNK_HWM]
        if free_n < node_margin:
            cap = max(2 * self._node_cap, self._node_cap + node_margin)
            log.debug("voxel map: growing node storage %d -> %d", self._node_cap, cap)
            self._alloc_nodes(cap)
        if free_c < chunk_margin:
            cap = max(2 * self._chunk_cap, self._chunk_cap + chunk_margin)
            log.debug("voxel map: growing point pool %d -> %d chunks", self._chunk_cap, cap)
            self._alloc_chunks(cap)

    # ------------------------------------------------------------------ inputs
    @staticmethod
    def _check_points(points_w, covs_w):
        p = np.ascontiguousarray(points_w, dtype=np.float64)
        c = np.ascontiguousarray(covs_w, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_w must be (N, 3), got {p.shape}")
        if c.shape != (p.shape[0], 3, 3):
            raise ValueError(f"covs_w must be (N, 3, 3) matching points, got {c.shape}")
        return p, c

    # ------------------------------------------------------------------ public API
    def update(self, points_w, covs_w, normals_w=None, sensor_pos=None):
        """Insert a batch of world points with world covariances (and optional world Ring-FALS normals).

        New voxels are created, existing ones updated by the §VI-C policy. Returns a dict of counts
        for this batch (inserted, dropped, rigorous recomputes, LUFA steps, splits, new roots).
        """
        p, c = self._check_points(points_w, covs_w)
        before = self._meta.copy()
        N = p.shape[0]
        if self._views_buf.shape[0] < N:
            cap = max(N, 2 * self._views_buf.shape[0])
            self._views_buf = np.empty((cap, 3))
            self._order_buf = np.empty(cap, dtype=np.int64)
        views = self._views_buf[:N]
        use_normals = normals_w is not None
        if use_normals:
            nw = np.ascontiguousarray(normals_w, dtype=np.float64)
            if nw.shape != p.shape:
                raise ValueError(f"normals_w must be (N, 3) like points, got {nw.shape}")
        else:
            nw = self._no_normals
        use_sensor = sensor_pos is not None
        sensor = (np.asarray(sensor_pos, dtype=np.float64).reshape(3) if use_sensor else self._no_sensor)
        n_ok = K.prepare_batch(p, c, nw, use_normals, sensor, use_sensor, self.voxel_size, views,
                               self._order_buf)
        order = self._order_buf[:n_ok]
        n_bad = N - n_ok
        if n_bad:
            self._n_nonfinite += n_bad
            log.debug("voxel map update: %d non-finite points dropped", n_bad)
        t = 0
        n = order.shape[0]
        while t < n:
            self._grow(self._ins_node_margin + 1, self._ins_chunk_margin + 1)
            t = K.insert_points(self._S, self._chunks, self._meta, self._nodes["free_nodes"],
                                self._free_chunks, self._nodes["dirty"], self._dict, self._ip,
                                self._fp, self.layer_point_size, p, c, views, order, t,
                                self._ins_node_margin, self._ins_chunk_margin)
        while True:
            self._grow(self._dirty_node_margin + 1, self._dirty_chunk_margin + 1)
            done = K.process_dirty(self._S, self._chunks, self._meta, self._nodes["free_nodes"],
                                   self._free_chunks, self._nodes["dirty"], self._nodes["removed"],
                                   self._ip, self._fp, self.layer_point_size, self._dirty_node_margin,
                                   self._dirty_chunk_margin)
            if done:
                break
        self._n_inserted += int(p.shape[0])
        self._n_updates += 1
        d = self._meta - before
        return {
            "points": int(p.shape[0]),
            "absorbed": int(d[K.M_ABSORBED]),
            "dropped_nonfinite": n_bad,
            "dropped_frozen": int(d[K.M_FROZEN_DROP]),
            "dropped_out_of_range": int(d[K.M_RANGE_DROP]),
            "new_roots": int(d[K.M_NEW_ROOTS]),
            "rigorous": int(d[K.M_RIGOROUS]),
            "lufa": int(d[K.M_LUFA]),
            "lufa_failed": int(d[K.M_LUFA_FAIL]),
            "ctn_forced": int(d[K.M_CTN_FORCED]),
            "splits": int(d[K.M_SPLITS]),
        }

    def associate(self, points_w, covs_w, sensor_pos=None, with_plane_cov=True):
        """Best plane per world point (covariances include pose uncertainty for the gate).

        with_plane_cov=False skips the (N, 6, 6) plane covariances (the filter needs only plane_var)."""
        p, c = self._check_points(points_w, covs_w)
        n = p.shape[0]
        valid = np.empty(n, dtype=np.bool_)
        normal = np.empty((n, 3))
        center = np.empty((n, 3))
        residual = np.empty(n)
        sigma2 = np.empty(n)
        plane_var = np.empty(n)
        plane_cov = np.empty((n if with_plane_cov else 0, 6, 6))
        use_sensor = sensor_pos is not None and self.check_normal
        sensor = (np.asarray(sensor_pos, dtype=np.float64).reshape(3) if sensor_pos is not None
                  else np.zeros(3))
        K.associate_kernel(self._S, self._dict, self._fp, self._ip, p, c, use_sensor, sensor,
                           valid, normal, center, residual, sigma2, plane_var, plane_cov, bool(with_plane_cov))
        return Association(valid, normal, center, residual, sigma2, plane_var, plane_cov)

    def prune(self, position, force=False):
        """Drop root voxels farther than det_range from position (lazily: only once the position has
        moved prune_step since the last prune, unless force). Returns the number of roots dropped."""
        pos = np.asarray(position, dtype=np.float64).reshape(3)
        if (not force and self._last_prune is not None
                and np.linalg.norm(pos - self._last_prune) < self.prune_step):
            return 0
        self._last_prune = pos.copy()
        nf, freed = K.prune_kernel(self._S, self._chunks, self._meta, self._nodes["free_nodes"],
                                   self._free_chunks, self._nodes["removed"], self._dict, self._fp,
                                   self._ip, pos[0], pos[1], pos[2], self.det_range)
        if nf:
            log.debug("voxel map: pruned %d roots (%d nodes) beyond %.1f m", nf, freed, self.det_range)
        return int(nf)

    def stats(self):
        """Map statistics for summaries: voxels, planes, per-layer histograms, points, memory."""
        nodes, planes, frozen, pts_leaves, pts_stored = K.stats_kernel(self._S, self._meta, self.max_layer)
        m = self._meta
        # storage in use (up to the high-water marks; capacity beyond them is reserved address space only)
        nbytes = sum(a.nbytes for a in self._nodes.values()) * int(m[K.M_NODE_HWM]) // self._node_cap
        nbytes += (sum(a.nbytes for a in self._chunks) + self._free_chunks.nbytes) * int(m[K.M_CHUNK_HWM]) // self._chunk_cap
        nbytes += 48 * len(self._dict)          # typed dict entry (key, value, hash, index) estimate
        return {
            "roots": len(self._dict),
            "voxels": int(nodes.sum()),
            "planes": int(planes.sum()),
            "frozen": int(frozen),
            "voxels_per_layer": nodes.tolist(),
            "planes_per_layer": planes.tolist(),
            "points_inserted": self._n_inserted,
            "points_absorbed": int(m[K.M_ABSORBED]),
            "points_in_leaves": int(pts_leaves),
            "points_stored": int(pts_stored),
            "dropped_nonfinite": self._n_nonfinite,
            "dropped_frozen": int(m[K.M_FROZEN_DROP]),
            "dropped_out_of_range": int(m[K.M_RANGE_DROP]),
            "rigorous_updates": int(m[K.M_RIGOROUS]),
            "lufa_steps": int(m[K.M_LUFA]),
            "lufa_failed": int(m[K.M_LUFA_FAIL]),
            "ctn_forced": int(m[K.M_CTN_FORCED]),
            "splits": int(m[K.M_SPLITS]),
            "pruned_roots": int(m[K.M_PRUNED_ROOTS]),
            "node_capacity": self._node_cap,
            "chunk_capacity": self._chunk_cap,
            "bytes": int(nbytes),
        }

    def export_planes(self, changed_only=True):
        """Planes for visualisation (changed since the last export when changed_only) and removed ids.

        Returns dict: id (M,), center (M,3), basis (M,3,3) columns [u3 (max), u2, u1 = normal]
        right-handed, extents (M,3) = 3 sqrt(lambda) per basis column, trace_nn (M,) trace of the
        normal covariance, layer (M,), changed (M,) bool, removed (R,) ids of planes gone since the
        last export.
        """
        ids, centers, basis, extents, trace_nn, layers, changed = K.export_kernel(
            self._S, self._meta, bool(changed_only))
        nr = int(self._meta[K.M_REMOVED_N])
        removed = self._nodes["removed"][:nr].copy()
        self._meta[K.M_REMOVED_N] = 0
        if removed.size and ids.size:
            removed = removed[~np.isin(removed, ids)]     # re-planarised since: an update, not a removal
        return {"id": ids, "center": centers, "basis": basis, "extents": extents,
                "trace_nn": trace_nn, "layer": layers, "changed": changed, "removed": removed}

    # ------------------------------------------------------------------ introspection (tests, tools)
    def planes(self):
        """All current planes as arrays (id, normal, center, evals, cov6, eigvar, count, layer, lufa_run =
        LUFA steps since the last rigorous recompute, voxel_center); does not touch the export flags."""
        f = self._nodes["flags"]
        hwm = int(self._meta[K.M_NODE_HWM])
        sel = np.flatnonzero((f[:hwm, K.F_ALIVE] == 1) & (f[:hwm, K.F_FITTED] == 1)
                             & (self._nodes["state"][:hwm] == K.PLANE))
        nd = self._nodes
        return {"id": nd["uid"][sel].copy(), "normal": nd["evecs"][sel, :, 0].copy(),
                "center": nd["center"][sel].copy(), "evals": nd["evals"][sel].copy(),
                "cov6": nd["cov6"][sel].copy(), "eigvar": nd["eigvar"][sel].copy(),
                "count": nd["count"][sel].copy(), "layer": nd["layer"][sel].copy(),
                "lufa_run": nd["lufa"][sel].copy(),
                "voxel_center": nd["vcenter"][sel].copy()}

    def __len__(self):
        return len(self._dict)
