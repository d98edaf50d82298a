"""Plane statistics (paper §V): rigorous form against finite differences, Welford against numpy, LUFA against
the rigorous form on simulated planes the benchmark does not use, the update policy, and the map running the same
policy as IncrementalPlane."""
import numpy as np
import pytest

from loglio2_ros.bench.lufa import relative_errors, simulate_scene
from loglio2_ros.core.plane import IncrementalPlane, rigorous_plane_covariance
from loglio2_ros.core.plane_lufa import plane_lufa_step_nb
from loglio2_ros.core.plane_rigorous import (MOM_SIZE, MOM_WS, plane_apply_rigorous_moments_nb, plane_apply_rigorous_nb,
                                             plane_flip_normal_nb, plane_moments_add_nb, plane_rigorous_nb,
                                             plane_welford_nb)


def _patch(rng, n, extent=(3.0, 1.5), noise=0.03):
    """A tilted noisy planar patch with random SPD point covariances."""
    uv = rng.uniform(-1, 1, (n, 2)) * extent
    P = np.c_[uv, rng.normal(0, noise, n)]
    Rm = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    P = P @ Rm.T + rng.uniform(-20, 20, 3)
    L = rng.normal(size=(n, 3, 3)) * 0.02
    C = L @ L.transpose(0, 2, 1) + 1e-4 * np.eye(3)
    return P, C


def _fd_stats(P, C, normal_ref, h=1e-6):
    """Covariance of [normal; centre; eigenvalues] by central differences of the eigen-decomposition."""

    def f(Q):
        q = Q.mean(0)
        D = Q - q
        w, U = np.linalg.eigh(D.T @ D / len(Q))
        u = U[:, 0] * np.sign(U[:, 0] @ normal_ref)
        return np.r_[u, q, w]

    n = len(P)
    J = np.zeros((n, 9, 3))
    for i in range(n):
        for a in range(3):
            Pp, Pm = P.copy(), P.copy()
            Pp[i, a] += h
            Pm[i, a] -= h
            J[i, :, a] = (f(Pp) - f(Pm)) / (2 * h)
    return np.einsum("nia,nab,njb->ij", J, C, J)


def test_rigorous_matches_finite_differences():
    rng = np.random.default_rng(21)
    for n in (12, 60):
        P, C = _patch(rng, n)
        normal, center, evals, cov, eigvar = rigorous_plane_covariance(P, C)
        full = _fd_stats(P, C, normal)
        assert np.allclose(center, P.mean(0), rtol=0, atol=1e-12)
        assert np.allclose(evals, np.linalg.eigvalsh(np.cov(P.T, bias=True)), rtol=1e-10)
        assert np.max(np.abs(full[:6, :6] - cov)) / np.max(np.abs(cov)) < 1e-6  # eq. (13)
        nn = full[:3, :3]
        assert np.max(np.abs(nn - cov[:3, :3])) / np.max(np.abs(nn)) < 1e-6
        assert np.max(np.abs(full[:3, 3:6] - cov[:3, 3:6])) / np.max(np.abs(full[:3, 3:6])) < 1e-6
        assert np.allclose(eigvar, np.diag(full)[6:], rtol=1e-4, atol=0)  # eq. (11)
        # flipping the normal flips the n-q blocks, as finite differences with the other sign say
        evecs = np.zeros((3, 3))
        evecs[:, 0] = normal
        c6 = cov.copy()
        plane_flip_normal_nb(evecs, c6)
        flipped = _fd_stats(P, C, -normal)
        assert np.max(np.abs(flipped[:6, :6] - c6)) / np.max(np.abs(c6)) < 1e-6
    with pytest.raises(ValueError):
        rigorous_plane_covariance(P[:2], C[:2])
    with pytest.raises(ValueError):
        rigorous_plane_covariance(P, C[:-1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigorous_from_moments_equals_the_traversal(seed):
    """The O(1) recompute from the five moments equals the O(n) sums of eqs. (11), (13) to rounding, for thin and
    thick patches, 6..900 points, origins near and 20 m away, and keeps the eigenvector signs of the state."""
    rng = np.random.default_rng(seed)
    for n, noise in ((6, 0.03), (41, 0.001), (900, 0.03), (301, 0.3)):
        P, C = _patch(rng, n, noise=noise)
        origin = P.mean(0) + rng.uniform(-0.8, 0.8, 3) if n % 2 == 0 else np.zeros(3)
        moms = np.zeros((2, MOM_SIZE))
        for i in range(n):
            x = P[i] - origin
            plane_moments_add_nb(moms, 1, x[0], x[1], x[2], *C[i][[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
        assert not moms[0].any()
        mom = moms[1]
        c_r, A_r, w_r, U_r, C6_r, ev_r = plane_rigorous_nb(P, C)
        state = [np.zeros(3), np.zeros((3, 3)), np.zeros(3), -U_r, np.zeros((6, 6)), np.zeros(3)]
        plane_apply_rigorous_moments_nb(mom, n, origin, *state, np.zeros(MOM_WS))
        center, A, w, U, C6, ev = state
        np.testing.assert_allclose(center, c_r, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(A, A_r, rtol=1e-9, atol=1e-12 * np.abs(A_r).max())
        np.testing.assert_allclose(w, w_r, rtol=1e-9, atol=1e-12 * w_r[2])
        np.testing.assert_allclose(U, -U_r, atol=1e-9)  # signs continuous with the evecs passed in
        flip = np.diag([-1.0] * 3 + [1.0] * 3)  # the normal flipped with them: n-q blocks negated
        np.testing.assert_allclose(C6, flip @ C6_r @ flip, rtol=1e-8, atol=1e-10 * np.abs(C6_r).max())
        np.testing.assert_allclose(ev, ev_r, rtol=1e-8, atol=1e-12 * ev_r.max())


def test_welford_matches_numpy():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(500, 3)) * [10, 5, 0.1] + 1000.0  # far from the origin: no cancellation trouble
    center, A = np.zeros(3), np.zeros((3, 3))
    for k, p in enumerate(P, start=1):
        plane_welford_nb(k, center, A, p)
    assert np.allclose(center, P.mean(0), rtol=0, atol=1e-9)
    assert np.allclose(A, np.cov(P.T, bias=True), rtol=1e-10, atol=1e-12)


def test_one_lufa_step_close_to_rigorous():
    rng = np.random.default_rng(8)
    P, C = _patch(rng, 400, extent=(8.0, 2.0))
    k = 300
    center, A, evals, evecs, cov6, eigvar = plane_rigorous_nb(P[:k - 1], C[:k - 1])
    ok = plane_lufa_step_nb(k, center, A, evals, evecs, cov6, eigvar, P[k - 1], C[k - 1], 1e-3, 1e-3)
    assert ok
    c_r, A_r, w_r, U_r, C6_r, ev_r = plane_rigorous_nb(P[:k], C[:k])
    assert np.allclose(center, c_r, atol=1e-12) and np.allclose(A, A_r, rtol=1e-10, atol=1e-14)
    sign = np.sign(U_r[:, 0] @ evecs[:, 0])
    C6_r[:3, 3:] *= sign
    C6_r[3:, :3] *= sign
    assert np.max(np.abs(cov6 - C6_r)) / np.max(np.abs(C6_r[:3, :3])) < 3e-5  # measured 1.1e-5
    assert np.allclose(cov6[3:, 3:], C6_r[3:, 3:], rtol=1e-12)  # eq. (19) is exact
    assert np.allclose(eigvar, ev_r, rtol=2e-3)
    # the old-point Jacobians are rescaled, not recomputed: the step is not exact
    assert not np.allclose(cov6[:3, :3], C6_r[:3, :3], rtol=1e-12, atol=0)


@pytest.mark.parametrize("seed", [101, 202, 303])
def test_lufa_accuracy_on_unseen_planes(seed):
    P, C, _ = simulate_scene(seed)  # the benchmark uses seed 0
    plane = IncrementalPlane(n_min=200, n_ctn=100, n_max=1000)
    N = len(P)
    res = dict(trace_lufa=np.full(N, np.nan), eigvar_lufa=np.full((N, 3), np.nan),
               trace_rig=np.full(N, np.nan), eigvar_rig=np.full((N, 3), np.nan))
    prev_normal = None
    for j in range(N):
        plane.add(P[j], C[j])
        if j >= 3:
            assert plane.normal @ prev_normal >= 0.0  # eigenvector signs stay continuous
        if j >= 50:
            assert plane.normal @ prev_normal > 0.99
        prev_normal = plane.normal.copy()
        if j + 1 > 200:
            _, _, _, _, C6, ev = plane_rigorous_nb(P[:j + 1], C[:j + 1])
            res["trace_rig"][j], res["eigvar_rig"][j] = np.trace(C6[:3, :3]), ev
            res["trace_lufa"][j], res["eigvar_lufa"][j] = np.trace(plane.cov[:3, :3]), plane.eigenvalue_var
    errs = relative_errors(res, 200)
    for name, e in errs.items():
        assert np.median(e) <= 0.011, (name, np.median(e))  # measured 0.0052 at most
        assert np.percentile(e, 95) <= 0.06, (name, np.percentile(e, 95))  # measured 0.031 at most
    assert plane.lufa_updates > 400  # LUFA did most of the work after n_min
    # at n_max the plane is recomputed rigorously and frozen
    assert plane.count == 1000 and plane.frozen
    assert np.isclose(np.trace(plane.cov[:3, :3]), res["trace_rig"][-1], rtol=1e-12)
    assert plane.add(P[0], C[0]) == "frozen" and plane.count == 1000 and plane.ignored == 1


def test_policy_counts_and_threshold_trip():
    rng = np.random.default_rng(4)
    P, C = _patch(rng, 1000, extent=(20.0, 2.0))  # lambda_2 << lambda_3: no eigenbasis rotation trips
    plane = IncrementalPlane(n_min=200, n_ctn=100, n_max=1000)
    st = [plane.add(p, c) for p, c in zip(P, C)]
    # rigorous for k = 3..200, after each 100 consecutive LUFA steps (301, 402, ..., 907) and at n_max
    rig = [k for k, s in enumerate(st, start=1) if s == "rigorous"]
    assert rig[-8:] == [301, 402, 503, 604, 705, 806, 907, 1000]
    assert plane.rigorous_updates == 198 + 8 and plane.lufa_updates == 1000 - 2 - 206
    tight = IncrementalPlane(n_min=200, n_ctn=100, n_max=1000, normal_threshold=1e-12)
    tight.add_batch(P[:300], C[:300])  # one batch: one rigorous recompute at the end
    assert tight.rigorous_updates == 1
    for p, c in zip(P[300:400], C[300:400]):
        tight.add(p, c)
    assert tight.lufa_updates == 0 and tight.rigorous_updates == 101  # the increment test always trips


def test_the_map_runs_the_same_policy_as_incremental_plane():
    """One voxel of the map and an IncrementalPlane fed the same scans: the same recomputes, LUFA steps and
    statistics (the moments' origins differ: voxel centre / first point, so equal to rounding)."""
    from loglio2_ros.core.voxel_map import VoxelMap

    rng = np.random.default_rng(9)
    n_min, n_ctn, n_max, N = 50, 20, 500, 520
    uv = rng.uniform(-1.0, 1.0, (N, 2)) * [1.0, 0.4]
    P = np.c_[uv, rng.normal(0.0, 0.01, N)] @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T * 0.5 + 2.0
    L = rng.normal(size=(N, 3, 3)) * 0.01
    C = L @ L.transpose(0, 2, 1) + 1e-5 * np.eye(3)
    vm = VoxelMap(voxel_size=4.0, max_layer=0, layer_point_size=[5], n_min=n_min, n_ctn=n_ctn,
                  max_points_size=n_max, update_size_threshold=0)
    pl = IncrementalPlane(n_min, n_ctn, n_max)
    for s in range(0, N, 13):  # scans of 13 points
        vm.update(P[s:s + 13], C[s:s + 13])
        pl.add_batch(P[s:s + 13], C[s:s + 13])
    st = vm.stats()
    assert st["roots"] == 1 and st["planes"] == 1 and st["dropped_frozen"] == pl.ignored == 20
    assert st["rigorous_updates"] == pl.rigorous_updates and st["ctn_forced"] > 0
    assert st["lufa_steps"] - st["lufa_failed"] == pl.lufa_updates > 100
    m = vm.planes()
    assert m["count"][0] == pl.count == n_max
    sg = np.sign(m["normal"][0] @ pl.normal)
    cov = pl.cov.copy()
    cov[:3, 3:] *= sg
    cov[3:, :3] *= sg
    np.testing.assert_allclose(m["cov6"][0], cov, rtol=0, atol=5e-15 * np.abs(cov).max())
    np.testing.assert_allclose(m["eigvar"][0], pl.eigenvalue_var, rtol=1e-12)
    np.testing.assert_allclose(m["center"][0], pl.center, rtol=1e-15)

