"""Point normals from the scan's own 3-D neighbours, for clouds without a ring structure (paper §VI-A).

Ring FALS (`ring_fals.py`) needs a ring x azimuth range image; a non-repetitive pattern (Livox Avia's
rosette, Mid-360) has lines that sweep the whole field of view, so image neighbours are not surface
neighbours. Here each point's normal is the eigenvector of the smallest eigenvalue of the covariance of its
k nearest neighbours in the same scan (within a range-proportional radius), accepted only when the
neighbourhood is a plane: lambda_1 >= min_spread * lambda_2 (not a single line of the pattern) and
lambda_0 <= max_thickness * lambda_1 (thin), oriented to face the sensor; NaN where none. `normal_method`
picks it ("neighbour"), Ring FALS ("ring_fals") or decides by the cloud ("auto", `choose_normal_method`).
"""
import logging
import math

import numpy as np
from numba import njit

from .config import NORMAL_METHODS
logger = logging.getLogger(__name__)

RING_SPREAD_MAX_DEG = 1.0   # a ring (laser) of a spinning LiDAR keeps one elevation, to bearing noise


@njit(cache=True, nogil=True, inline="always")
def _sym3_eig(a00, a01, a02, a11, a12, a22):
    """Eigenvalues l0 <= l1 <= l2 of a symmetric 3 x 3 matrix (trigonometric closed form) and the unit
    eigenvector of l0 (the largest cross product of two rows of A - l0 I); zero vector when l0 is not simple."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    if p <= 0.0:
        return q, q, q, 0.0, 0.0, 0.0
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p * p * p)
    r = min(1.0, max(-1.0, r))
    phi = math.acos(r) / 3.0
    l2 = q + 2.0 * p * math.cos(phi)
    l0 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    l1 = 3.0 * q - l0 - l2
    r0x, r0y, r0z = a00 - l0, a01, a02
    r1x, r1y, r1z = a01, a11 - l0, a12
    r2x, r2y, r2z = a02, a12, a22 - l0
    best, vx, vy, vz = 0.0, 0.0, 0.0, 0.0
    for u in range(3):
        if u == 0:
            cx, cy, cz = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
        elif u == 1:
            cx, cy, cz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
        else:
            cx, cy, cz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
        nn = cx * cx + cy * cy + cz * cz
        if nn > best:
            best, vx, vy, vz = nn, cx, cy, cz
    if best <= 0.0:
        return l0, l1, l2, 0.0, 0.0, 0.0
    inv = 1.0 / math.sqrt(best)
    return l0, l1, l2, vx * inv, vy * inv, vz * inv


@njit(cache=True, nogil=True)
def _pca_normals(points, query, nbr, dist, n_valid, min_radius, radius_frac, min_nb, min_spread, max_thick, out):
    """out[j] = unit normal of the neighbourhood of points[query[j]] (nbr[j] indices, dist[j] squared distances,
    index >= n_valid = no neighbour), facing the origin; NaN when it is too small, a line or too thick.
    Returns the number of NaN rows."""
    m = query.shape[0]
    k = nbr.shape[1]
    n_fail = 0
    for j in range(m):
        q = query[j]
        px, py, pz = points[q, 0], points[q, 1], points[q, 2]
        gate = max(min_radius, radius_frac * math.sqrt(px * px + py * py + pz * pz)) ** 2
        cnt = 0
        sx = 0.0
        sy = 0.0
        sz = 0.0
        for a in range(k):
            i = nbr[j, a]
            if i >= n_valid or dist[j, a] > gate:
                continue
            cnt += 1
            sx += points[i, 0]
            sy += points[i, 1]
            sz += points[i, 2]
        if cnt < min_nb:
            out[j, 0] = np.nan
            out[j, 1] = np.nan
            out[j, 2] = np.nan
            n_fail += 1
            continue
        mx = sx / cnt
        my = sy / cnt
        mz = sz / cnt
        c00 = 0.0
        c01 = 0.0
        c02 = 0.0
        c11 = 0.0
        c12 = 0.0
        c22 = 0.0
        for a in range(k):
            i = nbr[j, a]
            if i >= n_valid or dist[j, a] > gate:
                continue
            dx = points[i, 0] - mx
            dy = points[i, 1] - my
            dz = points[i, 2] - mz
            c00 += dx * dx
            c01 += dx * dy
            c02 += dx * dz
            c11 += dy * dy
            c12 += dy * dz
            c22 += dz * dz
        l0, l1, l2, nx, ny, nz = _sym3_eig(c00, c01, c02, c11, c12, c22)
        if not (l1 >= min_spread * l2 and l0 <= max_thick * l1 and l2 > 0.0) or nx == 0.0 and ny == 0.0 and nz == 0.0:
            out[j, 0] = np.nan
            out[j, 1] = np.nan
            out[j, 2] = np.nan
            n_fail += 1
            continue
        if nx * px + ny * py + nz * pz > 0.0:  # face the sensor: n . (0 - p) >= 0
            nx, ny, nz = -nx, -ny, -nz
        out[j, 0] = nx
        out[j, 1] = ny
        out[j, 2] = nz
    return n_fail


@njit(cache=True, nogil=True)
def _bearing_knn(points, cell_of, starts, order, n_az, n_el, wrap, query, out_idx, out_dist):
    """k nearest (squared 3-D distance) of every query point among the points of the 3 x 3 bearing cells around it.

    cell_of (N,) cell id = row * n_az + col of each point; order / starts: the points sorted by cell and each
    cell's first position (starts has n_az * n_el + 1 entries). Columns wrap around when `wrap` (360 deg
    sensors). Missing neighbours are index N and distance inf; rows are ascending in distance.
    """
    n = points.shape[0]
    k = out_idx.shape[1]
    for j in range(query.shape[0]):
        q = query[j]
        for a in range(k):
            out_idx[j, a] = n
            out_dist[j, a] = np.inf
        c = cell_of[q]
        row = c // n_az
        col = c - row * n_az
        qx, qy, qz = points[q, 0], points[q, 1], points[q, 2]
        for dr in range(-1, 2):
            r = row + dr
            if r < 0 or r >= n_el:
                continue
            for dc in range(-1, 2):
                cc = col + dc
                if cc < 0 or cc >= n_az:
                    if not wrap:
                        continue
                    cc = (cc + n_az) % n_az
                cell = r * n_az + cc
                for s in range(starts[cell], starts[cell + 1]):
                    i = order[s]
                    dx = points[i, 0] - qx
                    dy = points[i, 1] - qy
                    dz = points[i, 2] - qz
                    d = dx * dx + dy * dy + dz * dz
                    if d >= out_dist[j, k - 1]:
                        continue
                    a = k - 1  # insertion into the sorted row
                    while a > 0 and out_dist[j, a - 1] > d:
                        out_dist[j, a] = out_dist[j, a - 1]
                        out_idx[j, a] = out_idx[j, a - 1]
                        a -= 1
                    out_dist[j, a] = d
                    out_idx[j, a] = i


def _bearing_grid(cloud, cells_per_point=0.25):
    """Cells of about 1 / cells_per_point points each over the cloud's azimuth x elevation extent
    (points per solid angle is what a LiDAR keeps constant, so neighbours are found at every range)."""
    az = np.arctan2(cloud[:, 1], cloud[:, 0])
    el = np.arctan2(cloud[:, 2], np.hypot(cloud[:, 0], cloud[:, 1]))
    az0, az1 = float(az.min()), float(az.max())
    el0, el1 = float(el.min()), float(el.max())
    area = max((az1 - az0) * (el1 - el0), 1e-6)
    b = min(max(math.sqrt(area / (cells_per_point * cloud.shape[0])), math.radians(0.2)), math.radians(10.0))
    n_az = int((az1 - az0) / b) + 1
    n_el = int((el1 - el0) / b) + 1
    wrap = (az1 - az0) > 2.0 * math.pi - 2.0 * b
    cell = ((el - el0) / b).astype(np.int64) * n_az + ((az - az0) / b).astype(np.int64)
    order = np.argsort(cell, kind="stable")
    starts = np.zeros(n_az * n_el + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell, minlength=n_az * n_el), out=starts[1:])
    return cell, starts, order, n_az, n_el, wrap


def estimate_neighbour_normals(points, select=None, k=10, min_neighbours=6, min_radius=0.3, radius_frac=0.05,
                               min_spread=0.02, max_thickness=0.1, return_info=False):
    """Unit normals (LiDAR frame, facing the sensor) of the points of one scan from their 3-D neighbours.

    points: (N, 3) LiDAR-frame points of the scan (non-finite rows allowed: they are no one's neighbour and
    get NaN). select: indices of the points whose normals are wanted (all finite points are neighbours).
    k: neighbours searched (the point itself included); min_neighbours of them must lie within
    max(min_radius, radius_frac * range). min_spread / max_thickness: eigenvalue ratios lambda_1 / lambda_2
    and lambda_0 / lambda_1 a plane must pass. Returns (M, 3) float64, NaN rows where no plane was found
    (and the info dict {no_normal} with return_info).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    k = int(k)
    if k < 3 or not 3 <= int(min_neighbours) <= k:
        raise ValueError(f"need 3 <= min_neighbours <= k, got min_neighbours {min_neighbours}, k {k}")
    n = pts.shape[0]
    sel = np.arange(n) if select is None else np.ascontiguousarray(select, dtype=np.int64)
    out = np.full((sel.shape[0], 3), np.nan)
    finite = np.isfinite(pts).all(axis=1)
    fin_idx = np.nonzero(finite)[0]
    q_ok = finite[sel] if sel.size else np.zeros(0, bool)
    if fin_idx.size >= min_neighbours and q_ok.any():
        cloud = pts[fin_idx]
        query = np.searchsorted(fin_idx, sel[q_ok])
        cell, starts, order, n_az, n_el, wrap = _bearing_grid(cloud)
        nbr = np.empty((query.shape[0], k), dtype=np.int64)
        dist = np.empty((query.shape[0], k))
        _bearing_knn(cloud, cell, starts, order, n_az, n_el, wrap, query, nbr, dist)
        res = np.empty((query.shape[0], 3))
        _pca_normals(cloud, query, nbr, dist, cloud.shape[0], float(min_radius), float(radius_frac),
                     int(min_neighbours), float(min_spread), float(max_thickness), res)
        out[q_ok] = res
    if return_info:
        return out, {"no_normal": int(np.count_nonzero(~np.isfinite(out[:, 0])))}
    return out


def has_ring_structure(points, ring, n_rings, max_spread_deg=RING_SPREAD_MAX_DEG, stride=4):
    """True when the points of each ring share one elevation, as the beams of a spinning LiDAR do.

    The median over the rings (with >= 10 of every `stride`-th point) of the elevation's standard
    deviation must stay under `max_spread_deg`; a Livox line sweeps tens of degrees. False when no ring
    has enough points.
    """
    p = np.asarray(points, dtype=np.float64)[::stride]
    g = np.asarray(ring)[::stride].astype(np.int64)
    ok = (g >= 0) & (g < n_rings) & np.isfinite(p).all(axis=1)
    if not ok.any():
        return False
    p, g = p[ok], g[ok]
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    cnt = np.bincount(g, minlength=n_rings)
    s1 = np.bincount(g, el, minlength=n_rings)
    s2 = np.bincount(g, el * el, minlength=n_rings)
    use = cnt >= 10
    if not use.any():
        return False
    mean = s1[use] / cnt[use]
    std = np.sqrt(np.maximum(s2[use] / cnt[use] - mean * mean, 0.0))
    return bool(np.degrees(np.median(std)) <= max_spread_deg)


def choose_normal_method(method, lidar_type, points, ring, n_rings):
    """-> ("ring_fals" | "neighbour", ring_structure: bool or None when not checked).

    "auto": neighbour normals for Livox clouds (lidar_type "livox") and clouds whose rings do not keep one
    elevation (`has_ring_structure`); Ring FALS otherwise. A forced method is returned as given, with the
    structure checked for "ring_fals" so the caller can warn that its normals would be wrong.
    """
    if method not in NORMAL_METHODS:
        raise ValueError(f"normal_method must be one of {', '.join(NORMAL_METHODS)}, got {method!r}")
    if method == "neighbour":
        return "neighbour", None
    if method == "auto" and lidar_type == "livox":
        return "neighbour", False
    structured = has_ring_structure(points, ring, n_rings)
    if method == "auto":
        return ("ring_fals" if structured else "neighbour"), structured
    return "ring_fals", structured
