"""Spinning-LiDAR models and the motion-distorted ray caster (numba).

Simulates the measurement model of the paper §IV-A: each return has range noise sigma_d along the
ray, bearing noise sigma_omega in the plane orthogonal to it, and an incidence-angle term along the
ray, sigma_in = d sigma_omega tan(alpha) (eq. (3)), clamped like the reference
(`incident_cov_scale`, `incident_cov_max`, alpha <= 75 deg). The beam is cast along the *perturbed*
direction; the driver reports range x *nominal* direction, which is how bearing error appears.

Every column fires at its own instant t_c = stamp + c / n_cols / rate from the LiDAR pose at t_c
(motion-distorted sweeps). Per column the primitives are culled by an azimuth/bounding-circle
test before exact ray-primitive intersection.
"""
from dataclasses import dataclass
import functools
import logging

import numpy as np
from numba import njit

from .scenes import BOX, QUAD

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
    layout: str = "velodyne"          # point order and PointCloud2 fields
    lidar_type: int = 2               # preprocess.lidar_type (2 Velodyne, 3 Ouster)
    timestamp_unit: int = 0           # preprocess.timestamp_unit (0 s, 3 ns)
    topic: str = "/velodyne_points"
    imu_in_g: bool = False            # the sensor's built-in IMU reports acceleration in g

    def elevations(self):
        return np.deg2rad(np.linspace(self.elev_min_deg, self.elev_max_deg, self.n_rings))

    def with_cols(self, n_cols):
        d = dict(self.__dict__)
        d["n_cols"] = int(n_cols)
        return LidarModel(**d)

    def sweep(self, stamp, scene_arrays, origins, rots, noise, rng):
        """One sweep starting at `stamp` from the per-column poses (`simulate_sweep`); a spinning LiDAR
        fires the same beams every sweep."""
        return simulate_sweep(self, scene_arrays, origins, rots, noise, rng, _cached_directions(self))


MODELS = {
    "hdl32": LidarModel("hdl32", 32, -30.67, 10.67, 1800),
    "vlp16": LidarModel("vlp16", 16, -15.0, 15.0, 1800),
    "os1-64": LidarModel("os1-64", 64, -22.5, 22.5, 1024, layout="ouster", lidar_type=3, timestamp_unit=3,
                         topic="/os_cloud_node/points"),
}


def get_model(name, n_cols=None) -> LidarModel:
    try:
        m = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown lidar {name!r}; choose one of {', '.join(MODELS)}") from None
    return m.with_cols(n_cols) if n_cols else m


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


@functools.lru_cache(maxsize=8)
def _cached_directions(model: LidarModel):
    return beam_directions(model)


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
def _cast_scan(origins, rots, dirs, ptype, pdata, bc, br, rough, waves, max_range,
               out_t, out_prim, out_cos):
    """Cast all rays of one sweep.

    origins (C,3) LiDAR position per column (world), rots (C,3,3) LiDAR->world rotation per column,
    dirs (C,R,3) beam directions in the LiDAR frame (already bearing-perturbed).
    Writes out_t (C,R) true range along the beam including roughness (inf: no hit within
    max_range), out_prim (C,R) primitive index (-1), out_cos (C,R) |cos incidence|.
    """
    C, R = dirs.shape[0], dirs.shape[1]
    P = ptype.shape[0]
    cand = np.empty(P, np.int64)
    near = np.empty(P)        # lower bound of the range to each candidate (horizontal gap)
    wd = np.empty((R, 3))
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
                if t == QUAD:
                    th, nx, ny, nz = _hit_quad(pdata[i], o, dx, dy, dz)
                elif t == BOX:
                    th, nx, ny, nz = _hit_box(pdata[i], o, dx, dy, dz)
                else:
                    th, nx, ny, nz = _hit_cyl(pdata[i], o, dx, dy, dz)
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

    @staticmethod
    def none():
        return LidarNoise(0.0, 0.0, 0.0, 0.0, 75.0, 0.0)


def simulate_sweep(model: LidarModel, scene_arrays, origins, rots, noise: LidarNoise, rng, base_dirs):
    """One motion-distorted sweep.

    origins (C,3), rots (C,3,3): LiDAR pose in the world per column. base_dirs = beam_directions(model).
    Returns dict(points (N,3) LiDAR frame, ring (N,) int16, col (N,) int64, intensity (N,) float32,
    prim (N,) int64, counters) in the layout's point order (Velodyne column-major, Ouster ring-major).
    """
    d_nom, e_az, e_el = base_dirs
    C, R = model.n_cols, model.n_rings
    sw = np.deg2rad(noise.sigma_omega_deg)
    if sw > 0:
        g = rng.standard_normal((C, R, 2)) * sw
        dirs = d_nom + g[..., 0:1] * e_az + g[..., 1:2] * e_el
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    else:
        dirs = d_nom
    ptype, pdata, bc, br, rough, refl, waves = scene_arrays
    out_t = np.empty((C, R))
    out_p = np.empty((C, R), np.int64)
    out_c = np.empty((C, R))
    _cast_scan(np.ascontiguousarray(origins), np.ascontiguousarray(rots), np.ascontiguousarray(dirs),
               ptype, pdata, bc, br, rough, waves, float(model.max_range), out_t, out_p, out_c)
    hit = out_p >= 0
    rng_meas = out_t.copy()
    if noise.sigma_d > 0 or noise.incident_scale > 0:
        cos_min = np.cos(np.deg2rad(noise.max_incidence_deg))
        c = np.maximum(out_c, cos_min)
        tan_a = np.sqrt(np.maximum(1.0 - c * c, 0.0)) / c
        tt = np.where(hit, out_t, 0.0)
        var_inc = np.minimum(noise.incident_scale * (tt * sw * tan_a) ** 2, noise.incident_max)  # eq. (3)
        sig = np.sqrt(noise.sigma_d ** 2 + var_inc)
        rng_meas = rng_meas + sig * rng.standard_normal((C, R))
    dropped = (rng.random((C, R)) < noise.dropout) if noise.dropout > 0 else np.zeros((C, R), bool)
    far = hit & (rng_meas > model.max_range)
    near = hit & (rng_meas < model.min_range)
    keep = hit & ~far & ~near & ~dropped
    counters = {"rays": C * R, "no_return": int((~hit).sum() + far.sum()), "too_close": int(near.sum()),
                "dropout": int((hit & ~far & ~near & dropped).sum())}
    cols = np.broadcast_to(np.arange(C)[:, None], (C, R))
    rings = np.broadcast_to(np.arange(R)[None, :], (C, R))
    if model.layout == "ouster":   # ring-major (row by row) like the organised os_cloud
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


from .livox import MODELS as _LIVOX_MODELS  # noqa: E402  (the Livox models build on LidarModel)

MODELS.update(_LIVOX_MODELS)
