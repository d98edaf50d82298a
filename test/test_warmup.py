"""JIT warm-up: `loglio2 warmup` compiles every kernel a pipeline run uses into numba's cache; the background helper
compiles the pipeline's back half with the pipeline's own signatures, so a fresh process finds those kernels there
instead of compiling them."""
import json
import os
import subprocess
import sys

from loglio2_ros import warmup

BACK_HALF = {  # kernels the helper owns: none of them may compile again in the main process
    "loglio2_ros.core.voxel_map_association.associate_kernel",
    "loglio2_ros.core.uncertainty._world_cov_nb",
    "loglio2_ros.core.uncertainty._point_covariance_nb",
    "loglio2_ros.core.imu._propagate_nb",
    "loglio2_ros.core.imu._undistort_nb",
}
FRONT = {"loglio2_ros.core.voxel_map_update.insert_points", "loglio2_ros.core.ring_fals._fals_normals"}

_PIPELINE = """
import json
from loglio2_ros.bench.pipeline import warmup_seconds
print(json.dumps(warmup_seconds(per_kernel=True)[1]))
"""


def test_warmup_command_compiles_every_kernel_a_pipeline_run_uses(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), LOGLIO2_NO_BACKGROUND_JIT="1")
    r = subprocess.run([sys.executable, "-m", "loglio2_ros.cli", "warmup"], env=env, check=True, timeout=900,
                       capture_output=True, text=True)
    assert "compiling kernels" in r.stderr and "kernels compiled into numba's cache in" in r.stdout
    check = _PIPELINE + "from loglio2_ros import warmup\nprint(warmup._cache_is_cold())\n"
    r = subprocess.run([sys.executable, "-c", check], env=env, check=True, timeout=600, capture_output=True,
                       text=True)
    lines = r.stdout.strip().splitlines()
    ours = {k for k in json.loads(lines[-2]) if k.startswith("loglio2_ros.")}
    assert ours == set()  # nothing of ours left to compile: every kernel loads from the cache
    assert lines[-1] == "False"  # and the marker says so: no helper is started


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


def test_helper_is_stopped_at_exit_and_leaves_with_its_parent(tmp_path):
    """The parent's exit stops the helper (atexit); a parent killed outright leaves no helper behind either."""
    import signal
    import time

    code = ("import os, sys, time\n"
            "from loglio2_ros import warmup\n"
            "warmup._cache_is_cold = lambda: True\n"
            "p = warmup.start_background_warmup()\n"
            "print(p.pid, flush=True)\n"
            "time.sleep(float(sys.argv[1]))\n")
    env = {k: v for k, v in os.environ.items() if k != "LOGLIO2_NO_BACKGROUND_JIT"}
    env["NUMBA_CACHE_DIR"] = str(tmp_path)
    for how in ("exit", "kill"):
        parent = subprocess.Popen([sys.executable, "-c", code, "0.5" if how == "exit" else "60"], env=env,
                                  stdout=subprocess.PIPE, text=True)
        child = int(parent.stdout.readline())
        if how == "kill":
            time.sleep(0.5)
            parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            try:  # reap it if it is our grandchild turned zombie under a subreaper
                os.waitpid(child, os.WNOHANG)
            except ChildProcessError:
                pass
            time.sleep(0.1)
        else:
            os.kill(child, signal.SIGKILL)
            raise AssertionError(f"helper {child} still running {how=}")
