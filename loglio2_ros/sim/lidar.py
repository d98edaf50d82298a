"""Spinning-LiDAR models and the motion-distorted ray caster (numba).

Simulates the measurement model of the paper §IV-A: each return has range noise sigma_d along the
ray, bearing noise sigma_omega in the plane orthogonal to it, and an incidence-angle term along the
ray, sigma_in = d sigma_omega tan(alpha) (eq. (3)), clamped like the reference
(`incident_cov_scale`, `incident_cov_max`, alpha <= 75 deg). The beam is cast along the *perturbed*
direction; the driver reports range x *nominal* direction, which is how bearing error appears.

Every column fires at its own instant t_c = stamp + c / n_cols / rate from the LiDAR pose at t_c
(motion-distorted sweeps). Per column the primitives are culled by an azimuth/bounding-circle
test before exact ray-primitive intersection. Moving primitives (cars, pedestrians) translate at
a constant velocity and are intersected at the column's instant; vegetation volumes return from a
random depth inside them (exponential free path), so their returns are scattered, not planar.

Layouts live in the table `MODELS` (name -> LidarModel); `register(model)` adds one. A model
gives its beams through `beam_directions(model)` (a (columns, lasers) grid, one firing instant
per column); a pattern that is not a fixed spinning grid overrides `LidarModel.directions(k)` and
`LidarModel.column_offsets()` in a subclass and registers that (`livox.py`: Avia, Mid-360), and
`LidarModel.driver_output(sw, rng)` when its driver adds returns or per-point fields to the cast sweep.
"""
import dataclasses
import functools
from dataclasses import dataclass
import logging

import numpy as np
from numba import njit

from .scenes import BOX, QUAD, VEG

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarModel:
    name: str
    n_rings: int
    elev_min_deg: float
    elev_max_deg: float
    n_cols: int
    rate_hz: float = 10.0
    min_range: float = 0.5
    max_range: float = 100.0
    layout: str = "velodyne"          # PointCloud2 fields (io.pointcloud.cloud_array layout)
    lidar_type: int = 2               # preprocess.lidar_type (2 Velodyne, 3 Ouster)
    timestamp_unit: int = 0           # preprocess.timestamp_unit (0 s, 3 ns)
    topic: str = "/velodyne_points"
    order: str = "column"             # point order: "column" (column by column) | "ring" (laser by laser)
    elevation_table: tuple = None     # per-laser elevations (deg, ascending) of unevenly spaced heads
    imu_in_g: bool = False            # the sensor's built-in IMU reports acceleration in g

    def elevations(self):
        """Laser elevations (rad), ring 0 the lowest: the table, else evenly spaced from min to max."""
        if self.elevation_table is not None:
            return np.deg2rad(np.asarray(self.elevation_table, float))
        return np.deg2rad(np.linspace(self.elev_min_deg, self.elev_max_deg, self.n_rings))

    def directions(self, k):
        """(d, e_az, e_el) beam grid of sweep k (the same for every sweep of a spinning head; read-only)."""
        return _grid(self)

    def column_offsets(self):
        """(n_cols,) firing instant of each column after the sweep stamp, seconds."""
        return np.arange(self.n_cols) / self.n_cols * (1.0 / self.rate_hz)

    def with_cols(self, n_cols):
        return dataclasses.replace(self, n_cols=int(n_cols))

    def driver_output(self, sw, rng):
        """What the sensor's driver reports of the cast sweep `sw` (`simulate_sweep`'s dict): a spinning head
        reports the returns as cast. A subclass may add returns and per-point fields (Livox: noise returns
        and the `tag` field)."""
        return sw


def _hdl64_elevations():
    """HDL-64E-like laser elevations (deg): an upper block of 32 lasers from +2.0 to -8.33 deg about 1/3 deg
    apart and a lower block of 32 from -8.83 to -24.9 deg about 1/2 deg apart, each laser off its nominal
    angle by a calibration residual of a few hundredths of a degree (fixed, not random per run)."""
    upper = np.linspace(-8.33, 2.0, 32)
    lower = np.linspace(-24.9, -8.83, 32)
    el = np.concatenate([lower, upper])
    el[1:-1] += 0.04 * np.sin(2.7 * np.arange(1, 63))
    return tuple(float(x) for x in el)


MODELS = {}


def register(model: LidarModel) -> LidarModel:
    """Add (or replace) a layout in the table `MODELS` under `model.name`."""
    MODELS[model.name] = model
    return model


register(LidarModel("hdl32", 32, -30.67, 10.67, 1800))
register(LidarModel("vlp16", 16, -15.0, 15.0, 1800))
register(LidarModel("os1-64", 64, -22.5, 22.5, 1024, layout="ouster", lidar_type=3, timestamp_unit=3,
                    topic="/os_cloud_node/points", order="ring"))
register(LidarModel("hdl64", 64, -24.9, 2.0, 2000, max_range=120.0, order="ring",
                    elevation_table=_hdl64_elevations()))
register(LidarModel("os1-128", 128, -22.5, 22.5, 2048, layout="ouster", lidar_type=3, timestamp_unit=3,
                    topic="/os_cloud_node/points", order="ring"))


def get_model(name, n_cols=None) -> LidarModel:
    try:
        m = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown lidar {name!r}; choose one of {', '.join(MODELS)}") from None
    return m.with_cols(n_cols) if n_cols else m


@functools.lru_cache(maxsize=8)
def _grid(model):
    return beam_directions(model)


def beam_directions(model: LidarModel):
    """Nominal unit directions (n_cols, n_rings, 3) in the LiDAR frame and the tangent basis.

    Columns sweep clockwise seen from above (Velodyne/Ouster), column 0 pointing backwards (-x),
    so the scan seam lies behind the sensor. Ring 0 is the lowest beam.
    """
    el = model.elevations()
    az = np.pi - 2.0 * np.pi * np.arange(model.n_cols) / model.n_cols
    ce, se = np.cos(el)[None, :], np.sin(el)[None, :]
    ca, sa = np.cos(az)[:, None], np.sin(az)[:, None]
    d = np.stack([ce * ca, ce * sa, np.broadcast_to(se, (model.n_cols, model.n_rings))], -1)
    e_az = np.stack([np.broadcast_to(-sa, d.shape[:2]), np.broadcast_to(ca, d.shape[:2]),
                     np.zeros(d.shape[:2])], -1)
    e_el = np.stack([-se * ca, -se * sa, np.broadcast_to(ce, d.shape[:2])], -1)
    return d, e_az, e_el


@njit(cache=True, nogil=True)
def _wrap(a):
    while a > np.pi:
        a -= 2.0 * np.pi
    while a < -np.pi:
        a += 2.0 * np.pi
    return a


@njit(cache=True, nogil=True)
def _hit_box(d, o, dx, dy, dz):
    """Ray (o, (dx,dy,dz)) vs yawed box; returns (t, nx, ny, nz), t = inf when missed."""
    c, s = d[6], d[7]
    ox, oy, oz = o[0] - d[0], o[1] - d[1], o[2] - d[2]
    lo = (c * ox + s * oy, -s * ox + c * oy, oz)
    ld = (c * dx + s * dy, -s * dx + c * dy, dz)
    tn, tf = -np.inf, np.inf
    axis = -1
    for k in range(3):
        h = d[3 + k]
        if abs(ld[k]) < 1e-12:
            if abs(lo[k]) > h:
                return np.inf, 0.0, 0.0, 0.0
            continue
        t1 = (-h - lo[k]) / ld[k]
        t2 = (h - lo[k]) / ld[k]
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > tn:
            tn = t1
            axis = k
        if t2 < tf:
            tf = t2
        if tn > tf:
            return np.inf, 0.0, 0.0, 0.0
    if tn <= 1e-6 or axis < 0:  # behind, or the origin is inside the box
        return np.inf, 0.0, 0.0, 0.0
    nl0, nl1, nl2 = 0.0, 0.0, 0.0
    sg = -1.0 if ld[axis] > 0 else 1.0
    if axis == 0:
        nl0 = sg
    elif axis == 1:
        nl1 = sg
    else:
        nl2 = sg
    return tn, c * nl0 - s * nl1, s * nl0 + c * nl1, nl2


@njit(cache=True, nogil=True)
def _hit_cyl(d, o, dx, dy, dz):
    cx, cy, r, z0, z1 = d[0], d[1], d[2], d[3], d[4]
    best, nx, ny, nz = np.inf, 0.0, 0.0, 0.0
    ox, oy = o[0] - cx, o[1] - cy
    a = dx * dx + dy * dy
    c = ox * ox + oy * oy - r * r
    if a > 1e-14 and c > 0.0:
        b = ox * dx + oy * dy
        disc = b * b - a * c
        if disc >= 0.0:
            t = (-b - np.sqrt(disc)) / a
            if t > 1e-6:
                z = o[2] + t * dz
                if z0 <= z <= z1:
                    best = t
                    nx, ny = (ox + t * dx) / r, (oy + t * dy) / r
    # caps
    if abs(dz) > 1e-12:
        for zc, sg in ((z1, 1.0), (z0, -1.0)):
            if (sg > 0 and o[2] > zc and dz < 0) or (sg < 0 and o[2] < zc and dz > 0):
                t = (zc - o[2]) / dz
                if 1e-6 < t < best:
                    px, py = ox + t * dx, oy + t * dy
                    if px * px + py * py <= r * r:
                        best, nx, ny, nz = t, 0.0, 0.0, sg
    return best, nx, ny, nz


@njit(cache=True, nogil=True)
def _hit_quad(d, o, dx, dy, dz):
    nx, ny, nz = d[3], d[4], d[5]
    den = dx * nx + dy * ny + dz * nz
    if abs(den) < 1e-12:
        return np.inf, 0.0, 0.0, 0.0
    t = ((d[0] - o[0]) * nx + (d[1] - o[1]) * ny + (d[2] - o[2]) * nz) / den
    if t <= 1e-6:
        return np.inf, 0.0, 0.0, 0.0
    px, py, pz = o[0] + t * dx - d[0], o[1] + t * dy - d[1], o[2] + t * dz - d[2]
    if abs(px * d[6] + py * d[7] + pz * d[8]) > d[12] or abs(px * d[9] + py * d[10] + pz * d[11]) > d[13]:
        return np.inf, 0.0, 0.0, 0.0
    return t, nx, ny, nz


@njit(cache=True, nogil=True)
def _hit_veg(d, o, dx, dy, dz, u):
    """Ray vs a vertical cylinder of foliage: the return comes from t_in - mfp ln(u) inside the volume
    (exponential free path, u uniform in (0, 1]); inf when the ray passes through or misses."""
    cx, cy, r, z0, z1, mfp = d[0], d[1], d[2], d[3], d[4], d[5]
    t_in, t_out = 0.0, np.inf
    ox, oy = o[0] - cx, o[1] - cy
    a = dx * dx + dy * dy
    c = ox * ox + oy * oy - r * r
    if a > 1e-14:
        b = ox * dx + oy * dy
        disc = b * b - a * c
        if disc < 0.0:
            return np.inf
        sq = np.sqrt(disc)
        t_in, t_out = max(t_in, (-b - sq) / a), (-b + sq) / a
    elif c > 0.0:
        return np.inf
    if abs(dz) > 1e-12:
        ta, tb = (z0 - o[2]) / dz, (z1 - o[2]) / dz
        if ta > tb:
            ta, tb = tb, ta
        t_in, t_out = max(t_in, ta), min(t_out, tb)
    elif not z0 <= o[2] <= z1:
        return np.inf
    if t_out <= t_in:
        return np.inf
    t = t_in - mfp * np.log(u)
    return t if 1e-6 < t < t_out else np.inf


@njit(cache=True, nogil=True)
def _cast_scan(origins, rots, dirs, ptype, pdata, bc, br, rough, waves, max_range,
               out_t, out_prim, out_cos, vel, moving, t_col, u_veg):
    """Cast all rays of one sweep.

    origins (C,3) LiDAR position per column (world), rots (C,3,3) LiDAR->world rotation per column,
    dirs (C,R,3) beam directions in the LiDAR frame (already bearing-perturbed).
    Primitive i with moving[i] sits at its data + vel[i] t_col[c] when column c fires; VEG volumes
    draw their return depth from u_veg[c, r] (shape (1, 1) when the scene has none).
    Writes out_t (C,R) true range along the beam including roughness (inf: no hit within
    max_range), out_prim (C,R) primitive index (-1), out_cos (C,R) |cos incidence| (1 on foliage).
    """
    C, R = dirs.shape[0], dirs.shape[1]
    P = ptype.shape[0]
    cand = np.empty(P, np.int64)
    near = np.empty(P)        # lower bound of the range to each candidate (horizontal gap)
    wd = np.empty((R, 3))
    o_obj = np.empty(3)       # the ray origin in the frame of a moving primitive
    for c in range(C):
        o = origins[c]
        Rm = rots[c]
        # world directions of the column and their azimuth spread
        az0 = 0.0
        have0 = False
        spread = 0.0
        for r in range(R):
            for k in range(3):
                wd[r, k] = Rm[k, 0] * dirs[c, r, 0] + Rm[k, 1] * dirs[c, r, 1] + Rm[k, 2] * dirs[c, r, 2]
            hn = np.hypot(wd[r, 0], wd[r, 1])
            if hn < 1e-3:
                spread = np.pi
                continue
            a = np.arctan2(wd[r, 1], wd[r, 0])
            if not have0:
                az0 = a
                have0 = True
            else:
                da = abs(_wrap(a - az0))
                if da > spread:
                    spread = da
        # per-primitive bounding-circle culling
        nc = 0
        for i in range(P):
            ddx, ddy = bc[i, 0] - o[0], bc[i, 1] - o[1]
            if moving[i]:
                ddx += vel[i, 0] * t_col[c]
                ddy += vel[i, 1] * t_col[c]
            dist = np.hypot(ddx, ddy)
            if dist - br[i] > max_range:
                continue
            if dist <= br[i] + 1e-6 or spread >= np.pi:
                cand[nc] = i
                near[nc] = 0.0
                nc += 1
                continue
            half = np.arcsin(min(1.0, br[i] / dist))
            if abs(_wrap(np.arctan2(ddy, ddx) - az0)) <= spread + half + 1e-9:
                cand[nc] = i
                near[nc] = dist - br[i]
                nc += 1
        # nearest first: a ray cannot hit a primitive closer than its horizontal gap, so the
        # search along a ray stops once that gap exceeds the best hit
        order = np.argsort(near[:nc])
        cs = cand[:nc][order]
        ns = near[:nc][order]
        for r in range(R):
            dx, dy, dz = wd[r, 0], wd[r, 1], wd[r, 2]
            best, bi = max_range + 1.0, -1
            bnx, bny, bnz = 0.0, 0.0, 0.0
            for j in range(nc):
                if ns[j] > best:
                    break
                i = cs[j]
                t = ptype[i]
                oi = o
                if moving[i]:
                    for k in range(3):
                        o_obj[k] = o[k] - vel[i, k] * t_col[c]
                    oi = o_obj
                if t == QUAD:
                    th, nx, ny, nz = _hit_quad(pdata[i], oi, dx, dy, dz)
                elif t == BOX:
                    th, nx, ny, nz = _hit_box(pdata[i], oi, dx, dy, dz)
                elif t == VEG:
                    th, nx, ny, nz = _hit_veg(pdata[i], oi, dx, dy, dz, u_veg[c, r]), dx, dy, dz
                else:
                    th, nx, ny, nz = _hit_cyl(pdata[i], oi, dx, dy, dz)
                if th < best:
                    best, bi, bnx, bny, bnz = th, i, nx, ny, nz
            if bi < 0:
                out_t[c, r] = np.inf
                out_prim[c, r] = -1
                out_cos[c, r] = 0.0
                continue
            cosi = abs(dx * bnx + dy * bny + dz * bnz)
            # roughness: surface displaced by h(p) along its normal; first-order range change
            A = rough[bi]
            if A > 0.0:
                px, py, pz = o[0] + best * dx, o[1] + best * dy, o[2] + best * dz
                if moving[bi]:   # the bumps travel with the primitive
                    px -= vel[bi, 0] * t_col[c]
                    py -= vel[bi, 1] * t_col[c]
                    pz -= vel[bi, 2] * t_col[c]
                h = 0.0
                for k in range(waves.shape[0]):
                    h += np.sin(waves[k, 0] * px + waves[k, 1] * py + waves[k, 2] * pz + waves[k, 3])
                h *= A / waves.shape[0]
                best += h / max(cosi, 0.25)
            out_t[c, r] = best
            out_prim[c, r] = bi
            out_cos[c, r] = cosi


@dataclass
class LidarNoise:
    """Range/bearing noise of the simulated sensor (paper §IV-A)."""

    sigma_d: float = 0.02                  # m, along the ray
    sigma_omega_deg: float = 0.05          # deg, bearing (isotropic in the tangent plane)
    incident_scale: float = 0.5            # variance scale on (d sigma_omega tan alpha)^2, eq. (3)
    incident_max: float = 0.005            # m^2 clamp on the incidence variance
    max_incidence_deg: float = 75.0
    dropout: float = 0.02                  # random missing returns
    range_slope: float = 0.0               # extra ranging sigma per metre of range (m/m)

    @staticmethod
    def none():
        return LidarNoise(0.0, 0.0, 0.0, 0.0, 75.0, 0.0)

    def scaled(self, f):
        """The same sensor with every noise standard deviation times f (variances times f^2)."""
        return dataclasses.replace(self, sigma_d=self.sigma_d * f, sigma_omega_deg=self.sigma_omega_deg * f,
                                   incident_max=self.incident_max * f * f, range_slope=self.range_slope * f)


def simulate_sweep(model: LidarModel, scene_arrays, origins, rots, noise: LidarNoise, rng, base_dirs,
                   t_col=None, veg_rng=None):
    """One motion-distorted sweep.

    origins (C,3), rots (C,3,3): LiDAR pose in the world per column; t_col (C,) the columns' true
    firing times (where moving primitives are); veg_rng draws the foliage return depths (needed
    when the scene has vegetation). base_dirs = model.directions(k).
    Returns dict(points (N,3) LiDAR frame, ring (N,) int16, col (N,) int64, intensity (N,) float32,
    prim (N,) int64, counters) in the model's point order (column by column, or laser by laser).
    Ranging sigma^2 = sigma_d^2 + (range_slope d)^2 + the incidence term of eq. (3).
    """
    d_nom, e_az, e_el = base_dirs
    C, R = d_nom.shape[0], d_nom.shape[1]
    sw = np.deg2rad(noise.sigma_omega_deg)
    if sw > 0:
        g = rng.standard_normal((C, R, 2)) * sw
        dirs = d_nom + g[..., 0:1] * e_az + g[..., 1:2] * e_el
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    else:
        dirs = d_nom
    ptype, pdata, bc, br, rough, refl, waves, vel, moving = scene_arrays
    if moving.any() and t_col is None:
        raise ValueError("the scene has moving primitives: pass the columns' times t_col")
    if (ptype == VEG).any():
        if veg_rng is None:
            raise ValueError("the scene has vegetation: pass veg_rng for the return depths")
        u_veg = 1.0 - veg_rng.random((C, R))
    else:
        u_veg = np.ones((1, 1))
    t_col = np.zeros(C) if t_col is None else np.ascontiguousarray(t_col, dtype=float)
    out_t = np.empty((C, R))
    out_p = np.empty((C, R), np.int64)
    out_c = np.empty((C, R))
    _cast_scan(np.ascontiguousarray(origins), np.ascontiguousarray(rots), np.ascontiguousarray(dirs),
               ptype, pdata, bc, br, rough, waves, float(model.max_range), out_t, out_p, out_c,
               vel, moving, t_col, u_veg)
    hit = out_p >= 0
    rng_meas = out_t.copy()
    if noise.sigma_d > 0 or noise.incident_scale > 0 or noise.range_slope > 0:
        cos_min = np.cos(np.deg2rad(noise.max_incidence_deg))
        c = np.maximum(out_c, cos_min)
        tan_a = np.sqrt(np.maximum(1.0 - c * c, 0.0)) / c
        tt = np.where(hit, out_t, 0.0)
        var_inc = np.minimum(noise.incident_scale * (tt * sw * tan_a) ** 2, noise.incident_max)  # eq. (3)
        var = noise.sigma_d ** 2 + var_inc
        if noise.range_slope > 0:
            var = var + (noise.range_slope * tt) ** 2
        rng_meas = rng_meas + np.sqrt(var) * rng.standard_normal((C, R))
    dropped = (rng.random((C, R)) < noise.dropout) if noise.dropout > 0 else np.zeros((C, R), bool)
    far = hit & (rng_meas > model.max_range)
    near = hit & (rng_meas < model.min_range)
    keep = hit & ~far & ~near & ~dropped
    counters = {"rays": C * R, "no_return": int((~hit).sum() + far.sum()), "too_close": int(near.sum()),
                "dropout": int((hit & ~far & ~near & dropped).sum())}
    cols = np.broadcast_to(np.arange(C)[:, None], (C, R))
    rings = np.broadcast_to(np.arange(R)[None, :], (C, R))
    if model.order == "ring":   # laser by laser (row by row), like the organised os_cloud
        keep, rng_meas, out_p, out_c, cols, rings, dnom = (a.swapaxes(0, 1) for a in
                                                          (keep, rng_meas, out_p, out_c, cols, rings, d_nom))
    else:
        dnom = d_nom
    m = keep.ravel()
    pts = (np.where(keep, rng_meas, 0.0)[..., None] * dnom).reshape(-1, 3)[m]
    prim = out_p.ravel()[m]
    inten = (255.0 * refl[prim] * (0.25 + 0.75 * out_c.ravel()[m])).astype(np.float32)
    return dict(points=pts, ring=rings.ravel()[m].astype(np.int16), col=cols.ravel()[m].astype(np.int64),
                intensity=inten, prim=prim, counters=counters)


from . import livox as _livox  # noqa: E402,F401  (registers the Livox models, which build on LidarModel)
