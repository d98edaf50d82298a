"""Adaptive voxel map: plane recovery, splits without lost points, association gates, neighbour
lookup, pruning, export, and LUFA vs rigorous on identical input (paper §VI-B, §VI-C)."""
import numpy as np
import pytest

from loglio2_ros.core.plane import rigorous_plane_covariance
from loglio2_ros.core.voxel_map import VoxelMap

SIG_D = 0.004          # range std (m) of the test sensor model
SIG_W = np.deg2rad(0.05)


def sensor_cov(points, sensor):
    """Range/bearing covariance of each point seen from sensor: s_d^2 vv^T + (d s_w)^2 (I - vv^T)."""
    r = points - sensor
    d = np.linalg.norm(r, axis=1)
    v = r / d[:, None]
    vv = v[:, :, None] * v[:, None, :]
    return SIG_D ** 2 * vv + ((d * SIG_W) ** 2)[:, None, None] * (np.eye(3) - vv)


def noisy(rng, points, sensor):
    """Points perturbed by their own covariance; returns (points, covs)."""
    c = sensor_cov(points, sensor)
    L = np.linalg.cholesky(c)
    return points + np.einsum("nij,nj->ni", L, rng.standard_normal(points.shape)), c


# box room: x in [X0, X1], y in [Y0, Y1], z in [Z0, Z1]; walls as (normal axis, offset)
X0, X1, Y0, Y1, Z0, Z1 = 0.37, 5.9, -0.41, 4.29, 0.43, 2.75   # walls away from root faces
WALLS = [(0, X0), (0, X1), (1, Y0), (1, Y1), (2, Z0), (2, Z1)]
SENSOR = np.array([3.1, 2.0, 1.4])


def room_points(rng, n):
    lo = np.array([X0, Y0, Z0])
    hi = np.array([X1, Y1, Z1])
    area = np.array([(hi[(a + 1) % 3] - lo[(a + 1) % 3]) * (hi[(a + 2) % 3] - lo[(a + 2) % 3]) for a in range(3)])
    w = np.repeat(area, 2) / (2 * area.sum())
    wall = rng.choice(6, size=n, p=w)
    p = lo + rng.random((n, 3)) * (hi - lo)
    for k, (axis, off) in enumerate(WALLS):
        p[wall == k, axis] = off
    return p


def cube_walls(center, edge):
    """Indices of the room walls that pass through an axis-aligned cube."""
    lo, hi = center - edge / 2, center + edge / 2
    out = []
    rlo = np.array([X0, Y0, Z0])
    rhi = np.array([X1, Y1, Z1])
    for k, (axis, off) in enumerate(WALLS):
        if not lo[axis] <= off <= hi[axis]:
            continue
        others = [a for a in range(3) if a != axis]
        if all(hi[a] >= rlo[a] and lo[a] <= rhi[a] for a in others):
            out.append(k)
    return out


@pytest.fixture(scope="module")
def room_stream():
    rng = np.random.default_rng(7)
    batches = []
    for _ in range(12):
        p, c = noisy(rng, room_points(rng, 3000), SENSOR)
        batches.append((p, c))
    return batches


def build(batches, **kw):
    vm = VoxelMap(**kw)
    for p, c in batches:
        vm.update(p, c, sensor_pos=SENSOR)
    return vm


@pytest.fixture(scope="module")
def room_maps(room_stream):
    kw = dict(update_size_threshold=0)
    return build(room_stream, mode="lufa", **kw), build(room_stream, mode="rigorous", **kw)


def test_box_room_planes_recovered(room_maps):
    vm = room_maps[0]
    pl = vm.planes()
    assert pl["id"].size > 100
    edge = vm.voxel_size / 2.0 ** pl["layer"]
    checked = set()
    theta, tr_nn, count = [], [], []
    for i in range(pl["id"].size):
        walls = cube_walls(pl["voxel_center"][i], edge[i])
        if len(walls) != 1:
            continue
        axis, off = WALLS[walls[0]]
        n = pl["normal"][i]
        theta.append(np.arccos(min(1.0, abs(n[axis]))))
        tr_nn.append(np.trace(pl["cov6"][i][:3, :3]))
        count.append(pl["count"][i])
        assert abs(pl["center"][i, axis] - off) < 0.0015  # measured 0.65 mm at most
        # oriented towards the sensor (inside of the room)
        assert np.dot(n, SENSOR - pl["center"][i]) > 0
        checked.add(walls[0])
    theta, tr_nn, count = np.array(theta), np.array(tr_nn), np.array(count)
    assert checked == set(range(6))
    assert theta.size > 50
    # well-supported planes within 0.5 deg; every plane consistent with its own normal covariance
    assert (count >= 150).sum() > 38
    assert np.degrees(theta[count >= 150]).max() < 0.4  # measured 0.18 deg
    assert np.all(theta < 4.0 * np.sqrt(tr_nn))
    assert 0.5 < np.mean(theta ** 2 / tr_nn) < 2.0          # E[theta^2] = tr(Sigma_nn)
    st = vm.stats()
    assert st["points_inserted"] == 12 * 3000
    assert st["points_absorbed"] + st["dropped_frozen"] == st["points_inserted"]
    assert st["points_in_leaves"] == st["points_absorbed"]      # nothing lost in splits
    assert st["lufa_steps"] > 0 and st["rigorous_updates"] > 0


def test_lufa_vs_rigorous_same_input(room_maps):
    a, b = room_maps
    pa, pb = a.planes(), b.planes()
    ia = {u: i for i, u in enumerate(pa["id"])}
    common = [(ia[u], j) for j, u in enumerate(pb["id"]) if u in ia]
    # identical structure (same inputs, same planarity decisions) and identical Welford statistics
    assert len(common) == pa["id"].size == pb["id"].size
    ia_, ib_ = np.array(common).T
    assert np.array_equal(pa["count"][ia_], pb["count"][ib_])
    np.testing.assert_allclose(pa["center"][ia_], pb["center"][ib_], atol=1e-9)
    np.testing.assert_allclose(pa["evals"][ia_], pb["evals"][ib_], rtol=1e-6, atol=1e-12)
    big = pa["lufa_run"][ia_] >= 5                 # last updated by >= 5 LUFA steps (not a recompute)
    assert big.sum() >= 10
    assert np.all(pb["lufa_run"] == 0)
    tr_a = np.trace(pa["cov6"][ia_][big][:, :3, :3], axis1=1, axis2=2)
    tr_b = np.trace(pb["cov6"][ib_][big][:, :3, :3], axis1=1, axis2=2)
    rel = np.abs(tr_a / tr_b - 1.0)
    assert np.median(rel) < 0.002, np.median(rel)  # measured 0.0008
    assert np.percentile(rel, 95) < 0.03  # measured 0.015
    assert np.median(rel) > 0                      # really approximated, not a copy of the recompute
    # centre covariance: eq. (19) is exact
    np.testing.assert_allclose(pa["cov6"][ia_][big][:, 3:, 3:], pb["cov6"][ib_][big][:, 3:, 3:], rtol=1e-9)
    ev = np.abs(pa["eigvar"][ia_][big] / pb["eigvar"][ib_][big] - 1.0)
    assert np.all(np.median(ev, axis=0) < 0.03)
    assert a.stats()["lufa_steps"] > 1000 and b.stats()["lufa_steps"] == 0


def corner_points(rng, n, floor=True, wall=True):
    """Floor z = 0.75 (x >= 0.85) and wall x = 0.75 (z >= 0.85) inside the root voxel [0, 1.6)^3.

    The 10 cm gap at the edge keeps each surface in its own half-size child: the root is not planar,
    its children are."""
    parts = []
    if floor:
        parts.append(np.c_[rng.uniform(0.85, 1.55, n), rng.uniform(0.05, 1.55, n), np.full(n, 0.75)])
    if wall:
        parts.append(np.c_[np.full(n, 0.75), rng.uniform(0.05, 1.55, n), rng.uniform(0.85, 1.55, n)])
    return np.concatenate(parts)


@pytest.mark.parametrize("staged", [False, True])
def test_corner_splits_without_losing_points(staged):
    rng = np.random.default_rng(3)
    sensor = np.array([3.0, 0.8, 2.0])
    vm = VoxelMap(update_size_threshold=0)
    total = 0
    if staged:
        # floor first: the root is one plane; then the wall makes it non-planar -> split with its buffer
        p, c = noisy(rng, corner_points(rng, 150, wall=False), sensor)
        vm.update(p, c, sensor_pos=sensor)
        total += len(p)
        pl = vm.planes()
        assert pl["id"].size == 1 and pl["layer"][0] == 0
        for _ in range(5):
            p, c = noisy(rng, corner_points(rng, 30, floor=False), sensor)
            vm.update(p, c, sensor_pos=sensor)
            total += len(p)
    else:
        p, c = noisy(rng, corner_points(rng, 150), sensor)
        vm.update(p, c, sensor_pos=sensor)
        total += len(p)
    st = vm.stats()
    assert st["roots"] == 1
    assert st["splits"] >= 1
    assert st["voxels_per_layer"][1] >= 2
    assert st["points_absorbed"] == total
    assert st["points_in_leaves"] == total       # every buffered point reached a leaf 
    assert st["points_stored"] == total
    pl = vm.planes()
    # the four half-size children (2 floor, 2 wall halves along y) are planes holding every point
    assert np.all(pl["layer"] == 1) and pl["id"].size == 4
    assert pl["count"].sum() == total
    ax = np.abs(pl["normal"])
    assert (ax[:, 2] > 0.9999).sum() == 2 and (ax[:, 0] > 0.9999).sum() == 2
    assert np.all(pl["normal"][ax[:, 2] > 0.9999, 2] > 0) and np.all(pl["normal"][ax[:, 0] > 0.9999, 0] > 0)


def _traversal(points, covs, normal):
    """Independent O(n) rigorous statistics (eqs. (11), (13)) with the normal sign of the map's plane."""
    n, q, evals, cov6, eigvar = rigorous_plane_covariance(points, covs)
    if n @ normal < 0:
        f = np.diag([-1.0] * 3 + [1.0] * 3)
        cov6 = f @ cov6 @ f
    return q, evals, cov6, eigvar


@pytest.mark.parametrize("offset", [0.0, 3200.0])
def test_rigorous_planes_equal_the_traversal_of_their_points(offset):
    """The map refits from moments accumulated over batches (and routed through a split): every plane equals the
    O(n) rigorous form over exactly the points that fell into its cube, near the origin and 3.2 km away."""
    rng = np.random.default_rng(11)
    sensor = np.array([3.0, 0.8, 2.0]) + offset
    vm = VoxelMap(mode="rigorous", update_size_threshold=0)
    seen = []
    for k in range(6):
        p, c = noisy(rng, corner_points(rng, 40) + offset, sensor)
        vm.update(p, c, sensor_pos=sensor)
        seen.append((p, c))
    P = np.concatenate([s[0] for s in seen])
    C = np.concatenate([s[1] for s in seen])
    pl = vm.planes()
    assert vm.stats()["splits"] >= 1 and pl["id"].size == 4
    for i in range(pl["id"].size):
        h = vm.voxel_size / 2.0 ** pl["layer"][i] / 2.0
        inside = np.all(np.abs(P - pl["voxel_center"][i]) <= h, axis=1)
        assert inside.sum() == pl["count"][i]
        q, evals, cov6, eigvar = _traversal(P[inside], C[inside], pl["normal"][i])
        np.testing.assert_allclose(pl["center"][i], q, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(pl["evals"][i], evals, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(pl["cov6"][i], cov6, rtol=1e-6, atol=1e-9 * np.abs(cov6).max())
        np.testing.assert_allclose(pl["eigvar"][i], eigvar, rtol=1e-6, atol=1e-9 * eigvar.max())


def test_points_on_a_line_make_no_plane():
    """Points on a line determine no plane (and the moments form would divide its rounding by their vanishing
    eigen-gap, cov6 ~1e3 instead of ~1e-4): the voxel is not taken for a plane; the same points with a second
    direction are."""
    rng = np.random.default_rng(5)
    t = rng.uniform(0.1, 1.5, 12)
    line = np.c_[t, 0.3 + 0.2 * t, np.full(12, 0.7)]
    covs = np.tile(np.eye(3) * 1e-6, (12, 1, 1))
    sensor = np.array([0.8, 0.8, 3.0])
    vm = VoxelMap(mode="rigorous", update_size_threshold=0, max_layer=0)
    vm.update(line, covs, sensor_pos=sensor)
    assert vm.planes()["id"].size == 0 and vm.stats()["points_absorbed"] == 12
    patch = line.copy()
    patch[::2, 1] += 0.3  # a second in-plane direction: the horizontal plane z = 0.7
    vm2 = VoxelMap(mode="rigorous", update_size_threshold=0, max_layer=0)
    vm2.update(patch, covs, sensor_pos=sensor)
    pl = vm2.planes()
    assert pl["id"].size == 1 and abs(pl["normal"][0, 2]) > 0.999999
    q, evals, cov6, eigvar = _traversal(patch, covs, pl["normal"][0])
    np.testing.assert_allclose(pl["cov6"][0], cov6, rtol=1e-6, atol=1e-9 * np.abs(cov6).max())


def plane_map(rng, sensor, n=600, extent=(0.0, 1.6), z=0.3, **kw):
    """A single horizontal plane z = z over [extent]^2 (one root voxel for the default extent)."""
    p = np.c_[rng.uniform(*extent, n), rng.uniform(*extent, n), np.full(n, z)]
    p, c = noisy(rng, p, sensor)
    vm = VoxelMap(update_size_threshold=0, **kw)
    vm.update(p, c, sensor_pos=sensor)
    return vm


def sigma2_numpy(a, p, cov_p):
    """Independent sigma^2 = J Sigma J^T + n^T Sigma_p n with J = [(p - q)^T, -n^T]."""
    J = np.concatenate([p - a.center, -a.normal], axis=1)
    return (np.einsum("ni,nij,nj->n", J, a.plane_cov, J)
            + np.einsum("ni,nij,nj->n", a.normal, cov_p, a.normal))


def test_association_residual_sigma_and_5_sigma_rejection():
    rng = np.random.default_rng(11)
    sensor = np.array([0.8, 0.8, 2.5])
    vm = plane_map(rng, sensor)
    q = np.c_[rng.uniform(0.3, 1.3, 50), rng.uniform(0.3, 1.3, 50), np.full(50, 0.3)]
    cq = sensor_cov(q, sensor)
    a0 = vm.associate(q, cq, sensor_pos=sensor)
    assert a0.valid.all()
    assert np.all(a0.normal[:, 2] > 0.999)                         # oriented towards the sensor
    s = np.sqrt(sigma2_numpy(a0, q, cq))
    np.testing.assert_allclose(a0.sigma2, s ** 2, rtol=1e-10)
    # residual is the signed n^T (p - q) (eq. 22)
    for k_sig, expect in ((1.0, True), (2.5, True), (5.0, False), (-5.0, False), (-1.0, True)):
        qk = q.copy()
        qk[:, 2] = q[:, 2] + k_sig * s
        a = vm.associate(qk, cq, sensor_pos=sensor)
        assert np.all(a.valid == expect), (k_sig, a.valid.mean())
        if expect:
            r_ref = np.einsum("ni,ni->n", a.normal, qk - a.center)
            np.testing.assert_allclose(a.residual, r_ref, atol=1e-12)
            # signed: moving the point k sigma along the normal moves the residual by k sigma n_z
            np.testing.assert_allclose(a.residual - a0.residual, k_sig * s * a.normal[:, 2], atol=1e-12)
    assert a0.plane_cov.shape == (50, 6, 6)
    np.testing.assert_allclose(a0.plane_cov, np.swapaxes(a0.plane_cov, 1, 2), atol=1e-15)
    # the plane's share of sigma^2 (the filter's eq. (23) weight adds the LiDAR-frame point term to it)
    J = np.concatenate([q - a0.center, -a0.normal], axis=1)
    np.testing.assert_allclose(a0.plane_var, np.einsum("ni,nij,nj->n", J, a0.plane_cov, J), rtol=1e-10)
    assert np.all(a0.plane_var > 0) and np.all(a0.plane_var < a0.sigma2)
    lean = vm.associate(q, cq, sensor_pos=sensor, with_plane_cov=False)
    assert lean.plane_cov.shape == (0, 6, 6)
    for f in ("valid", "normal", "center", "residual", "sigma2", "plane_var"):
        assert np.array_equal(getattr(lean, f), getattr(a0, f)), f


def test_association_picks_right_plane_and_normal_check():
    rng = np.random.default_rng(5)
    sensor = np.array([3.0, 0.8, 2.0])
    vm = VoxelMap(update_size_threshold=0)
    p, c = noisy(rng, corner_points(rng, 400), sensor)
    vm.update(p, c, sensor_pos=sensor)
    # near the wall (x = 0.75), well above the floor; near the floor, far from the wall
    qw = np.c_[np.full(20, 0.75), rng.uniform(0.2, 1.4, 20), rng.uniform(1.0, 1.5, 20)]
    qf = np.c_[rng.uniform(1.0, 1.5, 20), rng.uniform(0.2, 1.4, 20), np.full(20, 0.75)]
    for qq, axis in ((qw, 0), (qf, 2)):
        a = vm.associate(qq, sensor_cov(qq, sensor), sensor_pos=sensor)
        assert a.valid.all()
        assert np.all(np.abs(a.normal[:, axis]) > 0.999)
        assert np.all(np.abs(a.residual) < 0.02)
    # seen from behind the wall (sensor at x < 0.75): the wall's oriented normal faces away -> rejected
    behind = np.array([-2.0, 0.8, 1.2])
    a = vm.associate(qw, sensor_cov(qw, behind), sensor_pos=behind)
    assert not a.valid.any()
    # without a sensor position no normal check
    a = vm.associate(qw, sensor_cov(qw, behind))
    assert a.valid.all()


def test_in_plane_gate():
    rng = np.random.default_rng(8)
    sensor = np.array([0.8, 0.8, 2.5])
    # a small patch in the middle of one root voxel: x, y in [0.6, 1.0]; lambda_max ~ 0.4^2 / 12
    p = np.c_[rng.uniform(0.6, 1.0, 300), rng.uniform(0.6, 1.0, 300), np.full(300, 0.3)]
    p, c = noisy(rng, p, sensor)
    vm = VoxelMap(update_size_threshold=0)
    vm.update(p, c, sensor_pos=sensor)
    pl = vm.planes()
    assert pl["id"].size == 1
    gate = 3.0 * np.sqrt(pl["evals"][0, 2])
    q0 = pl["center"][0]
    u3 = np.linalg.eigh(np.cov(p.T))[1][:, 2]
    inside = (q0 + 0.9 * gate * u3)[None]
    outside = (q0 + 1.1 * gate * u3)[None]
    assert np.all((inside >= 0) & (inside < 1.6)) and np.all((outside >= 0) & (outside < 1.6))
    assert vm.associate(inside, sensor_cov(inside, sensor), sensor_pos=sensor).valid[0]
    assert not vm.associate(outside, sensor_cov(outside, sensor), sensor_pos=sensor).valid[0]


def test_neighbour_root_lookup_in_metric_coordinates():
    rng = np.random.default_rng(2)
    sensor = np.array([0.8, 0.8, 2.5])
    vm = plane_map(rng, sensor)      # plane only in root (0, 0, 0): [0, 1.6)^3
    # a few points in root (1, 0, 0) so that it exists but has no plane
    junk = rng.uniform([1.7, 0.1, 0.9], [3.1, 1.5, 1.5], (4, 3))
    vm.update(junk, sensor_cov(junk, sensor), sensor_pos=sensor)
    assert vm.stats()["roots"] == 2 and vm.stats()["planes"] == 1
    q = np.array([[1.62, 0.8, 0.3],      # just across the x boundary: neighbour (0,0,0) via -x
                  [0.8, 1.63, 0.3],      # across y into a root that does not exist
                  [0.8, -0.02, 0.3],     # across the lower y boundary: neighbour via +y
                  [2.4, 0.8, 0.3]])      # centre of root (1,0,0): no neighbour within a quarter
    a = vm.associate(q, sensor_cov(q, sensor), sensor_pos=sensor)
    assert a.valid.tolist() == [True, True, True, False]
    assert np.all(a.center[:3, 0] < 1.6) and np.all(a.center[:3, 1] < 1.6)
    # the nearest face decides: x is 0.02 m across, y is 0.3 m inside its quarter band
    q2 = np.array([[1.62, 1.9, 0.3]])    # root (1,1,0): x face 0.02 m away, y face 0.3 m away
    a2 = vm.associate(q2, sensor_cov(q2, sensor), sensor_pos=sensor)
    assert not a2.valid[0]               # the x neighbour (0,1,0) has no plane; (0,0,0) is diagonal


def test_pruning_bounds_the_map_and_reports_removed_planes():
    rng = np.random.default_rng(4)
    vm = VoxelMap(det_range=30.0, update_size_threshold=0, initial_nodes=64)
    ids_seen = set()
    n_removed = 0
    max_roots = 0
    for step in range(30):
        x0 = 4.0 * step
        sensor = np.array([x0, 0.0, 1.5])
        p = np.c_[rng.uniform(x0 - 10, x0 + 10, 3000), rng.uniform(-3, 3, 3000), np.full(3000, 0.05)]
        p, c = noisy(rng, p, sensor)
        vm.update(p, c, sensor_pos=sensor)
        vm.prune(sensor)
        ex = vm.export_planes()
        ids_seen.update(ex["id"].tolist())
        assert set(ex["removed"].tolist()) <= ids_seen
        n_removed += ex["removed"].size
        max_roots = max(max_roots, vm.stats()["roots"])
    vm.prune(sensor, force=True)
    st = vm.stats()
    # every remaining root centre is within det_range of the last position
    centers = vm._store.nodes.vcenter[np.array(list(vm._dict.values()))]
    assert np.all(np.linalg.norm(centers - sensor, axis=1) <= 30.0)
    assert st["pruned_roots"] > 0 and n_removed > 0
    # the map holds a bounded window: (2 * 30 m) x 6 m of ground at 1.6 m roots, not the 136 m driven
    assert max_roots <= (2 * 31 / 1.6 + 2) * (6 / 1.6 + 2)
    # freed nodes are reused: the high-water mark stays near the live count, far below all ever created
    from loglio2_ros.core import voxel_map_storage as St
    created = vm._store.meta[St.M_UID]
    assert created > 300
    assert vm._store.meta[St.M_NODE_HWM] < 0.7 * created


def test_export_basis_extents_and_changed_only():
    rng = np.random.default_rng(9)
    sensor = np.array([0.8, 0.8, 2.5])
    vm = plane_map(rng, sensor, extent=(0.0, 3.2))       # 4 roots
    ex = vm.export_planes()
    m = ex["id"].size
    assert m == 4 and ex["removed"].size == 0 and ex["changed"].all()
    B = ex["basis"]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", B, B), np.tile(np.eye(3), (m, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(B), 1.0, atol=1e-9)
    pl = vm.planes()
    order = np.argsort(pl["id"])
    eo = np.argsort(ex["id"])
    np.testing.assert_allclose(np.abs(B[eo, :, 2]), np.abs(pl["normal"][order]), atol=1e-12)
    np.testing.assert_allclose(B[eo, :, 2], pl["normal"][order], atol=1e-12)
    np.testing.assert_allclose(ex["extents"][eo], 3 * np.sqrt(pl["evals"][order][:, ::-1]), rtol=1e-12)
    np.testing.assert_allclose(ex["trace_nn"][eo], np.trace(pl["cov6"][order][:, :3, :3], axis1=1, axis2=2))
    assert vm.export_planes()["id"].size == 0                        # nothing changed since
    assert vm.export_planes(changed_only=False)["id"].size == 4
    # new points in one root only -> only that plane is resent
    p = np.c_[rng.uniform(0.1, 1.5, 50), rng.uniform(0.1, 1.5, 50), np.full(50, 0.3)]
    p, c = noisy(rng, p, sensor)
    vm.update(p, c, sensor_pos=sensor)
    ex2 = vm.export_planes()
    assert ex2["id"].size == 1
    assert np.all(ex2["center"][0, :2] < 1.6)


def test_orientation_from_ring_fals_normals():
    rng = np.random.default_rng(12)
    p = np.c_[rng.uniform(0, 1.6, 300), rng.uniform(0, 1.6, 300), np.full(300, 0.3)]
    sensor = np.array([0.8, 0.8, 2.5])
    p, c = noisy(rng, p, sensor)
    for sign in (1.0, -1.0):
        nrm = np.tile([0.0, 0.0, sign], (300, 1)) + rng.normal(0, 0.05, (300, 3))
        vm = VoxelMap(update_size_threshold=0)
        vm.update(p, c, normals_w=nrm)                    # normals win over (absent) sensor
        assert vm.planes()["normal"][0, 2] * sign > 0.999
        vm2 = VoxelMap(update_size_threshold=0)
        vm2.update(p, c, normals_w=nrm, sensor_pos=sensor)  # normals take precedence over the sensor
        assert vm2.planes()["normal"][0, 2] * sign > 0.999


def test_freeze_at_n_max_counts_every_point():
    rng = np.random.default_rng(13)
    sensor = np.array([0.8, 0.8, 2.5])
    vm = VoxelMap(max_points_size=300, n_min=100, n_ctn=50, update_size_threshold=0)
    total = 0
    for _ in range(8):
        p = np.c_[rng.uniform(0.1, 1.5, 60), rng.uniform(0.1, 1.5, 60), np.full(60, 0.3)]
        p, c = noisy(rng, p, sensor)
        vm.update(p, c, sensor_pos=sensor)
        total += 60
    st = vm.stats()
    assert st["frozen"] == 1
    assert st["points_absorbed"] == 300
    assert st["dropped_frozen"] == total - 300
    assert st["points_stored"] == 0                          # released once frozen
    assert vm.planes()["count"][0] == 300
    # a frozen plane still associates
    q = np.array([[0.8, 0.8, 0.3]])
    assert vm.associate(q, sensor_cov(q, sensor), sensor_pos=sensor).valid[0]


def test_nonfinite_and_bad_shapes():
    vm = VoxelMap()
    p = np.array([[0.1, 0.2, 0.3], [np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]])
    c = np.tile(np.eye(3) * 1e-4, (3, 1, 1))
    info = vm.update(p, c)
    assert info["dropped_nonfinite"] == 2 and info["absorbed"] == 1
    a = vm.associate(p, c)
    assert not a.valid.any()
    with pytest.raises(ValueError):
        vm.update(p[:, :2], c)
    with pytest.raises(ValueError):
        vm.update(p, c[:2])
    with pytest.raises(ValueError):
        VoxelMap(mode="fast")
    with pytest.raises(ValueError):
        VoxelMap(layer_point_size=[5, 5], max_points_size=4)


def test_storage_grows_without_losing_state():
    rng = np.random.default_rng(21)
    sensor = np.array([5.0, 5.0, 2.0])
    vm = VoxelMap(initial_nodes=16, initial_chunks=16, update_size_threshold=0)
    ref = VoxelMap(update_size_threshold=0)
    p = np.c_[rng.uniform(0, 10, 4000), rng.uniform(0, 10, 4000), np.full(4000, 0.2)]
    p, c = noisy(rng, p, sensor)
    for s in range(0, 4000, 1000):
        vm.update(p[s:s + 1000], c[s:s + 1000], sensor_pos=sensor)
        ref.update(p[s:s + 1000], c[s:s + 1000], sensor_pos=sensor)
    assert vm.stats()["node_capacity"] > 16 and vm.stats()["chunk_capacity"] > 100
    a, b = vm.planes(), ref.planes()
    assert np.array_equal(np.sort(a["count"]), np.sort(b["count"]))
    oa, ob = np.argsort(a["id"]), np.argsort(b["id"])
    np.testing.assert_allclose(a["cov6"][oa], b["cov6"][ob], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("n", [1, 2, 31, 32, 33, 1000, 5821])
def test_insertion_order_sort_is_stable(n):
    """The map's insertion-order sort equals numpy's stable sort by root key (ties keep their order)."""
    from loglio2_ros.core.voxel_map_update import _merge_sort_by
    rng = np.random.default_rng(n)
    key = np.repeat(rng.integers(0, 40, n // 3 + 1), 3)[:n].astype(np.int64)  # short runs, many ties
    key[rng.random(n) < 0.2] = 7  # and ties far apart
    order = rng.permutation(n).astype(np.int64)
    expect = order[np.argsort(key, kind="stable")]
    _merge_sort_by(key.copy(), order, n)
    assert np.array_equal(order, expect)
