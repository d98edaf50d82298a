"""Background JIT warm-up (issue 8): the helper process compiles the pipeline's back half into numba's cache with
the pipeline's own signatures, so a fresh process finds those kernels there instead of compiling them."""
import json
import os
import subprocess
import sys

from loglio2_ros import warmup

BACK_HALF = {  # kernels the helper owns: none of them may compile again in the main process
    "loglio2_ros.core.voxel_map_kernels.associate_kernel",
    "loglio2_ros.core.voxel_map_kernels.prune_kernel",
    "loglio2_ros.core.uncertainty._world_cov_nb",
    "loglio2_ros.core.uncertainty._point_covariance_nb",
    "loglio2_ros.core.imu._propagate_nb",
    "loglio2_ros.core.imu._undistort_nb",
}
FRONT = {"loglio2_ros.core.voxel_map_kernels.insert_points", "loglio2_ros.core.ring_fals._fals_normals"}

_PIPELINE = """
import json
from loglio2_ros.bench.pipeline import warmup_seconds
print(json.dumps(warmup_seconds(per_kernel=True)[1]))
"""


def test_helper_compiles_the_back_half_with_the_pipelines_signatures(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), LOGLIO2_NO_BACKGROUND_JIT="1")
    subprocess.run([sys.executable, "-m", "loglio2_ros.warmup"], env=env, check=True, timeout=600)
    r = subprocess.run([sys.executable, "-c", _PIPELINE], env=env, check=True, timeout=600, capture_output=True,
                       text=True)
    compiled = set(json.loads(r.stdout.strip().splitlines()[-1]))
    assert not compiled & BACK_HALF, compiled & BACK_HALF
    assert FRONT <= compiled  # the front is the main process's own (and the cache dir really was cold)


def test_not_started_when_disabled_or_twice(monkeypatch):
    monkeypatch.setattr(warmup, "_started", None)
    monkeypatch.setenv("LOGLIO2_NO_BACKGROUND_JIT", "1")
    assert warmup.start_background_warmup() is None
    monkeypatch.delenv("LOGLIO2_NO_BACKGROUND_JIT")
    monkeypatch.setattr(warmup, "_cache_is_cold", lambda: False)  # warm cache: nothing to do
    assert warmup.start_background_warmup() is None and warmup._started is False
    assert warmup.start_background_warmup() is None  # once per process
