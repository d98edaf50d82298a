"""Shared fixtures: ROS 2 environment for in-process tests, a private Context + domain per test,
and one short simulated recording per session."""
import itertools
import os

import pytest

# before any rclpy import: local-only discovery, UDP instead of shared memory (small /dev/shm in containers)
os.environ.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "UDPv4")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# several engineers run tests on this machine at once: spread domain ids by process id
_DOMAINS = itertools.count((os.getpid() * 7) % 90)


def next_domain_id() -> int:
    return 1 + next(_DOMAINS) % 100


@pytest.fixture
def ros_context():
    """(context, domain_id) with rclpy initialised; shut down after the test (after its nodes are destroyed)."""
    rclpy = pytest.importorskip("rclpy")
    ctx = rclpy.Context()
    domain = next_domain_id()
    rclpy.init(context=ctx, domain_id=domain)
    yield ctx, domain
    rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory):
    """A 5 s simulated hdl32 street recording (2 s at rest, 600 columns): dict(bag=, groundtruth=, params=)."""
    from loglio2_ros.sim import generate, write_recording

    out = tmp_path_factory.mktemp("sim_street")
    rec = generate("street", seed=3, duration=5.0, lidar="hdl32", n_cols=600)
    return {k: str(v) for k, v in write_recording(rec, out, storage="mcap").items()}


def capture_node_warnings(monkeypatch) -> list:
    """The messages OdomNode logs as warnings (its rcutils logger wrapped), in order."""
    from loglio2_ros.ros import odom_node

    warnings = []

    class _Log:
        def __init__(self, real):
            self.real = real

        def warning(self, msg, *a, **k):
            warnings.append(msg)

        def __getattr__(self, name):
            return getattr(self.real, name)

    real = odom_node.OdomNode.get_logger
    monkeypatch.setattr(odom_node.OdomNode, "get_logger", lambda self: _Log(real(self)))
    return warnings
