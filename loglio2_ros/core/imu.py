"""IMU processing of paper §VI-A / Fig. 3 (from FAST-LIO2 [11]): static initialisation, forward propagation
of the state of eq. (21) and its covariance, and backward undistortion of a scan to its end time.
Over 600 lines: the propagation and undistortion share one motion model, and their numba kernels are written
out element by element (compile time), so the three stages stay in one module.

Conventions (see `ieskf` for the error-state order p, theta, v, b_g, b_a, g and the right perturbation):

- World = `camera_init`, gravity-aligned: g = (0, 0, -9.81) and the initial R rotates the measured specific
  force onto +z (roll and pitch from gravity, yaw 0 -- the smallest such rotation).
- Discrete step over dt with inputs (omega_m, a_m) (midpoint: the IMU measurement interpolated at the
  middle of the step, i.e. the head/tail average for a full IMU interval; the step after the newest
  sample extrapolates the last interval's slope)::

      w = omega_m - b_g,  a = a_m * acc_scale - b_a
      R'  = R Exp(w dt)
      a_w = R Exp(w dt/2) a + g                     (world acceleration at mid-step)
      p'  = p + v dt + a_w dt^2 / 2,   v' = v + a_w dt

  This is FAST-LIO's ``x [+] f(x, u) dt`` with a second-order position/velocity term, and it is exactly
  the motion model `undistort` uses inside a step, so the undistortion poses and the propagated state agree.
- Covariance: P <- F P F^T + G Q G^T, F = d(x')/d(x) on the manifold, G = dt F_w (the FAST-LIO2 noise
  input w = (n_g, n_a, n_bg, n_ba), entering as omega_m - n_g, a_m - n_a and random walks on the biases),
  Q = diag(gyr_cov I, acc_cov I, b_gyr_cov I, b_acc_cov I) as in the reference yaml files.
- Gaps: a step more than `max_gap` from its latest IMU sample is propagated with that sample held, split into
  sub-steps of at most `max_gap`, with Q scaled by `gap_noise_scale` (P grows with the missing time).
"""
import logging
import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
from numba import njit

from loglio2_ros.core import so3
from loglio2_ros.core.ieskf import DIM, GRAVITY, State
from loglio2_ros.core.measurements import ImuSamples

log = logging.getLogger(__name__)


_MAX_GAP_SUBSTEPS = 2000


class ImuError(ValueError):
    """Raised when the IMU data cannot support the requested operation (e.g. no sample at all)."""


def process_noise(gyr_cov: float, acc_cov: float, b_gyr_cov: float, b_acc_cov: float) -> np.ndarray:
    """Q (12, 12) = diag(gyr_cov I, acc_cov I, b_gyr_cov I, b_acc_cov I), noise order (n_g, n_a, n_bg, n_ba)."""
    return np.diag(np.repeat([gyr_cov, acc_cov, b_gyr_cov, b_acc_cov], 3).astype(np.float64))


def initial_covariance(static: bool = True) -> np.ndarray:
    """Initial P (18, 18), diagonal.

    The world frame is *defined* by the initial pose, so p and theta get 1e-4 (1 cm, 0.6 deg std: gauge plus
    gravity-alignment error); v keeps FAST-LIO's 1 (m/s)^2 even for a static-looking batch, because driving at
    constant velocity looks exactly like rest to an IMU; b_g 1e-4, b_a 1e-3, g 1e-5 as in FAST-LIO. A non-static
    start raises theta to 1e-2 and b_g to 1e-3 (the biases and tilt from a moving batch are poor).
    """
    d = np.ones(DIM)
    d[0:3] = 1e-4
    d[3:6] = 1e-4 if static else 1e-2
    d[9:12] = 1e-4 if static else 1e-3
    d[12:15] = 1e-3
    d[15:18] = 1e-5
    return np.diag(d)


# ---------------------------------------------------------------------------------------------------------
# static initialisation

@dataclass
class InitResult:
    """Outcome of the static initialisation (all values finite)."""

    state: State
    P: np.ndarray
    acc_scale: float  # multiply raw accelerometer samples by this to get m/s^2
    acc_in_g: bool  # |mean acc| ~ 1: the IMU reports in g
    static: bool  # passed the motion check
    mean_acc_norm: float  # raw units
    gyro_std: float  # rad/s, largest axis
    acc_std: float  # m/s^2 (scaled), largest axis
    n_samples: int
    n_dropped: int  # non-finite samples ignored
    R0: np.ndarray  # initial orientation (world <- IMU)
    last_sample: Optional[Tuple[float, np.ndarray, np.ndarray]]  # newest sample, raw units


def _rotation_between(a, b):
    """Smallest rotation R with R a/|a| = b/|b|."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    c = float(np.dot(a, b))
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # opposite: rotate by pi about any axis perpendicular to a
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return so3.exp(np.pi * perp / np.linalg.norm(perp))
    return so3.exp(axis / s * math.atan2(s, c))


def static_initialize(imu: ImuSamples, gravity: float = GRAVITY, gyro_std_max: float = 0.05,
                      acc_std_max: float = 0.5, gyro_mean_max: float = 0.2) -> InitResult:
    """Static initialisation from a batch of IMU samples (FAST-LIO2 `IMU_init`, plus a motion check).

    - acc_scale = gravity / |mean acc| (handles IMUs reporting in g and small scale errors). If the batch
      is not static the mean is polluted by motion, so the scale snaps to the nominal unit (1 for m/s^2,
      gravity for g) when |mean acc| is recognisably one of them.
    - gravity: g = (0, 0, -gravity); R0 the smallest rotation of the mean specific force onto +z.
    - b_g = mean(gyro) unless |mean(gyro)| > gyro_mean_max (then it is rotation, not bias: b_g = 0).
    - motion check: per-axis std of gyro > gyro_std_max (rad/s) or of the scaled acc > acc_std_max (m/s^2),
      or |mean gyro| > gyro_mean_max -> warning "IMU not at rest during initialisation"; initialises anyway.
    """
    t = np.asarray(imu.t, dtype=np.float64).reshape(-1)
    gyro = np.asarray(imu.gyro, dtype=np.float64).reshape(-1, 3)
    acc = np.asarray(imu.acc, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(t) & np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1)
    n_dropped = int(t.shape[0] - np.count_nonzero(ok))
    t, gyro, acc = t[ok], gyro[ok], acc[ok]
    n = int(t.shape[0])
    if n == 0:
        raise ImuError("static initialisation needs at least one finite IMU sample")
    mean_acc = acc.mean(axis=0)
    mean_gyro = gyro.mean(axis=0)
    norm = float(np.linalg.norm(mean_acc))
    if norm < 1e-3 or not np.isfinite(norm):
        log.warning("IMU initialisation: mean acceleration is ~0 (%.3g); assuming m/s^2 and gravity along -z",
                    norm)
        mean_acc_dir = np.array([0.0, 0.0, 1.0])
        scale_raw = 1.0
    else:
        mean_acc_dir = mean_acc / norm
        scale_raw = gravity / norm
    acc_in_g = 0.5 < norm < 1.5
    gyro_std = float(gyro.std(axis=0).max()) if n > 1 else 0.0
    acc_std = float((acc * scale_raw).std(axis=0).max()) if n > 1 else 0.0
    gyro_mean = float(np.linalg.norm(mean_gyro))
    static = gyro_std <= gyro_std_max and acc_std <= acc_std_max and gyro_mean <= gyro_mean_max
    acc_scale = scale_raw
    if not static:
        log.warning("IMU not at rest during initialisation (gyro std %.3f rad/s, acc std %.3f m/s^2, "
                    "|mean gyro| %.3f rad/s): initialising anyway", gyro_std, acc_std, gyro_mean)
        if acc_in_g:
            acc_scale = gravity
        elif 0.9 * gravity < norm < 1.1 * gravity:
            acc_scale = 1.0
    if not (0.5 < norm < 1.5 or 0.5 * gravity < norm < 1.5 * gravity):
        log.warning("IMU initialisation: |mean acc| = %.3f is neither ~1 g nor ~%.2f m/s^2; scale %.4f used",
                    norm, gravity, acc_scale)
    bg = mean_gyro.copy() if gyro_mean <= gyro_mean_max else np.zeros(3)
    R0 = _rotation_between(mean_acc_dir, np.array([0.0, 0.0, 1.0]))
    state = State(R=R0, bg=bg, g=np.array([0.0, 0.0, -gravity]))
    P = initial_covariance(static=static)
    last = (float(t[-1]), gyro[-1].copy(), acc[-1].copy())
    log.info("IMU initialised from %d samples: |acc| %.4f (%s), scale %.5f, b_g %s, static %s",
             n, norm, "g" if acc_in_g else "m/s^2", acc_scale, np.array2string(bg, precision=4), static)
    return InitResult(state=state, P=P, acc_scale=float(acc_scale), acc_in_g=bool(acc_in_g), static=bool(static),
                      mean_acc_norm=norm, gyro_std=gyro_std, acc_std=acc_std, n_samples=n, n_dropped=n_dropped,
                      R0=R0, last_sample=last)


class ImuInitializer:
    """Accumulates IMU batches until `min_samples` finite samples are there, then `initialise()`.

    >>> init = ImuInitializer(min_samples=20)
    >>> init.add(batch)            # returns init.ready
    >>> state, P, acc_scale = init.initialise()   # details in init.result; init.last_sample to carry
    """

    def __init__(self, min_samples: int = 20, gravity: float = GRAVITY, gyro_std_max: float = 0.05,
                 acc_std_max: float = 0.5, gyro_mean_max: float = 0.2):
        if min_samples < 1:
            raise ValueError("min_samples must be >= 1")
        self.min_samples = int(min_samples)
        self._kw = dict(gravity=gravity, gyro_std_max=gyro_std_max, acc_std_max=acc_std_max,
                        gyro_mean_max=gyro_mean_max)
        self.reset()

    def reset(self) -> None:
        self._t, self._g, self._a = [], [], []
        self._n_finite = 0
        self.result: Optional[InitResult] = None

    @property
    def n(self) -> int:
        return self._n_finite

    @property
    def ready(self) -> bool:
        return self._n_finite >= self.min_samples

    @property
    def last_sample(self):
        return None if self.result is None else self.result.last_sample

    def add(self, imu: ImuSamples) -> bool:
        if len(imu):
            t = np.asarray(imu.t, dtype=np.float64).reshape(-1)
            g = np.asarray(imu.gyro, dtype=np.float64).reshape(-1, 3)
            a = np.asarray(imu.acc, dtype=np.float64).reshape(-1, 3)
            self._t.append(t)
            self._g.append(g)
            self._a.append(a)
            self._n_finite += int(np.count_nonzero(np.isfinite(t) & np.isfinite(g).all(1) & np.isfinite(a).all(1)))
        return self.ready

    def add_sample(self, t: float, gyro, acc) -> bool:
        return self.add(ImuSamples(np.array([t], dtype=np.float64), np.asarray(gyro, dtype=np.float64).reshape(1, 3),
                                   np.asarray(acc, dtype=np.float64).reshape(1, 3)))

    def initialise(self):
        """-> (state, P, acc_scale). Raises ImuError before `ready`."""
        if not self.ready:
            raise ImuError(f"IMU initialisation needs {self.min_samples} samples, has {self._n_finite}")
        imu = ImuSamples(np.concatenate(self._t), np.concatenate(self._g), np.concatenate(self._a))
        self.result = static_initialize(imu, **self._kw)
        return self.result.state.copy(), self.result.P.copy(), self.result.acc_scale

    initialize = initialise


# ---------------------------------------------------------------------------------------------------------
# propagation kernels

# The kernels below are written with explicit element loops instead of `@` (a BLAS call per product and
# layout), array expressions and slice assignments: the same formulas at a fraction of the JIT compile time.

@njit(cache=True, nogil=True)
def _mm3(A, B):
    """A @ B of two 3x3 matrices."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True, nogil=True)
def _scaled(w, s):
    """w * s as a new contiguous 3-vector (the argument type so3 kernels are compiled for)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = w[i] * s
    return out


@njit(cache=True, nogil=True)
def _sub3(a, b):
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i] - b[i]
    return out


@njit(cache=True, nogil=True)
def imu_step(R, p, v, bg, ba, g, wm, am, dt):
    """One discrete step (module docstring). am is already scaled to m/s^2. -> (R', p', v', a_w, w)."""
    w = _sub3(wm, bg)
    a = _sub3(am, ba)
    Rh = _mm3(R, so3.exp(_scaled(w, 0.5 * dt)))
    R1 = _mm3(R, so3.exp(_scaled(w, dt)))
    aw = np.empty(3)
    p1 = np.empty(3)
    v1 = np.empty(3)
    for i in range(3):
        aw[i] = Rh[i, 0] * a[0] + Rh[i, 1] * a[1] + Rh[i, 2] * a[2] + g[i]  # R Exp(w dt/2) a + g
        p1[i] = p[i] + v[i] * dt + 0.5 * aw[i] * dt * dt
        v1[i] = v[i] + aw[i] * dt
    return R1, p1, v1, aw, w


@njit(cache=True, nogil=True)
def step_jacobians(R, bg, ba, wm, am, dt):
    """F (18,18) = d x'/d x and G (18,12) = d x'/d w (w = n_g, n_a, n_bg, n_ba) of `imu_step`.

    Rows 9..17 of F are the identity (biases and gravity are constant over a step); `_propagate_nb` uses that.
    """
    w = _sub3(wm, bg)
    a = _sub3(am, ba)
    Eh = so3.exp(_scaled(w, 0.5 * dt))
    Rh = _mm3(R, Eh)
    Jr = so3.right_jacobian(_scaled(w, dt))
    Jh = so3.right_jacobian(_scaled(w, 0.5 * dt))
    Er = so3.exp(_scaled(w, -dt))
    ea = np.empty(3)
    for i in range(3):
        ea[i] = Eh[i, 0] * a[0] + Eh[i, 1] * a[1] + Eh[i, 2] * a[2]
    R_ea = _mm3(R, so3.skew(ea))  # d a_w / d theta = -R [Exp(w dt/2) a]x
    d_bg = _mm3(_mm3(Rh, so3.skew(a)), Jh)  # d a_w / d b_g = R Exp(w dt/2) [a]x J_r(w dt/2) dt/2
    hd = 0.5 * dt
    h2 = 0.5 * dt * dt
    F = np.zeros((18, 18))
    for i in range(18):
        F[i, i] = 1.0
    G = np.zeros((18, 12))
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            dth = -R_ea[i, j]
            dbg = d_bg[i, j] * hd
            # rotation
            F[3 + i, 3 + j] = Er[i, j]
            F[3 + i, 9 + j] = -Jr[i, j] * dt
            # position
            F[0 + i, 6 + j] = e * dt
            F[0 + i, 3 + j] = dth * h2
            F[0 + i, 9 + j] = dbg * h2
            F[0 + i, 12 + j] = -Rh[i, j] * h2
            F[0 + i, 15 + j] = e * h2
            # velocity
            F[6 + i, 3 + j] = dth * dt
            F[6 + i, 9 + j] = dbg * dt
            F[6 + i, 12 + j] = -Rh[i, j] * dt
            F[6 + i, 15 + j] = e * dt
            # noise: n_g like b_g, n_a like b_a, bias random walks
            G[3 + i, 0 + j] = -Jr[i, j] * dt
            G[0 + i, 0 + j] = dbg * h2
            G[6 + i, 0 + j] = dbg * dt
            G[0 + i, 3 + j] = -Rh[i, j] * h2
            G[6 + i, 3 + j] = -Rh[i, j] * dt
            G[9 + i, 6 + j] = e * dt
            G[12 + i, 9 + j] = e * dt
    return F, G


@njit(cache=True, nogil=True)
def _propagate_nb(R, p, v, bg, ba, g, P, dts, ws, accs, qscale, qdiag):
    n = dts.shape[0]
    Rs = np.empty((n + 1, 3, 3))
    ps = np.empty((n + 1, 3))
    vs = np.empty((n + 1, 3))
    aws = np.zeros((n + 1, 3))
    oms = np.zeros((n + 1, 3))
    for i in range(3):
        ps[0, i] = p[i]
        vs[0, i] = v[i]
        for j in range(3):
            Rs[0, i, j] = R[i, j]
    Pk = P.copy()
    FP = np.empty((18, 18))
    gq = np.empty(12)
    for k in range(n):
        F, G = step_jacobians(R, bg, ba, ws[k], accs[k], dts[k])
        R, p, v, aw, om = imu_step(R, p, v, bg, ba, g, ws[k], accs[k], dts[k])
        # P <- F P F^T + G diag(Q_jj qscale_k) G^T; rows 9..17 of F are the identity, so F P needs rows 0..8
        # only and (F P) F^T columns 9..17 are copies (the zero / unit terms skipped add exactly nothing)
        for i in range(9):
            for j in range(18):
                s = 0.0
                for m in range(18):
                    s += F[i, m] * Pk[m, j]
                FP[i, j] = s
        for i in range(9, 18):
            for j in range(18):
                FP[i, j] = Pk[i, j]
        for m in range(12):
            gq[m] = qdiag[m] * qscale[k]
        for i in range(18):
            for j in range(18):
                if j < 9:
                    s = 0.0
                    for m in range(18):
                        s += FP[i, m] * F[j, m]
                else:
                    s = FP[i, j]
                for m in range(12):
                    s += G[i, m] * gq[m] * G[j, m]
                Pk[i, j] = s
        for i in range(3):
            aws[k, i] = aw[i]
            oms[k, i] = om[i]
            ps[k + 1, i] = p[i]
            vs[k + 1, i] = v[i]
            for j in range(3):
                Rs[k + 1, i, j] = R[i, j]
    if n > 0:
        for i in range(3):
            aws[n, i] = aws[n - 1, i]
            oms[n, i] = oms[n - 1, i]
    Ps = np.empty((18, 18))
    for i in range(18):  # 0.5 (P + P^T)
        for j in range(18):
            Ps[i, j] = 0.5 * (Pk[i, j] + Pk[j, i])
    return Rs, ps, vs, aws, oms, Ps


@dataclass
class ImuTrajectory:
    """Poses at the propagation nodes (start, IMU stamps, gap sub-steps, end), for undistortion.

    t (K,) absolute seconds, ascending, t[0] = t_start, t[-1] = t_end; R (K,3,3), p (K,3), v (K,3) the
    propagated state at t[k]; acc_world (K,3) and omega (K,3, bias-corrected, body frame) the constant
    rates of the step [t[k], t[k+1]] (the last entry repeats the last step's, for extrapolation).
    info: gap_s (longest time without IMU sample among steps over max_gap, 0 if none), n_gaps, n_steps,
    n_used, n_stale (samples at or before t_start that were not needed), n_future (after t_end, ignored),
    n_dropped (non-finite or non-increasing stamps). last_sample: newest sample <= t_end, raw units.
    """

    t: np.ndarray
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    acc_world: np.ndarray
    omega: np.ndarray
    info: dict = field(default_factory=dict)
    last_sample: Optional[Tuple[float, np.ndarray, np.ndarray]] = None

    @property
    def gap_s(self) -> float:
        return float(self.info.get("gap_s", 0.0))

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _as_q_diag(Q):
    Q = np.asarray(Q, dtype=np.float64)
    if Q.shape == (12, 12):
        if np.count_nonzero(Q - np.diag(np.diag(Q))):
            raise ValueError("Q must be diagonal (noise order n_g, n_a, n_bg, n_ba)")
        return np.ascontiguousarray(np.diag(Q))
    if Q.shape == (12,):
        return np.ascontiguousarray(Q)
    raise ValueError(f"Q must be (12,) or (12, 12), got {Q.shape}")


def propagate(state: State, P: np.ndarray, imu: ImuSamples, t_start: float, t_end: float, Q, acc_scale: float,
              last_sample=None, max_gap: float = 0.05, gap_noise_scale: float = 100.0):
    """Forward propagation of (state, P) from t_start (the previous scan end) to t_end.

    Steps are [t_start, s_1], [s_1, s_2], ..., [s_n, t_end] over the samples s_i in (t_start, t_end]; each
    uses the measurement interpolated at its middle (head/tail average for whole intervals); the head of the
    first step is `last_sample` (t, gyro, acc raw; the newest sample of the previous batch) or the newest
    sample <= t_start in `imu`; the final partial step [s_n, t_end] extrapolates the last interval linearly
    (FAST-LIO holds the last average, a first-order error). Raw acc is multiplied by `acc_scale`.
    Gaps: see the module docstring. Returns (state at t_end, P at t_end, ImuTrajectory).
    Raises ImuError when there is no IMU sample at all, ValueError on t_end < t_start.
    """
    t_start = float(t_start)
    t_end = float(t_end)
    if not (np.isfinite(t_start) and np.isfinite(t_end)):
        raise ValueError("t_start and t_end must be finite")
    if t_end < t_start:
        raise ValueError(f"t_end ({t_end:.6f}) is before t_start ({t_start:.6f})")
    if max_gap <= 0:
        raise ValueError("max_gap must be > 0")
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (DIM, DIM):
        raise ValueError(f"P must be {DIM}x{DIM}, got {P.shape}")
    qdiag = _as_q_diag(Q)

    t = np.asarray(imu.t, dtype=np.float64).reshape(-1)
    gy = np.asarray(imu.gyro, dtype=np.float64).reshape(-1, 3)
    ac = np.asarray(imu.acc, dtype=np.float64).reshape(-1, 3)
    from_batch = np.ones(t.shape[0], dtype=np.bool_)
    if last_sample is not None:
        lt, lg, la = last_sample
        t = np.concatenate([[float(lt)], t])
        gy = np.concatenate([np.asarray(lg, dtype=np.float64).reshape(1, 3), gy])
        ac = np.concatenate([np.asarray(la, dtype=np.float64).reshape(1, 3), ac])
        from_batch = np.r_[False, from_batch]
    n_in = t.shape[0]
    ok = np.isfinite(t) & np.isfinite(gy).all(axis=1) & np.isfinite(ac).all(axis=1)
    t, gy, ac, from_batch = t[ok], gy[ok], ac[ok], from_batch[ok]
    if t.shape[0] > 1:  # stable sort (the carried sample first on equal stamps), keep strictly increasing
        order = np.argsort(t, kind="stable")
        t, gy, ac, from_batch = t[order], gy[order], ac[order], from_batch[order]
        keep = np.r_[True, np.diff(t) > 0]
        t, gy, ac, from_batch = t[keep], gy[keep], ac[keep], from_batch[keep]
    n_dropped = n_in - t.shape[0]
    n_future = int(np.count_nonzero(t > t_end))
    if t.shape[0] - n_future == 0:
        raise ImuError(f"no IMU sample at or before {t_end:.6f}: cannot propagate")
    idx_in = np.nonzero((t > t_start) & (t <= t_end))[0]
    before = np.nonzero(t <= t_start)[0]
    has_head = before.shape[0] > 0
    if has_head:
        head = before[-1]
        n_stale = int(np.count_nonzero(from_batch[before])) - int(from_batch[head])
        sel = np.r_[head, idx_in]
    else:
        n_stale = 0
        sel = idx_in
    mt, mw, ma = t[sel], gy[sel], ac[sel] * acc_scale

    # step boundaries and their lower/upper measurement indices in (mt, mw, ma)
    s = t[idx_in]
    bounds = np.r_[t_start, s]
    if s.shape[0] == 0 or s[-1] < t_end:
        bounds = np.r_[bounds, t_end]
    a_b, b_b = bounds[:-1], bounds[1:]
    n_int = a_b.shape[0]
    off = 1 if has_head else 0
    # interval i ends at sample i (in s) when i < len(s); its lower measurement is sample i-1 (or head)
    lo = np.arange(n_int) - 1 + off
    hi = lo + 1
    lo = np.clip(lo, 0, mt.shape[0] - 1)
    has_hi = hi < mt.shape[0]
    hi = np.minimum(hi, mt.shape[0] - 1)
    t_lo = np.minimum(mt[lo], a_b)  # no head at all: the first sample is held backwards
    span = np.where(has_hi, mt[hi], b_b) - t_lo  # time between the measurements bounding the step
    is_gap = span > max_gap
    interp = has_hi & ~is_gap & (mt[hi] > mt[lo])
    # the final partial step (no sample after it) extrapolates the slope of the last IMU interval when that
    # interval is not a gap; otherwise the latest sample is held
    prv = lo - 1
    extrap = ~has_hi & ~is_gap & (prv >= 0)
    prv = np.maximum(prv, 0)
    extrap &= (mt[lo] > mt[prv]) & (mt[lo] - mt[prv] <= max_gap)
    base = np.where(extrap, prv, lo)
    top = np.where(interp, hi, lo)
    mid = 0.5 * (a_b + b_b)
    den = np.where(interp | extrap, mt[top] - mt[base], 1.0)
    frac = np.where(interp | extrap, (mid - mt[base]) / den, 0.0)[:, None]
    w_in = mw[base] + frac * (mw[top] - mw[base])
    a_in = ma[base] + frac * (ma[top] - ma[base])
    dur = b_b - a_b
    # gap steps are split into sub-steps of <= max_gap (at most _MAX_GAP_SUBSTEPS per gap)
    nsub = np.where(is_gap, np.clip(np.ceil(dur / max_gap - 1e-9), 1, _MAX_GAP_SUBSTEPS), 1).astype(np.int64)
    rep = np.repeat(np.arange(n_int), nsub)
    sub_k = np.arange(rep.shape[0]) - np.repeat(np.cumsum(nsub) - nsub, nsub)
    sub_h = dur[rep] / nsub[rep]
    node_t = np.r_[a_b[rep] + sub_k * sub_h, t_end]
    dts = np.diff(node_t)
    keep = dts > 0
    dts = np.ascontiguousarray(dts[keep])
    node_t = np.r_[node_t[:-1][keep], t_end]
    ws = np.ascontiguousarray(w_in[rep][keep])
    accs = np.ascontiguousarray(a_in[rep][keep])
    qscale = np.ascontiguousarray(np.where(is_gap[rep], gap_noise_scale, 1.0)[keep])

    Rs, ps, vs, aws, oms, P_new = _propagate_nb(
        np.ascontiguousarray(state.R), state.p, state.v, state.bg, state.ba, state.g,
        np.ascontiguousarray(P), dts, ws, accs, qscale, qdiag)
    if dts.shape[0] == 0:  # zero-length propagation: rates from the held measurement
        w0 = mw[-1] - state.bg if mw.shape[0] else np.zeros(3)
        a0 = state.R @ (ma[-1] - state.ba) + state.g if ma.shape[0] else np.zeros(3)
        aws[0], oms[0] = a0, w0
    Rs[-1] = so3.project_to_so3(Rs[-1])
    out = State(Rs[-1], ps[-1], vs[-1], state.bg, state.ba, state.g)
    gap_s = float(span[is_gap].max()) if np.any(is_gap) else 0.0
    valid = t <= t_end
    last = (float(t[valid][-1]), gy[valid][-1].copy(), ac[valid][-1].copy())
    info = {"gap_s": gap_s, "n_gaps": int(np.count_nonzero(is_gap)), "n_steps": int(dts.shape[0]),
            "n_used": int(idx_in.shape[0]), "n_stale": int(n_stale), "n_future": n_future,
            "n_dropped": int(n_dropped)}
    if gap_s > 0:
        log.debug("IMU gap of %.3f s propagated with the last sample held (Q x %g)", gap_s, gap_noise_scale)
    traj = ImuTrajectory(t=node_t, R=Rs, p=ps, v=vs, acc_world=aws, omega=oms, info=info, last_sample=last)
    return out, P_new, traj


# ---------------------------------------------------------------------------------------------------------
# undistortion

@njit(cache=True, nogil=True)
def _undistort_nb(points, rel_t, tt, Rs, ps, vs, aws, oms, R_LI, t_LI):
    N = points.shape[0]
    K = tt.shape[0]
    out = np.empty((N, 3))
    Re = Rs[K - 1]
    pe = ps[K - 1]
    k = 0
    for i in range(N):
        # step k: the last node with tt[k] <= t (0 before the first); a walk from the previous point's step
        # (times are usually sorted), a binary search when the time went backwards
        ti = rel_t[i]
        if k > 0 and ti < tt[k]:
            lo = 0
            hi = k  # tt[hi] > ti
            while hi - lo > 1:
                mid = (lo + hi) >> 1
                if tt[mid] <= ti:
                    lo = mid
                else:
                    hi = mid
            k = lo
        while k + 1 < K and tt[k + 1] <= ti:
            k += 1
        dt = ti - tt[k]
        # body-frame point p_b = R_LI p_L + t_LI
        x0, x1, x2 = points[i, 0], points[i, 1], points[i, 2]
        b0 = R_LI[0, 0] * x0 + R_LI[0, 1] * x1 + R_LI[0, 2] * x2 + t_LI[0]
        b1 = R_LI[1, 0] * x0 + R_LI[1, 1] * x1 + R_LI[1, 2] * x2 + t_LI[1]
        b2 = R_LI[2, 0] * x0 + R_LI[2, 1] * x1 + R_LI[2, 2] * x2 + t_LI[2]
        # Exp(omega_k dt) p_b (Rodrigues on the vector)
        f0, f1, f2 = oms[k, 0] * dt, oms[k, 1] * dt, oms[k, 2] * dt
        th2 = f0 * f0 + f1 * f1 + f2 * f2
        if th2 < 1e-12:
            ca = 1.0 - th2 / 6.0
            cb = 0.5 - th2 / 24.0
        else:
            th = math.sqrt(th2)
            ca = math.sin(th) / th
            cb = (1.0 - math.cos(th)) / th2
        c0 = f1 * b2 - f2 * b1
        c1 = f2 * b0 - f0 * b2
        c2 = f0 * b1 - f1 * b0
        d0 = f1 * c2 - f2 * c1
        d1 = f2 * c0 - f0 * c2
        d2 = f0 * c1 - f1 * c0
        r0 = b0 + ca * c0 + cb * d0
        r1 = b1 + ca * c1 + cb * d1
        r2 = b2 + ca * c2 + cb * d2
        # world point p_w = R_k r + p_k + v_k dt + a_k dt^2 / 2, minus the end position
        hd = 0.5 * dt * dt
        e0 = (Rs[k, 0, 0] * r0 + Rs[k, 0, 1] * r1 + Rs[k, 0, 2] * r2 + ps[k, 0] + vs[k, 0] * dt
              + aws[k, 0] * hd - pe[0])
        e1 = (Rs[k, 1, 0] * r0 + Rs[k, 1, 1] * r1 + Rs[k, 1, 2] * r2 + ps[k, 1] + vs[k, 1] * dt
              + aws[k, 1] * hd - pe[1])
        e2 = (Rs[k, 2, 0] * r0 + Rs[k, 2, 1] * r1 + Rs[k, 2, 2] * r2 + ps[k, 2] + vs[k, 2] * dt
              + aws[k, 2] * hd - pe[2])
        # to the end body frame, then to the LiDAR frame: R_LI^T (R_e^T e - t_LI)
        q0 = Re[0, 0] * e0 + Re[1, 0] * e1 + Re[2, 0] * e2 - t_LI[0]
        q1 = Re[0, 1] * e0 + Re[1, 1] * e1 + Re[2, 1] * e2 - t_LI[1]
        q2 = Re[0, 2] * e0 + Re[1, 2] * e1 + Re[2, 2] * e2 - t_LI[2]
        out[i, 0] = R_LI[0, 0] * q0 + R_LI[1, 0] * q1 + R_LI[2, 0] * q2
        out[i, 1] = R_LI[0, 1] * q0 + R_LI[1, 1] * q1 + R_LI[2, 1] * q2
        out[i, 2] = R_LI[0, 2] * q0 + R_LI[1, 2] * q1 + R_LI[2, 2] * q2
    return out


def undistort(points, times, scan_start: float, trajectory: ImuTrajectory, R_LI, t_LI) -> np.ndarray:
    """Backward compensation of every point to the LiDAR frame at the trajectory end (scan end).

    points (N,3) LiDAR frame, times (N,) offsets in s from `scan_start`; any order. A point at absolute
    time t in step k (t[k] <= t < t[k+1], found by binary search) is moved with
    R_i = R_k Exp(omega_k dt), p_i = p_k + v_k dt + a_k dt^2/2, dt = t - t[k]; then
    p' = R_LI^T (R_end^T (R_i (R_LI p + t_LI) + p_i - p_end) - t_LI). Times outside the trajectory are
    extrapolated from the first / last step. Raises ValueError on non-finite times.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    times = np.ascontiguousarray(times, dtype=np.float64).reshape(-1)
    if times.shape[0] != pts.shape[0]:
        raise ValueError(f"times has {times.shape[0]} entries for {pts.shape[0]} points")
    if not np.isfinite(times).all():
        raise ValueError("undistort: non-finite point times")
    if len(trajectory) == 0:
        raise ValueError("undistort: empty trajectory")
    tt = np.ascontiguousarray(trajectory.t - float(scan_start))
    R_LI = np.ascontiguousarray(R_LI, dtype=np.float64).reshape(3, 3)
    t_LI = np.ascontiguousarray(t_LI, dtype=np.float64).reshape(3)
    return _undistort_nb(pts, times, tt, np.ascontiguousarray(trajectory.R), np.ascontiguousarray(trajectory.p),
                         np.ascontiguousarray(trajectory.v), np.ascontiguousarray(trajectory.acc_world),
                         np.ascontiguousarray(trajectory.omega), R_LI, t_LI)
