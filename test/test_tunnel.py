"""Near-degenerate tunnel (issue 5 target, issue 7 item 5): degeneracy handling of the iEKF.

The long 60 s accuracy target is not met yet (see the report of this piece); these tests pin what is known.
"""
import dataclasses

import numpy as np

from loglio2_ros.core import ieskf


def _rows(rng, m=400):
    H = rng.normal(size=(m, 6))
    H[:, 0] *= 1e-3  # x barely observed, as along a tunnel's axis
    H[:5, 0] = 1.0   # a few rows aligned with x (an end face)
    return H, rng.normal(size=m), rng.uniform(1.0, 2.0, m)


def test_align_limits_match_no_suppression_and_truncation():
    """align=0 keeps A, b; align=1 equals the eigen truncation; the weak direction carries nothing."""
    rng = np.random.default_rng(3)
    H, z, r = _rows(rng)
    H[:5, 0] = 1e-3
    A = H.T @ (r[:, None] * H)
    b = H.T @ (r * z)
    A0, b0, n0, _ = ieskf._suppress_weak_directions(A, b, 1e-2, H, z, r, 0.0)
    assert n0 == 1 and np.allclose(A0, A, atol=1e-10) and np.allclose(b0, b, atol=1e-10)
    A1, b1, n1, k1 = ieskf._suppress_weak_directions(A, b, 1e-2, H, z, r, 1.0)
    d = ieskf._lever_scale(A)
    lam, V = np.linalg.eigh(A * d[:, None] * d[None, :])
    w = V[:, 0] * d  # the weak direction as a perturbation in the original coordinates
    assert n1 == 1 and k1 == 0
    assert abs(w @ A1 @ w) < 1e-9 * np.abs(A).max() and abs(w @ b1) < 1e-9 * np.abs(b).max()


def test_static_identical_scans_do_not_drift():
    """A static sensor seeing the same tunnel scan 15 times stays put: with the weak axis left to the prediction
    (Schmidt update) nothing moves p/v along it (it drifted 0.45-0.85 m in 1.5 s before)."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.replay import run_pipeline_on_recording
    from loglio2_ros.sim import generate

    rec = generate("tunnel", seed=0, duration=3.0, lidar="hdl32", n_cols=900)
    params = dict(rec.params)
    params["preprocess.Horizon_SCAN"] = 900
    s0 = rec.scans[0]
    rec.scans = [dataclasses.replace(s0, stamp=rec.scans[i].stamp) for i in range(15)]
    pipe, res, _ = run_pipeline_on_recording(rec, Config.from_flat(params))
    p = np.array([r.p for r in res])
    assert np.isfinite(p).all() and pipe.counters["degenerate_scans"] > 0
    assert np.abs(p - p[0]).max() < 0.05
