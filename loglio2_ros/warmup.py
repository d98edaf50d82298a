"""JIT warm-up: compile the pipeline's numba kernels into numba's on-disk cache before the first scans need them.

Two entry points, both used by the entry points of the package (CLI, node `main`), never by the core:

- `warm_all` (`loglio2 warmup`): compiles every kernel a pipeline run uses, in every `odometry.mode`, with a
  progress bar, for installers and Dockerfiles; a later process only loads them.
- `start_background_warmup`: with a cold cache, starts one helper process that compiles the kernels the pipeline
  needs a little later (the map's plane callees, then association, covariances, IMU, downsampling: `warm_back_half`)
  while this process compiles those of the first scan as it reaches them (numba compiles under a global lock, so
  threads cannot share the work; cache files are written atomically, so either process loads what the other
  finished). Skipped when numba's JIT is disabled or LOGLIO2_NO_BACKGROUND_JIT is set; the helper is stopped when
  this process exits and leaves by itself when this process is killed.

The cache counts as warm once a warm-up (either entry point) has completed and written its marker file
(`cache_marker`) for these sources, numba and Python; the marker sits beside numba's cache.
`python -m loglio2_ros.warmup` runs the helper's work in the foreground (what the helper process runs).
"""
import atexit
import hashlib
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

_ENV_OFF = "LOGLIO2_NO_BACKGROUND_JIT"
_started = None
_PKG = Path(__file__).resolve().parent


def warm_back_half() -> None:
    """Call, once, through the pipeline's own wrappers (they normalise dtypes and layouts, so the compiled
    signatures are the pipeline's): the map's plane callees (`voxel_map.warm_up_callees`; the main process reaches
    the map kernels a few seconds in and then finds their heaviest callees cached), then the kernels the pipeline
    first needs at its second scan: association, world covariances, IMU propagation and undistortion, point
    covariances, downsampling, the point-to-plane Jacobian, the state difference. Ring FALS, pre-processing and the
    map kernels themselves are the main process's (it needs them at once)."""
    from loglio2_ros.core import ieskf, preprocess, voxel_map
    from loglio2_ros.core.imu import process_noise, propagate, undistort
    from loglio2_ros.core.measurements import ImuSamples
    from loglio2_ros.core.uncertainty import point_covariance, world_covariance

    voxel_map.warm_up_callees()
    rng = np.random.default_rng(0)
    n = 64
    pts = np.c_[rng.uniform(0.1, 1.5, n), rng.uniform(0.1, 1.5, n), np.full(n, 0.3)] + [5.0, 0.0, 0.0]
    times = np.linspace(0.0, 0.1, n)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    eye = np.eye(3)
    cov = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    voxel_map.VoxelMap().associate(pts, cov, sensor_pos=np.zeros(3), with_plane_cov=False)  # an empty map will do
    world_covariance(pts, cov, eye, np.zeros(3), eye, np.zeros(3), 1e-4 * eye, 1e-4 * eye)
    t = np.linspace(0.0, 0.1, 21)
    imu = ImuSamples(t, np.zeros((21, 3)), np.tile([0.0, 0.0, 9.81], (21, 1)))
    state, P, traj = propagate(ieskf.State(), np.eye(ieskf.DIM) * 1e-4, imu, 0.0, 0.1,
                               process_noise(1e-3, 1e-2, 1e-5, 1e-4), 1.0)
    undistort(pts, times, 0.0, traj, eye, np.zeros(3))
    point_covariance(pts, 0.04, 1e-3, plane_normals=normals, point_normals=normals, roughness_eta=0.005,
                     incident_scale=0.5, incident_max=0.005)
    preprocess.voxel_downsample(pts, times, normals, 0.4)
    ieskf.point_to_plane_jacobian(eye, pts, normals)
    state.boxplus(state.boxminus(ieskf.State()))


def _warm_pipeline(mode: str, rec) -> None:
    """One offline pipeline run in `mode` on a short recording: every kernel of that mode, with its signatures."""
    from loglio2_ros.core.config import Config
    from loglio2_ros.offline import run_pipeline_on_recording

    cfg = Config.from_flat(rec.params)
    cfg.odometry.mode = mode
    run_pipeline_on_recording(rec, cfg)


def warm_all(progress: bool = True) -> float:
    """Compile (or load) every kernel of a pipeline run in every odometry mode into numba's cache, then write the
    marker. Returns the seconds it took. progress: a tqdm bar over the steps."""
    from tqdm import tqdm

    from loglio2_ros.core.config import MODES

    t0 = time.perf_counter()
    rec_box = []

    def recording():
        from loglio2_ros.sim import generate
        rec_box.append(generate("street", seed=0, duration=1.6, lidar="hdl32", n_cols=256))

    steps = [("simulator", recording), ("map and back-half kernels", warm_back_half)]
    steps += [(f"pipeline, mode {m}", (lambda m=m: _warm_pipeline(m, rec_box[0]))) for m in MODES]
    with tqdm(steps, desc="compiling kernels", unit="step", disable=not progress, file=sys.stderr) as bar:
        for name, fn in bar:
            bar.set_postfix_str(name)
            fn()
    mark_cache_warm()
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------- marker
def cache_marker() -> Path:
    """Marker file of a complete warm-up: in NUMBA_CACHE_DIR when set (numba.config.CACHE_DIR), else in the
    package's __pycache__ (numba's default cache place for a writable install), else in ~/.cache/loglio2_ros. Its
    name carries a digest of the package's sources (names, sizes, mtimes), the numba and the Python version."""
    import numba
    from numba.core import config

    h = hashlib.sha1(f"{numba.__version__} {sys.version}".encode())
    for f in sorted(_PKG.rglob("*.py")):
        st = f.stat()
        h.update(f"{f.relative_to(_PKG)} {st.st_size} {st.st_mtime_ns}".encode())
    name = f"loglio2_ros-warm-{h.hexdigest()[:16]}"
    if config.CACHE_DIR:
        return Path(config.CACHE_DIR) / name
    here = _PKG / "__pycache__"
    if os.access(_PKG, os.W_OK) and (not here.exists() or os.access(here, os.W_OK)):
        return here / name
    return Path.home() / ".cache" / "loglio2_ros" / name


def mark_cache_warm() -> None:
    """Write the marker (a failure to write only means the next start warms up again)."""
    try:
        m = cache_marker()
        m.parent.mkdir(parents=True, exist_ok=True)
        m.write_text(f"{time.time():.0f}\n")
    except OSError as e:
        log.debug("warm-up marker not written: %s", e)


def _cache_is_cold() -> bool:
    """True unless numba's JIT is disabled or a complete warm-up wrote its marker for these sources."""
    from numba.core.config import DISABLE_JIT
    if DISABLE_JIT:
        return False
    return not cache_marker().exists()


# ---------------------------------------------------------------------------------------------------- helper
def start_background_warmup():
    """Start the helper process, once per process; not when it was already started, when numba's JIT is
    disabled, when LOGLIO2_NO_BACKGROUND_JIT is set or when the cache is warm. Returns the Popen or None."""
    global _started
    if _started is not None or os.environ.get(_ENV_OFF):
        return None
    if not _cache_is_cold():
        _started = False
        return None
    env = dict(os.environ, **{_ENV_OFF: "helper"})  # the helper must not start helpers of its own
    try:
        _started = subprocess.Popen([sys.executable, "-m", "loglio2_ros.warmup"], env=env,
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
    except OSError as e:  # no fork possible: the kernels compile in this process as they are needed
        log.debug("background JIT warm-up not started: %s", e)
        _started = False
        return None
    atexit.register(_stop, _started)
    return _started


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.terminate()  # a cache file being written is a temporary name until complete: nothing half-written
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()


def _exit_with_parent() -> None:
    """In the helper: leave as soon as the process that started it is gone (killed without its atexit)."""
    import threading

    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


def run_cli(args) -> int:
    """`loglio2 warmup`: compile every kernel into numba's cache and print the time it took."""
    seconds = warm_all(progress=not args.no_progress)
    print(f"kernels compiled into numba's cache in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    if os.environ.get(_ENV_OFF) == "helper":
        _exit_with_parent()
    warm_back_half()
    mark_cache_warm()
