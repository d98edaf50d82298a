"""Adaptive voxel map with plane uncertainty (paper §VI-B association, §VI-C map update with LUFA).

Hash of root voxels (floor keys in metres) with an octree below each root (VoxelMap / PV-LIO),
plane statistics per voxel by the §VI-C policy of ``core/plane.py`` (the one `plane.IncrementalPlane` runs):
rigorous (eqs. (11), (13), evaluated in O(1) from moments the voxel accumulates, so a refit never reads the stored
points) below ``n_min``, after ``n_ctn`` consecutive LUFA steps, when the increment test fails and at ``n_max``;
LUFA (eqs. (12), (15)-(20)) once per added point otherwise (mode "lufa"); mode "rigorous" refits instead. Association returns, per point, the
best plane by likelihood with the residual of eq. (22) and its variance.
All per-point / per-voxel work runs in numba kernels on the named storage of ``voxel_map_storage``: insertion and
the update policy in ``voxel_map_update``, association in ``voxel_map_association``, read-out in
``voxel_map_export``.
"""
import logging
from typing import NamedTuple

import numpy as np
from numba import types
from numba.typed import Dict

from loglio2_ros.core import voxel_map_storage as St
from loglio2_ros.core.voxel_map_association import associate_kernel
from loglio2_ros.core.voxel_map_export import export_kernel, stats_kernel
from loglio2_ros.core.plane import plane_recompute_nb
from loglio2_ros.core.plane_lufa import plane_lufa_step_nb
from loglio2_ros.core.plane_rigorous import MOM_WS
from loglio2_ros.core.voxel_map_update import _merge_sort_by, insert_points, prepare_batch, process_dirty, split_node

log = logging.getLogger(__name__)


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
        ip = np.zeros(St.N_IP, dtype=np.int64)
        ip[St.I_MAX_LAYER] = self.max_layer
        ip[St.I_N_MAX] = self.max_points_size
        ip[St.I_N_MIN] = self.n_min
        ip[St.I_N_CTN] = self.n_ctn
        ip[St.I_MODE] = 0 if mode == "lufa" else 1
        if update_size_threshold < 0:
            raise ValueError("update_size_threshold must be >= 0")
        self.update_size_threshold = int(update_size_threshold)
        ip[St.I_REFIT] = self.update_size_threshold
        fp = np.zeros(St.N_FP)
        fp[St.P_VOXEL] = self.voxel_size
        fp[St.P_PLANAR] = self.plannar_threshold
        fp[St.P_LAMBDA_THR] = float(lambda_threshold)
        fp[St.P_NORMAL_THR] = float(normal_threshold)
        fp[St.P_SIGMA_NUM] = float(sigma_num)
        fp[St.P_INPLANE_K] = float(inplane_k)
        # margins that make one kernel step safe without reallocating
        self._ins_node_margin = self.max_layer + 2
        self._ins_chunk_margin = 2
        self._dirty_node_margin = 9
        self._dirty_chunk_margin = self.max_points_size // St.CHUNK + 10

        nodes, planes = St.new_nodes(max(int(initial_nodes), 16))
        pool = St.new_pool(max(int(initial_chunks), self._dirty_chunk_margin + 8))
        self._store = St.MapStore(nodes=nodes, planes=planes, pool=pool, meta=np.zeros(St.N_META, dtype=np.int64),
                                  ip=ip, fp=fp, lps=lps)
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
    def _grow(self, node_margin, chunk_margin):
        old = self._store
        self._store = St.grow_store(old, node_margin, chunk_margin)
        if self._store.nodes is not old.nodes:
            log.debug("voxel map: node storage grown to %d", self._store.nodes.layer.shape[0])
        if self._store.pool is not old.pool:
            log.debug("voxel map: point pool grown to %d chunks", self._store.pool.next.shape[0])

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
        before = self._store.meta.copy()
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
        n_ok = prepare_batch(p, c, nw, use_normals, sensor, use_sensor, self.voxel_size, views,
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
            t = insert_points(self._store, self._dict, p, c, views, order, t, self._ins_node_margin,
                              self._ins_chunk_margin)
        while True:
            self._grow(self._dirty_node_margin + 1, self._dirty_chunk_margin + 1)
            done = process_dirty(self._store, self._dirty_node_margin, self._dirty_chunk_margin)
            if done:
                break
        self._n_inserted += int(p.shape[0])
        self._n_updates += 1
        d = self._store.meta - before
        return {
            "points": int(p.shape[0]),
            "absorbed": int(d[St.M_ABSORBED]),
            "dropped_nonfinite": n_bad,
            "dropped_frozen": int(d[St.M_FROZEN_DROP]),
            "dropped_out_of_range": int(d[St.M_RANGE_DROP]),
            "new_roots": int(d[St.M_NEW_ROOTS]),
            "rigorous": int(d[St.M_RIGOROUS]),
            "lufa": int(d[St.M_LUFA]),
            "lufa_failed": int(d[St.M_LUFA_FAIL]),
            "ctn_forced": int(d[St.M_CTN_FORCED]),
            "splits": int(d[St.M_SPLITS]),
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
        associate_kernel(self._store, self._dict, p, c, use_sensor, sensor, valid, normal, center, residual, sigma2,
                         plane_var, plane_cov, bool(with_plane_cov))
        return Association(valid, normal, center, residual, sigma2, plane_var, plane_cov)

    def prune(self, position, force=False):
        """Drop root voxels farther than det_range from position (lazily: only once the position has
        moved prune_step since the last prune, unless force). Returns the number of roots dropped."""
        pos = np.asarray(position, dtype=np.float64).reshape(3)
        if (not force and self._last_prune is not None
                and np.linalg.norm(pos - self._last_prune) < self.prune_step):
            return 0
        self._last_prune = pos.copy()
        nf, freed = St.prune_kernel(self._store, self._dict, pos[0], pos[1], pos[2], self.det_range)
        if nf:
            log.debug("voxel map: pruned %d roots (%d nodes) beyond %.1f m", nf, freed, self.det_range)
        return int(nf)

    def stats(self):
        """Map statistics for summaries: voxels, planes, per-layer histograms, points, memory."""
        nodes, planes, frozen, pts_leaves, pts_stored = stats_kernel(self._store)
        m = self._store.meta
        nbytes = St.store_nbytes(self._store)
        nbytes += 48 * len(self._dict)          # typed dict entry (key, value, hash, index) estimate
        return {
            "roots": len(self._dict),
            "voxels": int(nodes.sum()),
            "planes": int(planes.sum()),
            "frozen": int(frozen),
            "voxels_per_layer": nodes.tolist(),
            "planes_per_layer": planes.tolist(),
            "points_inserted": self._n_inserted,
            "points_absorbed": int(m[St.M_ABSORBED]),
            "points_in_leaves": int(pts_leaves),
            "points_stored": int(pts_stored),
            "dropped_nonfinite": self._n_nonfinite,
            "dropped_frozen": int(m[St.M_FROZEN_DROP]),
            "dropped_out_of_range": int(m[St.M_RANGE_DROP]),
            "rigorous_updates": int(m[St.M_RIGOROUS]),
            "lufa_steps": int(m[St.M_LUFA]),
            "lufa_failed": int(m[St.M_LUFA_FAIL]),
            "ctn_forced": int(m[St.M_CTN_FORCED]),
            "splits": int(m[St.M_SPLITS]),
            "pruned_roots": int(m[St.M_PRUNED_ROOTS]),
            "node_capacity": int(self._store.nodes.layer.shape[0]),
            "chunk_capacity": int(self._store.pool.next.shape[0]),
            "bytes": int(nbytes),
        }

    def export_planes(self, changed_only=True):
        """Planes for visualisation (changed since the last export when changed_only) and removed ids.

        Returns dict: id (M,), center (M,3), basis (M,3,3) columns [u3 (max), u2, u1 = normal]
        right-handed, extents (M,3) = 3 sqrt(lambda) per basis column, trace_nn (M,) trace of the
        normal covariance, layer (M,), changed (M,) bool, removed (R,) ids of planes gone since the
        last export.
        """
        ids, centers, basis, extents, trace_nn, layers, changed = export_kernel(self._store, bool(changed_only))
        m = self._store.meta
        removed = self._store.nodes.removed[:int(m[St.M_REMOVED_N])].copy()
        m[St.M_REMOVED_N] = 0
        if removed.size and ids.size:
            removed = removed[~np.isin(removed, ids)]     # re-planarised since: an update, not a removal
        return {"id": ids, "center": centers, "basis": basis, "extents": extents,
                "trace_nn": trace_nn, "layer": layers, "changed": changed, "removed": removed}

    # ------------------------------------------------------------------ introspection (tests, tools)
    def planes(self):
        """All current planes as arrays (id, normal, center, evals, cov6, eigvar, count, layer, lufa_run =
        LUFA steps since the last rigorous recompute, voxel_center); does not touch the export flags."""
        nd, pl = self._store.nodes, self._store.planes
        hwm = int(self._store.meta[St.M_NODE_HWM])
        sel = np.flatnonzero((nd.flags[:hwm, St.F_ALIVE] == 1) & (nd.flags[:hwm, St.F_FITTED] == 1)
                             & (nd.state[:hwm] == St.PLANE))
        return {"id": nd.uid[sel].copy(), "normal": pl.evecs[sel, :, 0].copy(),
                "center": pl.center[sel].copy(), "evals": pl.evals[sel].copy(),
                "cov6": pl.cov6[sel].copy(), "eigvar": pl.eigvar[sel].copy(),
                "count": pl.count[sel].copy(), "layer": nd.layer[sel].copy(),
                "lufa_run": pl.lufa_run[sel].copy(),
                "voxel_center": nd.vcenter[sel].copy()}

    def __len__(self):
        return len(self._dict)


def warm_up_callees() -> None:
    """Compile (or load from numba's cache) the heavy callees of the map kernels with the signatures the kernels
    pass them: the LUFA step, the rigorous recompute from moments, the insertion-order sort and the split (on a
    throwaway map's root). For a process that fills the cache ahead of the one that runs the map."""
    vm = VoxelMap()
    M = vm._store
    pts = np.random.default_rng(1).normal(size=(8, 3)) * [1.0, 1.0, 0.01]
    covs = np.tile(np.eye(3) * 1e-4, (8, 1, 1))
    pl = M.planes
    plane_lufa_step_nb(np.int64(9), pl.center[0], pl.A[0], pl.evals[0], pl.evecs[0], pl.cov6[0], pl.eigvar[0],
                       pts[0], covs[0], 1e-3, 1e-3)
    pl.count[0] = 8
    plane_recompute_nb(pl, np.int64(0), M.nodes.vcenter, np.zeros(MOM_WS))
    _merge_sort_by(np.arange(4, dtype=np.int64), np.arange(4, dtype=np.int64), np.int64(4))
    split_node(M, St.alloc_node(M.nodes, M.planes, M.meta, np.int64(0), 0.8, 0.8, 0.8))
