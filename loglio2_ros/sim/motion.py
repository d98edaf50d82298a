"""Smooth ground-truth trajectories for the simulator (ground vehicle and hand-held).

Not a paper section: it supplies the true body (IMU) motion from which the LiDAR sweeps and the
IMU samples are both derived. Position, velocity, acceleration, orientation and body angular
velocity are closed-form derivatives of one parametrisation, so the IMU is exactly consistent with
the ground truth:

    p(t) = P(s(t)) + z(t) e_z,   s(t) = integral from 0 of a cubic B-spline speed (zero for t < t_rest,
                                  or the initial speed v0 for t <= 0 on a moving start)
    R(t) = Rz(psi) Ry(theta) Rx(phi),  psi = heading of P'(s) + yaw offset

Offsets (yaw look-around, pitch/roll from suspension or hand motion, heave/bobbing) are sums of
sines multiplied by the normalised speed m(t) = s'(t)/v_ref, so they vanish while at rest.
"""
from dataclasses import dataclass, field
import logging

import numpy as np
from scipy.interpolate import BSpline

log = logging.getLogger(__name__)


class Sines:
    """g(t) = sum_i A_i sin(w_i t + phi_i) with exact derivatives."""

    def __init__(self, amps, freqs_hz, phases):
        self.A = np.asarray(amps, float)
        self.w = 2.0 * np.pi * np.asarray(freqs_hz, float)
        self.phi = np.asarray(phases, float)

    def __call__(self, t):
        arg = np.multiply.outer(t, self.w) + self.phi
        s, c = np.sin(arg), np.cos(arg)
        return s @ self.A, c @ (self.A * self.w), -(s @ (self.A * self.w * self.w))

    @staticmethod
    def random(rng, amp_range, freq_range, n):
        return Sines(rng.uniform(*amp_range, n) * rng.choice([-1.0, 1.0], n),
                     rng.uniform(*freq_range, n), rng.uniform(0.0, 2.0 * np.pi, n))

    @staticmethod
    def zero():
        return Sines([], [], [])


class SpeedProfile:
    """Path-parameter speed s'(t) as a cubic B-spline with non-negative coefficients.

    Coefficients of basis functions whose support starts before t_rest are v0 (zero: a rest), so
    s'(t) = 0 exactly for t <= t_rest (the rest period), or s'(t) = v0 with s''(0) = 0 for t <= 0
    on a moving start (t_rest = 0, v0 > 0), and s' >= 0 everywhere (convex-hull property).
    """

    def __init__(self, speeds, dt_knot, t_rest, v0=0.0):
        k = 3
        if v0 > 0.0 and t_rest > 0.0:
            raise ValueError("a moving start (initial speed > 0) has no rest: use t_rest=0")
        # basis j is non-zero before t_rest iff t_j < t_rest iff j < n_zero; the base interval
        # [t_3, t_n] must start at or before t = 0
        n_zero = max(6, 3 + int(np.ceil(t_rest / dt_knot)))
        coef = np.concatenate([np.full(n_zero, float(v0)), np.asarray(speeds, float)])
        n = coef.size
        knots = t_rest + dt_knot * (np.arange(n + k + 1) - n_zero)
        self.t_rest = float(t_rest)
        self.v0 = float(v0)
        self.n_lead = n_zero
        self.speed = BSpline(knots, coef, k, extrapolate=False)
        self.t_min = knots[k]
        self.t_max = knots[n]
        self._rebuild()

    def _rebuild(self):
        self.pos = self.speed.antiderivative()
        self.acc = self.speed.derivative()
        self.jerk = self.acc.derivative()
        self.s0 = float(self.pos(0.0)) if self.v0 > 0.0 else 0.0   # s(0) = 0

    def scale(self, factor):
        """Scale the speed after the start (the initial speed v0 stays)."""
        c = self.speed.c.copy()
        c[self.n_lead:] *= factor
        self.speed = BSpline(self.speed.t, c, self.speed.k, extrapolate=False)
        self._rebuild()

    def scale_to(self, s_target, t_end):
        """Scale the speed after the start so that s(t_end) = s_target (s is linear in the factor)."""
        s1 = float(self(np.array([t_end]))[0][0])
        c = self.speed.c.copy()
        self.scale(0.0)
        s_lead = float(self(np.array([t_end]))[0][0])
        self.speed = BSpline(self.speed.t, c, self.speed.k, extrapolate=False)
        self._rebuild()
        self.scale((s_target - s_lead) / (s1 - s_lead))

    def __call__(self, t):
        t = np.asarray(t, float)
        if np.any(t < self.t_min) or np.any(t > self.t_max):
            raise ValueError(f"time outside the trajectory span [{self.t_min:.3f}, {self.t_max:.3f}] s")
        s, sd, sdd, sddd = self.pos(t), self.speed(t), self.acc(t), self.jerk(t)
        if self.v0 > 0.0:
            return s - self.s0, np.maximum(sd, 0.0), sdd, sddd
        before = t <= self.t_rest  # exact rest; the spline is zero there up to round-off
        s = np.where(before, 0.0, s)
        sd = np.where(before, 0.0, np.maximum(sd, 0.0))
        sdd = np.where(before, 0.0, sdd)
        sddd = np.where(before, 0.0, sddd)
        return s, sd, sdd, sddd


class StraightPath:
    """P(s) = [x0 + s, y0 + sum A sin(2 pi s / L + phi)] (s ~ arc length)."""

    closed = False

    def __init__(self, x0, y0, amps, lengths, phases):
        self.x0, self.y0 = float(x0), float(y0)
        self.A = np.asarray(amps, float)
        self.k = 2.0 * np.pi / np.asarray(lengths, float)
        self.phi = np.asarray(phases, float)
        self.perimeter = np.inf

    def __call__(self, s):
        arg = np.multiply.outer(s, self.k) + self.phi
        sn, cs = np.sin(arg), np.cos(arg)
        P = np.stack([self.x0 + s, self.y0 + sn @ self.A], -1)
        P1 = np.stack([np.ones_like(s), cs @ (self.A * self.k)], -1)
        P2 = np.stack([np.zeros_like(s), -(sn @ (self.A * self.k ** 2))], -1)
        return P, P1, P2


class LoopPath:
    """Closed loop P(theta) = c + [a cos theta, b sin theta] + small radial harmonics, theta = 2 pi s / perimeter.

    s is an approximate arc length (Ramanujan perimeter); s = k * perimeter closes the loop exactly.
    """

    closed = True

    def __init__(self, cx, cy, a, b, harm_amp=(), harm_n=(), harm_phase=()):
        self.c = np.array([cx, cy], float)
        self.a, self.b = float(a), float(b)
        self.hA = np.asarray(harm_amp, float)
        self.hn = np.asarray(harm_n, float)
        self.hphi = np.asarray(harm_phase, float)
        h = ((a - b) / (a + b)) ** 2
        self.perimeter = np.pi * (a + b) * (1.0 + 3.0 * h / (10.0 + np.sqrt(4.0 - 3.0 * h)))
        self.w = 2.0 * np.pi / self.perimeter

    def __call__(self, s):
        th = self.w * s
        arg = np.multiply.outer(th, self.hn) + self.hphi
        f = 1.0 + np.sin(arg) @ self.hA  # radial scale factor
        f1 = np.cos(arg) @ (self.hA * self.hn)
        f2 = -(np.sin(arg) @ (self.hA * self.hn ** 2))
        ct, st = np.cos(th), np.sin(th)
        ex, ey = self.a * ct, self.b * st
        ex1, ey1 = -self.a * st, self.b * ct
        ex2, ey2 = -self.a * ct, -self.b * st
        x, y = f * ex, f * ey
        x1, y1 = f1 * ex + f * ex1, f1 * ey + f * ey1
        x2, y2 = f2 * ex + 2 * f1 * ex1 + f * ex2, f2 * ey + 2 * f1 * ey1 + f * ey2
        w = self.w
        P = np.stack([self.c[0] + x, self.c[1] + y], -1)
        P1 = np.stack([x1, y1], -1) * w
        P2 = np.stack([x2, y2], -1) * (w * w)
        return P, P1, P2


def euler_zyx_matrix(yaw, pitch, roll):
    """R = Rz(yaw) Ry(pitch) Rx(roll), vectorised -> (N, 3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def body_rate_zyx(pitch, roll, dyaw, dpitch, droll):
    """Body angular velocity of R = Rz(yaw) Ry(pitch) Rx(roll): R^T dR/dt = [w]x."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    wx = droll - dyaw * sp
    wy = dpitch * cr + dyaw * sr * cp
    wz = dyaw * cr * cp - dpitch * sr
    return np.stack([wx, wy, wz], -1)


@dataclass
class MotionState:
    """Body (IMU) motion at times t: world pose, derivatives, body angular velocity."""

    t: np.ndarray
    p: np.ndarray       # (N, 3) world position
    v: np.ndarray       # (N, 3) world velocity
    a: np.ndarray       # (N, 3) world acceleration
    R: np.ndarray       # (N, 3, 3) body -> world
    omega: np.ndarray   # (N, 3) body angular velocity (rad/s)


@dataclass
class Motion:
    """Analytic body trajectory; `evaluate(t)` gives exact pose and derivatives."""

    kind: str
    path: object
    speed: SpeedProfile
    v_ref: float
    z0: float
    yaw_off: Sines = field(default_factory=Sines.zero)
    pitch_off: Sines = field(default_factory=Sines.zero)
    roll_off: Sines = field(default_factory=Sines.zero)
    heave: Sines = field(default_factory=Sines.zero)
    pitch0: float = 0.0
    roll0: float = 0.0

    def evaluate(self, t) -> MotionState:
        t = np.atleast_1d(np.asarray(t, float))
        s, sd, sdd, sddd = self.speed(t)
        P, P1, P2 = self.path(s)
        # motion factor m(t) = s'/v_ref (zero at rest) and its derivatives
        m, m1, m2 = sd / self.v_ref, sdd / self.v_ref, sddd / self.v_ref

        def modulated(g):
            g0, g1, g2 = g(t)
            return m * g0, m1 * g0 + m * g1, m2 * g0 + 2.0 * m1 * g1 + m * g2

        # heading of the path tangent and its time derivative psi' = kappa(s) s'
        n2 = P1[:, 0] ** 2 + P1[:, 1] ** 2
        heading = np.arctan2(P1[:, 1], P1[:, 0])
        dheading = (P1[:, 0] * P2[:, 1] - P1[:, 1] * P2[:, 0]) / n2 * sd
        y0, y1, _ = modulated(self.yaw_off)
        p0, p1, _ = modulated(self.pitch_off)
        r0, r1, _ = modulated(self.roll_off)
        z0, z1, z2 = modulated(self.heave)
        yaw, dyaw = heading + y0, dheading + y1
        pitch, dpitch = self.pitch0 + p0, p1
        roll, droll = self.roll0 + r0, r1

        pos = np.column_stack([P, self.z0 + z0])
        vel = np.column_stack([P1 * sd[:, None], z1])
        acc = np.column_stack([P2 * (sd * sd)[:, None] + P1 * sdd[:, None], z2])
        R = euler_zyx_matrix(yaw, pitch, roll)
        omega = body_rate_zyx(pitch, roll, dyaw, dpitch, droll)
        return MotionState(t, pos, vel, acc, R, omega)

    def path_length(self, t_end, n=4000) -> float:
        ts = np.linspace(self.speed.t_rest, t_end, n) if t_end > self.speed.t_rest else np.array([0.0])
        st = self.evaluate(ts)
        return float(np.sum(np.linalg.norm(np.diff(st.p, axis=0), axis=1)))


def _speeds(rng, n, lo, hi, step):
    v = np.empty(n)
    v[0] = rng.uniform(lo, hi)
    for i in range(1, n):
        v[i] = np.clip(v[i - 1] + rng.uniform(-step, step), lo, hi)
    return v


VEHICLE_HEIGHT = 1.6   # IMU height above ground (m)
HANDHELD_HEIGHT = 1.3


def _curve_at_start(path):
    """Phase the lateral harmonics of a StraightPath so their curvatures add up at s = 0 (a moving
    start enters a bend): y''(0) = -sum |A_i| k_i^2."""
    path.phi = np.where(path.A >= 0.0, 0.5 * np.pi, -0.5 * np.pi)


def make_trajectory(scene: str, rng: np.random.Generator, duration: float, t_rest: float = 2.0,
                    initial_speed: float = 0.0) -> Motion:
    """The motion of a scene: vehicle for street/campus/tunnel, hand-held walking for indoor.

    initial_speed > 0 (with t_rest = 0) starts moving at that speed along a bend of the path; the
    speed then wanders from there like the scene's usual speed profile.
    """
    if scene == "indoor":
        dt_knot, lo, hi, step = 1.0, 1.0, 1.4, 0.2
    else:
        dt_knot, lo, hi, step = 1.2, 3.0, 8.0, 1.5
        if scene == "campus":
            hi = 7.0
    v0 = float(initial_speed)
    if not 0.0 <= v0 <= 15.0:
        raise ValueError(f"initial_speed {v0} m/s: use 0..15 m/s")
    n = int(np.ceil((duration - t_rest) / dt_knot)) + 6
    if v0 > 0.0:
        lo, hi = min(lo, v0), max(hi, v0)
    speeds = _speeds(rng, n, lo, hi, step)
    if v0 > 0.0:
        speeds[0] = v0
    prof = SpeedProfile(speeds, dt_knot, t_rest, v0)
    if prof.t_max < duration:
        raise RuntimeError("speed profile does not cover the duration")  # cannot happen with n above

    if scene in ("street", "tunnel"):
        if scene == "street":
            path = StraightPath(0.0, rng.uniform(-2.0, 2.0), rng.uniform(0.4, 0.9, 2) * rng.choice([-1, 1], 2),
                                rng.uniform(45.0, 90.0, 2), rng.uniform(0, 2 * np.pi, 2))
        else:
            path = StraightPath(0.0, 0.0, [rng.uniform(0.15, 0.35)], [rng.uniform(80.0, 120.0)],
                                [rng.uniform(0, 2 * np.pi)])
        if v0 > 0.0:
            _curve_at_start(path)
        traj = Motion("vehicle", path, prof, v_ref=hi, z0=VEHICLE_HEIGHT,
                          pitch_off=Sines.random(rng, (0.002, 0.008), (0.8, 2.0), 2),
                          roll_off=Sines.random(rng, (0.003, 0.012), (0.7, 1.8), 2),
                          heave=Sines.random(rng, (0.002, 0.006), (1.0, 2.5), 2),
                          pitch0=rng.uniform(-0.01, 0.01), roll0=rng.uniform(-0.01, 0.01))
    elif scene == "campus":
        path = LoopPath(0.0, 0.0, 30.0, 20.0, harm_amp=[rng.uniform(0.01, 0.03)], harm_n=[3.0],
                        harm_phase=[rng.uniform(0, 2 * np.pi)])
        traj = Motion("vehicle", path, prof, v_ref=hi, z0=VEHICLE_HEIGHT,
                          pitch_off=Sines.random(rng, (0.002, 0.008), (0.8, 2.0), 2),
                          roll_off=Sines.random(rng, (0.003, 0.012), (0.7, 1.8), 2),
                          heave=Sines.random(rng, (0.002, 0.006), (1.0, 2.5), 2),
                          pitch0=rng.uniform(-0.01, 0.01), roll0=rng.uniform(-0.01, 0.01))
    elif scene == "indoor":
        path = LoopPath(0.0, 0.0, 9.0, 5.0, harm_amp=[rng.uniform(0.02, 0.05)], harm_n=[2.0],
                        harm_phase=[rng.uniform(0, 2 * np.pi)])
        step_hz = rng.uniform(1.7, 2.0)
        traj = Motion("handheld", path, prof, v_ref=1.2, z0=HANDHELD_HEIGHT,
                          yaw_off=Sines.random(rng, (0.15, 0.3), (0.1, 0.35), 2),
                          pitch_off=Sines([rng.uniform(0.02, 0.04), rng.uniform(0.05, 0.1)],
                                          [step_hz, rng.uniform(0.1, 0.3)], rng.uniform(0, 2 * np.pi, 2)),
                          roll_off=Sines([rng.uniform(0.02, 0.04), rng.uniform(0.02, 0.06)],
                                         [step_hz / 2.0, rng.uniform(0.1, 0.3)], rng.uniform(0, 2 * np.pi, 2)),
                          heave=Sines([rng.uniform(0.015, 0.025)], [step_hz], [rng.uniform(0, 2 * np.pi)]),
                          pitch0=rng.uniform(-0.05, 0.05), roll0=rng.uniform(-0.03, 0.03))
    else:
        raise ValueError(f"unknown scene {scene!r}")
    if v0 > 0.0:   # s is not exactly arc length: start at v0 metres per second, not path units
        g = float(np.linalg.norm(traj.path(np.array([0.0]))[1][0]))
        speeds[0] = v0 / g
        traj.speed = prof = SpeedProfile(speeds, dt_knot, t_rest, v0 / g)
        a0 = np.linalg.norm(traj.evaluate(np.array([0.0])).a[0, :2])
        if a0 > 5.0:
            log.warning("%s: starting at %.1f m/s on this path means %.1f m/s^2 of lateral acceleration", scene, v0, a0)
    if scene == "campus":
        # close the loop: scale the speed so that the path parameter at the end is k perimeters
        s_end = float(prof(np.array([duration]))[0][0])
        k = round(s_end / path.perimeter)
        if k >= 1:
            prof.scale_to(k * path.perimeter, duration)
        else:
            log.info("campus: %.1f s is too short for a closed loop (%.0f of %.0f m)", duration, s_end,
                     path.perimeter)
    return traj
