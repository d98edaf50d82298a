"""Procedural analytic scenes for the simulator: street, indoor hall, campus loop, tunnel.

Not a paper section: the scenes stand in for the paper's M2DGR recordings (§VI). Every surface is
an analytic primitive so the LiDAR model can ray-cast it exactly and tests can measure point-to-
surface residuals against the true geometry:

- box:  centre, half extents, yaw about z (axis-aligned when yaw = 0)
- cylinder: vertical, centre xy, radius, z range (poles, pillars, tree trunks and crowns)
- quad: finite plane, centre, unit normal, in-plane axes u, v = n x u, half sizes (ground, walls,
  slanted roofs, ramps, tunnel arch facets)
- foliage: vertical cylinder volume with a mean free path (bushes, tree crowns): a ray returns from
  a random depth inside it, or passes through, so its returns scatter instead of lying on a surface

Any primitive may move at a constant velocity (cars and pedestrians driving or walking through the
scene): its data give its place at t = 0, and it sits at data + vel t at time t.

Surface roughness is a deterministic bump field h(p) = A/3 sum_i sin(k_i . p + phi_i), |h| <= A,
applied along the surface normal at the hit point (A per primitive).
"""
from dataclasses import dataclass, field
import logging

import numpy as np

log = logging.getLogger(__name__)

BOX, CYL, QUAD, VEG = 0, 1, 2, 3
PRIM_NAMES = {BOX: "box", CYL: "cylinder", QUAD: "quad", VEG: "foliage"}
N_DATA = 14

SCENES = ("street", "indoor", "campus", "tunnel")


@dataclass
class Scene:
    """Primitive arrays consumed by the ray-casting kernel (lidar._cast_scan)."""

    name: str
    ptype: list = field(default_factory=list)
    pdata: list = field(default_factory=list)
    bc: list = field(default_factory=list)      # bounding circle centre (xy)
    br: list = field(default_factory=list)      # bounding circle radius
    rough: list = field(default_factory=list)   # roughness amplitude (m)
    refl: list = field(default_factory=list)    # reflectivity 0..1 (intensity model)
    label: list = field(default_factory=list)
    vel: list = field(default_factory=list)     # (3,) velocity of a moving primitive (m/s), zeros if static
    waves: np.ndarray = None                    # (3, 4): k_x, k_y, k_z, phase

    # -- builders ---------------------------------------------------------------------------
    def _add(self, t, data, bc, br, rough, refl, label, vel=(0.0, 0.0, 0.0)):
        d = np.zeros(N_DATA)
        d[: len(data)] = data
        self.vel.append(np.asarray(vel, float))
        self.ptype.append(t)
        self.pdata.append(d)
        self.bc.append(np.asarray(bc, float)[:2])
        self.br.append(float(br))
        self.rough.append(float(rough))
        self.refl.append(float(refl))
        self.label.append(label)

    def add_box(self, center, half, yaw=0.0, rough=0.003, refl=0.5, label="box", vel=(0.0, 0.0, 0.0)):
        c = np.asarray(center, float)
        h = np.abs(np.asarray(half, float))
        self._add(BOX, [*c, *h, np.cos(yaw), np.sin(yaw)], c, np.hypot(h[0], h[1]), rough, refl, label, vel)

    def add_cylinder(self, cx, cy, r, z0, z1, rough=0.002, refl=0.5, label="cylinder", vel=(0.0, 0.0, 0.0)):
        self._add(CYL, [cx, cy, r, z0, z1], (cx, cy), r, rough, refl, label, vel)

    def add_foliage(self, cx, cy, r, z0, z1, mfp, refl=0.2, label="foliage"):
        """Foliage volume: returns at a depth ~ Exp(mfp) past the entry point, if still inside."""
        self._add(VEG, [cx, cy, r, z0, z1, mfp], (cx, cy), r, 0.0, refl, label)

    def add_quad(self, center, normal, u, hu, hv, rough=0.003, refl=0.5, label="quad"):
        c = np.asarray(center, float)
        n = np.asarray(normal, float)
        n = n / np.linalg.norm(n)
        u = np.asarray(u, float)
        u = u - n * (u @ n)
        u = u / np.linalg.norm(u)
        v = np.cross(n, u)
        # bounding circle of the quad's xy footprint
        corners = np.array([c + a * hu * u + b * hv * v for a in (-1, 1) for b in (-1, 1)])
        br = np.max(np.hypot(corners[:, 0] - c[0], corners[:, 1] - c[1]))
        self._add(QUAD, [*c, *n, *u, *v, hu, hv], c, br, rough, refl, label)

    def add_ground(self, cx, cy, half, rough=0.006, refl=0.3):
        self.add_quad((cx, cy, 0.0), (0, 0, 1), (1, 0, 0), half, half, rough, refl, "ground")

    def arrays(self):
        """(ptype int64 (P,), pdata (P,14), bc (P,2), br (P,), rough (P,), refl (P,), waves (3,4),
        vel (P,3), moving bool (P,))."""
        vel = np.asarray(self.vel, float).reshape(-1, 3)
        return (np.asarray(self.ptype, np.int64), np.asarray(self.pdata, float).reshape(-1, N_DATA),
                np.asarray(self.bc, float).reshape(-1, 2), np.asarray(self.br, float),
                np.asarray(self.rough, float), np.asarray(self.refl, float), self.waves,
                vel, np.any(vel != 0.0, axis=1))

    def __len__(self):
        return len(self.ptype)

    def counts(self) -> dict:
        out = {}
        for lab in self.label:
            out[lab] = out.get(lab, 0) + 1
        return out


def _waves(rng):
    w = np.empty((3, 4))
    for i in range(3):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        w[i, :3] = d * 2.0 * np.pi / rng.uniform(0.4, 2.0)
        w[i, 3] = rng.uniform(0, 2 * np.pi)
    return w


def _dist_to_path(xy, path_xy):
    """Distance of points xy (N,2) to a polyline sample set path_xy (M,2) (nearest sample)."""
    xy = np.atleast_2d(xy)
    d2 = ((xy[:, None, :] - path_xy[None, :, :]) ** 2).sum(-1)
    return np.sqrt(d2.min(1))


# -- scenes ---------------------------------------------------------------------------------------

def build_street(rng, x_min, x_max):
    """Straight-ish road along +x, ~15 m wide, facades both sides with recesses, gaps, poles, cars."""
    sc = Scene("street")
    sc.waves = _waves(rng)
    x0, x1 = x_min - 80.0, x_max + 110.0
    sc.add_ground(0.5 * (x0 + x1), 0.0, 0.5 * (x1 - x0) + 100.0, rough=0.008)
    W = 7.5            # road half-width
    facade = W + 3.0   # sidewalk 3 m
    for side in (-1.0, 1.0):
        x = x0
        while x < x1:
            L = rng.uniform(8.0, 25.0)
            if rng.random() < 0.18:            # gap (alley, parking lot)
                x += rng.uniform(4.0, 12.0)
                continue
            setback = rng.uniform(0.0, 2.5)     # recesses between neighbouring blocks
            depth = rng.uniform(8.0, 15.0)
            height = rng.uniform(6.0, 25.0)
            yaw = rng.uniform(-0.25, 0.25) if rng.random() < 0.15 else 0.0
            # a rotated block is pushed back so no corner enters the sidewalk
            push = 0.5 * L * abs(np.sin(yaw)) + 0.5 * depth * (1 - abs(np.cos(yaw)))
            cy = side * (facade + setback + push + 0.5 * depth)
            sc.add_box((x + 0.5 * L, cy, 0.5 * height), (0.5 * L, 0.5 * depth, 0.5 * height), yaw,
                       rough=0.003, refl=rng.uniform(0.3, 0.8), label="building")
            if yaw == 0.0 and rng.random() < 0.35:      # ground-floor shop front / porch
                pl = rng.uniform(2.0, min(6.0, L - 1.0))
                pd = rng.uniform(0.4, 1.2)
                ph = rng.uniform(2.5, 3.5)
                px = x + rng.uniform(0.5 * pl, L - 0.5 * pl)
                py = side * (facade + setback - 0.5 * pd)
                sc.add_box((px, py, 0.5 * ph), (0.5 * pl, 0.5 * pd, 0.5 * ph), 0.0, refl=0.6, label="porch")
            elif yaw == 0.0 and rng.random() < 0.3:     # slanted awning
                aw = rng.uniform(1.2, 2.0)
                tilt = rng.uniform(0.25, 0.5)
                al = rng.uniform(3.0, min(8.0, L))
                ax = x + rng.uniform(0.5 * al, L - 0.5 * al + 1e-9)
                ay = side * (facade + setback - 0.5 * aw * np.cos(tilt))
                az = 3.2 - 0.5 * aw * np.sin(tilt)
                n = np.array([0.0, -side * np.sin(tilt), np.cos(tilt)])
                sc.add_quad((ax, ay, az), n, (1, 0, 0), 0.5 * al, 0.5 * aw, refl=0.7, label="awning")
            x += L
        # poles on the sidewalk
        x = x0 + rng.uniform(0.0, 15.0)
        while x < x1:
            sc.add_cylinder(x, side * (W + rng.uniform(0.8, 1.5)), rng.uniform(0.08, 0.2), 0.0,
                            rng.uniform(4.0, 9.0), refl=0.6, label="pole")
            x += rng.uniform(12.0, 30.0)
        # parked vehicles along the curb
        x = x0 + rng.uniform(0.0, 5.0)
        while x < x1:
            if rng.random() < 0.45:
                L = rng.uniform(3.8, 4.8) if rng.random() < 0.85 else rng.uniform(6.0, 9.0)
                Wc = rng.uniform(1.7, 1.95)
                H = rng.uniform(1.3, 1.7) if L < 5 else rng.uniform(2.5, 3.2)
                yc = side * (W - 0.3 - 0.5 * Wc)
                sc.add_box((x + 0.5 * L, yc, 0.5 * (0.2 + H)), (0.5 * L, 0.5 * Wc, 0.5 * (H - 0.2)),
                           rng.uniform(-0.04, 0.04), rough=0.001, refl=rng.uniform(0.2, 0.9), label="car")
                x += L + rng.uniform(0.8, 2.0)
            else:
                x += rng.uniform(4.0, 15.0)
    return sc


def build_tunnel(rng, x_min, x_max):
    """Long straight tunnel along +x, 8 m wide, smooth walls, arched ceiling, only faint features."""
    sc = Scene("tunnel")
    sc.waves = _waves(rng)
    x0, x1 = x_min - 60.0, x_max + 110.0
    cx, L2 = 0.5 * (x0 + x1), 0.5 * (x1 - x0)
    half_w, wall_h, rise = 4.0, 4.5, 2.0
    sc.add_ground(cx, 0.0, L2 + 5.0, rough=0.004)
    # long surfaces are cut into 30 m segments so the per-column culling stays effective
    n_seg = int(np.ceil(2.0 * L2 / 30.0))
    seg = 2.0 * L2 / n_seg
    seg_x = x0 + seg * (np.arange(n_seg) + 0.5)
    for side in (-1.0, 1.0):
        for sx in seg_x:
            sc.add_quad((sx, side * half_w, 0.5 * wall_h), (0, -side, 0), (1, 0, 0), 0.5 * seg, 0.5 * wall_h,
                        rough=0.002, refl=0.5, label="wall")
            # kerb / walkway along the wall (along-axis structure only)
            sc.add_box((sx, side * (half_w - 0.4), 0.1), (0.5 * seg, 0.4, 0.1), 0.0, rough=0.002, refl=0.6,
                       label="kerb")
    # arched ceiling: elliptic arc y = half_w cos(a), z = wall_h + rise sin(a), a in [0, pi], 12 facets
    n_f = 12
    a = np.linspace(0.0, np.pi, n_f + 1)
    ys, zs = half_w * np.cos(a), wall_h + rise * np.sin(a)
    for i in range(n_f):
        p0 = np.array([ys[i], zs[i]])
        p1 = np.array([ys[i + 1], zs[i + 1]])
        mid = 0.5 * (p0 + p1)
        tang = p1 - p0
        w = np.linalg.norm(tang)
        n = np.array([0.0, tang[1], -tang[0]]) / w   # rotate tangent; pick the inward (downward) side
        if n[2] > 0 or (n[1] * mid[0] > 0 and abs(n[2]) < 1e-9):
            n = -n
        for sx in seg_x:
            sc.add_quad((sx, mid[0], mid[1]), n, (1, 0, 0), 0.5 * seg, 0.5 * w, rough=0.002, refl=0.45,
                        label="ceiling")
    # faint features: sparse wall cabinets and ceiling lamps
    x = x0 + rng.uniform(10.0, 40.0)
    while x < x1:
        side = rng.choice([-1.0, 1.0])
        d = rng.uniform(0.08, 0.2)
        sc.add_box((x, side * (half_w - 0.5 * d), 1.4), (rng.uniform(0.4, 0.7), 0.5 * d, rng.uniform(0.5, 0.8)),
                   0.0, rough=0.001, refl=0.8, label="cabinet")
        x += rng.uniform(45.0, 80.0)
    x = x0 + rng.uniform(5.0, 30.0)
    while x < x1:
        sc.add_box((x, rng.uniform(-0.3, 0.3), wall_h + rise - 0.35), (0.6, 0.15, 0.06), 0.0, rough=0.0,
                   refl=0.9, label="lamp")
        x += rng.uniform(25.0, 45.0)
    return sc


def _place_buildings(sc, rng, n, region, path_xy, clearance, taken, size=(8.0, 20.0), height=(6.0, 20.0),
                     accept=None, roof_prob=0.4):
    placed, tries = 0, 0
    while placed < n and tries < 400:
        tries += 1
        lx, ly = rng.uniform(*size), rng.uniform(*size) * rng.uniform(0.5, 1.0)
        x, y = rng.uniform(region[0], region[1]), rng.uniform(region[2], region[3])
        if accept is not None and not accept(x, y):
            continue
        r = 0.5 * np.hypot(lx, ly)
        if _dist_to_path([[x, y]], path_xy)[0] < r + clearance:
            continue
        if any(np.hypot(x - tx, y - ty) < r + tr + 2.0 for tx, ty, tr in taken):
            continue
        yaw = rng.uniform(-0.5, 0.5) if rng.random() < 0.4 else 0.0
        h = rng.uniform(*height)
        sc.add_box((x, y, 0.5 * h), (0.5 * lx, 0.5 * ly, 0.5 * h), yaw, rough=0.003,
                   refl=rng.uniform(0.3, 0.8), label="building")
        if rng.random() < roof_prob:           # gable roof from two slanted quads along the local x axis
            pitch = rng.uniform(0.35, 0.6)
            c, s = np.cos(yaw), np.sin(yaw)
            ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
            half_span = 0.5 * ly
            slope_len = half_span / np.cos(pitch)
            for side in (-1.0, 1.0):
                centre = np.array([x, y, h]) + side * 0.5 * half_span * ey + np.array([0, 0, 0.5 * half_span * np.tan(pitch)])
                nrm = side * np.sin(pitch) * ey + np.array([0.0, 0.0, np.cos(pitch)])
                sc.add_quad(centre, nrm, ex, 0.5 * lx, 0.5 * slope_len, rough=0.003, refl=0.4, label="roof")
        taken.append((x, y, r))
        placed += 1
    return placed


def build_campus(rng, path_xy):
    """Open ~60 x 40 m loop road around buildings, sparse trees (cylinders), lamp posts, open ground."""
    sc = Scene("campus")
    sc.waves = _waves(rng)
    sc.add_ground(0.0, 0.0, 200.0, rough=0.01)
    taken = []
    inner = lambda x, y: (x / 30.0) ** 2 + (y / 20.0) ** 2 < 0.6
    outer = lambda x, y: (x / 30.0) ** 2 + (y / 20.0) ** 2 > 1.8
    _place_buildings(sc, rng, rng.integers(2, 4), (-20, 20, -12, 12), path_xy, 5.0, taken,
                     size=(7.0, 15.0), height=(6.0, 18.0), accept=inner)
    _place_buildings(sc, rng, rng.integers(7, 11), (-75, 75, -60, 60), path_xy, 9.0, taken,
                     size=(10.0, 25.0), height=(6.0, 25.0), accept=outer)
    n_trees, tries = int(rng.integers(25, 40)), 0
    while n_trees > 0 and tries < 1000:
        tries += 1
        x, y = rng.uniform(-65, 65), rng.uniform(-50, 50)
        crown_r = rng.uniform(1.2, 2.5)
        if _dist_to_path([[x, y]], path_xy)[0] < crown_r + 3.0:
            continue
        if any(np.hypot(x - tx, y - ty) < crown_r + tr + 1.0 for tx, ty, tr in taken):
            continue
        trunk_h = rng.uniform(2.5, 4.0)
        sc.add_cylinder(x, y, rng.uniform(0.12, 0.3), 0.0, trunk_h, rough=0.01, refl=0.3, label="trunk")
        sc.add_cylinder(x, y, crown_r, trunk_h - 0.3, trunk_h + rng.uniform(2.0, 4.5), rough=0.05, refl=0.2,
                        label="crown")
        taken.append((x, y, crown_r))
        n_trees -= 1
    # lamp posts along the road, 3.5-5 m beside the loop
    idx = np.sort(rng.choice(len(path_xy), size=min(8, len(path_xy)), replace=False))
    for i in idx:
        j = (i + 1) % len(path_xy)
        t = path_xy[j] - path_xy[i]
        nrm = np.array([-t[1], t[0]]) / (np.linalg.norm(t) + 1e-12)
        p = path_xy[i] + nrm * rng.choice([-1.0, 1.0]) * rng.uniform(3.5, 5.0)
        if any(np.hypot(p[0] - tx, p[1] - ty) < tr + 0.5 for tx, ty, tr in taken):
            continue
        sc.add_cylinder(p[0], p[1], 0.1, 0.0, rng.uniform(4.0, 6.0), refl=0.7, label="pole")
        taken.append((p[0], p[1], 0.1))
    return sc


def build_indoor(rng, path_xy):
    """Hall 30 x 20 x 6 m: walls, ceiling, pillars, furniture boxes, a ramp (slanted plane)."""
    sc = Scene("indoor")
    sc.waves = _waves(rng)
    X, Y, H, T = 15.0, 10.0, 6.0, 0.15
    sc.add_ground(0.0, 0.0, X + 5.0, rough=0.002)
    sc.add_quad((0, 0, H), (0, 0, -1), (1, 0, 0), X + 1.0, Y + 1.0, rough=0.002, refl=0.5, label="ceiling")
    sc.add_box((X + T, 0, 0.5 * H), (T, Y + 2 * T, 0.5 * H), label="wall")
    sc.add_box((-X - T, 0, 0.5 * H), (T, Y + 2 * T, 0.5 * H), label="wall")
    sc.add_box((0, Y + T, 0.5 * H), (X + 2 * T, T, 0.5 * H), label="wall")
    sc.add_box((0, -Y - T, 0.5 * H), (X + 2 * T, T, 0.5 * H), label="wall")
    taken = []
    # pillars: two rows near the long walls and a centre row, jittered; skip those near the path
    for px in (-10.0, -5.0, 0.0, 5.0, 10.0):
        for py in (-7.8, 0.0, 7.8):
            x, y = px + rng.uniform(-0.5, 0.5), py + rng.uniform(-0.4, 0.4)
            r = rng.uniform(0.25, 0.4)
            if _dist_to_path([[x, y]], path_xy)[0] < r + 1.2 or rng.random() < 0.2:
                continue
            if rng.random() < 0.5:
                sc.add_cylinder(x, y, r, 0.0, H, rough=0.001, refl=0.6, label="pillar")
            else:
                sc.add_box((x, y, 0.5 * H), (r, r, 0.5 * H), 0.0, rough=0.001, refl=0.6, label="pillar")
            taken.append((x, y, r * 1.5))
    # furniture
    kinds = [((1.2, 2.0), (0.6, 0.9), (0.72, 0.78)),   # tables
             ((0.8, 1.6), (0.35, 0.5), (1.6, 2.2)),    # shelves
             ((0.4, 0.8), (0.4, 0.6), (0.9, 1.3))]     # cabinets
    n_f, tries = int(rng.integers(10, 16)), 0
    while n_f > 0 and tries < 600:
        tries += 1
        (l0, l1), (w0, w1), (h0, h1) = kinds[rng.integers(0, 3)]
        lx, ly, hz = rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1)
        x, y = rng.uniform(-X + 1.0, X - 1.0), rng.uniform(-Y + 1.0, Y - 1.0)
        r = 0.5 * np.hypot(lx, ly)
        if _dist_to_path([[x, y]], path_xy)[0] < r + 1.0:
            continue
        if any(np.hypot(x - tx, y - ty) < r + tr + 0.3 for tx, ty, tr in taken):
            continue
        if max(abs(x) + r, 0) > X - 0.05 or abs(y) + r > Y - 0.05:
            continue
        sc.add_box((x, y, 0.5 * hz), (0.5 * lx, 0.5 * ly, 0.5 * hz), rng.uniform(-np.pi, np.pi), rough=0.001,
                   refl=rng.uniform(0.2, 0.9), label="furniture")
        taken.append((x, y, r))
        n_f -= 1
    # a ramp against one short wall: slanted plane rising 2 m over 5 m
    side = rng.choice([-1.0, 1.0])
    ang = np.arctan2(2.0, 5.0)
    run = 5.0
    cx = side * (X - 0.5 * run)
    cy = rng.uniform(-Y + 2.0, Y - 2.0)
    if _dist_to_path([[cx, cy]], path_xy)[0] > 3.5:
        n = np.array([-side * np.sin(ang), 0.0, np.cos(ang)])
        sc.add_quad((cx, cy, 1.0), n, (0, 1, 0), 1.0, 0.5 * np.hypot(run, 2.0), rough=0.001, refl=0.5,
                    label="ramp")
    return sc


# -- moving objects and vegetation (optional layers on top of a scene) ---------------------------

# lateral offset ranges from the driven path (m): cars in a lane beside it, pedestrians on the walkway
_DYNAMIC_OFFSETS = {"street": ((3.5, 4.5), (5.5, 8.0)), "tunnel": ((2.3, 2.7), (3.0, 3.4)),
                    "campus": ((3.5, 5.0), (2.5, 5.0)), "indoor": (None, (1.5, 3.0))}


def add_dynamic_objects(sc, rng, n, t_path, p_path, duration):
    """n cars (boxes) and pedestrians (cylinders) moving at constant velocity through the scene.

    Object i passes beside the driven path when the sensor is there (at a random instant of the
    recording, a lateral offset from _DYNAMIC_OFFSETS), moving along or against the path direction:
    cars at 4-12 m/s, pedestrians at 0.8-1.6 m/s (indoor: pedestrians only).
    t_path (M,), p_path (M,2): the body path sampled in time.
    """
    car_off, ped_off = _DYNAMIC_OFFSETS[sc.name]
    for _ in range(int(n)):
        t_i = rng.uniform(0.15, 0.85) * duration
        j = int(np.clip(np.searchsorted(t_path, t_i), 1, len(t_path) - 1))
        tan = p_path[j] - p_path[j - 1]
        if np.linalg.norm(tan) < 1e-6:          # at rest there: use the path ahead
            ahead = p_path[j:] - p_path[j]
            k = int(np.argmax(np.linalg.norm(ahead, axis=1) > 0.5)) if len(ahead) else 0
            tan = ahead[k] if k > 0 else np.array([1.0, 0.0])
        tan = tan / np.linalg.norm(tan)
        nrm = np.array([-tan[1], tan[0]])
        heading = tan * rng.choice([-1.0, 1.0])
        side = rng.choice([-1.0, 1.0])
        if car_off is not None and rng.random() < 0.6:
            pos = p_path[j] + side * rng.uniform(*car_off) * nrm
            v = heading * rng.uniform(4.0, 12.0)
            L, W, H = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
            c0 = pos - v * t_i
            sc.add_box((c0[0], c0[1], 0.2 + 0.5 * H), (0.5 * L, 0.5 * W, 0.5 * H), np.arctan2(v[1], v[0]),
                       rough=0.001, refl=rng.uniform(0.2, 0.9), label="moving_car", vel=(v[0], v[1], 0.0))
        else:
            pos = p_path[j] + side * rng.uniform(*ped_off) * nrm
            v = heading * rng.uniform(0.8, 1.6)
            c0 = pos - v * t_i
            sc.add_cylinder(c0[0], c0[1], rng.uniform(0.2, 0.3), 0.0, rng.uniform(1.6, 1.9), rough=0.01,
                            refl=rng.uniform(0.2, 0.6), label="pedestrian", vel=(v[0], v[1], 0.0))


def add_vegetation(sc, rng, path_xy, x_range=None):
    """Bushes and tree crowns as foliage volumes (scattered, non-planar returns), trunks as solid
    cylinders: along both sidewalks of the street, beside the campus loop, potted plants indoors;
    none in the tunnel."""
    def tree(x, y, crown_r):
        trunk_h = rng.uniform(2.2, 3.5)
        sc.add_cylinder(x, y, rng.uniform(0.1, 0.25), 0.0, trunk_h + 0.5, rough=0.01, refl=0.3, label="trunk")
        sc.add_foliage(x, y, crown_r, trunk_h, trunk_h + rng.uniform(2.0, 4.0), rng.uniform(0.3, 0.6), label="crown")

    if sc.name == "street":
        x0, x1 = x_range[0] - 60.0, x_range[1] + 90.0
        for side in (-1.0, 1.0):
            x = x0 + rng.uniform(0.0, 8.0)
            while x < x1:
                y = side * rng.uniform(9.3, 10.0)
                if rng.random() < 0.5:
                    tree(x, y, rng.uniform(1.2, 2.2))
                else:
                    sc.add_foliage(x, y, rng.uniform(0.4, 0.9), 0.0, rng.uniform(0.6, 1.3), rng.uniform(0.15, 0.35),
                                   label="bush")
                x += rng.uniform(6.0, 18.0)
    elif sc.name in ("campus", "indoor"):
        indoor = sc.name == "indoor"
        n, placed, tries = (6 if indoor else 30), 0, 0
        centre = path_xy.mean(0)
        half = 0.5 * (path_xy.max(0) - path_xy.min(0)) + (1.0 if indoor else 15.0)
        while placed < n and tries < 2000:
            tries += 1
            x, y = centre + rng.uniform(-1.0, 1.0, 2) * half
            if indoor and (abs(x) > 14.0 or abs(y) > 9.0):
                continue
            d = _dist_to_path([[x, y]], path_xy)[0]
            if indoor:
                if not 1.0 < d < 4.0:
                    continue
                sc.add_foliage(x, y, rng.uniform(0.25, 0.45), 0.0, rng.uniform(0.8, 1.6), rng.uniform(0.1, 0.2),
                               label="plant")
            elif rng.random() < 0.5:
                if not 2.0 < d < 8.0:
                    continue
                sc.add_foliage(x, y, rng.uniform(0.5, 1.2), 0.0, rng.uniform(0.6, 1.5), rng.uniform(0.15, 0.35),
                               label="bush")
            else:
                if not 4.5 < d < 20.0:
                    continue
                tree(x, y, rng.uniform(1.5, 3.0))
            placed += 1


def build_scene(name, rng, path_xy, x_range=None) -> Scene:
    """Build scene `name` around the trajectory (path_xy: (M,2) samples of the body path)."""
    if name == "street":
        sc = build_street(rng, *x_range)
    elif name == "tunnel":
        sc = build_tunnel(rng, *x_range)
    elif name == "campus":
        sc = build_campus(rng, path_xy)
    elif name == "indoor":
        sc = build_indoor(rng, path_xy)
    else:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    log.debug("scene %s: %d primitives %s", name, len(sc), sc.counts())
    return sc
