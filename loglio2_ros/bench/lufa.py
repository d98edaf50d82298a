"""`loglio2 bench lufa`: the paper's LUFA simulation (§VII-B, Figs. 4-6).

A 20 m x 20 m slightly uneven plane with a random centre and normal, 20 LiDARs on one side within 100 m
of its centre, 50 points each; noisy poses and ranges; point covariances by eq. (5) propagated to the
world with the pose uncertainty. Points are added one at a time to a `plane.IncrementalPlane` (the §VI-C policy
the voxel map runs, n_min = 200, n_ctn = 100: LUFA, and the exact recompute from moments); after each, its
statistics and those of the O(n) rigorous form (eqs. (11), (13)) are recorded with the time each takes.
"""
import json
import logging
import time

import numpy as np
from numba import njit

from ..core import so3
from ..core.plane import IncrementalPlane
from ..core.plane_lufa import plane_lufa_step_nb
from ..core.plane_rigorous import (MOM_SIZE, MOM_WS, plane_apply_rigorous_moments_nb, plane_moments_add_nb,
                                   plane_rigorous_nb)
from ..core.uncertainty import point_covariance, world_covariance

log = logging.getLogger(__name__)

SIGMA_D = 0.04  # m (noise_model.ranging_cov)
SIGMA_W = np.deg2rad(0.1)  # rad (noise_model.angle_cov)
ETA, KAPPA, INC_MAX = 0.005, 0.5, 0.005  # cov_scale.* of m2dgr.yaml
SIGMA_ROT = np.deg2rad(0.05)  # LiDAR attitude noise (rad) and position noise (m)
SIGMA_POS = 0.02
UNEVEN = 0.01  # plane unevenness, m (std along the normal)
NORMAL_NOISE = np.deg2rad(3.0)  # scatter of the simulated local (Ring-FALS) normals


def simulate_scene(seed=0, n_lidars=20, n_per_lidar=50, size=20.0, radius=100.0):
    """Points (N, 3) in the world and their covariances (N, 3, 3), ordered LiDAR by LiDAR, and a meta dict."""
    rng = np.random.default_rng(seed)
    center = rng.uniform(-50.0, 50.0, 3)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    pts_all, cov_all = [], []
    for _ in range(n_lidars):
        while True:  # LiDAR on the normal's side, within `radius` of the centre, at least 2 m off the plane
            pos = center + rng.uniform(-radius, radius, 3)
            h = (pos - center) @ normal
            if np.linalg.norm(pos - center) <= radius and h > 2.0:
                break
        R_true = so3.exp(rng.normal(size=3))  # LiDAR -> world
        uv = rng.uniform(-size / 2, size / 2, (n_per_lidar, 2))
        bump = rng.normal(0.0, UNEVEN, n_per_lidar)
        p_w = center + uv[:, :1] * e1 + uv[:, 1:] * e2 + bump[:, None] * normal
        p_l = (p_w - pos) @ R_true  # true points in the LiDAR frame
        n_l = np.broadcast_to(R_true.T @ normal, p_l.shape)
        nr = R_true.T @ normal + rng.normal(0.0, NORMAL_NOISE, (n_per_lidar, 3))
        cov_l = point_covariance(p_l, SIGMA_D, SIGMA_W, n_l, nr, ETA, KAPPA, INC_MAX)
        meas = p_l + np.stack([rng.multivariate_normal(np.zeros(3), c) for c in cov_l])
        # noisy pose estimate: the points are placed in the world with it
        dth = rng.normal(0.0, SIGMA_ROT, 3)
        dp = rng.normal(0.0, SIGMA_POS, 3)
        R_est = R_true @ so3.exp(dth)
        p_est = pos + dp
        P_rot = np.eye(3) * SIGMA_ROT ** 2
        P_pos = np.eye(3) * SIGMA_POS ** 2
        cov_w = world_covariance(meas, cov_l, R_est, p_est, np.eye(3), np.zeros(3), P_rot, P_pos)
        pts_all.append(meas @ R_est.T + p_est)
        cov_all.append(cov_w)
    meta = dict(seed=seed, center=center.tolist(), normal=normal.tolist(), n_lidars=n_lidars,
                n_per_lidar=n_per_lidar)
    return np.concatenate(pts_all), np.concatenate(cov_all), meta


@njit(cache=True, nogil=True)
def _repeat_rigorous(reps, pts, covs):
    acc = 0.0
    for _ in range(reps):
        c, A, w, V, C6, ev = plane_rigorous_nb(pts, covs)
        acc += C6[0, 0]
    return acc


@njit(cache=True, nogil=True)
def _repeat_lufa(reps, k, center, A, evals, evecs, cov6, eigvar, p, cov_p, lt, nt, do_step):
    acc = 0.0
    for _ in range(reps):
        c = center.copy()
        a = A.copy()
        w = evals.copy()
        V = evecs.copy()
        C6 = cov6.copy()
        ev = eigvar.copy()
        if do_step:
            plane_lufa_step_nb(k, c, a, w, V, C6, ev, p, cov_p, lt, nt)
        acc += C6[0, 0]
    return acc


@njit(cache=True, nogil=True)
def _repeat_moments(reps, pts, covs, n):
    """The rigorous recompute from moments of points[:n] (moments about the first point), reps times."""
    mom = np.zeros((1, MOM_SIZE))
    for j in range(n):
        plane_moments_add_nb(mom, 0, pts[j, 0] - pts[0, 0], pts[j, 1] - pts[0, 1], pts[j, 2] - pts[0, 2],
                             covs[j, 0, 0], 0.5 * (covs[j, 0, 1] + covs[j, 1, 0]), 0.5 * (covs[j, 0, 2] + covs[j, 2, 0]),
                             covs[j, 1, 1], 0.5 * (covs[j, 1, 2] + covs[j, 2, 1]), covs[j, 2, 2])
    center, A, evals, evecs = np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3))
    cov6, eigvar, ws = np.zeros((6, 6)), np.zeros(3), np.zeros(MOM_WS)
    acc = 0.0
    for _ in range(reps):
        evecs[:, :] = 0.0
        plane_apply_rigorous_moments_nb(mom[0], n, pts[0], center, A, evals, evecs, cov6, eigvar, ws)
        acc += cov6[0, 0]
    return acc


def _best_time(fn, reps, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def run_experiment(points, covs, n_min=200, n_ctn=100, n_max=None, lambda_threshold=1e-3,
                   normal_threshold=1e-3, timing=True, timing_stride=1):
    """Add the points one by one to an IncrementalPlane; record its statistics and the rigorous ones after each.

    Returns a dict of arrays indexed by n = 1..N: eigvar_lufa/eigvar_rig (N, 3), trace_lufa/trace_rig (N,),
    status (N,) (1 = LUFA step, 2 = rigorous recompute), and, with timing, in seconds (NaN where not timed; every
    `timing_stride`-th n plus every rigorous step of the policy): t_rig (the O(n) rigorous form at n), t_mom (the
    recompute from moments at n, what the policy runs), t_step (one LUFA kernel step n-1 -> n, n > n_min) and
    t_lufa (what the policy spent on point n: t_step or t_mom).
    """
    N = points.shape[0]
    n_max = N if n_max is None else n_max
    plane = IncrementalPlane(n_min, n_ctn, n_max, lambda_threshold, normal_threshold)
    out = dict(eigvar_lufa=np.full((N, 3), np.nan), eigvar_rig=np.full((N, 3), np.nan),
               trace_lufa=np.full(N, np.nan), trace_rig=np.full(N, np.nan), status=np.zeros(N, np.int64),
               t_lufa=np.full(N, np.nan), t_rig=np.full(N, np.nan), t_mom=np.full(N, np.nan),
               t_step=np.full(N, np.nan))
    for j in range(N):
        n = j + 1
        if n > n_max:
            break
        prev = (plane.center.copy(), plane.A.copy(), plane.eigenvalues.copy(), plane.evecs.copy(), plane.cov.copy(),
                plane.eigenvalue_var.copy())
        st = plane.add(points[j], covs[j])
        out["status"][j] = 1 if st == "lufa" else 2
        out["eigvar_lufa"][j] = plane.eigenvalue_var
        out["trace_lufa"][j] = np.trace(plane.cov[:3, :3])
        if n >= 3:
            _, _, _, _, C6, ev = plane_rigorous_nb(points[:n], covs[:n])
            out["eigvar_rig"][j] = ev
            out["trace_rig"][j] = np.trace(C6[:3, :3])
        if timing and n >= 3 and (n % timing_stride == 0 or st == "rigorous" or n in (250, 500, 1000)):
            pts_n, cov_n = points[:n], covs[:n]
            reps_r = max(3, int(20000 // n))
            out["t_rig"][j] = _best_time(lambda: _repeat_rigorous(reps_r, pts_n, cov_n), reps_r)
            out["t_mom"][j] = _best_time(lambda: _repeat_moments(400, pts_n, cov_n, n), 400)
            if n > n_min:  # the LUFA kernel from the previous state, whatever the policy did at this n
                args = (n,) + prev + (points[j], covs[j], lambda_threshold, normal_threshold)
                reps = 400
                t_step = _best_time(lambda: _repeat_lufa(reps, *args, True), reps)
                t_copy = _best_time(lambda: _repeat_lufa(reps, *args, False), reps)
                out["t_step"][j] = max(t_step - t_copy, 0.0)
            out["t_lufa"][j] = out["t_step"][j] if st == "lufa" else out["t_mom"][j]
    return out


def relative_errors(res, n_min):
    """Relative errors |lufa - rig| / rig per n for trace(Sigma_nn) and each eigenvalue variance, after n_min."""
    sl = slice(n_min, None)
    tr = np.abs(res["trace_lufa"][sl] - res["trace_rig"][sl]) / res["trace_rig"][sl]
    ev = np.abs(res["eigvar_lufa"][sl] - res["eigvar_rig"][sl]) / res["eigvar_rig"][sl]
    ok = np.isfinite(tr)
    return dict(trace=tr[ok], lambda1=ev[ok, 0], lambda2=ev[ok, 1], lambda3=ev[ok, 2])


def summarize(res, n_min=200, checkpoints=(250, 500, 1000)):
    errs = relative_errors(res, n_min)
    acc = {name: dict(median_pct=100 * float(np.median(e)), p95_pct=100 * float(np.percentile(e, 95)),
                      max_pct=100 * float(np.max(e))) for name, e in errs.items()}
    timing = {}
    for n in checkpoints:
        if n <= len(res["t_rig"]) and np.isfinite(res["t_rig"][n - 1]):
            tl, tr = float(res["t_step"][n - 1]), float(res["t_rig"][n - 1])
            timing[str(n)] = dict(lufa_step_us=1e6 * tl, rigorous_us=1e6 * tr,
                                  moments_us=1e6 * float(res["t_mom"][n - 1]),
                                  ratio=tr / tl if tl > 0 else float("inf"),
                                  policy_us=1e6 * float(res["t_lufa"][n - 1]),
                                  policy_step=("lufa" if res["status"][n - 1] == 1 else "rigorous"))
    lufa_t = res["t_step"][np.isfinite(res["t_step"])]
    return dict(accuracy=acc, timing=timing,
                lufa_step_us_median=1e6 * float(np.median(lufa_t)) if lufa_t.size else None,
                rigorous_steps=int((res["status"] == 2).sum()),
                lufa_steps=int((res["status"] == 1).sum()))


def plot(res, path, n_min=200):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.arange(1, len(res["trace_rig"]) + 1)
    fig, axs = plt.subplots(2, 2, figsize=(11, 7))
    series = [("trace of $\\Sigma_{nn}$ (v$_1$)", "trace_lufa", "trace_rig", None)] + \
             [(f"variance of $\\lambda_{j + 1}$", "eigvar_lufa", "eigvar_rig", j) for j in range(3)]
    for ax, (title, kl, kr, j) in zip(axs.flat, series):
        yl = res[kl] if j is None else res[kl][:, j]
        yr = res[kr] if j is None else res[kr][:, j]
        v = n >= 10  # the first few fits are degenerate
        ax.semilogy(n[v], yr[v], "k-", lw=1.5, label="rigorous (BALM)")
        ax.semilogy(n[v], yl[v], "r--", lw=1.0, label="LUFA")
        ax.axvline(n_min, color="gray", lw=0.5)
        ax.set_title(title)
        ax.set_xlabel("number of points n")
    axs[0, 0].legend()
    fig.suptitle("Fig. 5: covariance by LUFA and by the rigorous form")
    fig.tight_layout()
    fig2, ax = plt.subplots(figsize=(8, 4))
    ok = np.isfinite(res["t_rig"])
    ax.plot(n[ok], 1e6 * res["t_rig"][ok], "k-", lw=1, label="rigorous (BALM), per point")
    ok = np.isfinite(res["t_lufa"])
    ax.plot(n[ok], 1e6 * res["t_lufa"][ok], "r-", lw=1, label="LUFA policy (n_min = 200, n_ctn = 100), per point")
    ok = np.isfinite(res["t_mom"])
    ax.plot(n[ok], 1e6 * res["t_mom"][ok], "b:", lw=1, label="rigorous from moments, O(1)")
    ax.set_xlabel("number of points n")
    ax.set_ylabel("time per added point (us)")
    ax.set_title("Fig. 6: processing time (numba, single thread)")
    ax.legend()
    fig2.tight_layout()
    # one PNG with both figures stacked
    import io

    bufs = []
    for f in (fig, fig2):
        b = io.BytesIO()
        f.savefig(b, format="png", dpi=90)
        plt.close(f)
        b.seek(0)
        bufs.append(plt.imread(b))
    w = max(b.shape[1] for b in bufs)
    padded = [np.pad(b, ((0, 0), (0, w - b.shape[1]), (0, 0)), constant_values=1.0) for b in bufs]
    plt.imsave(path, np.concatenate(padded, axis=0))


def run_cli(args):
    """Entry point of `loglio2 bench lufa`: args.json (path or None), args.plot (PNG or None), args.seed."""
    seed = int(getattr(args, "seed", 0) or 0)
    points, covs, meta = simulate_scene(seed)
    run_experiment(points[:260], covs[:260], timing=True, timing_stride=50)  # warm-up (numba compile)
    res = run_experiment(points, covs)
    summary = summarize(res)
    summary["scene"] = meta
    acc = summary["accuracy"]
    print(f"LUFA vs rigorous, seed {seed}, n = 201..{len(points)} (relative error, %):")
    for name, a in acc.items():
        print(f"  {name:8s} median {a['median_pct']:6.3f}  p95 {a['p95_pct']:6.3f}  max {a['max_pct']:7.3f}")
    print("time per added point:")
    for n, t in summary["timing"].items():
        print(f"  n = {n:>4s}: LUFA step {t['lufa_step_us']:6.2f} us   rigorous {t['rigorous_us']:7.2f} us   "
              f"ratio {t['ratio']:5.1f}x   from moments {t['moments_us']:6.2f} us   "
              f"(policy: {t['policy_step']}, {t['policy_us']:.2f} us)")
    print(f"  LUFA steps {summary['lufa_steps']}, rigorous steps {summary['rigorous_steps']}, "
          f"median LUFA step {summary['lufa_step_us_median']:.2f} us")
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    if getattr(args, "plot", None):
        plot(res, args.plot)
    return 0
