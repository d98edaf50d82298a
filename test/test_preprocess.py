"""Pre-processing (paper §VI-A): counters, time handling, derived rings, voxel downsampling."""
from collections import defaultdict

import numpy as np
import pytest

from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.preprocess import preprocess, voxel_downsample
from loglio2_ros.core.scan_layout import rings_from_elevation
from loglio2_ros.core.ring_fals import estimate_normals

HDL32 = np.linspace(-30.67, 10.67, 32)
# VLP-32C-like: dense around the horizon, sparse at the extremes (non-uniform spacing)
VLP32C = np.sort(np.r_[-25.0, -15.64, -11.31, -8.84, -7.25, np.linspace(-6.0, 4.0, 24), 7.0, 10.33, 15.0])


def room_scan(el_deg=HDL32, n_cols=360, noise=0.0, seed=0, half=(9.0, 7.0), h=1.8, top=4.0, duration=0.1):
    """Ideal spinning LiDAR inside a box room (floor, ceiling, 4 walls): every ray returns.

    Returns points, ring, time (column-major firing: t = col / n_cols * duration)."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.asarray(el_deg))
    E, C = np.meshgrid(el, np.arange(n_cols), indexing="ij")
    A = (C + rng.uniform(-0.3, 0.3, C.shape)) * 2 * np.pi / n_cols
    V = np.stack([-np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    with np.errstate(divide="ignore"):
        tx = np.abs(half[0] / V[:, 0])
        ty = np.abs(half[1] / V[:, 1])
        tz = np.where(V[:, 2] < 0, -h / V[:, 2], top / V[:, 2])
    rho = np.minimum(np.minimum(tx, ty), tz) + (rng.normal(0, noise, len(V)) if noise else 0.0)
    ring = np.repeat(np.arange(len(el)), n_cols)
    t = np.tile(np.arange(n_cols), len(el)) / n_cols * duration
    return V * rho[:, None], ring, t


def brute_force_counts(pts, ring, t, blind, k, n_rings):
    """Independent slow form of the filter chain: NaN -> blind -> every k-th per ring (cloud order)."""
    nan = blind_n = 0
    seen = defaultdict(int)
    kept = []
    for i in range(len(pts)):
        if not (np.all(np.isfinite(pts[i])) and np.isfinite(t[i])):
            nan += 1
            continue
        if np.sqrt(np.sum(pts[i] ** 2)) < blind:
            blind_n += 1
            continue
        g = ring[i] if 0 <= ring[i] < n_rings else -1
        if seen[g] % k == 0:
            kept.append(i)
        seen[g] += 1
    return nan, blind_n, kept


def test_counters_exact_on_crafted_scan():
    pts, ring, t = room_scan(noise=0.01, seed=1)
    rng = np.random.default_rng(2)
    perm = rng.permutation(len(pts))  # arbitrary cloud order: decimation must follow it per ring
    pts, ring, t = pts[perm], ring[perm], t[perm]
    bad = rng.choice(len(pts), 9, replace=False)
    pts[bad[:4], 0] = np.nan
    pts[bad[4:7], 2] = np.inf
    t[bad[7:]] = np.nan
    close = rng.choice(np.setdiff1d(np.arange(len(pts)), bad), 25, replace=False)
    pts[close] *= (0.5 / np.linalg.norm(pts[close], axis=1))[:, None]  # 0.5 m < blind
    ring[close[:3]] = 99  # out of range but also blind
    oor = rng.choice(np.setdiff1d(np.arange(len(pts)), np.r_[bad, close]), 6, replace=False)
    ring[oor] = np.r_[32, 33, 40, -1, -2, 1000]
    inten = rng.random(len(pts)).astype(np.float32)
    scan = Scan(stamp=10.0, points=pts, intensity=inten, ring=ring.astype(np.int16), time=t)
    out = preprocess(scan, blind=2.0, point_filter_num=3, n_rings=32, n_cols=360)
    nan, blind_n, kept = brute_force_counts(pts, ring, t, 2.0, 3, 32)
    c = out.counters
    assert (c["nan_points"], c["blind_points"]) == (9, 25) == (nan, blind_n)
    assert c["bad_ring_points"] == 9  # 6 out of range + 3 blind ones with ring 99
    assert c["kept"] == len(kept) == len(out)
    assert c["filtered_points"] == len(pts) - nan - blind_n - len(kept)
    assert c["derived_rings"] == 0 and c["stamp_shift"] == 0.0 and out.has_time
    # same points, with their own time and intensity, sorted by time
    o = np.lexsort((np.array(kept), t[kept]))
    exp = np.array(kept)[o]
    np.testing.assert_array_equal(out.points, pts[exp])
    np.testing.assert_array_equal(out.times, t[exp])
    np.testing.assert_array_equal(out.intensity, inten[exp])
    assert np.all(np.diff(out.times) >= 0)
    assert out.scan_duration == pytest.approx(np.nanmax(t[np.all(np.isfinite(pts), axis=1)]))
    # normals: the Ring FALS normals of all finite raw points, carried with the kept points
    fin = np.all(np.isfinite(pts), axis=1) & np.isfinite(t)
    r = ring[fin].astype(np.int64)
    r[(r < 0) | (r >= 32)] = -1
    ref = np.full((len(pts), 3), np.nan)
    ref[fin] = estimate_normals(pts[fin], r, 32, 360)
    np.testing.assert_array_equal(out.normals, ref[exp])
    assert c["no_normal_points"] == np.isnan(ref[exp, 0]).sum()
    oor_kept = np.isin(exp, oor)
    assert np.all(np.isnan(out.normals[oor_kept])) and np.all(out.ring[oor_kept] == -1)
    ok = np.isfinite(out.normals[:, 0])
    assert ok.mean() > 0.9
    np.testing.assert_allclose(np.linalg.norm(out.normals[ok], axis=1), 1.0, atol=1e-9)


def test_no_time_no_ring_and_empty():
    pts, ring, t = room_scan(seed=3)
    with_ring = preprocess(Scan(0.0, pts, ring=ring.astype(np.int16)), 1.0, 1, 32, 360, time_from_azimuth=False)
    out = preprocess(Scan(0.0, pts), blind=1.0, point_filter_num=1, n_rings=32, n_cols=360,
                     time_from_azimuth=False)
    assert not out.has_time and np.all(out.times == 0.0) and out.scan_duration == 0.0
    assert out.counters["derived_rings"] == 1 and with_ring.counters["derived_rings"] == 0
    assert out.counters["no_time_scans"] == 1 and out.counters["derived_times"] == 0
    # derived rings are the true rings here, so the normals are the same
    np.testing.assert_array_equal(out.ring, with_ring.ring)
    np.testing.assert_array_equal(out.normals, with_ring.normals)
    assert out.intensity.shape == (len(out),) and out.intensity.dtype == np.float32
    empty = preprocess(Scan(0.0, np.zeros((0, 3)), time=np.zeros(0)), 1.0, 4, 32, 360)
    assert len(empty) == 0 and empty.counters["kept"] == 0 and empty.scan_duration == 0.0
    allnan = preprocess(Scan(0.0, np.full((50, 3), np.nan), ring=np.zeros(50, np.int16)), 1.0, 4, 32, 360)
    assert len(allnan) == 0 and allnan.counters["nan_points"] == 50
    with pytest.raises(ValueError):
        preprocess(Scan(0.0, np.zeros((5, 3)), time=np.zeros(4)), 1.0, 1, 32, 360)
    with pytest.raises(ValueError):
        preprocess(Scan(0.0, np.zeros((5, 3))), 1.0, 0, 32, 360)


def test_end_stamped_scan_is_shifted():
    pts, ring, t = room_scan(seed=4)
    t_end = t - 0.1  # header stamp at scan end: offsets in [-0.1, 0)
    a = preprocess(Scan(5.0, pts, ring=ring, time=t), 0.5, 2, 32, 360)
    b = preprocess(Scan(5.1, pts, ring=ring, time=t_end), 0.5, 2, 32, 360)
    assert b.stamp_shift == pytest.approx(-0.1) == pytest.approx(b.counters["stamp_shift"])
    assert b.times.min() == pytest.approx(0.0, abs=1e-12)
    assert 5.1 + b.stamp_shift == pytest.approx(5.0)
    np.testing.assert_allclose(b.times, a.times, atol=1e-12)
    np.testing.assert_array_equal(b.points, a.points)
    assert b.scan_duration == pytest.approx(a.scan_duration)


@pytest.mark.parametrize("pattern", [HDL32, VLP32C])
def test_rings_from_elevation_recovers_true_rings(pattern):
    pts, ring, _ = room_scan(el_deg=pattern, n_cols=900, noise=0.02, seed=5)
    perm = np.random.default_rng(6).permutation(len(pts))
    pts, ring = pts[perm].astype(np.float32).astype(np.float64), ring[perm]  # PointCloud2 float32
    np.testing.assert_array_equal(rings_from_elevation(pts, 32), ring)
    # the top 3 beams see the sky: rows stay numbered from the bottom
    low = ring < 29
    np.testing.assert_array_equal(rings_from_elevation(pts[low], 32), ring[low])
    bad = pts.copy()
    bad[:5] = np.nan
    r = rings_from_elevation(bad, 32)
    assert np.all(r[:5] == -1)
    np.testing.assert_array_equal(r[5:], ring[5:])


def brute_force_voxels(pts, t, nrm, inten, leaf):
    groups = defaultdict(list)
    for i in range(len(pts)):
        groups[tuple(np.floor(pts[i] / leaf).astype(int))].append(i)
    res = {}
    for key, ids in groups.items():
        valid = [i for i in ids if np.all(np.isfinite(nrm[i]))]
        n = np.sum(nrm[valid], axis=0) if valid else np.full(3, np.nan)
        res[key] = (pts[ids].mean(0), t[ids].mean(), n / np.linalg.norm(n), inten[ids].mean(),
                    t[ids].min(), t[ids].max())
    return res


def test_voxel_downsample_against_brute_force():
    rng = np.random.default_rng(8)
    n = 4000
    pts = rng.uniform(-3, 3, (n, 3)) + np.array([100.0, -50.0, 2.0])
    t = rng.uniform(0, 0.1, n)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm += 0.8 * np.array([0.0, 0.0, 1.0])  # mostly consistent, not unit: output must be unit anyway
    nrm[rng.random(n) < 0.3] = np.nan
    inten = rng.random(n).astype(np.float32)
    leaf = 0.7
    P, T, N, I = voxel_downsample(pts, t, nrm, leaf, intensity=inten)
    ref = brute_force_voxels(pts, t, nrm, inten, leaf)
    assert len(P) == len(ref)
    assert np.all(np.diff(T) >= 0)
    keys = [tuple(np.floor(p / leaf).astype(int)) for p in P]
    assert len(set(keys)) == len(keys) == len(ref)
    n_nan = 0
    for k, p, ti, ni, ii in zip(keys, P, T, N, I):
        c, tm, nm, im, tmin, tmax = ref[k]
        np.testing.assert_allclose(p, c, atol=1e-9)
        assert ti == pytest.approx(tm) and tmin <= ti <= tmax
        assert ii == pytest.approx(im, rel=1e-6)
        if np.isnan(nm[0]):
            assert np.all(np.isnan(ni))
            n_nan += 1
        else:
            np.testing.assert_allclose(ni, nm, atol=1e-9)
            assert np.linalg.norm(ni) == pytest.approx(1.0)
    assert n_nan > 0  # some voxels have only NaN-normal members (the NaN branch is exercised)
    P3 = voxel_downsample(pts, t, nrm, leaf)
    assert len(P3) == 3
    np.testing.assert_array_equal(P3[0], P)


def test_voxel_downsample_edge_cases():
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [-0.1, 0.1, 0.1]])
    t = np.array([0.05, 0.01, 0.02])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # opposite normals cancel
    P, T, N = voxel_downsample(pts, t, nrm, 1.0)
    # floor keys: x = -0.1 is its own voxel; outputs sorted by time
    np.testing.assert_allclose(T, [0.02, 0.03])
    np.testing.assert_allclose(P, [[-0.1, 0.1, 0.1], [0.15, 0.15, 0.15]])
    np.testing.assert_allclose(N[0], [1.0, 0.0, 0.0])
    assert np.all(np.isnan(N[1]))
    P0, T0, N0 = voxel_downsample(pts, t, nrm, 0.0)
    np.testing.assert_array_equal(T0, np.sort(t))
    assert voxel_downsample(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), 0.5)[0].shape == (0, 3)
    with pytest.raises(ValueError):
        voxel_downsample(pts, t, nrm, -1.0)
    with pytest.raises(ValueError):
        voxel_downsample(np.r_[pts, [[np.nan, 0, 0]]], np.r_[t, 0.0], np.r_[nrm, [[0, 0, 1.0]]], 0.5)


def test_max_range_and_decimation_per_ring():
    pts, ring, t = room_scan(seed=10)
    rng = np.linalg.norm(pts, axis=1)
    out = preprocess(Scan(0.0, pts, ring=ring, time=t), blind=4.0, point_filter_num=4, n_rings=32,
                     n_cols=360, compute_normals=False, max_range=8.0)
    c = out.counters
    assert c["blind_points"] == np.sum(rng < 4.0) > 0
    assert c["far_points"] == np.sum(rng > 8.0) > 0
    assert np.all(np.isnan(out.normals)) and c["no_normal_points"] == c["kept"]
    # cloud order here is ring-major: every 4th point of each ring, so each ring keeps ceil(n_r / 4)
    mid = (rng >= 4.0) & (rng <= 8.0)
    per_ring = np.bincount(ring[mid], minlength=32)
    np.testing.assert_array_equal(np.bincount(out.ring, minlength=32), (per_ring + 3) // 4)
    assert c["kept"] + c["filtered_points"] + c["blind_points"] + c["far_points"] == len(pts)


def test_invalid_arguments_are_refused():
    pts, ring, t = room_scan(seed=11)
    scan = Scan(0.0, pts, ring=ring, time=t)
    for kw in (dict(blind=-1.0), dict(point_filter_num=0), dict(n_rings=0), dict(n_cols=2),
               dict(max_range=0.5)):
        args = dict(blind=1.0, point_filter_num=1, n_rings=32, n_cols=360)
        args.update(kw)
        with pytest.raises(ValueError):
            preprocess(scan, **args)
    with pytest.raises(ValueError):
        preprocess(Scan(0.0, np.zeros((4, 2))), 1.0, 1, 32, 360)
    assert len(preprocess(Scan(0.0, np.zeros(0)), 1.0, 1, 32, 360)) == 0


def test_voxel_downsample_order_ties_and_cloud_order():
    """Output order is (mean time, voxel key); the voxels do not depend on the cloud order."""
    rng = np.random.default_rng(21)
    n = 3000
    pts = rng.uniform(-4, 4, (n, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    t = np.round(rng.uniform(0, 0.1, n), 2)  # many equal mean times
    t[: n // 3] = 0.0
    P, T, N = voxel_downsample(pts, t, nrm, 0.9)
    keys = np.floor(P / 0.9).astype(int)
    assert len({tuple(k) for k in keys}) == len(P)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0], T))  # time first, then x, y, z
    np.testing.assert_array_equal(order, np.arange(len(P)))
    assert np.sum(np.diff(T) == 0) > 100  # ties were exercised
    perm = rng.permutation(n)
    P2, T2, N2 = voxel_downsample(pts[perm], t[perm], nrm[perm], 0.9)  # sums in another order: rounding
    k2 = np.floor(P2 / 0.9).astype(int)
    a, b = np.lexsort(keys.T[::-1]), np.lexsort(k2.T[::-1])
    np.testing.assert_array_equal(keys[a], k2[b])
    np.testing.assert_allclose(P2[b], P[a], atol=1e-12)
    np.testing.assert_allclose(T2[b], T[a], atol=1e-15)


def test_time_ordered_cloud_fields_against_brute_force():
    """A cloud already in time order (column-major firing) takes no sort: kept points, times, rings and
    intensities (non-finite -> 0) equal the brute-force selection, in cloud order."""
    pts, ring, t = room_scan(seed=12)
    order = np.argsort(t, kind="stable")  # column-major: ascending time
    pts, ring, t = pts[order], ring[order], t[order] + 0.01
    inten = np.random.default_rng(3).uniform(0, 100, len(pts)).astype(np.float32)
    inten[::7] = np.nan
    inten[::11] = np.inf
    out = preprocess(Scan(0.0, pts, intensity=inten, ring=ring, time=t), blind=1.0, point_filter_num=3,
                     n_rings=32, n_cols=360, compute_normals=True)
    _, _, kept = brute_force_counts(pts, ring, t, 1.0, 3, 32)
    assert len(kept) == out.counters["kept"] > 1000
    np.testing.assert_array_equal(out.points, pts[kept])
    np.testing.assert_array_equal(out.times, t[kept])
    np.testing.assert_array_equal(out.ring, ring[kept])
    exp_int = np.where(np.isfinite(inten[kept]), inten[kept], 0.0).astype(np.float32)
    np.testing.assert_array_equal(out.intensity, exp_int)
    assert out.intensity.dtype == np.float32
    full = estimate_normals(pts, ring, 32, 360)[kept]
    np.testing.assert_array_equal(out.normals, full)
    assert out.counters["no_normal_points"] == int(np.sum(~np.isfinite(full[:, 0])))
