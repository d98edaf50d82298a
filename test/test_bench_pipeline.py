"""`loglio2 bench pipeline`'s map update by mode: the modes really differ in how the
planes are updated, and each reports a plausible map-update time and ATE."""
import pytest

from loglio2_ros.bench.pipeline import map_update_by_mode
from loglio2_ros.core.config import Config
from loglio2_ros.sim import generate


@pytest.fixture(scope="module")
def by_mode():
    rec = generate("street", seed=4, duration=4.0, lidar="hdl32")
    return map_update_by_mode(rec, Config.from_flat(rec.params), modes=("loglio2", "log2i"), repeats=1)


def test_lufa_mode_takes_lufa_steps_and_rigorous_mode_none(by_mode):
    # n_min = 200: the ground voxels pass it within 4 s, so LUFA runs in loglio2 mode only
    assert by_mode["loglio2"]["lufa_steps"] > 100
    assert by_mode["log2i"]["lufa_steps"] == 0
    assert by_mode["log2i"]["rigorous_updates"] > by_mode["loglio2"]["rigorous_updates"]
    for m in ("loglio2", "log2i"):
        assert by_mode[m]["ate_rmse_m"] < 0.03
        assert 0.0 < by_mode[m]["map_update_ms"] < by_mode[m]["total_ms"]
