"""Ring FALS normals (paper §VI-A) on range images of an ideal spinning LiDAR."""
import numpy as np
import pytest

from loglio2_ros.core.ring_fals import _median_filter, estimate_normals

N_RINGS, N_COLS = 32, 1800
EL_DEG = np.linspace(-30.67, 10.67, N_RINGS)  # hdl32-like beam elevations, 0 = lowest
STEP = 2 * np.pi / N_COLS


def spin_scan(planes=(), cylinders=(), noise=0.0, seed=0, jitter=0.3, max_range=80.0, rotate_z=0.0):
    """Ray-cast an ideal spinning LiDAR at the origin.

    planes: (n, d) with n^T p = d; cylinders: (cx, cy, radius) vertical. Column c fires at azimuth
    atan2(y, -x) = (c + u) * STEP, u ~ U(-jitter, jitter) (so the column binning is known).
    Returns points, ring, col, surface id, true normal facing the sensor, bearings.
    """
    rng = np.random.default_rng(seed)
    el = np.deg2rad(EL_DEG)
    E, Cc = np.meshgrid(el, np.arange(N_COLS), indexing="ij")
    A = (Cc + rng.uniform(-jitter, jitter, Cc.shape)) * STEP
    V = np.stack([-np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(N_RINGS), N_COLS)
    col = np.tile(np.arange(N_COLS), N_RINGS)
    best = np.full(len(V), np.inf)
    sid = np.full(len(V), -1)
    nrm = np.full((len(V), 3), np.nan)
    for k, (n, d) in enumerate(planes):
        n = np.asarray(n, float)
        nv = V @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(nv) > 1e-12, d / nv, np.inf)
        t[t <= 0] = np.inf
        m = t < best
        best[m], sid[m] = t[m], k
        nrm[m] = -np.sign(d) * n
    for k, (cx, cy, rad) in enumerate(cylinders, start=len(planes)):
        # |t v_xy - c|^2 = r^2, nearest positive root
        a = V[:, 0] ** 2 + V[:, 1] ** 2
        b = -2 * (V[:, 0] * cx + V[:, 1] * cy)
        c = cx * cx + cy * cy - rad * rad
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        t[~(disc > 0) | ~(t > 0)] = np.inf
        m = t < best
        best[m], sid[m] = t[m], k
        p = V[m] * t[m, None]
        r = np.c_[p[:, 0] - cx, p[:, 1] - cy, np.zeros(m.sum())]
        nrm[m] = r / np.linalg.norm(r, axis=1, keepdims=True)
    ok = best < max_range
    rho = best[ok] + (rng.normal(0, noise, ok.sum()) if noise > 0 else 0.0)
    pts = V[ok] * rho[:, None]
    if rotate_z:
        c, s = np.cos(rotate_z), np.sin(rotate_z)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        pts = pts @ Rz.T
    return dict(points=pts, ring=ring[ok], col=col[ok], sid=sid[ok], normal=nrm[ok], bearing=V[ok])


def interior_mask(scan, radius=3):
    """Points whose pixel neighbourhood (rows +-radius, cols +-radius, wrapped) is all one surface."""
    img = np.full((N_RINGS, N_COLS), -1)
    img[scan["ring"], scan["col"]] = scan["sid"]
    good = np.ones_like(img, dtype=bool)
    pad = np.full((N_RINGS + 2 * radius, N_COLS), -2)
    pad[radius:radius + N_RINGS] = img
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            good &= np.roll(pad, -dc, axis=1)[radius + dr: radius + dr + N_RINGS] == img
    return good[scan["ring"], scan["col"]] & (scan["sid"] >= 0)


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


GROUND = ((0.0, 0.0, 1.0), -1.8)
WALL30 = ((np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30)), 0.0), 8.0)


def check_basic(N, pts):
    ok = np.isfinite(N[:, 0])
    assert np.all(np.isfinite(N[ok]))
    np.testing.assert_allclose(np.linalg.norm(N[ok], axis=1), 1.0, atol=1e-9)
    assert np.all(np.sum(N[ok] * pts[ok], axis=1) <= 0.0)  # facing the sensor
    return ok


def test_ground_wall_cylinder_match_true_normals():
    s = spin_scan([GROUND, WALL30], cylinders=[(3.0, 6.0, 1.5)])
    N = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS)
    check_basic(N, s["points"])
    inner = interior_mask(s)
    for k, min_count in ((0, 20000), (1, 5000), (2, 1500)):
        m = inner & (s["sid"] == k)
        assert m.sum() > min_count
        err = angle_deg(N[m], s["normal"][m])
        assert np.all(np.isfinite(err))
        # planes are exact; the cylinder (radius 1.5 m) is radial within its curvature over a 7x7 patch
        assert err.max() < (2.0 if k == 2 else 1e-3), (k, err.max())
    # the wall normal faces the sensor: -(cos 30, sin 30, 0)
    m = inner & (s["sid"] == 1)
    np.testing.assert_allclose(N[m].mean(0), -np.array(WALL30[0]), atol=1e-6)


def test_noisy_scene_agrees_with_brute_force_pca():
    """FALS (no median) vs PCA of the same 3x3 pixel neighbourhood: they fit the same points."""
    s = spin_scan([GROUND, WALL30], cylinders=[(3.0, 6.0, 1.5)], noise=0.01, seed=2)
    N1 = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS, median=1)
    img = np.full((N_RINGS, N_COLS), -1)
    img[s["ring"], s["col"]] = np.arange(len(s["ring"]))
    sel = np.random.default_rng(0).choice(len(s["ring"]), 1500, replace=False)
    diff, err_fals = [], []
    for i in sel:
        r, c = s["ring"][i], s["col"][i]
        ids = [img[rr, (c + dc) % N_COLS] for rr in range(max(0, r - 1), min(N_RINGS, r + 2)) for dc in (-1, 0, 1)]
        ids = [j for j in ids if j >= 0]
        if len(ids) < 5 or not np.isfinite(N1[i, 0]):
            continue
        q = s["points"][ids] - s["points"][ids].mean(0)
        n = np.linalg.eigh(q.T @ q)[1][:, 0]
        diff.append(np.degrees(np.arccos(min(1.0, abs(n @ N1[i])))))
        err_fals.append(np.degrees(np.arccos(min(1.0, abs(s["normal"][i] @ N1[i])))))
    diff, err_fals = np.array(diff), np.array(err_fals)
    assert len(diff) > 1400
    # each method is ~2.4 deg off the truth at 1 cm noise; they agree with each other much better
    assert np.median(err_fals) > 1.0
    assert np.median(diff) < 0.7  # deg, measured 0.35
    assert np.median(diff) < 0.3 * np.median(err_fals)


def test_median_filter_reduces_noise():
    s = spin_scan([GROUND, WALL30], noise=0.01, seed=5)
    inner = interior_mask(s)
    N1 = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS, median=1)
    N5 = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS, median=5)
    check_basic(N5, s["points"])
    e1 = np.median(angle_deg(N1[inner], s["normal"][inner]))
    e5 = np.median(angle_deg(N5[inner], s["normal"][inner]))
    assert e5 < 1.1  # deg, measured 0.53
    assert e5 < 0.5 * e1


def _window_median(img, r, c, half):
    """Slow form: per-channel np.median of the valid normals of the (2 half + 1)^2 window around (r, c) (rows
    clipped, columns wrapped), the centre counted twice when their number is even."""
    R, C = img.shape[:2]
    vals = [img[rr, (c + dc) % C] for rr in range(max(0, r - half), min(R, r + half + 1))
            for dc in range(-half, half + 1)]
    vals = np.array([v for v in vals if np.isfinite(v[0])])
    if len(vals) % 2 == 0:
        vals = np.vstack([vals, img[r, c]])
    return np.median(vals, axis=0)


def test_median_filter_matches_numpy():
    """5x5 and 3x3 per-channel median over valid pixels vs np.median (centre counted twice when even)."""
    rng = np.random.default_rng(7)
    R, C = 9, 40
    img = rng.normal(size=(R, C, 3))
    img /= np.linalg.norm(img, axis=2, keepdims=True)
    img[rng.random((R, C)) < 0.3] = np.nan
    for half in (1, 2):
        out = np.empty_like(img)
        _median_filter(img, half, out)
        for r in range(R):
            for c in range(C):
                if not np.isfinite(img[r, c, 0]):
                    assert np.all(np.isnan(out[r, c]))
                    continue
                m = _window_median(img, r, c, half)
                np.testing.assert_allclose(out[r, c], m / np.linalg.norm(m), atol=1e-12)


def test_wraparound_at_azimuth_zero():
    scene = [GROUND, WALL30, ((1.0, 0.0, 0.0), -5.0), ((0.0, 1.0, 0.0), 7.0)]
    # a wall crossing azimuth 0 (the -x direction): correct at the first and last columns
    s = spin_scan(scene)
    N = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS)
    edge = ((s["col"] < 3) | (s["col"] >= N_COLS - 3)) & (s["sid"] == 2) & interior_mask(s, radius=3)
    edge &= (s["ring"] >= 3) & (s["ring"] < N_RINGS - 3)
    assert edge.sum() > 50
    assert angle_deg(N[edge], np.tile([1.0, 0.0, 0.0], (edge.sum(), 1))).max() < 1e-3
    # noisy: the scene rotated by exactly 180 deg (900 columns) gives the rotated normals everywhere,
    # which only holds if windows at columns 0 / 1799 see their neighbours across the seam
    a = spin_scan(scene, noise=0.01, seed=4)
    b = spin_scan(scene, noise=0.01, seed=4, rotate_z=np.pi)
    Na = estimate_normals(a["points"], a["ring"], N_RINGS, N_COLS)
    Nb = estimate_normals(b["points"], b["ring"], N_RINGS, N_COLS) * np.array([-1.0, -1.0, 1.0])
    np.testing.assert_array_equal(np.isnan(Na[:, 0]), np.isnan(Nb[:, 0]))
    wrap = (a["col"] < 3) | (a["col"] >= N_COLS - 3)
    assert np.isfinite(Na[wrap, 0]).sum() > 150
    np.testing.assert_allclose(Na[wrap], Nb[wrap], atol=1e-6)
    np.testing.assert_allclose(np.nan_to_num(Na), np.nan_to_num(Nb), atol=1e-6)


def test_nan_bad_ring_and_isolated_points():
    s = spin_scan([GROUND, WALL30], noise=0.005, seed=9)
    ref = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS)
    extra = np.array([[np.nan, 1.0, 2.0], [np.inf, 0.0, 0.0], [3.0, 1.0, 0.5], [3.0, 1.0, 0.5], [0.0, 0.0, 0.0]])
    extra_ring = np.array([3, 4, -1, N_RINGS, 5])
    pts = np.vstack([extra, s["points"]])
    ring = np.r_[extra_ring, s["ring"]]
    N, info = estimate_normals(pts, ring, N_RINGS, N_COLS, return_info=True)
    assert np.all(np.isnan(N[:5]))
    assert info["bad_points"] == 5
    np.testing.assert_array_equal(N[5:], ref)
    # an isolated point, and a single row (no second ring in the window), get no normal
    lone = np.array([[5.0, 0.0, 0.0]])
    assert np.all(np.isnan(estimate_normals(lone, np.array([10]), N_RINGS, N_COLS)))
    row = s["ring"] == 10
    Nrow = estimate_normals(s["points"][row], s["ring"][row], N_RINGS, N_COLS)
    assert np.all(np.isnan(Nrow))


def test_holes_exact_vs_reference_approximation():
    """20 % random holes: the exact least squares stays exact; the reference's approximate M
    (empty neighbours contribute their mean bearing with b = 0) bends the normals badly."""
    s = spin_scan([GROUND, WALL30])
    inner = interior_mask(s)
    keep = np.random.default_rng(3).random(len(inner)) > 0.2
    P, Rg, T, inner = s["points"][keep], s["ring"][keep], s["normal"][keep], inner[keep]
    N = estimate_normals(P, Rg, N_RINGS, N_COLS)
    m = inner & np.isfinite(N[:, 0])
    assert m.sum() > 0.95 * inner.sum()
    assert angle_deg(N[m], T[m]).max() < 2e-6
    Na = estimate_normals(P, Rg, N_RINGS, N_COLS, include_empty=True)
    assert np.median(angle_deg(Na[m], T[m])) > 15.0  # deg, measured 30
    # on an image without holes both forms are the same least squares
    full = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS, include_empty=True)
    ref = estimate_normals(s["points"], s["ring"], N_RINGS, N_COLS)
    np.testing.assert_allclose(full[interior_mask(s)], ref[interior_mask(s)], atol=1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError):
        estimate_normals(np.zeros((3, 2)), np.zeros(3, int), N_RINGS, N_COLS)
    with pytest.raises(ValueError):
        estimate_normals(np.zeros((3, 3)), np.zeros(4, int), N_RINGS, N_COLS)
    with pytest.raises(ValueError):
        estimate_normals(np.zeros((3, 3)), np.zeros(3, int), N_RINGS, N_COLS, window=4)
    assert estimate_normals(np.zeros((0, 3)), np.zeros(0, int), N_RINGS, N_COLS).shape == (0, 3)


def test_select_gives_the_same_normals_as_the_full_image():
    """Median only at the requested pixels == full median filter then indexing."""
    from loglio2_ros.sim import generate

    s = generate("street", seed=7, duration=0.2, lidar="hdl32", n_cols=900).scans[1]
    sel = np.arange(3, len(s), 4)
    full = estimate_normals(s.points, s.ring, 32, 900)[sel]
    part = estimate_normals(s.points, s.ring, 32, 900, select=sel)
    assert part.shape == (len(sel), 3)
    assert np.array_equal(np.isnan(full), np.isnan(part))
    assert np.nanmax(np.abs(full - part)) == 0.0
    assert np.isfinite(part[:, 0]).mean() > 0.995


def _brute_force_fals(points, ring, half, min_valid, include_empty, idx):
    """Per-pixel least squares n~^T v_i = 1 / rho_i (np.linalg.lstsq) over the window of each point in idx."""
    rho = np.linalg.norm(points, axis=1)
    az = np.mod(np.arctan2(points[:, 1], -points[:, 0]), 2 * np.pi)
    col = np.floor(az / STEP + 0.5).astype(int) % N_COLS
    img = np.full((N_RINGS, N_COLS), -1)
    img[ring, col] = np.arange(len(points))
    has = img >= 0
    sin_el = np.array([np.mean(points[img[r][has[r]], 2] / rho[img[r][has[r]]]) for r in range(N_RINGS)])
    out = np.full((len(idx), 3), np.nan)
    for o, i in enumerate(idx):
        r, c = ring[i], col[i]
        A, b, rows, cols = [], [], set(), set()
        for rr in range(max(0, r - half), min(N_RINGS, r + half + 1)):
            for dc in range(-half, half + 1):
                cc = (c + dc) % N_COLS
                j = img[rr, cc]
                if j >= 0:
                    A.append(points[j] / rho[j])
                    b.append(1.0 / rho[j])
                    rows.add(rr)
                    cols.add(dc)
                elif include_empty:
                    ce = np.sqrt(1 - sin_el[rr] ** 2)
                    A.append([-ce * np.cos(cc * STEP), ce * np.sin(cc * STEP), sin_el[rr]])
                    b.append(0.0)
        if len(rows) < 2 or len(cols) < 2 or sum(bb > 0 for bb in b) < min_valid:
            continue
        n = np.linalg.lstsq(np.array(A), np.array(b), rcond=None)[0]
        n /= np.linalg.norm(n)
        out[o] = -n if n @ points[i] > 0 else n
    return out


@pytest.mark.parametrize("window,include_empty", [(3, False), (5, False), (3, True)])
def test_fals_matches_brute_force_least_squares(window, include_empty):
    """The box-summed normal equations vs a per-pixel lstsq of the same window (holes, edges, wrap, noise)."""
    s = spin_scan([GROUND, WALL30, ((1.0, 0.0, 0.0), -5.0)], cylinders=[(3.0, 6.0, 1.5)], noise=0.01, seed=11)
    keep = np.random.default_rng(4).random(len(s["ring"])) > 0.25
    P, Rg = s["points"][keep], s["ring"][keep]
    N = estimate_normals(P, Rg, N_RINGS, N_COLS, window=window, median=1, include_empty=include_empty)
    rng = np.random.default_rng(1)
    idx = np.r_[rng.choice(len(P), 2500, replace=False), np.nonzero(Rg == 0)[0][:100],
                np.nonzero(Rg == N_RINGS - 1)[0][:100]]
    ref = _brute_force_fals(P, Rg, window // 2, (window * window + 1) // 2, include_empty, idx)
    ok = np.isfinite(ref[:, 0])
    assert ok.sum() > 1500 and (~ok).sum() > 20  # both outcomes exercised (25 % holes)
    np.testing.assert_array_equal(np.isfinite(N[idx, 0]), ok)
    assert np.abs(N[idx][ok] - ref[ok]).max() < 1e-6


def test_median_gather_lanes_match_numpy_with_holes_edges_and_seam():
    """The vectorised 5x5 median at requested pixels (holes, top / bottom rows, the 360 deg seam, more than one
    lane batch and block) vs np.median of the valid window values (centre twice when their number is even)."""
    from loglio2_ros.core.ring_fals import _PAD, _median_gather, _median_gather_select

    rng = np.random.default_rng(3)
    R, C = 11, 130
    img = rng.normal(size=(R, C, 3))
    img /= np.linalg.norm(img, axis=2, keepdims=True)
    img[rng.random((R, C)) < 0.35] = np.nan
    img[4, :] = np.nan  # a whole empty row
    nrmp = np.full((R + 2 * _PAD, C, 3), np.nan)
    nrmp[_PAD:_PAD + R] = img
    pix = np.r_[rng.permutation(R * C), -1, rng.integers(0, R * C, 200)]
    for half in (2, 1, 3):
        out = np.empty((len(pix), 3))
        (_median_gather if half == 2 else _median_gather_select)(nrmp, half, pix, out)
        n_checked = 0
        for o, p in enumerate(pix):
            if p < 0:
                assert np.all(np.isnan(out[o]))
                continue
            r, c = divmod(int(p), C)
            if not np.isfinite(img[r, c, 0]):
                assert np.all(np.isnan(out[o]))
                continue
            m = _window_median(img, r, c, half)
            nrm = np.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])  # the kernel's operation order
            if nrm < 1e-6:
                assert np.all(np.isnan(out[o]))
                continue
            np.testing.assert_array_equal(out[o], m / nrm)  # the median is one of the values: exact
            n_checked += 1
        assert n_checked > 700


def test_range_image_columns_match_exact_atan2():
    """Columns from the polynomial atan2 (exact atan2 near bin edges) vs numpy's arctan2 rounding, including
    azimuths within 1e-9 rad of bin edges, the 0 / 360 deg seam and x = y = 0."""
    from loglio2_ros.core.ring_fals import _build_image

    rng = np.random.default_rng(8)
    for n_cols in (1800, 1024, 4000):
        step = 2 * np.pi / n_cols
        ang = np.r_[rng.uniform(-np.pi, np.pi, 50000),
                    (rng.integers(0, n_cols, 50000) - 0.5) * step + rng.normal(0, 1e-9, 50000),
                    rng.normal(0, 1e-12, 100), np.pi + rng.normal(0, 1e-12, 100)]
        rad = rng.uniform(0.5, 80.0, len(ang))
        P = np.c_[-np.cos(ang) * rad, np.sin(ang) * rad, rng.normal(0, 2, len(ang))]
        P = np.r_[P, [[0.0, 0.0, 1.0], [-0.0, 0.0, -2.0], [3.0, -0.0, 0.5], [-3.0, -0.0, 0.5]]]
        ring = np.zeros(len(P), np.int64)
        pix = np.empty(len(P), np.int64)
        _build_image(P, ring, 1, n_cols, np.zeros((1, n_cols)), np.zeros((1, n_cols, 3)), pix)
        az = np.arctan2(P[:, 1], -P[:, 0])
        az = np.where(az < 0, az + 2 * np.pi, az)
        col = np.floor(az / step + 0.5).astype(np.int64) % n_cols
        np.testing.assert_array_equal(pix, col)
