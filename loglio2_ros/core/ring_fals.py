"""Ring FALS point normals on the ring x azimuth range image (paper §VI-A, "Pre-processing").

FALS of Badino et al. (2011), "Fast and accurate computation of surface normals from range
images", as used by LOG-LIO/LOG-LIO2 (the reference code's Ring FALS). Every pixel holds one point p = rho v
(v its unit bearing, rho its range). A plane n^T p = delta through the pixels of a W x W window
gives, with n~ = n / delta,

    n~^T v_i = 1 / rho_i                 for every valid pixel i of the window,

whose least-squares solution is n~ = M^-1 b with M = sum v v^T, b = sum v / rho. The normal is
n~ / |n~|, flipped to face the sensor, median filtered per channel and renormalised.

Over 600 lines: the range image, the windowed FALS sums and the median filters (a 25-element selection network
written out) are numba kernels over one image layout, kept with the public entry point they serve.

Differences from the reference, on purpose:
- M is built from this scan's own unit vectors (no lookup tables): it is the exact least-squares
  matrix over the valid pixels of the window. The reference's "approximate" M also sums the
  mean bearing of *empty* neighbours, which is the constraint n~^T v = 0 (a point at infinite
  range) and bends normals next to holes. `include_empty=True` reproduces that behaviour
  (empty pixels use the mean elevation of their row and the centre azimuth of their column).
- Windows wrap around horizontally at 360 deg; rows are clipped at the top/bottom image edge
  (no reflected duplicate rows).
- The 5 x 5 median runs a branchless median-of-25 network, vectorised over (point, channel) lanes
  (other sizes: selection); with an even
  number of valid neighbours the centre pixel counts twice.
- The row direction does not matter (Ouster's ring 0 is the top beam, Velodyne's the bottom one).
- Pixels whose window holds too few valid pixels (fewer than `min_valid`, or all on one row or
  one column, or a singular M) get NaN normals, as do points that are not finite or whose ring
  is outside [0, n_rings).
"""
import logging
import math

# All kernels here are serial (no parallel=True): the median is vectorised over the pixels (`_median_block`);
# a parallel loop would add cold-compile time for no gain at a scan's size.

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

logger = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi


# atan(a) ~ a P(a^2) on [0, 1], degree 6 in a^2 (iteratively reweighted least squares; max error
# 2.5e-7 rad over a 2e6-point grid)
_ATAN_C = (0.9999961106668864, -0.3331736544928561, 0.19807793918413283, -0.13233265663889526,
           0.07962236752040903, -0.03360315524839378, 0.006811459662014673)
# the polynomial's column is used only when az / step + 0.5 is farther than _ATAN_TOL / step bins from a bin
# edge (ten times the polynomial's error); math.atan2 decides the others
_ATAN_TOL = 2.5e-6


@njit(cache=True, nogil=True, inline="always")
def _atan2_fast(y, x):
    """atan2(y, x) to ~2.5e-7 rad (a polynomial, Estrin's scheme, no libm call); NaN for x = y = 0."""
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    mx = ay if swap else ax
    if not (mx > 0.0):
        return np.nan
    a = (ax if swap else ay) / mx
    s = a * a
    s2 = s * s
    c = _ATAN_C
    t = a * ((c[0] + c[1] * s) + s2 * (c[2] + c[3] * s) + s2 * s2 * ((c[4] + c[5] * s) + s2 * c[6]))
    if swap:
        t = 0.5 * math.pi - t
    if x < 0.0:
        t = math.pi - t
    return -t if y < 0.0 else t


@njit(cache=True, nogil=True, error_model="numpy")
def _build_image(points, ring, n_rings, n_cols, rng, vec, pix):
    """Range image: rng (R, C) range (0 = empty), vec (R, C, 3) unit bearing, pix (N,) pixel or -1.

    Column from atan2(y, -x) in [0, 360) degrees, rounded to the nearest of n_cols bins (as the reference
    LOG-LIO2 code does).
    A later point overwrites an earlier one in the same pixel. The angle comes from a polynomial
    (`_atan2_fast`, cheaper than libm's); within ten times its error of a bin edge it is recomputed with
    math.atan2, so every column is the one math.atan2 gives.
    """
    n = points.shape[0]
    step = _TWO_PI / n_cols
    edge = _ATAN_TOL / step
    n_bad = 0
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        r = ring[i]
        rho = math.sqrt(x * x + y * y + z * z)
        if not (np.isfinite(rho) and rho > 1e-9) or r < 0 or r >= n_rings:
            pix[i] = -1
            n_bad += 1
            continue
        az = _atan2_fast(y, -x)
        if az < 0.0:
            az += _TWO_PI
        u = az / step + 0.5
        f = u - math.floor(u)
        if not (f > edge and f < 1.0 - edge):  # near a bin edge (or x = y = 0: NaN): exact angle
            az = math.atan2(y, -x)
            if az < 0.0:
                az += _TWO_PI
            u = az / step + 0.5
        c = int(math.floor(u))  # u in [0.5, n_cols + 0.5]
        if c >= n_cols:
            c -= n_cols
        rng[r, c] = rho
        vec[r, c, 0] = x / rho
        vec[r, c, 1] = y / rho
        vec[r, c, 2] = z / rho
        pix[i] = r * n_cols + c
    return n_bad


@njit(cache=True, nogil=True)
def _row_elevation_sin(rng, vec):
    """Mean sin(elevation) of every row from its valid pixels; rows without any are interpolated."""
    R = rng.shape[0]
    C = rng.shape[1]
    s = np.zeros(R)
    has = np.zeros(R, dtype=np.bool_)
    for r in range(R):
        acc = 0.0
        cnt = 0
        for c in range(C):
            if rng[r, c] > 0.0:
                acc += vec[r, c, 2]
                cnt += 1
        if cnt > 0:
            s[r] = acc / cnt
            has[r] = True
    idx = np.nonzero(has)[0]
    if idx.shape[0] == 0:
        return s
    if idx.shape[0] == 1:
        for r in range(R):
            s[r] = s[idx[0]]
        return s
    for r in range(R):
        if has[r]:
            continue
        # nearest rows with data on both sides (or the two nearest on one side): linear inter/extrapolation
        j = np.searchsorted(idx, r)
        if j == 0:
            a, b = idx[0], idx[1]
        elif j >= idx.shape[0]:
            a, b = idx[idx.shape[0] - 2], idx[idx.shape[0] - 1]
        else:
            a, b = idx[j - 1], idx[j]
        v = s[a] + (s[b] - s[a]) * (r - a) / (b - a)
        s[r] = min(1.0, max(-1.0, v))
    return s


@njit(cache=True, nogil=True)
def _fals_normals(rng, vec, half, min_valid, include_empty, sin_el, out):
    """Per valid pixel n = M^-1 b over the (2 half + 1)^2 window, normalised, facing the sensor.

    M = sum v v^T and b = sum v / rho are box sums: each pixel's contribution is formed once per scan, summed
    along its row over the window width (horizontal wrap at 360 deg) into a rolling buffer of the last
    2 half + 1 rows, and those row sums are added over the window rows (clipped at the top / bottom edge).
    The valid-pixel count and the occupied rows / columns of every window come the same way from per-row
    bit masks. Serial (no parallel loop): each pixel's contribution is summed once, not once per window.
    sin_el (R,): mean sin(elevation) per row, used for the empty pixels when include_empty.
    out (R, C, 3) is written for every pixel (NaN where no normal). Returns the number of valid
    pixels left without a normal.
    """
    R = rng.shape[0]
    C = rng.shape[1]
    W = 2 * half + 1
    step = _TWO_PI / C
    # row sums over the window width for the last W rows: M upper triangle (6) and b (3), the number of
    # valid pixels, and a column mask (bit d: column c - half + d valid)
    H = np.empty((W, C, 9))
    Hn = np.empty((W, C), dtype=np.int64)
    Hm = np.empty((W, C), dtype=np.int64)
    q = np.empty((C + 2 * half, 9))  # contributions of the entering row, wrapped at both ends
    qm = np.empty(C + 2 * half, dtype=np.int64)
    slots = np.empty(W, dtype=np.int64)
    n_fail = 0
    for r in range(-half, R):
        rn = r + half  # the row whose horizontal sums enter the buffer
        if rn < R:
            slot = rn % W
            for j in range(C + 2 * half):
                c = j - half  # wrapped at 360 deg (|c| < C: no modulo needed)
                if c < 0:
                    c += C
                elif c >= C:
                    c -= C
                rho = rng[rn, c]
                if rho > 0.0:
                    v0 = vec[rn, c, 0]
                    v1 = vec[rn, c, 1]
                    v2 = vec[rn, c, 2]
                    inv = 1.0 / rho
                    q[j, 6] = v0 * inv
                    q[j, 7] = v1 * inv
                    q[j, 8] = v2 * inv
                    qm[j] = 1
                elif include_empty:
                    # reference "approximate" M: mean bearing of the empty pixel, b contribution 0
                    se = sin_el[rn]
                    ce = math.sqrt(max(0.0, 1.0 - se * se))
                    th = c * step
                    v0 = -ce * math.cos(th)
                    v1 = ce * math.sin(th)
                    v2 = se
                    q[j, 6] = 0.0
                    q[j, 7] = 0.0
                    q[j, 8] = 0.0
                    qm[j] = 0
                else:
                    v0 = 0.0
                    v1 = 0.0
                    v2 = 0.0
                    q[j, 6] = 0.0
                    q[j, 7] = 0.0
                    q[j, 8] = 0.0
                    qm[j] = 0
                q[j, 0] = v0 * v0
                q[j, 1] = v0 * v1
                q[j, 2] = v0 * v2
                q[j, 3] = v1 * v1
                q[j, 4] = v1 * v2
                q[j, 5] = v2 * v2
            for c in range(C):
                nv = 0
                msk = 0
                for k in range(9):
                    H[slot, c, k] = q[c, k]
                if qm[c]:
                    nv = 1
                    msk = 1
                for d in range(1, W):
                    for k in range(9):
                        H[slot, c, k] += q[c + d, k]
                    if qm[c + d]:
                        nv += 1
                        msk |= 1 << d
                Hn[slot, c] = nv
                Hm[slot, c] = msk
        if r < 0:
            continue
        # window sums of row r: the row sums of rows r - half .. r + half clipped to the image
        r0 = max(0, r - half)
        r1 = min(R - 1, r + half)
        nr = r1 - r0 + 1
        for j in range(nr):
            slots[j] = (r0 + j) % W
        s0 = slots[0]
        for c in range(C):
            out[r, c, 0] = np.nan
            out[r, c, 1] = np.nan
            out[r, c, 2] = np.nan
            if rng[r, c] <= 0.0:
                continue
            m00 = H[s0, c, 0]
            m01 = H[s0, c, 1]
            m02 = H[s0, c, 2]
            m11 = H[s0, c, 3]
            m12 = H[s0, c, 4]
            m22 = H[s0, c, 5]
            b0 = H[s0, c, 6]
            b1 = H[s0, c, 7]
            b2 = H[s0, c, 8]
            cnt = Hn[s0, c]
            cols = Hm[s0, c]
            rows = 1 if cols != 0 else 0
            for j in range(1, nr):
                s = slots[j]
                m00 += H[s, c, 0]
                m01 += H[s, c, 1]
                m02 += H[s, c, 2]
                m11 += H[s, c, 3]
                m12 += H[s, c, 4]
                m22 += H[s, c, 5]
                b0 += H[s, c, 6]
                b1 += H[s, c, 7]
                b2 += H[s, c, 8]
                cnt += Hn[s, c]
                if Hm[s, c] != 0:
                    rows += 1
                    cols |= Hm[s, c]
            # too few valid pixels, or all on one row or one column: no normal
            if cnt < min_valid or rows < 2 or (cols & (cols - 1)) == 0:
                n_fail += 1
                continue
            # n~ = M^-1 b = adj(M) b / det(M); the scale is dropped by the normalisation
            a00 = m11 * m22 - m12 * m12
            a01 = m02 * m12 - m01 * m22
            a02 = m01 * m12 - m02 * m11
            a11 = m00 * m22 - m02 * m02
            a12 = m01 * m02 - m00 * m12
            a22 = m00 * m11 - m01 * m01
            det = m00 * a00 + m01 * a01 + m02 * a02
            tr = m00 + m11 + m22
            if not (det > 1e-22 * tr * tr * tr):
                n_fail += 1
                continue
            n0 = a00 * b0 + a01 * b1 + a02 * b2
            n1 = a01 * b0 + a11 * b1 + a12 * b2
            n2 = a02 * b0 + a12 * b1 + a22 * b2
            nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if not (nn > 0.0) or not np.isfinite(nn):
                n_fail += 1
                continue
            n0 /= nn
            n1 /= nn
            n2 /= nn
            # flip towards the sensor: n . p > 0 -> -n (p = rho v)
            if n0 * vec[r, c, 0] + n1 * vec[r, c, 1] + n2 * vec[r, c, 2] > 0.0:
                n0 = -n0
                n1 = -n1
                n2 = -n2
            out[r, c, 0] = n0
            out[r, c, 1] = n1
            out[r, c, 2] = n2
    return n_fail


@njit(cache=True, nogil=True)
def _select(a, n, k):
    """k-th smallest of a[:n] (Wirth's selection, partially reorders a); a[k+1:n] >= a[k] after."""
    lo = 0
    hi = n - 1
    while lo < hi:
        x = a[k]
        i = lo
        j = hi
        while True:
            while a[i] < x:
                i += 1
            while x < a[j]:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
            if i > j:
                break
        if j < k:
            lo = i
        if k < i:
            hi = j
    return a[k]


@njit(cache=True, nogil=True, inline="always")
def _med25(p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14, p15, p16, p17, p18, p19, p20, p21,
           p22, p23, p24):
    """Median of 25 values: a 99-comparator median network (Paeth / Devillard "opt_med25"),
    branchless min/max; verified exhaustively with the 0-1 principle when written. Scalars in, so a
    loop over lanes that calls it is vectorised by LLVM (see `_median_rows`)."""
    p0, p1 = min(p0, p1), max(p0, p1)
    p3, p4 = min(p3, p4), max(p3, p4)
    p2, p4 = min(p2, p4), max(p2, p4)
    p2, p3 = min(p2, p3), max(p2, p3)
    p6, p7 = min(p6, p7), max(p6, p7)
    p5, p7 = min(p5, p7), max(p5, p7)
    p5, p6 = min(p5, p6), max(p5, p6)
    p9, p10 = min(p9, p10), max(p9, p10)
    p8, p10 = min(p8, p10), max(p8, p10)
    p8, p9 = min(p8, p9), max(p8, p9)
    p12, p13 = min(p12, p13), max(p12, p13)
    p11, p13 = min(p11, p13), max(p11, p13)
    p11, p12 = min(p11, p12), max(p11, p12)
    p15, p16 = min(p15, p16), max(p15, p16)
    p14, p16 = min(p14, p16), max(p14, p16)
    p14, p15 = min(p14, p15), max(p14, p15)
    p18, p19 = min(p18, p19), max(p18, p19)
    p17, p19 = min(p17, p19), max(p17, p19)
    p17, p18 = min(p17, p18), max(p17, p18)
    p21, p22 = min(p21, p22), max(p21, p22)
    p20, p22 = min(p20, p22), max(p20, p22)
    p20, p21 = min(p20, p21), max(p20, p21)
    p23, p24 = min(p23, p24), max(p23, p24)
    p2, p5 = min(p2, p5), max(p2, p5)
    p3, p6 = min(p3, p6), max(p3, p6)
    p0, p6 = min(p0, p6), max(p0, p6)
    p0, p3 = min(p0, p3), max(p0, p3)
    p4, p7 = min(p4, p7), max(p4, p7)
    p1, p7 = min(p1, p7), max(p1, p7)
    p1, p4 = min(p1, p4), max(p1, p4)
    p11, p14 = min(p11, p14), max(p11, p14)
    p8, p14 = min(p8, p14), max(p8, p14)
    p8, p11 = min(p8, p11), max(p8, p11)
    p12, p15 = min(p12, p15), max(p12, p15)
    p9, p15 = min(p9, p15), max(p9, p15)
    p9, p12 = min(p9, p12), max(p9, p12)
    p13, p16 = min(p13, p16), max(p13, p16)
    p10, p16 = min(p10, p16), max(p10, p16)
    p10, p13 = min(p10, p13), max(p10, p13)
    p20, p23 = min(p20, p23), max(p20, p23)
    p17, p23 = min(p17, p23), max(p17, p23)
    p17, p20 = min(p17, p20), max(p17, p20)
    p21, p24 = min(p21, p24), max(p21, p24)
    p18, p24 = min(p18, p24), max(p18, p24)
    p18, p21 = min(p18, p21), max(p18, p21)
    p19, p22 = min(p19, p22), max(p19, p22)
    p8, p17 = min(p8, p17), max(p8, p17)
    p9, p18 = min(p9, p18), max(p9, p18)
    p0, p18 = min(p0, p18), max(p0, p18)
    p0, p9 = min(p0, p9), max(p0, p9)
    p10, p19 = min(p10, p19), max(p10, p19)
    p1, p19 = min(p1, p19), max(p1, p19)
    p1, p10 = min(p1, p10), max(p1, p10)
    p11, p20 = min(p11, p20), max(p11, p20)
    p2, p20 = min(p2, p20), max(p2, p20)
    p2, p11 = min(p2, p11), max(p2, p11)
    p12, p21 = min(p12, p21), max(p12, p21)
    p3, p21 = min(p3, p21), max(p3, p21)
    p3, p12 = min(p3, p12), max(p3, p12)
    p13, p22 = min(p13, p22), max(p13, p22)
    p4, p22 = min(p4, p22), max(p4, p22)
    p4, p13 = min(p4, p13), max(p4, p13)
    p14, p23 = min(p14, p23), max(p14, p23)
    p5, p23 = min(p5, p23), max(p5, p23)
    p5, p14 = min(p5, p14), max(p5, p14)
    p15, p24 = min(p15, p24), max(p15, p24)
    p6, p24 = min(p6, p24), max(p6, p24)
    p6, p15 = min(p6, p15), max(p6, p15)
    p7, p16 = min(p7, p16), max(p7, p16)
    p7, p19 = min(p7, p19), max(p7, p19)
    p13, p21 = min(p13, p21), max(p13, p21)
    p15, p23 = min(p15, p23), max(p15, p23)
    p7, p13 = min(p7, p13), max(p7, p13)
    p7, p15 = min(p7, p15), max(p7, p15)
    p1, p9 = min(p1, p9), max(p1, p9)
    p3, p11 = min(p3, p11), max(p3, p11)
    p5, p17 = min(p5, p17), max(p5, p17)
    p11, p17 = min(p11, p17), max(p11, p17)
    p9, p17 = min(p9, p17), max(p9, p17)
    p4, p10 = min(p4, p10), max(p4, p10)
    p6, p12 = min(p6, p12), max(p6, p12)
    p7, p14 = min(p7, p14), max(p7, p14)
    p4, p6 = min(p4, p6), max(p4, p6)
    p4, p7 = min(p4, p7), max(p4, p7)
    p12, p14 = min(p12, p14), max(p12, p14)
    p10, p14 = min(p10, p14), max(p10, p14)
    p6, p7 = min(p6, p7), max(p6, p7)
    p10, p12 = min(p10, p12), max(p10, p12)
    p6, p10 = min(p6, p10), max(p6, p10)
    p6, p17 = min(p6, p17), max(p6, p17)
    p12, p17 = min(p12, p17), max(p12, p17)
    p7, p17 = min(p7, p17), max(p7, p17)
    p7, p10 = min(p7, p10), max(p7, p10)
    p12, p18 = min(p12, p18), max(p12, p18)
    p7, p12 = min(p7, p12), max(p7, p12)
    p10, p18 = min(p10, p18), max(p10, p18)
    p12, p20 = min(p12, p20), max(p12, p20)
    p10, p20 = min(p10, p20), max(p10, p20)
    p10, p12 = min(p10, p12), max(p10, p12)
    return p12


@njit(cache=True, nogil=True)
def _median_rows(V, n, med):
    """med[l] = median of V[0:25, l] for l < n: one lane per column, vectorised (4 lanes per AVX2 op)."""
    for l in range(n):
        med[l] = _med25(V[0, l], V[1, l], V[2, l], V[3, l], V[4, l], V[5, l], V[6, l], V[7, l], V[8, l], V[9, l],
                        V[10, l], V[11, l], V[12, l], V[13, l], V[14, l], V[15, l], V[16, l], V[17, l], V[18, l],
                        V[19, l], V[20, l], V[21, l], V[22, l], V[23, l], V[24, l])


@njit(cache=True, nogil=True, inline="always")
def _unit_or_nan(m0, m1, m2, out, o):
    """out[o] = the median vector renormalised, NaN when it (nearly) vanishes (normals that disagree)."""
    s = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    if s < 1e-6:
        out[o, 0] = np.nan
        out[o, 1] = np.nan
        out[o, 2] = np.nan
    else:
        out[o, 0] = m0 / s
        out[o, 1] = m1 / s
        out[o, 2] = m2 / s


@njit(cache=True, nogil=True)
def _median_select_one(nrm, r, c, half, buf0, buf1, buf2, out, i):
    """Median normal of pixel (r, c) into out[i] by selection, any window size (see `_median_filter`)."""
    R = nrm.shape[0]
    C = nrm.shape[1]
    cnt = 0
    for dr in range(-half, half + 1):
        rr = r + dr
        if rr < 0 or rr >= R:
            continue
        for dc in range(-half, half + 1):
            cc = c + dc
            if cc < 0:
                cc += C
            elif cc >= C:
                cc -= C
            x = nrm[rr, cc, 0]
            if np.isfinite(x):
                buf0[cnt] = x
                buf1[cnt] = nrm[rr, cc, 1]
                buf2[cnt] = nrm[rr, cc, 2]
                cnt += 1
    if cnt % 2 == 0:
        buf0[cnt] = nrm[r, c, 0]
        buf1[cnt] = nrm[r, c, 1]
        buf2[cnt] = nrm[r, c, 2]
        cnt += 1
    k = (cnt - 1) // 2
    m0 = _select(buf0, cnt, k)
    m1 = _select(buf1, cnt, k)
    m2 = _select(buf2, cnt, k)
    _unit_or_nan(m0, m1, m2, out, i)


@njit(cache=True, nogil=True)
def _median_filter(nrm, half, out):
    """Per-channel median over the valid normals of the (2 half + 1)^2 window, then renormalise.

    Only pixels that have a normal get one; horizontal wrap-around, rows clipped. With an even
    number of valid normals the centre pixel is counted twice (odd count, a centre-weighted
    median). By selection (`_median_select_one`); the pipeline's `_median_gather` computes the same medians
    at the points' pixels only.
    """
    R = nrm.shape[0]
    C = nrm.shape[1]
    w = 2 * half + 1
    buf0 = np.empty(w * w)
    buf1 = np.empty(w * w)
    buf2 = np.empty(w * w)
    flat = out.reshape(R * C, 3)
    for r in range(R):
        for c in range(C):
            if np.isfinite(nrm[r, c, 0]):
                _median_select_one(nrm, r, c, half, buf0, buf1, buf2, flat, r * C + c)
            else:
                flat[r * C + c, :] = np.nan


_LANE_POINTS = 64  # points per vectorised median batch: V (25, 3 x 64) float64 = 38 KB stays in L1
_PAD = 2  # NaN rows above and below the normal image given to `_median_gather`


@njit(cache=True, nogil=True)
def _median_block(nrmp, pix, i0, i1, out):
    """`_median_gather` for the points i0 <= i < i1.

    5 x 5 windows go through the median network together, one lane per (point, channel)
    (`_median_rows`, vectorised). Each window is gathered into its 25 fixed slots without branches: a
    valid normal as it is, an empty pixel (the NaN rows of nrmp beyond the image edge included) as -2 and
    +2 in turn, and when their number is odd the last one becomes the centre. That is the multiset of
    `_median_select_one` (valid normals, the centre twice when their number is even, equal numbers of -2 / +2
    outside [-1, 1]), so the medians are identical. Other window sizes: `_median_gather_select`."""
    C = nrmp.shape[1]
    flat = nrmp.reshape(nrmp.shape[0] * C * 3)
    V = np.empty((25, 3 * _LANE_POINTS))
    med = np.empty(3 * _LANE_POINTS)
    slot = np.empty(_LANE_POINTS, dtype=np.int64)
    cols = np.empty(5, dtype=np.int64)
    nf = 0
    for i in range(i0, i1 + 1):
        if i < i1:
            p = pix[i]
            if p < 0 or not np.isfinite(flat[3 * (p + _PAD * C)]):
                out[i, 0] = np.nan
                out[i, 1] = np.nan
                out[i, 2] = np.nan
                continue
            r = p // C
            c = p - r * C
            for d in range(5):
                cc = c - 2 + d
                if cc < 0:
                    cc += C
                elif cc >= C:
                    cc -= C
                cols[d] = 3 * cc
            j = 3 * nf
            pv = -2.0
            last = 0
            for dr in range(5):
                q0 = 3 * (r + _PAD - 2 + dr) * C
                for d in range(5):
                    k = 5 * dr + d
                    q = q0 + cols[d]
                    x = flat[q]
                    ok = np.isfinite(x)
                    V[k, j] = x if ok else pv
                    V[k, j + 1] = flat[q + 1] if ok else pv
                    V[k, j + 2] = flat[q + 2] if ok else pv
                    last = k if not ok else last
                    pv = pv if ok else -pv
            if pv > 0.0:  # odd number of empty pixels: the last one counts the centre again
                q = 3 * (p + _PAD * C)
                V[last, j] = flat[q]
                V[last, j + 1] = flat[q + 1]
                V[last, j + 2] = flat[q + 2]
            slot[nf] = i
            nf += 1
        if nf == _LANE_POINTS or (i == i1 and nf > 0):
            _median_rows(V, 3 * nf, med)
            for j in range(nf):
                m0 = med[3 * j]
                m1 = med[3 * j + 1]
                m2 = med[3 * j + 2]
                _unit_or_nan(m0, m1, m2, out, slot[j])
            nf = 0


@njit(cache=True, nogil=True)
def _median_gather(nrmp, half, pix, out):
    """The median-filtered normal at each requested pixel only (pix -1: NaN); same values as
    `_median_filter` followed by `_gather`, without filtering pixels no kept point uses.
    nrmp (R + 2 _PAD, C, 3): the normal image between _PAD NaN rows above and below.
    Serial (no parallel=True: it would add cold-compile time for no gain at a scan's size).
    5 x 5 only (`_median_block`); other sizes: `_median_gather_select`."""
    if half != 2:
        raise ValueError("_median_gather is the 5 x 5 median")
    _median_block(nrmp, pix, 0, pix.shape[0], out)


@njit(cache=True, nogil=True)
def _median_gather_select(nrmp, half, pix, out):
    """`_median_gather` for any window size, by selection per point (a separate kernel, so the default
    5 x 5 path does not compile it)."""
    C = nrmp.shape[1]
    w = 2 * half + 1
    buf0 = np.empty(w * w)
    buf1 = np.empty(w * w)
    buf2 = np.empty(w * w)
    for i in range(pix.shape[0]):
        p = pix[i]
        if p < 0 or not np.isfinite(nrmp[_PAD + p // C, p % C, 0]):
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan
            continue
        r = p // C
        _median_select_one(nrmp, r + _PAD, p - r * C, half, buf0, buf1, buf2, out, i)


@njit(cache=True, nogil=True)
def _gather(img, pix, out):
    C = img.shape[1]
    for i in range(pix.shape[0]):
        p = pix[i]
        if p < 0:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan
        else:
            r = p // C
            c = p - r * C
            out[i, 0] = img[r, c, 0]
            out[i, 1] = img[r, c, 1]
            out[i, 2] = img[r, c, 2]


def estimate_normals(points, ring, n_rings, n_cols, window=3, median=5, min_valid=None,
                     include_empty=False, return_info=False, select=None):
    """Ring FALS unit normals of the points of one scan, in the LiDAR frame, facing the sensor.

    points: (N, 3) LiDAR-frame points (non-finite rows allowed: NaN normal).
    ring:   (N,) int laser row, 0 = lowest beam; rows outside [0, n_rings) get NaN normals.
    n_rings, n_cols: range image size (preprocess.scan_line, preprocess.Horizon_SCAN).
    window: odd FALS window W (W x W pixels); median: odd median window (0 or 1 = no median).
    min_valid: valid pixels needed in the window (default ceil(W^2 / 2), 5 for W = 3).
    include_empty: reproduce the reference's approximate M (empty neighbours add their mean bearing).
    return_info: also return a dict with counts (bad_points, no_normal_pixels, pixels).
    select: indices of the points whose normals are wanted (all points take part in the image);
    the median filter then runs only at their pixels, and the result has len(select) rows.

    Returns (N, 3) float64; rows are NaN where no normal could be estimated.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    rg = np.ascontiguousarray(ring).astype(np.int64, copy=False)
    if rg.shape != (pts.shape[0],):
        raise ValueError(f"ring must be ({pts.shape[0]},), got {rg.shape}")
    n_rings = int(n_rings)
    n_cols = int(n_cols)
    if n_rings < 1 or n_cols < 3:
        raise ValueError(f"range image must be at least 1 x 3, got {n_rings} x {n_cols}")
    window = int(window)
    if window < 3 or window % 2 == 0 or window > 63:
        raise ValueError(f"window must be odd and in [3, 63], got {window}")
    median = int(median)
    if median < 0 or (median > 1 and median % 2 == 0):
        raise ValueError(f"median must be 0, 1 or odd, got {median}")
    if window > n_cols or median > n_cols:
        raise ValueError(f"window ({window}) and median ({median}) must not exceed n_cols ({n_cols})")
    if min_valid is None:
        min_valid = (window * window + 1) // 2
    min_valid = max(3, int(min_valid))

    rng = np.zeros((n_rings, n_cols))
    vec = np.zeros((n_rings, n_cols, 3))
    pix = np.empty(pts.shape[0], dtype=np.int64)
    n_bad = _build_image(pts, rg, n_rings, n_cols, rng, vec, pix)
    nrmp = np.empty((n_rings + 2 * _PAD, n_cols, 3))
    nrmp[:_PAD] = np.nan
    nrmp[n_rings + _PAD:] = np.nan
    nrm = nrmp[_PAD:n_rings + _PAD]  # contiguous view: the image between NaN rows
    sin_el = _row_elevation_sin(rng, vec) if include_empty else np.zeros(n_rings)
    n_fail = _fals_normals(rng, vec, window // 2, min_valid, bool(include_empty), sin_el, nrm)
    if select is not None:
        pix = np.ascontiguousarray(pix[np.asarray(select, dtype=np.int64)])
    out = np.empty((pix.shape[0], 3))
    if median > 1:
        if median == 5:
            _median_gather(nrmp, 2, pix, out)
        else:
            _median_gather_select(nrmp, median // 2, pix, out)
    else:
        _gather(nrm, pix, out)
    if return_info:
        info = {"bad_points": int(n_bad), "no_normal_pixels": int(n_fail),
                "pixels": int(np.count_nonzero(rng))}
        return out, info
    return out
