"""TUM trajectories and the accuracy metrics of the paper's evaluation (§V: ATE RMSE after SE(3) alignment).

`read_tum` / `write_tum` use the evo-compatible `t x y z qx qy qz qw` format; `evaluate` matches
an estimate to a (denser) ground truth by interpolation, aligns it with Umeyama's method
(rotation + translation, no scale) and reports absolute trajectory error and relative drift.
"""
from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["Trajectory", "TrajectoryError", "read_tum", "write_tum", "align_umeyama", "interpolate", "evaluate", "run_cli"]

DRIFT_LENGTHS_M = tuple(range(10, 101, 10))


class TrajectoryError(ValueError):
    """A trajectory file or pair of trajectories that cannot be used (message says where)."""


@dataclass
class Trajectory:
    """Poses: t (N,) s ascending, xyz (N, 3) m, quat (N, 4) unit (x, y, z, w)."""

    t: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _as_traj(obj: Any) -> Trajectory:
    if isinstance(obj, Trajectory):
        return obj
    if isinstance(obj, (str, Path)):
        return read_tum(obj)
    t, xyz, quat = obj
    return Trajectory(np.asarray(t, np.float64), np.asarray(xyz, np.float64), np.asarray(quat, np.float64))


# ----------------------------------------------------------------------------------------
# TUM files
# ----------------------------------------------------------------------------------------
def read_tum(path: Any) -> Trajectory:
    """Read a TUM file (`t x y z qx qy qz qw` per line; `#` comments and blank lines allowed).

    Raises TrajectoryError with the line number for malformed lines, non-finite values, zero
    quaternions and non-increasing stamps, and for a file without poses. Quaternions are
    normalised.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise TrajectoryError(f"cannot read trajectory {path}: {err.strerror or err}") from None
    rows, lines = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise TrajectoryError(f"{path}:{lineno}: expected 8 numbers 't x y z qx qy qz qw', got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise TrajectoryError(f"{path}:{lineno}: not a number in {s!r}") from None
        if not all(np.isfinite(vals)):
            raise TrajectoryError(f"{path}:{lineno}: non-finite value in {s!r}")
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise TrajectoryError(f"{path}: no poses (empty file or only comments)")
    a = np.array(rows, dtype=np.float64)
    t, xyz, q = a[:, 0], a[:, 1:4], a[:, 4:8]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryError(f"{path}:{lines[k]}: timestamp {t[k]:.9f} does not increase (previous {t[k - 1]:.9f})")
    norm = np.linalg.norm(q, axis=1)
    zero = np.nonzero(norm < 1e-12)[0]
    if zero.size:
        raise TrajectoryError(f"{path}:{lines[int(zero[0])]}: zero quaternion")
    return Trajectory(t.copy(), xyz.copy(), q / norm[:, None])


def write_tum(path: Any, t, xyz, quat) -> None:
    """Write `t x y z qx qy qz qw` lines with 9 decimals (evo-compatible), one comment header."""
    t = np.asarray(t, np.float64).reshape(-1)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    quat = np.asarray(quat, np.float64).reshape(-1, 4)
    if not (t.shape[0] == xyz.shape[0] == quat.shape[0]):
        raise ValueError(f"t, xyz, quat lengths differ: {t.shape[0]}, {xyz.shape[0]}, {quat.shape[0]}")
    data = np.column_stack([t, xyz, quat])
    with open(path, "w") as f:
        f.write("# t x y z qx qy qz qw\n")
        np.savetxt(f, data, fmt="%.9f")


# ----------------------------------------------------------------------------------------
# matching, alignment, metrics
# ----------------------------------------------------------------------------------------
def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-8
    s = np.sin(theta)
    safe = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate(traj: Any, t_query, max_dt: float = np.inf):
    """Pose of `traj` at `t_query` (linear position, slerp orientation).

    Returns (ok (M,) bool, xyz (M,3), quat (M,4)); ok is False outside [t0, tN] or when the
    nearer neighbouring sample is farther than `max_dt`.
    """
    traj = _as_traj(traj)
    tq = np.asarray(t_query, np.float64).reshape(-1)
    n = len(traj)
    if n < 2:
        ok = np.isclose(tq, traj.t[0], atol=max_dt if np.isfinite(max_dt) else 0.0) if n else np.zeros(tq.size, bool)
        return ok, np.repeat(traj.xyz[:1], tq.size, 0), np.repeat(traj.quat[:1], tq.size, 0)
    left = np.clip(np.searchsorted(traj.t, tq, side="right") - 1, 0, n - 2)
    right = left + 1
    tl, tr = traj.t[left], traj.t[right]
    a = np.clip((tq - tl) / (tr - tl), 0.0, 1.0)
    ok = (tq >= traj.t[0]) & (tq <= traj.t[-1]) & (np.minimum(np.abs(tq - tl), np.abs(tr - tq)) <= max_dt)
    xyz = traj.xyz[left] + a[:, None] * (traj.xyz[right] - traj.xyz[left])
    quat = _slerp(traj.quat[left], traj.quat[right], a)
    return ok, xyz, quat


def align_umeyama(gt_xyz, est_xyz):
    """(R, t) minimising sum |gt - (R est + t)|^2 over SE(3) (Umeyama 1991, no scale)."""
    g = np.asarray(gt_xyz, np.float64).reshape(-1, 3)
    e = np.asarray(est_xyz, np.float64).reshape(-1, 3)
    if g.shape != e.shape:
        raise ValueError(f"gt and est point counts differ: {g.shape[0]} vs {e.shape[0]}")
    if g.shape[0] < 3:
        raise TrajectoryError(f"alignment needs at least 3 matched poses, got {g.shape[0]}")
    mg, me = g.mean(0), e.mean(0)
    sigma = (g - mg).T @ (e - me) / g.shape[0]
    U, _, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    return R, mg - R @ me


def _relative_drift(gt_xyz: np.ndarray, est_xyz: np.ndarray, lengths=DRIFT_LENGTHS_M) -> dict:
    """{L: mean % translational end-point error over segments of GT path length L}.

    For every start pose i, the end j is the first pose with path(j) - path(i) >= L; error =
    |(est_j - est_i) - (gt_j - gt_i)| / L with est already SE(3)-aligned (positions only;
    unlike KITTI it is not expressed in the segment's start frame). Lengths longer than the
    trajectory are left out.
    """
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))])
    out = {}
    for L in lengths:
        j = np.searchsorted(dist, dist + L, side="left")
        i = np.nonzero(j < dist.size)[0]
        if i.size == 0:
            continue
        j = j[i]
        err = np.linalg.norm((est_xyz[j] - est_xyz[i]) - (gt_xyz[j] - gt_xyz[i]), axis=1)
        out[int(L)] = float(np.mean(err) / L * 100.0)
    return out


def evaluate(gt: Any, est: Any, max_dt: float = 0.02) -> dict:
    """ATE and relative drift of `est` against `gt` (Trajectory, (t, xyz, quat) or TUM path).

    The GT is interpolated at the estimate stamps; estimates outside the GT time span or
    farther than `max_dt` from a GT sample are dropped (coverage = matched fraction). The
    estimate is SE(3)-aligned (Umeyama, no scale) before the errors are taken.
    """
    gt, est = _as_traj(gt), _as_traj(est)
    if len(est) == 0 or len(gt) == 0:
        raise TrajectoryError("empty trajectory")
    ok, gxyz, _ = interpolate(gt, est.t, max_dt)
    n = int(ok.sum())
    if n < 3:
        raise TrajectoryError(
            f"only {n} of {len(est)} estimate poses match the ground truth "
            f"(GT {gt.t[0]:.3f}..{gt.t[-1]:.3f} s, est {est.t[0]:.3f}..{est.t[-1]:.3f} s, max_dt {max_dt} s)"
        )
    gxyz, exyz = gxyz[ok], est.xyz[ok]
    R, t = align_umeyama(gxyz, exyz)
    aligned = exyz @ R.T + t
    err = np.linalg.norm(aligned - gxyz, axis=1)
    drift = _relative_drift(gxyz, aligned)
    return {
        "ate_rmse_m": float(np.sqrt(np.mean(err**2))),
        "ate_mean_m": float(np.mean(err)),
        "ate_max_m": float(np.max(err)),
        "rel_drift_pct": float(np.mean(list(drift.values()))) if drift else None,
        "rel_drift_by_length_pct": {str(k): v for k, v in drift.items()},
        "n_matched": n,
        "n_estimate": len(est),
        "coverage": n / len(est),
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(gxyz, axis=0), axis=1))),
    }


def run_cli(args: Any) -> int:
    """`loglio2 eval GT EST [--json FILE]`: metrics as JSON on stdout; 2 with a one-line error."""
    try:
        metrics = evaluate(read_tum(args.gt), read_tum(args.est), max_dt=float(getattr(args, "max_dt", None) or 0.02))
    except (TrajectoryError, ValueError) as err:
        sys.stderr.write(f"loglio2 eval: {err}\n")
        return 2
    text = json.dumps(metrics, indent=2)
    sys.stdout.write(text + "\n")
    out = getattr(args, "json", None)
    if out:
        try:
            Path(out).write_text(text + "\n")
        except OSError as err:
            sys.stderr.write(f"loglio2 eval: cannot write {out}: {err.strerror or err}\n")
            return 2
    return 0
