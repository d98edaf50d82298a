"""`ros2 run loglio2_ros odom_node` resolves from a colcon-style install and from a plain pip install,
starts with `--params-file`, and exits 0 within 2 s on SIGINT / SIGTERM (also while a scan is processed).

ros2cli is not on PyPI, so its lookup is applied here as it is implemented (ros2run, Jazzy):
prefix = ament_index_python.get_package_prefix(PKG) (first AMENT_PREFIX_PATH entry holding the marker),
then exactly one executable file named EXE under prefix/lib/PKG, dot-directories skipped.
"""
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import next_domain_id

REPO = Path(__file__).resolve().parents[1]
PKG, EXE = "loglio2_ros", "odom_node"
MARKER = Path("share/ament_index/resource_index/packages") / PKG

pytestmark = pytest.mark.timeout(300)


def _copy_source(dst: Path) -> Path:
    """The source tree without caches, build outputs, tests or the venv (nothing lands in /work/main)."""
    src = dst / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "__pycache__", "*.egg-info", "build", "test", "docs", ".ci", "*.nbi", "*.nbc", "*.pyc"))
    return src


def _site_packages(prefix: Path) -> Path:
    return prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


@pytest.fixture(scope="module")
def colcon_prefix(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("colcon")
    src = _copy_source(tmp)
    build, prefix = tmp / "build", tmp / "install"
    build.mkdir()
    # exactly colcon's ament_python invocation
    cmd = [sys.executable, "setup.py", "egg_info", "--egg-base", str(build), "build", "--build-base",
           str(build / "build"), "install", "--prefix", str(prefix), "--record", str(build / "install.log"),
           "--single-version-externally-managed"]
    r = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return prefix


def _can_build_wheels() -> bool:
    """pip without build isolation needs bdist_wheel: the `wheel` package, or setuptools >= 70.1."""
    try:
        import wheel  # noqa: F401
        return True
    except ImportError:
        import setuptools

        major_minor = tuple(int(x) for x in setuptools.__version__.split(".")[:2])
        return major_minor >= (70, 1)


@pytest.fixture(scope="module")
def pip_prefix(tmp_path_factory):
    if not _can_build_wheels():
        pytest.skip("pip --no-build-isolation needs the optional `wheel` package (or setuptools >= 70.1)")
    tmp = tmp_path_factory.mktemp("pip")
    src = _copy_source(tmp)
    prefix = tmp / "prefix"
    cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "--ignore-installed", "--no-build-isolation", "--no-compile",
           "--disable-pip-version-check", "--no-index", "--prefix", str(prefix), "."]
    r = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return prefix


def package_prefix(monkeypatch, prefixes) -> Path:
    """ament_index_python.get_package_prefix under AMENT_PREFIX_PATH=prefixes (the rule itself if absent)."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join(str(p) for p in prefixes))
    try:
        from ament_index_python import get_package_prefix
    except ImportError:  # the same rule: the first entry holding the marker file
        for p in prefixes:
            if (Path(p) / MARKER).is_file():
                return Path(p)
        raise LookupError(PKG)
    return Path(get_package_prefix(PKG))


def ros2run_executables(prefix: Path, pkg: str, exe: str) -> list:
    """ros2run's get_executable_path: executable files named `exe` under prefix/lib/pkg, dot-dirs skipped."""
    found = []
    for dirpath, dirnames, filenames in os.walk(prefix / "lib" / pkg):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        if exe in filenames:
            path = os.path.join(dirpath, exe)
            if os.path.isfile(path) and os.access(path, os.X_OK):
                found.append(path)
    return found


def _start_and_stop(prefix: Path, exe: str, sig: int, tmp: Path) -> tuple:
    """Run the executable with the installed params file (voxel_size changed to the integer 2, which a
    float parameter must accept), wait for its ready line, send `sig`.
    Returns (returncode, seconds from the signal to exit, log text)."""
    installed = prefix / "share" / PKG / "config" / "velodyne32.yaml"
    assert installed.is_file(), "config/velodyne32.yaml not installed under share/loglio2_ros/config"
    text = installed.read_text()
    assert "voxel_size: 1.6" in text
    params = tmp / "params.yaml"
    params.write_text(text.replace("voxel_size: 1.6", "voxel_size: 2"))
    env = dict(os.environ, PYTHONPATH=str(_site_packages(prefix)), AMENT_PREFIX_PATH=str(prefix),
               ROS_DOMAIN_ID=str(next_domain_id()))  # LD_LIBRARY_PATH etc. inherited
    return _signal_when(["--ros-args", "--params-file", str(params)], exe, env, "ready", sig, settle=0.3)


def _signal_when(args: list, exe: str, env: dict, marker: str, sig: int, settle: float, wait: float = 2.0) -> tuple:
    """Start `python exe args`, wait until a line contains `marker`, `settle` s later send `sig`.
    Returns (returncode or None if still running `wait` s after the signal, seconds to exit, log text)."""
    proc = subprocess.Popen([sys.executable, exe, *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines, seen = [], threading.Event()

    def reader():
        for line in proc.stdout:
            lines.append(line)
            if marker in line:
                seen.set()

    th = threading.Thread(target=reader)
    th.start()
    try:
        assert seen.wait(90), f"no line with {marker!r}:\n" + "".join(lines)
        time.sleep(settle)
        t0 = time.monotonic()
        proc.send_signal(sig)
        try:
            rc = proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            rc = None
        dt = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        th.join(5)
    return rc, dt, "".join(lines)


def test_colcon_install_layout_and_lookup(colcon_prefix, monkeypatch, tmp_path):
    assert (colcon_prefix / MARKER).is_file()
    share = colcon_prefix / "share" / PKG
    assert (share / "launch" / "odom.launch.py").is_file() and (share / "config" / "loglio2.rviz").is_file()
    # another prefix earlier on the path without the marker must be skipped, as ament does
    other = tmp_path / "other"
    (other / "share").mkdir(parents=True)
    assert package_prefix(monkeypatch, [other, colcon_prefix]) == colcon_prefix
    exes = ros2run_executables(colcon_prefix, PKG, EXE)
    assert len(exes) == 1, exes


def test_pip_install_layout_and_lookup(pip_prefix, monkeypatch):
    assert (pip_prefix / MARKER).is_file()
    assert package_prefix(monkeypatch, [pip_prefix]) == pip_prefix
    exes = ros2run_executables(pip_prefix, PKG, EXE)
    assert len(exes) == 1, exes


def test_lookup_fails_without_marker(tmp_path, monkeypatch):
    (tmp_path / "lib" / PKG).mkdir(parents=True)
    with pytest.raises(LookupError):
        package_prefix(monkeypatch, [tmp_path])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_colcon_executable_starts_and_stops(colcon_prefix, monkeypatch, sig, tmp_path):
    prefix = package_prefix(monkeypatch, [colcon_prefix])
    (exe,) = ros2run_executables(prefix, PKG, EXE)
    rc, dt, text = _start_and_stop(prefix, exe, sig, tmp_path)
    assert rc == 0, f"exit code {rc} after {dt:.2f} s:\n{text}"
    assert dt < 2.0
    assert "Traceback" not in text, text
    assert "voxel 2.0 m" in text
    assert "voxel 2.0 m" in text  # the params file was read, the integer accepted for a float


def test_pip_executable_starts_and_stops(pip_prefix, monkeypatch, tmp_path):
    prefix = package_prefix(monkeypatch, [pip_prefix])
    (exe,) = ros2run_executables(prefix, PKG, EXE)
    rc, dt, text = _start_and_stop(prefix, exe, signal.SIGINT, tmp_path)
    assert rc == 0, f"exit code {rc} after {dt:.2f} s:\n{text}"
    assert dt < 2.0
    assert "Traceback" not in text, text


# the node's main() with a scan that takes far longer than the stop bound (a cold numba cache: 20-40 s)
_BUSY_NODE = r"""
import sys, time
import loglio2_ros.core.odometry as odometry
import loglio2_ros.ros.odom_node as odom_node

def slow_add_scan(self, scan):
    print("pipeline busy", flush=True)
    time.sleep(30.0)
    return []

odometry.Pipeline.add_scan = slow_add_scan
_init = odom_node.OdomNode.__init__

def init(self, *args, **kwargs):
    _init(self, *args, **kwargs)
    with self._lock:  # one (placeholder) scan for the worker, as a cloud callback would queue it
        self._scans.append(object())
        self._lock.notify_all()

odom_node.OdomNode.__init__ = init
odom_node.run([])
"""


def test_executable_exits_promptly_while_the_worker_is_busy():
    env = dict(os.environ, ROS_DOMAIN_ID=str(next_domain_id()), LOGLIO2_NO_BACKGROUND_JIT="1")
    rc, dt, text = _signal_when([_BUSY_NODE], "-c", env, "pipeline busy", signal.SIGINT, settle=0.2, wait=10.0)
    print(f"SIGINT to exit with the worker busy: {dt:.2f} s")
    assert rc == 0, f"exit code {rc} after {dt:.2f} s:\n{text}"
    assert dt < 2.0, f"{dt:.2f} s from SIGINT to exit:\n{text}"  # README: the node stops within 2 s
    assert text.count("worker still busy") == 1, text  # one bounded wait, not one per stop() call
    assert "Traceback" not in text, text
