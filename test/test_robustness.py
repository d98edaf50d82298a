"""Robustness of the offline runner and the pipeline (issue 7, offline side): bad clouds, bad IMU streams,
time faults, damaged bags, estimation faults, long-run bounds, determinism and config validation.

Every case runs a short reduced recording (600 columns, 4.5 s) through `Pipeline` directly, through
`replay.run_pipeline_on_bag` on a written bag, or through `loglio2 replay --offline`, and checks the
behaviour the issue asks for against an independent reference: the clean run of the same data (bit for
bit where the fault must be dropped without a trace), the ground truth, or the fault's own construction.
The node-side cases live in test/test_node.py.
"""
from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from loglio2_ros.core.config import Config
from loglio2_ros.core.measurements import Scan
from loglio2_ros.core.odometry import Pipeline
from loglio2_ros.replay import ate_of, run_pipeline_on_bag
from loglio2_ros.sim import generate

N_COLS = 600
PERIOD = 0.1


# ------------------------------------------------------------------------------------------------ helpers
def _cfg(rec, **over) -> Config:
    return Config.from_flat(dict(rec.params, **{"preprocess.Horizon_SCAN": N_COLS}, **over))


def _copy_scan(s: Scan, **kw) -> Scan:
    return dataclasses.replace(s, **kw)


def arrival_events(rec):
    """Sensor events in arrival order: ("imu", t, gyro, acc) at its stamp, ("scan", Scan) when its sweep ends."""
    ev = [(float(t), 0, ("imu", float(t), rec.imu.gyro[j], rec.imu.acc[j])) for j, t in enumerate(rec.imu.t)]
    ev += [(s.stamp + float(s.time.max()), 1, ("scan", s)) for s in rec.scans]
    ev.sort(key=lambda e: (e[0], e[1]))
    return [e[2] for e in ev]


def feed(pipe: Pipeline, events, flush=True):
    out = []
    for e in events:
        if e[0] == "imu":
            pipe.add_imu(e[1], e[2], e[3])
        else:
            out += pipe.add_scan(e[1])
    if flush:
        out += pipe.flush()
    return out


def run_events(rec, events, cfg=None):
    pipe = Pipeline(cfg or _cfg(rec))
    return pipe, feed(pipe, events)


def traj(results):
    """(stamps, positions, rotations) stacked, for bit-for-bit comparisons."""
    return (np.array([r.stamp for r in results]), np.array([r.p for r in results]),
            np.array([r.R for r in results]))


def assert_same_trajectory(a, b):
    ta, tb = traj(a), traj(b)
    assert len(a) == len(b)
    for x, y in zip(ta, tb):
        np.testing.assert_array_equal(x, y)


def assert_finite(results):
    for r in results:
        assert np.all(np.isfinite(r.p)) and np.all(np.isfinite(r.R)) and np.all(np.isfinite(r.v))
        assert np.all(np.isfinite(r.cov6)) and np.all(np.isfinite(r.points_world))


def warnings_matching(caplog, text):
    return [r for r in caplog.records if r.levelno >= logging.WARNING and text in r.getMessage()]


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def rec():
    """4.5 s hdl32 street at 600 columns, 1 s at rest then driving."""
    return generate("street", seed=5, duration=4.5, lidar="hdl32", n_cols=N_COLS, t_rest=1.0)


@pytest.fixture(scope="module")
def events(rec):
    return arrival_events(rec)


@pytest.fixture(scope="module")
def baseline(rec, events):
    pipe, results = run_events(rec, events)
    return pipe, results


def test_baseline_is_sane(rec, baseline):
    """The reference every fault is compared with: every scan processed, accurate, moving."""
    pipe, results = baseline
    assert len(results) == len(rec.scans)
    assert ate_of(results, rec.gt)["ate_rmse_m"] < 0.05
    assert np.linalg.norm(results[-1].p - results[0].p) > 5.0
    assert pipe.counters["resets"] == 0


# ------------------------------------------------------------------------------------------------ determinism
def test_same_input_twice_is_bit_identical(rec, events, baseline):
    _, again = run_events(rec, events)
    assert_same_trajectory(baseline[1], again)
    for a, b in zip(baseline[1], again):
        np.testing.assert_array_equal(a.cov6, b.cov6)
        np.testing.assert_array_equal(a.points_world, b.points_world)
