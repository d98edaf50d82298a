"""Recovery of a spinning LiDAR's scan layout when the cloud lacks fields (paper §VI-A needs both).

- Rings (range-image rows for Ring FALS): from the point order of an organised cloud (N = rings x columns,
  row-major as Ouster / organised drivers publish it, or column-major as a Velodyne firing sequence),
  accepted only when every row's elevations cluster; or of a cloud ordered ring by ring with the invalid
  returns left out (a row ends where the azimuth falls back by half a turn); otherwise by clustering the
  elevation angles seen from the beams' common origin (its height found from the data) with a 1-D
  histogram: one peak per beam, boundaries at the valleys between peaks, so unevenly spaced heads
  (HDL-64E-like) keep one row per laser.
- Per-point times: from the azimuth and the scan rate (as FAST-LIO does for clouds without a time field),
  t = phase / (2 pi scan_rate), the phase measured in the rotation direction from the azimuth of the first
  point of the cloud. The rotation direction is read from the cloud order (consecutive points of one ring);
  each ring's phase is unwrapped along its own point order, so a sweep a little over 360 deg keeps
  increasing times. A cloud whose order is not a sweep (shuffled points, a non-repetitive scanner) is
  refused (None), never given made-up times.
"""
import math

import numpy as np
from numba import njit

from .ring_fals import _atan2_fast

_TWO_PI = 2.0 * math.pi
_ORDER_INLIERS = 0.9  # fraction of a cloud's points that must sit in their row's elevation cluster
_JITTER = math.radians(2.0)  # backward azimuth steps within one ring up to this are noise, not a new turn
_START_SLACK = math.radians(10.0)  # a ring's first point up to this behind the start belongs to the start
_MAX_BACKWARD = 0.05  # fraction of larger backward steps above which the order is not a sweep


@njit(cache=True, nogil=True)
def _angles_kernel(points, az, el):
    n = points.shape[0]
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        h2 = x * x + y * y
        if not (np.isfinite(h2 + z * z) and h2 + z * z > 1e-6 and h2 > 0.0):
            az[i] = np.nan
            el[i] = np.nan
            continue
        az[i] = _atan2_fast(y, x)
        el[i] = _atan2_fast(z, math.sqrt(h2))


def scan_angles(points):
    """(azimuth atan2(y, x), elevation atan2(z, hypot(x, y))) of every point, (N,) each, to ~2.5e-7 rad; NaN
    for non-finite points and points at the origin or on the z axis (organised clouds hold zeros)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    az = np.empty(pts.shape[0])
    el = np.empty(pts.shape[0])
    _angles_kernel(pts, az, el)
    return az, el


@njit(cache=True, nogil=True)
def _row_means(row, el, n_rows):
    """(count (R,), mean elevation (R,), trimmed mean (R,)) of the valid points of every row; the trimmed mean
    keeps the points within half the mean row spacing of the plain mean (one step against outliers)."""
    cnt = np.zeros(n_rows, dtype=np.int64)
    acc = np.zeros(n_rows)
    for i in range(row.shape[0]):
        e = el[i]
        if np.isfinite(e):
            cnt[row[i]] += 1
            acc[row[i]] += e
    lo = np.inf
    hi = -np.inf
    nr = 0
    for g in range(n_rows):
        if cnt[g] > 0:
            acc[g] /= cnt[g]
            lo = min(lo, acc[g])
            hi = max(hi, acc[g])
            nr += 1
    trim = 0.5 * (hi - lo) / max(1, nr - 1)
    cn = np.zeros(n_rows, dtype=np.int64)
    tm = np.zeros(n_rows)
    for i in range(row.shape[0]):
        e = el[i]
        g = row[i]
        if np.isfinite(e) and abs(e - acc[g]) < trim:
            cn[g] += 1
            tm[g] += e
    for g in range(n_rows):
        tm[g] = tm[g] / cn[g] if cn[g] > 0 else acc[g]
    return cnt, acc, tm


def _rank_rows(row, el, n_rows, strict=True):
    """Ring of every point: its row renumbered by the row's elevation (0 = lowest), or None when two rows share
    it or (strict) fewer than 90 % of the points lie within half the spacing to the nearer neighbouring row of
    their row's elevation (the trimmed mean of `_row_means`). Invalid points (NaN elevation) get -1."""
    cnt, _, mean = _row_means(row, el, n_rows)
    idx = np.nonzero(cnt)[0]
    if idx.size < 2:
        return None
    m = mean[idx]
    srt = np.sort(m)
    if not (np.diff(srt) > 0).all():
        return None
    if strict:
        pos = np.searchsorted(srt, m)
        lo = np.where(pos > 0, srt[np.maximum(pos - 1, 0)], -np.inf)
        hi = np.where(pos < srt.size - 1, srt[np.minimum(pos + 1, srt.size - 1)], np.inf)
        tol = np.zeros(n_rows)
        tol[idx] = 0.5 * np.minimum(m - lo, hi - m)
        ok = np.isfinite(el)
        r = row[ok]
        if np.count_nonzero(np.abs(el[ok] - mean[r]) < tol[r]) < _ORDER_INLIERS * r.size:
            return None
    rank = np.full(n_rows + 1, -1, dtype=np.int64)  # the last entry: invalid points
    rank[idx[np.argsort(m)]] = np.arange(idx.size)
    return rank[np.where(np.isfinite(el), row, n_rows)]


def rings_from_order(points, n_rings, angles=None):
    """Rings from the point order of an organised cloud of N = n_rings x W points, or None.

    Tries row-major (row = i // W) and column-major (row = i % n_rings); a layout is accepted when at
    least 90 % of the valid points lie within half the spacing to the neighbouring row of their row's
    elevation. Rows are renumbered by elevation, 0 = lowest (the order of a Velodyne's firing sequence
    or of Ouster's top-first rows does not matter). Invalid points get -1. angles: `scan_angles(points)`.
    """
    n_rings = int(n_rings)
    n = int(np.asarray(points).shape[0])
    if n_rings < 2 or n == 0 or n % n_rings:
        return None
    _, el = angles if angles is not None else scan_angles(points)
    i = np.arange(n, dtype=np.int64)
    for row in (i // (n // n_rings), i % n_rings):
        out = _rank_rows(row, el, n_rings)
        if out is not None:
            return out
    return None


@njit(cache=True, nogil=True)
def _sweep_rows(az, row, max_rows):
    """Rows of a cloud ordered ring by ring (each ring one sweep): a new row starts where the azimuth phase,
    measured from the first valid point in the direction of the median step, falls back by more than half a
    turn. row[i] = -1 for invalid points (NaN azimuth). Returns (rows, valid points in rows whose phase spans
    at least half a turn, valid points); (0, 0, valid) when the direction cannot be told; stops (row
    unfinished) once there are more than max_rows rows."""
    n = az.shape[0]
    votes = 0  # sign of the median step between consecutive valid points
    n_valid = 0
    prev = np.nan
    for i in range(n):
        a = az[i]
        if not np.isfinite(a):
            continue
        n_valid += 1
        if np.isfinite(prev):
            d = a - prev
            d -= _TWO_PI * math.floor((d + math.pi) / _TWO_PI)
            votes += 1 if d > 0.0 else (-1 if d < 0.0 else 0)
        prev = a
    if n_valid < 16 or votes == 0:
        return 0, 0, n_valid
    sign = 1.0 if votes > 0 else -1.0
    n_rows = 0
    n_long = 0
    a0 = np.nan
    last = 0.0
    lo = 0.0
    hi = 0.0
    cnt = 0
    for i in range(n):
        a = az[i]
        if not np.isfinite(a):
            row[i] = -1
            continue
        if not np.isfinite(a0):
            a0 = a
        p = sign * (a - a0)
        p -= _TWO_PI * math.floor(p / _TWO_PI)  # in [0, 2 pi)
        if n_rows == 0 or p < last - math.pi:  # a new row: close the last one
            if n_rows > 0 and hi - lo >= math.pi:
                n_long += cnt
            n_rows += 1
            if n_rows > max_rows:
                return n_rows, n_long, n_valid
            lo = p
            hi = p
            cnt = 0
        lo = min(lo, p)
        hi = max(hi, p)
        cnt += 1
        row[i] = n_rows - 1
        last = p
    if n_rows > 0 and hi - lo >= math.pi:
        n_long += cnt
    return n_rows, n_long, n_valid


def rings_from_sweeps(points, n_rings, angles=None):
    """Rings of a cloud ordered ring by ring without being organised (dropped returns left out, as KITTI-like
    clouds and drivers that publish laser by laser do), or None.

    Rows end where the azimuth falls back by half a turn (`_sweep_rows`); accepted when there are at most
    n_rings rows and 90 % of the valid points lie in rows sweeping at least half a turn; rows are numbered
    by their elevation. Unlike elevation clustering this holds when the elevation seen from the
    frame origin changes with range (lasers offset from the origin), so the rows' elevations are not checked
    to cluster. angles: `scan_angles(points)`.
    """
    az, el = angles if angles is not None else scan_angles(points)
    row = np.empty(az.shape[0], dtype=np.int64)
    n_rows, n_long, n_valid = _sweep_rows(az, row, int(n_rings))
    if n_rows < 2 or n_rows > int(n_rings) or n_long < _ORDER_INLIERS * n_valid:
        return None
    return _rank_rows(row, el, n_rows, strict=False)


@njit(cache=True, nogil=True)
def _sharpness(points, idx, h, width):
    """Sum of the squared counts of a histogram (bins of `width` rad) of the elevations seen from (0, 0, h): the
    larger, the tighter the beams' clusters."""
    nb = int(math.pi / width) + 2
    cnt = np.zeros(nb, dtype=np.int64)
    for k in range(idx.shape[0]):
        i = idx[k]
        x = points[i, 0]
        y = points[i, 1]
        e = _atan2_fast(points[i, 2] - h, math.sqrt(x * x + y * y))
        cnt[min(nb - 1, max(0, int((e + 0.5 * math.pi) / width)))] += 1
    s = 0
    for b in range(nb):
        s += cnt[b] * cnt[b]
    return s


def beam_origin_height(points, valid, spacing, max_offset=0.5, n_sample=2000):
    """Height h of the beams' common origin above the frame origin, from the data: the h in
    [-max_offset, max_offset] m whose elevations atan2(z - h, hypot(x, y)) cluster tightest (a coarse grid of
    5 cm, then 5 mm around the best), on at most n_sample points. 0 unless it sharpens the histogram by 5 %.
    A frame origin away from the optical centres makes a beam's elevation change with range (by h / range),
    which blurs 1/3 deg beams into each other at short range."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    idx = np.flatnonzero(valid)
    idx = idx[:: max(1, idx.size // n_sample)]
    width = 0.25 * float(spacing)
    if idx.size < 100 or not width > 0.0:
        return 0.0
    base = _sharpness(pts, idx, 0.0, width)
    grid = np.arange(-max_offset, max_offset + 1e-9, 0.05)
    score = [_sharpness(pts, idx, float(h), width) for h in grid]
    h0 = float(grid[int(np.argmax(score))])
    fine = h0 + np.arange(-0.025, 0.02501, 0.005)
    score = [_sharpness(pts, idx, float(h), width) for h in fine]
    k = int(np.argmax(score))
    return float(fine[k]) if score[k] > 1.05 * base else 0.0


def rings_from_elevation(points, n_rings, bins_per_spacing=16, angles=None):
    """Ring index (0 = lowest beam) by clustering the elevations of a spinning LiDAR's points.

    The elevations are taken from the beams' common origin (`beam_origin_height`). A histogram of them with
    `bins_per_spacing` bins per mean beam spacing (the 0.1-99.9 % span / (n_rings - 1)), smoothed by a 3-bin
    box, has one peak per beam; the n_rings highest local maxima at least a quarter of the mean spacing apart
    are the beams, and each cluster ends at the lowest bin between two peaks. Beams may be spaced unevenly (a
    third of the mean spacing apart still separates). Fewer visible beams give fewer rows, numbered from the
    bottom. Non-finite points and points at the origin get -1. angles: `scan_angles(points)`.
    """
    n_rings = int(n_rings)
    if n_rings < 1:
        raise ValueError(f"n_rings must be >= 1, got {n_rings}")
    _, el = angles if angles is not None else scan_angles(points)
    ok = np.isfinite(el)
    out = np.full(el.shape[0], -1, dtype=np.int64)
    if not ok.any():
        return out
    e = el[ok]
    if n_rings == 1 or not (e.max() > e.min()):
        out[ok] = 0
        return out
    lo, hi = np.quantile(e[:: max(1, e.size // 20000)], (0.001, 0.999))
    h = beam_origin_height(points, ok, (hi - lo) / (n_rings - 1))
    if h != 0.0:  # the elevations seen from (0, 0, h)
        p = np.asarray(points, dtype=np.float64)[ok]
        e = np.arctan2(p[:, 2] - h, np.hypot(p[:, 0], p[:, 1]))
    lo, hi = float(e.min()), float(e.max())
    width = (hi - lo) / (n_rings - 1) / float(bins_per_spacing)
    nb = int((hi - lo) / width) + 3
    b = np.minimum(((e - lo) / width).astype(np.int64) + 1, nb - 2)
    hist = np.bincount(b, minlength=nb).astype(np.float64)
    s = hist.copy()
    s[1:-1] = hist[:-2] + hist[1:-1] + hist[2:]
    bounds = _valley_bounds(s, n_rings, max(1, bins_per_spacing // 4))
    out[ok] = np.searchsorted(bounds, np.arange(nb), side="right")[b]  # cluster of every bin
    return out


def _valley_bounds(s, n_peaks, min_sep):
    """First bins of clusters 1.. of the smoothed histogram s: at the minimum between the n_peaks highest
    local maxima that are at least min_sep bins apart."""
    inner = s[1:-1]
    peak = np.nonzero((inner > 0) & (inner >= s[:-2]) & (inner > s[2:]))[0] + 1
    chosen = []
    taken = np.zeros(s.shape[0], dtype=bool)
    for p in peak[np.argsort(-s[peak], kind="stable")]:
        if len(chosen) == n_peaks:
            break
        if taken[max(0, p - min_sep + 1):p + min_sep].any():
            continue
        chosen.append(p)
        taken[p] = True
    chosen.sort()
    bounds = []
    for a, c in zip(chosen[:-1], chosen[1:]):
        seg = s[a:c + 1]
        m = np.nonzero(seg == seg.min())[0]
        bounds.append(a + int(m[(m.size - 1) // 2]))  # middle of the lowest run
    return np.asarray(bounds, dtype=np.int64)


def recover_rings(points, n_rings, method="auto", angles=None):
    """(ring (N,) int64, how): rings of a cloud without a ring field.

    method: "auto" (the point order when it checks out: `rings_from_order`, then `rings_from_sweeps`; else
    elevation clustering) or "elevation". how is "order" or "elevation", whichever was used.
    angles: `scan_angles(points)` (computed here when not given).
    """
    if method not in ("auto", "elevation"):
        raise ValueError(f"unknown ring recovery method {method!r}; use auto or elevation")
    if angles is None:
        angles = scan_angles(points)
    if method != "elevation":
        ring = rings_from_order(points, n_rings, angles)
        if ring is None:
            ring = rings_from_sweeps(points, n_rings, angles)
        if ring is not None:
            return ring, "order"
    return rings_from_elevation(points, n_rings, angles=angles), "elevation"


@njit(cache=True, nogil=True)
def _azimuth_steps(az, ring, n_rings):
    """The wrapped azimuth steps between consecutive valid points of the same ring in cloud order
    ((K,) in (-pi, pi]) and the first point of each ring (-1: none)."""
    n = az.shape[0]
    last = np.full(n_rings, -1, dtype=np.int64)
    first = np.full(n_rings, -1, dtype=np.int64)
    steps = np.empty(n)
    k = 0
    for i in range(n):
        g = ring[i]
        a = az[i]
        if not np.isfinite(a) or g < 0 or g >= n_rings:
            continue
        j = last[g]
        if j >= 0:
            d = a - az[j]
            if d > math.pi:
                d -= _TWO_PI
            elif d <= -math.pi:
                d += _TWO_PI
            steps[k] = d
            k += 1
        else:
            first[g] = i
        last[g] = i
    return steps[:k], first


@njit(cache=True, nogil=True)
def _unwrap_phase(az, ring, n_rings, sign, a0, slack, jitter, out):
    """out[i] = the phase of point i from a0 in the rotation direction (sign), unwrapped along each ring's
    point order; a ring's first point starts in [-slack, 2 pi - slack). Invalid points (NaN azimuth): 0.
    Returns the number of backward steps larger than the jitter (each taken as a new turn)."""
    n = az.shape[0]
    prev = np.full(n_rings, np.nan)
    phase = np.zeros(n_rings)
    n_back = 0
    for i in range(n):
        a = az[i]
        g = ring[i]
        if not np.isfinite(a) or g < 0 or g >= n_rings:
            out[i] = 0.0
            continue
        if np.isfinite(prev[g]):
            d = sign * (a - prev[g])
            if d - _TWO_PI * math.floor((d + math.pi) / _TWO_PI) < -jitter:  # wrapped to [-pi, pi)
                n_back += 1
            d -= _TWO_PI * math.floor((d + jitter) / _TWO_PI)  # in [-jitter, 2 pi - jitter)
            phase[g] += d
        else:
            d = sign * (a - a0)
            phase[g] = d - _TWO_PI * math.floor((d + slack) / _TWO_PI)
        prev[g] = a
        out[i] = phase[g]
    return n_back


def times_from_azimuth(points, ring, n_rings, scan_rate, jitter=_JITTER, angles=None):
    """(times (N,) s from the first point's firing, info) for a spinning LiDAR's cloud without a time field,
    or (None, info) when the cloud order is not a sweep.

    ring: (N,) rows in [0, n_rings) (-1 / out of range: time 0). The rotation direction is the sign of the
    median azimuth step between consecutive points of one ring; the start is the first valid point's azimuth.
    Phases below 0 (points a little behind the start) are clamped to 0. info: direction (+1 counter-clockwise
    seen from above, -1 clockwise), start_deg, sweep_deg (the largest phase), backward (steps against the
    rotation larger than `jitter`), reason (why None). angles: `scan_angles(points)`.
    """
    az, _ = angles if angles is not None else scan_angles(points)
    rg = np.ascontiguousarray(ring, dtype=np.int64)
    n_rings = int(n_rings)
    scan_rate = float(scan_rate)
    if not scan_rate > 0.0:
        raise ValueError(f"scan_rate must be > 0, got {scan_rate}")
    steps, first = _azimuth_steps(az, rg, n_rings)
    info = {"direction": 0, "start_deg": float("nan"), "sweep_deg": 0.0, "backward": 0, "reason": ""}
    small = steps[np.abs(steps) < math.radians(10.0)]
    if small.size < 16:
        info["reason"] = "too few consecutive points of one ring"
        return None, info
    sign = float(np.sign(np.count_nonzero(small > 0.0) - np.count_nonzero(small < 0.0)))  # the median's sign
    if sign == 0.0:
        info["reason"] = "the azimuth does not advance along the point order"
        return None, info
    # the start: the earliest first azimuth of the rings (the beams may be staggered in azimuth, and a ring's
    # first return may come late), ignoring rings that start more than 45 deg before the median one
    fa = az[first[first >= 0]]
    a_first = float(az[first[first >= 0].min()])
    rel = sign * (fa - a_first)
    rel -= _TWO_PI * np.floor((rel + math.pi) / _TWO_PI)
    a0 = a_first + sign * float(rel[rel >= np.median(rel) - math.pi / 4].min())
    out = np.empty(az.shape[0])
    n_back = _unwrap_phase(az, rg, n_rings, sign, a0, _START_SLACK, float(jitter), out)
    sweep = float(out.max())
    info.update(direction=int(sign), start_deg=math.degrees(a0), sweep_deg=math.degrees(sweep),
                backward=int(n_back))
    if n_back > _MAX_BACKWARD * steps.size or sweep > 1.5 * _TWO_PI:
        info["reason"] = "the point order is not one sweep (azimuth steps back or turns more than 1.5 times)"
        return None, info
    np.maximum(out, 0.0, out=out)
    return out / (_TWO_PI * scan_rate), info
