"""JIT warm-up on the second core: a helper process compiles part of the pipeline's kernels.

With a cold numba cache the first scans of a fresh process wait for the compilation of every kernel, one after
the other (numba compiles under a global lock, so threads cannot share the work). `start_background_warmup`
starts one helper process that compiles, into the same on-disk cache, the plane kernels map insertion calls and
the kernels the pipeline first needs at its second scan (IMU, association, covariances, downsampling) while
this process compiles those of the first scan (Ring FALS, pre-processing, map insertion) as it reaches them;
when this process gets to a kernel the helper has finished, numba loads it from the cache (cache files are
written atomically). With a warm cache the helper is not started. It is skipped when numba's JIT is disabled
or LOGLIO2_NO_BACKGROUND_JIT is set, stopped when this process exits, and leaves by itself when this process
is killed.

`python -m loglio2_ros.warmup` runs the helper's work in the foreground (what the helper process runs).
"""
import atexit
import logging
import os
import subprocess
import sys

import numpy as np

log = logging.getLogger(__name__)

_ENV_OFF = "LOGLIO2_NO_BACKGROUND_JIT"
_started = None


def warm_back_half() -> None:
    """Call, once, through the pipeline's own wrappers (they normalise dtypes and layouts, so the compiled
    signatures are the pipeline's): the plane kernels that map insertion and refits call (the main process
    reaches those kernels a few seconds in and then finds their heaviest callees cached), then the kernels the
    pipeline first needs at its second scan, the one that takes longest to compile first: association, world
    covariances, IMU propagation and undistortion, point covariances, downsampling, the point-to-plane
    Jacobian, the state difference. Ring FALS, pre-processing and
    the map kernels themselves are the main process's (it needs them at once)."""
    from loglio2_ros.core import ieskf, preprocess
    from loglio2_ros.core.imu import process_noise, propagate, undistort
    from loglio2_ros.core.measurements import ImuSamples
    from loglio2_ros.core.uncertainty import point_covariance, world_covariance
    from loglio2_ros.core.voxel_map import VoxelMap

    _warm_plane_callees()
    rng = np.random.default_rng(0)
    n = 64
    pts = np.c_[rng.uniform(0.1, 1.5, n), rng.uniform(0.1, 1.5, n), np.full(n, 0.3)] + [5.0, 0.0, 0.0]
    times = np.linspace(0.0, 0.1, n)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    eye = np.eye(3)
    cov = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    VoxelMap().associate(pts, cov, sensor_pos=np.zeros(3), with_plane_cov=False)  # an empty map will do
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


def _warm_plane_callees() -> None:
    """The (not inlined) plane kernels that map insertion and refits call, with the argument types they get there
    (rows of the map's structure-of-arrays: 1-D / 2-D C views, int64 counts, float64 thresholds), compiled and
    cached through their own dispatchers: the LUFA step first (insertion needs it first), then the moments
    recompute, the insertion-order sort and the split."""
    from loglio2_ros.core import plane

    S = {name: np.zeros((2,) + shape) for name, shape in (("c", (3,)), ("A", (3, 3)), ("ev", (3,)), ("U", (3, 3)),
                                                          ("C6", (6, 6)), ("eigvar", (3,)), ("mom", (plane.MOM_SIZE,)))}
    pts = np.random.default_rng(1).normal(size=(8, 3)) * [1.0, 1.0, 0.01]
    covs = np.tile(np.eye(3) * 1e-4, (8, 1, 1))
    plane.plane_lufa_step_nb(np.int64(9), S["c"][0], S["A"][0], S["ev"][0], S["U"][0], S["C6"][0],
                             S["eigvar"][0], pts[0], covs[0], 1e-3, 1e-3)
    plane.plane_apply_rigorous_moments_nb(S["mom"][0], np.int64(8), S["c"][1], S["c"][0], S["A"][0], S["ev"][0],
                                          S["U"][0], S["C6"][0], S["eigvar"][0], np.zeros(plane.MOM_WS))
    # the map kernels' own heavy callees: the insertion-order sort and the split (on a throwaway map's root)
    from loglio2_ros.core import voxel_map_kernels as K
    from loglio2_ros.core.voxel_map import VoxelMap

    K._merge_sort_by(np.arange(4, dtype=np.int64), np.arange(4, dtype=np.int64), 4)
    vm = VoxelMap()
    node = K._alloc_node(vm._S, vm._meta, vm._nodes["free_nodes"], np.int64(0), 0.8, 0.8, 0.8)
    K._split(vm._S, vm._chunks, vm._meta, vm._nodes["free_nodes"], vm._free_chunks, vm._nodes["dirty"],
             vm._nodes["removed"], vm._ip, vm._fp, vm.layer_point_size, node)


def _cache_is_cold() -> bool:
    """True unless numba's cache already holds one of the helper's heaviest kernels (the association): then the
    cache is warm and the helper would only load."""
    from numba.core.config import DISABLE_JIT
    if DISABLE_JIT:
        return False
    try:
        from loglio2_ros.core import voxel_map_kernels
        return not os.path.exists(voxel_map_kernels.associate_kernel._cache._cache_file._index_path)
    except Exception:  # numba internals moved: assume cold (the helper then just loads what is there)
        return True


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
    import time

    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


if __name__ == "__main__":
    if os.environ.get(_ENV_OFF) == "helper":
        _exit_with_parent()
    warm_back_half()
