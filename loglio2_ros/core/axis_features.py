"""Degeneracy-aware point selection, an optional strategy of the estimator step beyond the paper (which leaves
near-degenerate scenes such as a tunnel to the plain iEKF; FAST-LIO2 and LOG-LIO2 have no equivalent).

When an iterated update reports a weak position axis a (`ieskf.iterated_update`, info['weak_axes']), the next
scan's undistorted, not downsampled points whose Ring FALS normal lies along a are candidates. They are associated
with local planes fitted in a small feature map of such points (a voxel of the map mixes the few thin faces that
face the axis with the wall around them), and their point-to-plane rows (eq. (22), weighted as eq. (23)) are
flagged as aligned with the weak axis, so they keep their information along it. The feature map then takes the
scan's candidates at the updated pose.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
from scipy.spatial import cKDTree

from loglio2_ros.core import ieskf
from loglio2_ros.core.config import AxisFeaturesConfig


class Candidates(NamedTuple):
    """Candidate points of one scan, LiDAR frame: points (k, 3), Ring FALS normals (k, 3), covariances (k, 3, 3)."""

    points: np.ndarray
    normals: np.ndarray
    covs: np.ndarray


class AxisFeatureMap:
    """World points whose Ring FALS normal faces a weak axis, with local planes fitted on demand."""

    def __init__(self, cfg: AxisFeaturesConfig):
        self.cfg = cfg
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self._tree = None

    def __len__(self):
        return int(self.points.shape[0])

    def add(self, points_w: np.ndarray, normals_w: np.ndarray, position: np.ndarray, max_range: float) -> None:
        """Append world points and normals; keep those within max_range of `position`, the newest max_points."""
        pts = np.vstack([self.points, points_w])
        nrm = np.vstack([self.normals, normals_w])
        d = pts - position
        near = np.einsum("ij,ij->i", d, d) <= max_range ** 2
        pts, nrm = pts[near], nrm[near]
        n_max = self.cfg.max_points
        if pts.shape[0] > n_max:  # oldest first out
            pts, nrm = pts[-n_max:], nrm[-n_max:]
        self.points, self.normals = pts, nrm
        self._tree = None

    def associate(self, q: np.ndarray, nq: np.ndarray):
        """Local plane of each query point q (m, 3) with normal nq (m, 3), world frame.

        The plane is the PCA of up to `neighbors` map points within `radius` whose normals agree with nq
        (cosine > normal_agree), at least `min_neighbors` of them; it is kept when its normal agrees with nq, its
        RMS thickness is at most `thickness` and it is planar (second eigenvalue > 4x the smallest).
        -> (valid (m,), normal (m, 3), center (m, 3), var (m,)): var is the variance of the point-to-plane
        distance from the fit, lambda_0 / n along the normal plus the tilt term lambda_0 / (n lambda_1) |q - c|^2.
        """
        cfg = self.cfg
        m = q.shape[0]
        valid = np.zeros(m, dtype=bool)
        normal = np.zeros((m, 3))
        center = np.zeros((m, 3))
        var = np.zeros(m)
        n_map = len(self)
        if m == 0 or n_map < cfg.min_neighbors:
            return valid, normal, center, var
        if self._tree is None:
            self._tree = cKDTree(self.points)
        k = min(cfg.neighbors, n_map)
        dist, idx = self._tree.query(q, k=k, distance_upper_bound=cfg.radius)
        dist, idx = dist.reshape(m, k), idx.reshape(m, k)
        found = np.isfinite(dist)
        idx_c = np.where(found, idx, 0)
        P = self.points[idx_c]  # (m, k, 3)
        Nn = self.normals[idx_c]
        use = found & (np.einsum("mkj,mj->mk", Nn, nq) > cfg.normal_agree)
        cnt = use.sum(axis=1)
        ok = cnt >= cfg.min_neighbors
        if not ok.any():
            return valid, normal, center, var
        w = use[ok].astype(float)
        Po = P[ok]
        c = np.einsum("mk,mkj->mj", w, Po) / cnt[ok, None]
        D = (Po - c[:, None, :]) * w[:, :, None]
        C = np.einsum("mki,mkj->mij", D, D) / cnt[ok, None, None]
        lam, vec = np.linalg.eigh(C)
        u = vec[:, :, 0]
        nqo = nq[ok]
        s = np.einsum("mj,mj->m", u, nqo)
        u = u * np.where(s < 0, -1.0, 1.0)[:, None]
        good = ((np.abs(s) > cfg.normal_agree) & (lam[:, 0] <= cfg.thickness ** 2)
                & (lam[:, 1] > 4.0 * lam[:, 0]))
        rows = np.flatnonzero(ok)[good]
        valid[rows] = True
        normal[rows] = u[good]
        center[rows] = c[good]
        n_nb = cnt[ok][good]
        dq = q[rows] - c[good]
        var[rows] = lam[good, 0] / n_nb * (1.0 + np.einsum("mj,mj->m", dq, dq) / lam[good, 1])
        return valid, normal, center, var


class AxisFeatures:
    """The strategy: candidate selection, their measurement rows and the feature map of one run.

    R_LI, t_LI: the LiDAR-to-IMU extrinsic; covariance(points_l) -> (k, 3, 3): the range + bearing point
    covariance of eq. (5) the estimator uses for its points."""

    def __init__(self, cfg: AxisFeaturesConfig, R_LI: np.ndarray, t_LI: np.ndarray, covariance):
        self.cfg = cfg
        self.R_LI, self.t_LI = R_LI, t_LI
        self._covariance = covariance
        self.map = AxisFeatureMap(cfg)

    def candidates(self, pts_l: np.ndarray, normals_l: Optional[np.ndarray], R: np.ndarray,
                   weak_axes: np.ndarray) -> Optional[Candidates]:
        """The points whose Ring FALS normal, rotated to the world by the body attitude R, has |n . a| >=
        normal_min for a weak world axis a (the best aligned max_candidates); None without a weak axis."""
        if weak_axes.shape[0] == 0 or normals_l is None or pts_l.shape[0] == 0:
            return None
        n_w = normals_l @ (R @ self.R_LI).T
        align = np.abs(n_w @ weak_axes.T).max(axis=1)  # NaN normals compare False
        idx = np.flatnonzero(align >= self.cfg.normal_min)
        if idx.size == 0:
            return None
        if idx.size > self.cfg.max_candidates:
            idx = idx[np.argsort(-align[idx], kind="stable")[:self.cfg.max_candidates]]
        pts = np.ascontiguousarray(pts_l[idx])
        return Candidates(pts, np.ascontiguousarray(normals_l[idx]), self._covariance(pts))

    def rows(self, state: ieskf.State, cand: Candidates, P_pos: np.ndarray):
        """Point-to-plane rows (H (k, 6), z (k,), sigma^2 (k,)) of the candidates against the feature map's
        local planes, eq. (22); sigma^2 = n^T Sigma_L n + the fit's variance. A row is kept when its residual
        passes a 3-sigma gate that includes the prior position covariance P_pos (3, 3) along the normal."""
        pts_b = cand.points @ self.R_LI.T + self.t_LI
        R_wl = state.R @ self.R_LI
        q = pts_b @ state.R.T + state.p
        valid, n_w, c_w, var = self.map.associate(q, cand.normals @ R_wl.T)
        i = np.flatnonzero(valid)
        n_w, c_w = n_w[i], c_w[i]
        h = np.einsum("ij,ij->i", n_w, q[i] - c_w)
        n_l = n_w @ R_wl  # the plane normal in the LiDAR frame
        sigma2 = np.einsum("ij,ijk,ik->i", n_l, cand.covs[i], n_l) + var[i]
        gate = h * h <= 9.0 * (sigma2 + np.einsum("ij,jk,ik->i", n_w, P_pos, n_w))
        i, n_w, h, sigma2 = i[gate], n_w[gate], h[gate], np.maximum(sigma2[gate], 1e-12)
        return ieskf.point_to_plane_jacobian(state.R, pts_b[i], n_w), -h, sigma2

    def add(self, cand: Candidates, state: ieskf.State, max_range: float) -> None:
        """The candidates, at the updated pose, into the feature map."""
        R_wl = state.R @ self.R_LI
        self.map.add((cand.points @ self.R_LI.T + self.t_LI) @ state.R.T + state.p, cand.normals @ R_wl.T,
                     state.p, max_range)
