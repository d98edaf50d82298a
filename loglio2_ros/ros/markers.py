"""Voxel-map plane markers for RViz / Foxglove (the planes of paper §V with their normal uncertainty).

One flat CYLINDER per plane from `VoxelMap.export_planes(changed_only=True)`: positioned at the plane
centre, oriented by the eigenvector basis [u3 (max), u2 (mid), u3 x u2 (normal)] (always right-handed;
the reference LOG-LIO2 code can emit a left-handed basis), scaled (3 sqrt(l3), 3 sqrt(l2), thin) and
coloured by jet((min(tr Sigma_nn, 0.25) / 0.25)^0.2) as in LOG-LIO2's pubSinglePlane. Only changed planes
are sent; removed planes (or voxels that stopped being planar) get a DELETE.

The numpy helpers (`jet`, `plane_orientations`, `plane_scales`, `plane_colors`) are ROS-free;
`PlaneMarkers.build` makes the visualization_msgs/MarkerArray.
"""
from __future__ import annotations

import logging
from typing import Dict, Optional, Set

import numpy as np

from loglio2_ros.core import so3

log = logging.getLogger(__name__)

NS = "plane"
ALPHA = 0.8
MIN_THICKNESS = 0.01  # m: a plane with lambda_1 ~ 0 is still visible
TRACE_SATURATION = 0.25  # tr(Sigma_nn) mapped to the top of the colour map


def jet(t: np.ndarray) -> np.ndarray:
    """Jet colour map (the reference's mapJet) of t in [0, 1] -> (K, 3) rgb in [0, 1]."""
    t = np.clip(np.asarray(t, dtype=float).reshape(-1), 0.0, 1.0)
    r = np.ones_like(t)
    g = np.ones_like(t)
    b = np.ones_like(t)
    m = t < 0.25
    r[m], g[m] = 0.0, 4.0 * t[m]
    m = (t >= 0.25) & (t < 0.5)
    r[m], b[m] = 0.0, 1.0 + 4.0 * (0.25 - t[m])
    m = (t >= 0.5) & (t < 0.75)
    r[m], b[m] = 4.0 * (t[m] - 0.5), 0.0
    m = t >= 0.75
    g[m], b[m] = 1.0 + 4.0 * (0.75 - t[m]), 0.0
    return np.stack([r, g, b], axis=1)


def plane_colors(trace_nn: np.ndarray, alpha: float = ALPHA) -> np.ndarray:
    """(K, 4) rgba from the trace of the normal covariance block: jet((min(tr, 0.25)/0.25)^0.2)."""
    tr = np.nan_to_num(np.asarray(trace_nn, dtype=float).reshape(-1), nan=TRACE_SATURATION,
                       posinf=TRACE_SATURATION)
    t = (np.clip(tr, 0.0, TRACE_SATURATION) / TRACE_SATURATION) ** 0.2
    return np.concatenate([jet(t), np.full((t.size, 1), alpha)], axis=1)


def right_handed(basis: np.ndarray) -> np.ndarray:
    """(K, 3, 3) orthonormal right-handed bases from bases whose first two columns are [u3 (max), u2 (mid)]:
    columns [u3, u2, u3 x u2]; the third column (the normal, up to sign) is recomputed."""
    B = np.asarray(basis, dtype=float).reshape(-1, 3, 3)
    u3, u2 = B[:, :, 0], B[:, :, 1]
    u3 = u3 / np.linalg.norm(u3, axis=1, keepdims=True)
    u2 = u2 - np.sum(u2 * u3, axis=1, keepdims=True) * u3  # re-orthogonalise round-off
    u2 = u2 / np.linalg.norm(u2, axis=1, keepdims=True)
    return np.stack([u3, u2, np.cross(u3, u2)], axis=2)


def plane_bases(evecs: np.ndarray) -> np.ndarray:
    """(K, 3, 3) right-handed marker bases from eigenvectors in columns for ascending eigenvalues [u1, u2, u3]."""
    E = np.asarray(evecs, dtype=float).reshape(-1, 3, 3)
    return right_handed(E[:, :, ::-1])


def orientations(bases: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions (x, y, z, w) of right-handed rotation matrices."""
    B = np.asarray(bases, dtype=float).reshape(-1, 3, 3)
    out = np.empty((B.shape[0], 4))
    for i in range(B.shape[0]):  # one call per plane (not per point), O(planes) at <= planes_rate Hz
        out[i] = so3.quat_from_matrix(np.ascontiguousarray(B[i]))
    return out


def plane_orientations(evecs: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions (x, y, z, w) of `plane_bases(evecs)`."""
    return orientations(plane_bases(evecs))


def plane_scales(evals: np.ndarray, min_thickness: float = MIN_THICKNESS) -> np.ndarray:
    """(K, 3) cylinder scale from ascending eigenvalues: (3 sqrt(l3), 3 sqrt(l2), max(2 sqrt(l1), min))."""
    lam = np.clip(np.asarray(evals, dtype=float).reshape(-1, 3), 0.0, None)
    s = np.sqrt(lam)
    return np.stack([3.0 * s[:, 2], 3.0 * s[:, 1], np.maximum(2.0 * s[:, 0], min_thickness)], axis=1)


def extent_scales(extents: np.ndarray, min_thickness: float = MIN_THICKNESS) -> np.ndarray:
    """(K, 3) cylinder scale from extents (3 sqrt(l3), 3 sqrt(l2), 3 sqrt(l1)) along the basis columns:
    the thickness is 2 sqrt(l1) (the reference's), at least `min_thickness`."""
    e = np.clip(np.asarray(extents, dtype=float).reshape(-1, 3), 0.0, None)
    return np.stack([e[:, 0], e[:, 1], np.maximum(e[:, 2] * (2.0 / 3.0), min_thickness)], axis=1)


def _field(planes: Dict[str, np.ndarray], *names: str) -> Optional[np.ndarray]:
    for n in names:
        if n in planes:
            return np.asarray(planes[n])
    return None


def marker_id(plane_id: int) -> int:
    """Marker.id is int32: fold the 64-bit plane ids into it."""
    return int(plane_id) % 2_147_483_647


class PlaneMarkers:
    """Turns successive `export_planes(changed_only=True)` exports into MarkerArrays of changes only.

    Export keys (arrays over K changed planes, `VoxelMap.export_planes`): `id` (K,), `center` (K,3),
    `basis` (K,3,3) columns [u3, u2, normal] with `extents` (K,3) = 3 sqrt(lambda) per column (or `evals`
    ascending with `evecs` in columns), `trace_nn` (K,) trace of the normal block of the 6x6 covariance;
    optional `is_plane` (K,) bool, `layer` (K,) int and `removed` (R,) ids of planes that no longer exist.
    """

    def __init__(self, max_layer: Optional[int] = None, frame_id: str = "camera_init"):
        self.max_layer = max_layer
        self.frame_id = frame_id
        self.shown: Set[int] = set()
        self.counters = {"markers_added": 0, "markers_deleted": 0, "planes_skipped_invalid": 0}

    def build(self, planes: Dict[str, np.ndarray], t: float):
        """MarkerArray with an ADD per changed plane and a DELETE per removed one, or None if nothing changed."""
        from visualization_msgs.msg import Marker, MarkerArray

        from loglio2_ros.ros.messages import stamp_msg

        ids = _field(planes, "id", "ids", "plane_id")
        n = 0 if ids is None else int(ids.shape[0])
        removed = _field(planes, "removed", "removed_ids", "deleted")
        delete_ids = set() if removed is None else {marker_id(i) for i in np.asarray(removed).reshape(-1)}
        keep = np.zeros(n, dtype=bool)
        if n:
            ids = ids.reshape(-1).astype(np.int64)
            center = _field(planes, "center", "centers").reshape(-1, 3).astype(float)
            basis = _field(planes, "basis")
            if basis is not None:
                basis = basis.reshape(-1, 3, 3).astype(float)
                size = _field(planes, "extents", "extent").reshape(-1, 3).astype(float)
            else:
                size = _field(planes, "evals", "eigenvalues").reshape(-1, 3).astype(float)
                basis = _field(planes, "evecs", "eigenvectors").reshape(-1, 3, 3).astype(float)
            trace = _field(planes, "trace_nn", "normal_cov_trace", "normal_trace")
            trace = np.full(n, TRACE_SATURATION) if trace is None else trace.reshape(-1).astype(float)
            is_plane = _field(planes, "is_plane", "plane")
            keep = np.ones(n, dtype=bool) if is_plane is None else is_plane.reshape(-1).astype(bool)
            layer = _field(planes, "layer", "layers")
            if layer is not None and self.max_layer is not None:
                keep &= layer.reshape(-1) <= self.max_layer
            finite = (np.isfinite(center).all(1) & np.isfinite(size).all(1) & np.isfinite(basis).all((1, 2)))
            self.counters["planes_skipped_invalid"] += int(np.count_nonzero(keep & ~finite))
            # a plane that is shown but no longer qualifies (stopped being planar, invalid) is deleted
            for i in np.flatnonzero(~(keep & finite)):
                mid = marker_id(ids[i])
                if mid in self.shown:
                    delete_ids.add(mid)
            keep &= finite
        stamp = stamp_msg(t)
        out = MarkerArray()
        markers = []
        if n and keep.any():
            sel = np.flatnonzero(keep)
            if "basis" in planes:
                quats = orientations(right_handed(basis[sel]))
                scales = extent_scales(size[sel])
            else:
                quats = plane_orientations(basis[sel])
                scales = plane_scales(size[sel])
            colors = plane_colors(trace[sel])
            for j, i in enumerate(sel):
                m = Marker()
                m.header.stamp = stamp
                m.header.frame_id = self.frame_id
                m.ns = NS
                m.id = marker_id(ids[i])
                m.type = Marker.CYLINDER
                m.action = Marker.ADD
                c = center[i]
                m.pose.position.x, m.pose.position.y, m.pose.position.z = float(c[0]), float(c[1]), float(c[2])
                q = quats[j]
                m.pose.orientation.x, m.pose.orientation.y = float(q[0]), float(q[1])
                m.pose.orientation.z, m.pose.orientation.w = float(q[2]), float(q[3])
                m.scale.x, m.scale.y, m.scale.z = (float(x) for x in scales[j])
                m.color.r, m.color.g, m.color.b, m.color.a = (float(x) for x in colors[j])
                markers.append(m)
                self.shown.add(m.id)
                delete_ids.discard(m.id)
        for mid in sorted(delete_ids):
            if mid not in self.shown:
                continue
            m = Marker()
            m.header.stamp = stamp
            m.header.frame_id = self.frame_id
            m.ns = NS
            m.id = mid
            m.action = Marker.DELETE
            markers.append(m)
            self.shown.discard(mid)
            self.counters["markers_deleted"] += 1
        if not markers:
            return None
        self.counters["markers_added"] += int(keep.sum()) if n else 0
        out.markers = markers
        return out

    def clear(self, t: float):
        """A DELETEALL marker array (after a pipeline reset)."""
        from visualization_msgs.msg import Marker, MarkerArray

        from loglio2_ros.ros.messages import stamp_msg

        m = Marker()
        m.header.stamp = stamp_msg(t)
        m.header.frame_id = self.frame_id
        m.ns = NS
        m.action = Marker.DELETEALL
        self.shown.clear()
        out = MarkerArray()
        out.markers = [m]
        return out
