"""`loglio2 bench pipeline`'s map update by mode (issue 4's comparison): the modes really differ in how the
planes are updated, and the ratio reported is the one of the figures reported."""
import pytest

from loglio2_ros.bench.pipeline import PAPER_MAP_UPDATE_MS, map_update_by_mode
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


def test_ratio_is_the_quotient_of_the_reported_means(by_mode):
    r = by_mode["loglio2"]["map_update_ms"] / by_mode["log2i"]["map_update_ms"]
    assert by_mode["ratios"]["loglio2/log2i"] == pytest.approx(r, rel=1e-12)
    assert by_mode["paper_ratios"]["loglio2/log2i"] == pytest.approx(19.13 / 28.67, rel=1e-12)
    assert set(PAPER_MAP_UPDATE_MS) == {"loglio2", "log2i", "pvlio"}
