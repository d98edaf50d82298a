"""Scan pre-processing (paper §VI-A): finite/blind/decimation filters, per-point times, Ring FALS
normals on all raw points, time sorting, and the voxel-grid downsampling of §VI (as the reference LOG-LIO2 code pre-processes).

Input is a `Scan` whose `time` is already in seconds (the unit is detected in `io.pointcloud`).
Every point that is dropped is counted in `PreprocessedScan.counters`.
"""
import logging
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .livox_tags import tag_keep
from .measurements import Scan
from .neighbour_normals import choose_normal_method, estimate_neighbour_normals
from .ring_fals import estimate_normals
from .scan_layout import recover_rings, scan_angles, times_from_azimuth

logger = logging.getLogger(__name__)

_warned = set()


def _warn_once(key, msg, *args, level=logging.WARNING):
    if key not in _warned:
        _warned.add(key)
        logger.log(level, msg, *args)


@dataclass
class PreprocessedScan:
    """One scan ready for undistortion, in the LiDAR frame, sorted by time.

    points:        (M, 3) float64.
    times:         (M,) float64 offsets in s from the (possibly shifted) scan start, ascending.
    normals:       (M, 3) float64 Ring FALS unit normals facing the sensor; NaN rows where unavailable.
    intensity:     (M,) float32 (zeros when the cloud has none).
    ring:          (M,) int64 range-image row of each point (-1 where the ring was out of range).
    scan_duration: last point time in s (over all finite points), the scan end is stamp + this.
    has_time:      False when there are no per-point times (times are all 0: no undistortion): no time field
                   and none recovered, or the cloud is deskewed.
    stamp_shift:   seconds to add to `scan.stamp`: negative when the header stamp was at the scan
                   end (offsets were <= 0) and the offsets were shifted so the earliest is 0.
    counters:      nan_points, bad_ring_points, blind_points, far_points, filtered_points
                   (removed by point_filter_num), no_normal_points (kept points without a normal),
                   normal_points (kept points with one), kept, derived_rings (1 if rings were recovered),
                   derived_times (1 if times were recovered from the azimuth), no_time_scans (1 if the scan
                   has no per-point times although it needs them), stamp_shift (s).
    """

    points: np.ndarray
    times: np.ndarray
    normals: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    scan_duration: float
    has_time: bool
    stamp_shift: float = 0.0
    counters: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])


def preprocess(scan: Scan, blind, point_filter_num, n_rings, n_cols, compute_normals=True,
               max_range=math.inf, fals_window=3, fals_median=5, *, scan_rate=10.0, deskewed=False,
               time_from_azimuth=True, ring_recovery="auto", normal_method="auto",
               tag_filter="noise") -> PreprocessedScan:
    """Filter one scan and attach Ring FALS normals (paper §VI-A).

    Order: Livox clouds (scan.tag) lose the points their tags flag (`livox_tags.tag_keep`, mode
    `tag_filter`; counted in noise_tag_points) -> rings from the cloud or, if absent, recovered
    (`scan_layout.recover_rings(ring_recovery)`) -> per-point times from the cloud or, if absent (or one value
    for all) and `time_from_azimuth`, from the azimuth at `scan_rate` (`scan_layout.times_from_azimuth`; none
    when `deskewed`, none for a Livox cloud, whose pattern is no sweep) -> drop non-finite
    points (and non-finite times) -> Ring FALS on all finite points (when `compute_normals`) -> shift the
    offsets if the header stamp was at the scan end -> drop points closer than `blind` (and points exactly
    at the origin, the invalid returns of organised clouds, counted with them) or farther than `max_range`
    -> keep every `point_filter_num`-th point of each ring -> sort by time.
    Points without a normal are kept (and counted); the reference drops them. One function (about 140
    lines): its stages hand each other the same per-point arrays and masks, in this order. `normal_method` auto |
    ring_fals | neighbour (`neighbour_normals.choose_normal_method`: auto takes neighbour normals where the
    rings have no structure).
    """
    pts = np.ascontiguousarray(scan.points, dtype=np.float64)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"scan.points must be (N, 3), got {pts.shape}")
    blind = float(blind)
    point_filter_num = int(point_filter_num)
    if not (blind >= 0.0):
        raise ValueError(f"blind must be >= 0, got {blind}")
    if point_filter_num < 1:
        raise ValueError(f"point_filter_num must be >= 1, got {point_filter_num}")
    n_rings = int(n_rings)
    if n_rings < 1 or int(n_cols) < 3:
        raise ValueError(f"range image must be at least 1 x 3 (scan_line x Horizon_SCAN), got {n_rings} x {n_cols}")
    if not (float(max_range) > blind):
        raise ValueError(f"max_range must exceed blind ({blind}), got {max_range}")
    n = pts.shape[0]
    counters = {"input_points": n, "nan_points": 0, "bad_ring_points": 0, "blind_points": 0,
                "far_points": 0, "filtered_points": 0, "no_normal_points": 0, "normal_points": 0, "kept": 0,
                "derived_rings": 0, "derived_times": 0, "no_time_scans": 0, "stamp_shift": 0.0,
                "noise_tag_points": 0, "ring_fals_unstructured": 0}

    def _field(a, name, dtype):
        if a is None:
            return None
        a = np.asarray(a)
        if a.shape != (n,):
            raise ValueError(f"scan.{name} must have shape ({n},), got {a.shape}")
        return np.ascontiguousarray(a, dtype=dtype)

    time_ = _field(scan.time, "time", np.float64)
    ring_ = _field(scan.ring, "ring", np.int64)
    inten = _field(scan.intensity, "intensity", np.float32)
    if scan.tag is not None:  # Livox: drop the points the driver tags as noise
        keep = tag_keep(_field(scan.tag, "tag", np.uint8), tag_filter)
        if not keep.all():
            counters["noise_tag_points"] = int(n - np.count_nonzero(keep))
            pts, time_, ring_, inten = (None if a is None else a[keep] for a in (pts, time_, ring_, inten))
            n = pts.shape[0]

    if time_ is not None and time_from_azimuth and not deskewed and n > 1 and _constant(time_):
        _warn_once("constant_time", "the cloud's time field holds one value for every point: treated as absent")
        time_ = None
    sweep = scan.lidar_type != "livox"  # a Livox pattern is no sweep: no times from the azimuth
    need_time = time_ is None and time_from_azimuth and not deskewed and n > 0 and sweep
    if time_ is None and not sweep and not deskewed:
        _warn_once("livox_no_time", "Livox cloud without a time field: no per-point times")
    angles = scan_angles(pts) if (ring_ is None or need_time) else None  # shared by both recoveries
    if ring_ is None:
        ring, how = recover_rings(pts, n_rings, ring_recovery, angles=angles)
        counters["derived_rings"] = 1
        _warn_once("ring_" + how, "cloud has no ring field: rings recovered from the %s",
                   "point order (organised cloud)" if how == "order" else "elevation angles (histogram clusters)",
                   level=logging.INFO)
    else:
        ring = ring_.copy()
    if deskewed:
        time_ = None  # motion-compensated to the stamp: all points at offset 0
    elif need_time:
        time_, info = times_from_azimuth(pts, ring, n_rings, scan_rate, angles=angles)
        if time_ is None:
            _warn_once("azimuth_time", "cloud has no time field and no times from the azimuth (%s): no per-point "
                                       "times", info["reason"])
        else:
            counters["derived_times"] = 1
            _warn_once("azimuth_time_ok", "cloud has no time field: per-point times from the azimuth at %.1f Hz "
                                          "(rotation %s, start %.1f deg)", float(scan_rate),
                       "clockwise" if info["direction"] < 0 else "counter-clockwise", info["start_deg"],
                       level=logging.INFO)
    has_time = time_ is not None
    counters["no_time_scans"] = int(not has_time and not deskewed)
    sel = np.empty(n, dtype=np.int64)
    max2 = float(max_range) ** 2 if math.isfinite(float(max_range)) else math.inf
    # one pass: non-finite -> ring -1; bad ring -> ring -1; blind / far; every k-th per ring
    (counters["nan_points"], counters["bad_ring_points"], counters["blind_points"], counters["far_points"],
     counters["filtered_points"], tmin, tmax, n_sel) = _filter_chain(
        pts, time_ if has_time else np.zeros(0), has_time, ring, n_rings, blind * blind, max2,
        point_filter_num, sel)
    if counters["bad_ring_points"] and ring_ is not None:
        _warn_once("bad_ring", "ring values outside [0, %d): those points get no normal", n_rings)

    sel = sel[:n_sel]
    if has_time:
        n_fin = n - counters["nan_points"]
        # header stamp at (or inside) the scan: offsets relative to the earliest point instead
        shift = float(tmin) if (n_fin > 0 and tmin < 0.0) else 0.0
        counters["stamp_shift"] = shift
        scan_duration = float(tmax - shift) if n_fin > 0 else 0.0
    else:
        shift = 0.0
        scan_duration = 0.0
    t = np.zeros(n_sel)
    out_p = np.empty((n_sel, 3))
    out_int = np.zeros(n_sel, dtype=np.float32)
    out_ring = np.empty(n_sel, dtype=np.int64)
    args = (pts, ring, time_ if has_time else np.zeros(0), has_time, shift,
            inten if inten is not None else np.zeros(0, np.float32), inten is not None)
    if not _take(*args, sel, t, out_p, out_int, out_ring):  # not yet in time order: stable sort, take again
        sel = sel[np.argsort(t, kind="stable")]
        _take(*args, sel, t, out_p, out_int, out_ring)

    if compute_normals and n > counters["nan_points"]:
        method, structured = choose_normal_method(normal_method, scan.lidar_type, pts, ring, n_rings)
        if method == "neighbour":
            normals = estimate_neighbour_normals(pts, select=sel)
        else:  # Ring FALS on every finite raw point (ring -1 rows are left out of the image)
            if structured is False:
                counters["ring_fals_unstructured"] = 1
                _warn_once("ring_fals_unstructured", "normal.normal_method ring_fals on a cloud whose rings do not "
                           "keep one elevation (a non-repetitive pattern): its normals are wrong; use auto or neighbour")
            normals = estimate_normals(pts, ring, n_rings, n_cols, window=fals_window, median=fals_median, select=sel)
    else:
        normals = np.full((n_sel, 3), np.nan)
    counters["no_normal_points"] = int(np.count_nonzero(~np.isfinite(normals[:, 0])))
    counters["normal_points"] = int(n_sel) - counters["no_normal_points"]
    counters["kept"] = int(n_sel)
    return PreprocessedScan(points=out_p, times=t, normals=normals, intensity=out_int,
                            ring=out_ring, scan_duration=scan_duration, has_time=has_time,
                            stamp_shift=shift, counters=counters)


@njit(cache=True, nogil=True)
def _constant(t):
    """True when every finite value of t is the same (and there is one): a time field a driver left unfilled."""
    first = np.nan
    for i in range(t.shape[0]):
        v = t[i]
        if np.isfinite(v):
            if first != first:
                first = v
            elif v != first:
                return False
    return first == first


@njit(cache=True, nogil=True)
def _take(points, ring, times, has_time, shift, intensity, has_intensity, sel, out_t, out_p, out_int, out_ring):
    """The kept points, rings, intensities (non-finite -> 0) and times (times - shift) by index; returns True
    when the times are ascending."""
    ok = True
    prev = -np.inf
    for j in range(sel.shape[0]):
        i = sel[j]
        out_p[j, 0] = points[i, 0]
        out_p[j, 1] = points[i, 1]
        out_p[j, 2] = points[i, 2]
        out_ring[j] = ring[i]
        if has_intensity:
            v = intensity[i]
            out_int[j] = v if np.isfinite(v) else np.float32(0.0)
        if has_time:
            v = times[i] - shift
            out_t[j] = v
            if v < prev:
                ok = False
            prev = v
    return ok


@njit(cache=True, nogil=True)
def _filter_chain(points, times, has_time, ring, n_rings, blind2, max2, k, sel):
    """Filters of `preprocess` in one pass over the cloud, in cloud order.

    Writes the indices of the kept points to sel[:n_kept] (ascending) and sets ring to -1 for non-finite
    points and rings outside [0, n_rings). Returns (nan, bad_ring, blind, far, filtered, t_min, t_max,
    n_kept), t_min / t_max over the finite points.
    """
    n = points.shape[0]
    phase = np.zeros(n_rings + 1, dtype=np.int64)  # points of the ring since its last kept one, mod k
    n_sel = 0
    n_nan = 0
    n_bad = 0
    n_blind = 0
    n_far = 0
    n_filt = 0
    tmin = np.inf
    tmax = -np.inf
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)) or (has_time and not np.isfinite(times[i])):
            n_nan += 1
            ring[i] = -1
            continue
        g = ring[i]
        if g < 0 or g >= n_rings:
            n_bad += 1
            ring[i] = -1
            g = n_rings
        if has_time:
            tmin = min(tmin, times[i])
            tmax = max(tmax, times[i])
        r2 = x * x + y * y + z * z
        if r2 < blind2 or r2 == 0.0:  # exact zeros: invalid returns of organised clouds, whatever the blind
            n_blind += 1
            continue
        if r2 > max2:
            n_far += 1
            continue
        ph = phase[g]
        if ph == 0:
            sel[n_sel] = i
            n_sel += 1
        else:
            n_filt += 1
        ph += 1
        phase[g] = 0 if ph == k else ph
    return n_nan, n_bad, n_blind, n_far, n_filt, tmin, tmax, n_sel


@njit(cache=True, nogil=True)
def _voxel_group(points, leaf, times, normals, intensity, table):
    """Leaf-voxel grouping by hashing (one pass, no sort of the points) and the per-voxel means.

    table: int64 scratch of a power-of-two size >= 2 N (open addressing, linear probing). Groups are numbered
    in order of first occurrence; members are summed in cloud order (the order a stable sort by voxel key
    gives, so the means are the same to the bit). Returns (keys (G, 3), centroid, mean time, mean valid
    normal renormalised or NaN, mean intensity), G voxels.
    """
    n = points.shape[0]
    mask = table.shape[0] - 1
    for h in range(table.shape[0]):
        table[h] = -1
    keys = np.empty((n, 3), dtype=np.int64)
    acc = np.zeros((n, 8))  # sum x, y, z, t, intensity, nx, ny, nz
    cnt = np.zeros(n, dtype=np.int64)
    ncnt = np.zeros(n, dtype=np.int64)
    G = 0
    for i in range(n):
        kx = int(math.floor(points[i, 0] / leaf))
        ky = int(math.floor(points[i, 1] / leaf))
        kz = int(math.floor(points[i, 2] / leaf))
        h = ((kx * 73856093) ^ (ky * 19349663) ^ (kz * 83492791)) & mask
        while True:
            g = table[h]
            if g < 0:
                g = G
                G += 1
                table[h] = g
                keys[g, 0] = kx
                keys[g, 1] = ky
                keys[g, 2] = kz
                break
            if keys[g, 0] == kx and keys[g, 1] == ky and keys[g, 2] == kz:
                break
            h = (h + 1) & mask
        acc[g, 0] += points[i, 0]
        acc[g, 1] += points[i, 1]
        acc[g, 2] += points[i, 2]
        acc[g, 3] += times[i]
        acc[g, 4] += intensity[i]
        cnt[g] += 1
        if np.isfinite(normals[i, 0]) and np.isfinite(normals[i, 1]) and np.isfinite(normals[i, 2]):
            acc[g, 5] += normals[i, 0]
            acc[g, 6] += normals[i, 1]
            acc[g, 7] += normals[i, 2]
            ncnt[g] += 1
    out_p = np.empty((G, 3))
    out_t = np.empty(G)
    out_n = np.empty((G, 3))
    out_i = np.empty(G)
    for g in range(G):
        m = cnt[g]
        out_p[g, 0] = acc[g, 0] / m
        out_p[g, 1] = acc[g, 1] / m
        out_p[g, 2] = acc[g, 2] / m
        out_t[g] = acc[g, 3] / m
        out_i[g] = acc[g, 4] / m
        nx = acc[g, 5]
        ny = acc[g, 6]
        nz = acc[g, 7]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if ncnt[g] > 0 and nn > 1e-9:
            out_n[g, 0] = nx / nn
            out_n[g, 1] = ny / nn
            out_n[g, 2] = nz / nn
        else:
            out_n[g, 0] = np.nan
            out_n[g, 1] = np.nan
            out_n[g, 2] = np.nan
    return keys[:G], out_p, out_t, out_n, out_i


@njit(cache=True, nogil=True)
def _before(t, keys, a, b):
    """Voxel a sorts before voxel b: by mean time (NaN last), then by key (x, y, z) -- a total order."""
    ta = t[a]
    tb = t[b]
    na = ta != ta
    nb = tb != tb
    if na != nb:
        return nb
    if not na and ta != tb:
        return ta < tb
    for k in range(3):
        if keys[a, k] != keys[b, k]:
            return keys[a, k] < keys[b, k]
    return False


@njit(cache=True, nogil=True)
def _time_key_order(t, keys):
    """Indices sorting the voxels by (mean time, key): natural merge sort, O(G) when nearly sorted (the
    voxels of a time-sorted cloud come in roughly that order). Keys are distinct, so this equals the stable
    time sort of the voxels in key order."""
    G = t.shape[0]
    a = np.arange(G)
    b = np.empty(G, dtype=np.int64)
    runs = np.empty(G + 1, dtype=np.int64)
    nr = 0
    i = 0
    while i < G:  # ascending runs
        runs[nr] = i
        nr += 1
        i += 1
        while i < G and not _before(t, keys, a[i], a[i - 1]):
            i += 1
    runs[nr] = G
    while nr > 1:  # merge neighbouring runs pairwise
        m = 0
        for q in range(0, nr, 2):
            lo = runs[q]
            if q + 1 >= nr:
                for x in range(lo, G):
                    b[x] = a[x]
                runs[m] = lo
                m += 1
                continue
            mid = runs[q + 1]
            hi = runs[q + 2]
            x = lo
            y = mid
            o = lo
            while x < mid and y < hi:
                if _before(t, keys, a[y], a[x]):
                    b[o] = a[y]
                    y += 1
                else:
                    b[o] = a[x]
                    x += 1
                o += 1
            while x < mid:
                b[o] = a[x]
                x += 1
                o += 1
            while y < hi:
                b[o] = a[y]
                y += 1
                o += 1
            runs[m] = lo
            m += 1
        runs[m] = G
        nr = m
        a, b = b, a
    return a


_workspace = threading.local()  # the hash table, kept between scans per thread


def voxel_downsample(points, times, normals, leaf, intensity=None):
    """Voxel-grid downsampling (PCL VoxelGrid, as the reference code downsamples), normals kept unit.

    One output point per occupied leaf voxel (key floor(p / leaf)): the centroid of its members,
    their mean time, and the mean of their valid normals renormalised to unit length (NaN when no
    member has a normal; the reference code leaves the averaged normal unnormalised).
    Outputs are sorted by time ascending (equal times by voxel key). leaf == 0 returns time-sorted copies.
    Returns (points, times, normals), plus intensity (mean per voxel) when `intensity` is given.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    n = pts.shape[0]
    t = np.ascontiguousarray(times, dtype=np.float64)
    nrm = np.ascontiguousarray(normals, dtype=np.float64)
    if t.shape != (n,) or nrm.shape != (n, 3):
        raise ValueError(f"times must be ({n},) and normals ({n}, 3), got {t.shape} and {nrm.shape}")
    inten = None
    if intensity is not None:
        inten = np.ascontiguousarray(intensity, dtype=np.float64)
        if inten.shape != (n,):
            raise ValueError(f"intensity must be ({n},), got {inten.shape}")
    leaf = float(leaf)
    if not (leaf >= 0.0) or not math.isfinite(leaf):
        raise ValueError(f"leaf must be a finite size >= 0, got {leaf}")
    if not np.isfinite(pts).all():
        raise ValueError("voxel_downsample needs finite points (preprocess drops the others)")

    if leaf == 0.0 or n == 0:
        o = np.argsort(t, kind="stable")
        res = (pts[o].copy(), t[o].copy(), nrm[o].copy())
        if inten is not None:
            return res + (inten[o].astype(np.float32),)
        return res

    size = 1 << max(4, int(2 * n - 1).bit_length())  # power of two >= 2 n
    table = getattr(_workspace, "table", None)
    if table is None or table.shape[0] < size:
        table = _workspace.table = np.empty(size, dtype=np.int64)
    table = table[:size]
    keys, out_p, out_t, out_n, out_i = _voxel_group(pts, leaf, t, nrm, inten if inten is not None else np.zeros(n),
                                                    table)
    o = _time_key_order(out_t, keys)
    res = (out_p[o], out_t[o], out_n[o])
    if inten is not None:
        return res + (out_i[o].astype(np.float32),)
    return res
