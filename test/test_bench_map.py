"""`loglio2 bench map`: its scans are simulated street sweeps brought into one world frame by the exact
LiDAR pose of every return, and the benchmark writes both maps' figures."""
import json
import types

import numpy as np
import pytest
from scipy.spatial import cKDTree

from loglio2_ros.bench import map as M

MEDIAN_NN_BOUND_M = 0.37   # about 2x the measured median (0.4 m leaf centroids of two sweeps)


@pytest.fixture(scope="module")
def scans():
    return M.make_scans(4, 0.4, seed=0)


def test_scans_share_one_world_frame(scans):
    (p0, c0, o0), (p3, c3, o3) = scans[0], scans[3]
    assert np.linalg.norm(o3 - o0) > 0.3           # the sensor moved between the two scans
    # returns of scan 3 near the sensor lie on the surfaces scan 0 saw: a wrong pose or an undistortion
    # with the wrong sign puts them decimetres off
    near = np.linalg.norm(p3 - o3, axis=1) < 15.0
    d, _ = cKDTree(p0).query(p3[near])
    print(f"median distance to scan 0: {np.median(d):.3f} m over {near.sum()} points")
    assert np.median(d) < MEDIAN_NN_BOUND_M
    ev = np.linalg.eigvalsh(c3)
    np.testing.assert_allclose(c3, np.swapaxes(c3, 1, 2), atol=1e-15)
    assert ev.min() > 0.0


def test_cli_writes_both_maps(tmp_path, scans, monkeypatch):
    monkeypatch.setattr(M, "make_scans", lambda n, leaf, seed=0: scans[:n])
    out = tmp_path / "map.json"
    args = types.SimpleNamespace(scans=3, leaf=0.4, assoc_calls=1, seed=0, json=str(out))
    assert M.run_cli(args) == 0
    res = json.loads(out.read_text())
    for mode in ("lufa", "rigorous"):
        r = res[mode]
        assert r["update_ms_mean"] > 0 and len(r["update_ms_series"]) == args.scans
        assert 0.5 < r["valid_fraction_mean"] <= 1.0 and r["map"]["planes"] > 0
