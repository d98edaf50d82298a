"""The accumulated map cloud behind `Laser_map`, the `map_save` service and `pcd_save.*` (ROS-free).

`MapCloud` keeps the first point of every `leaf`-sized voxel the registered scans touch (world frame), with its
intensity: bounded by the mapped volume, not by the run length. `ScanChunks` gathers the registered scans of
`pcd_save.interval` scans for the per-interval files. Both are fed from the node's worker thread and read by the
service from the executor thread, so they lock.
"""
from __future__ import annotations

import threading
from typing import List, Tuple

import numpy as np

KEY_BITS = 21  # per axis: +-2^20 leaves (+-210 km at 0.2 m)
_OFF = 1 << (KEY_BITS - 1)


def voxel_keys(points: np.ndarray, leaf: float) -> np.ndarray:
    """(N,) int64 keys of the leaf voxels of (N, 3) points (21 bits per axis)."""
    idx = np.floor(np.asarray(points, dtype=np.float64) / leaf).astype(np.int64) + _OFF
    idx = np.clip(idx, 0, (1 << KEY_BITS) - 1)
    return (idx[:, 0] << (2 * KEY_BITS)) | (idx[:, 1] << KEY_BITS) | idx[:, 2]


def registered_points(res) -> Tuple[np.ndarray, np.ndarray]:
    """(points, intensity) of a ScanResult: the dense registered cloud, else the downsampled one."""
    for pts, inten in ((res.points_world_dense, res.intensity_world_dense), (res.points_world, res.intensity_world)):
        if pts is not None and len(pts):
            return pts, inten
    return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)


class MapCloud:
    """First point per voxel of `leaf` m over every scan added."""

    def __init__(self, leaf: float):
        self.leaf = float(leaf)
        self._lock = threading.Lock()
        self.clear()

    def clear(self) -> None:
        with self._lock:
            self._keys = np.zeros(0, np.int64)  # sorted
            self._pts: List[np.ndarray] = []
            self._inten: List[np.ndarray] = []
            self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, points: np.ndarray, intensity=None) -> int:
        """Add the points of new voxels (the first of each); returns how many were added."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if pts.shape[0] == 0:
            return 0
        finite = np.isfinite(pts).all(axis=1)
        pts = pts[finite]
        inten = (np.zeros(pts.shape[0], np.float32) if intensity is None or len(intensity) != len(finite)
                 else np.asarray(intensity, dtype=np.float32)[finite])
        keys = voxel_keys(pts, self.leaf)
        keys, first = np.unique(keys, return_index=True)  # first point of each voxel within the scan
        with self._lock:
            pos = np.searchsorted(self._keys, keys)
            known = (pos < self._keys.shape[0]) & (self._keys[np.minimum(pos, self._keys.shape[0] - 1)] == keys) \
                if self._keys.shape[0] else np.zeros(keys.shape[0], bool)
            new = ~known
            if not new.any():
                return 0
            self._keys = np.insert(self._keys, pos[new], keys[new])
            sel = first[new]
            self._pts.append(pts[sel])
            self._inten.append(inten[sel])
            self._n += int(sel.shape[0])
            return int(sel.shape[0])

    def add_result(self, res) -> Tuple[np.ndarray, np.ndarray]:
        """Add a ScanResult's registered points (the dense ones when it has them); returns (points, intensity)
        added from (for pcd_save.interval chunks)."""
        pts, inten = registered_points(res)
        if len(pts):
            self.add(pts, inten)
        return pts, inten

    def save(self, path, frame_id: str):
        """The whole map as a binary PCD (io/pcd.py); returns (path, points)."""
        from loglio2_ros.io.pcd import write_pcd

        pts, inten = self.arrays()
        return write_pcd(path, pts, inten, frame_id), int(len(pts))

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """((N, 3) float32 points, (N,) float32 intensity) of the whole map (a copy)."""
        with self._lock:
            if len(self._pts) > 1:  # compact, so later calls are cheap
                self._pts = [np.concatenate(self._pts)]
                self._inten = [np.concatenate(self._inten)]
            if not self._pts:
                return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
            return self._pts[0].copy(), self._inten[0].copy()


class ScanChunks:
    """The registered scans since the last `take()` (for pcd_save.interval files)."""

    def __init__(self):
        self._pts: List[np.ndarray] = []
        self._inten: List[np.ndarray] = []
        self.scans = 0

    def add(self, points: np.ndarray, intensity=None) -> None:
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        self._pts.append(pts)
        self._inten.append(np.zeros(pts.shape[0], np.float32) if intensity is None or len(intensity) != len(pts)
                           else np.asarray(intensity, dtype=np.float32))
        self.scans += 1

    def take(self) -> Tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate(self._pts) if self._pts else np.zeros((0, 3), np.float32)
        inten = np.concatenate(self._inten) if self._inten else np.zeros(0, np.float32)
        self._pts, self._inten, self.scans = [], [], 0
        return pts, inten
