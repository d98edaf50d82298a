"""The `loglio2` command line: expected failures are one line on
stderr with a non-zero exit and no traceback; `sim` -> `replay --offline` -> `eval` produces the summary JSON.

Most cases call `loglio2_ros.cli.main(argv)` in-process (an uncaught exception fails the test, so "no
traceback" is checked by construction); two run the installed `loglio2` entry point as a subprocess.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loglio2_ros.cli import main

STAGES = ("preprocess", "undistort", "ieskf", "map_update", "total")
# what the summary must always report, zero or not (nothing dropped silently)
STANDARD_COUNTERS = ("nan_points", "blind_points", "scans_skipped_empty", "imu_dropped_nan",
                     "imu_dropped_out_of_order", "imu_dropped_saturated", "resets", "degenerate_scans",
                     "bag_messages_skipped")


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def error_line(err: str, command: str = "replay") -> str:
    """The single `loglio2 <command>: error: ...` line of stderr (asserts there is exactly one)."""
    lines = [line for line in err.splitlines() if line.startswith(f"loglio2 {command}:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def params(sim_recording):
    return sim_recording["params"]


# ------------------------------------------------------------------------------------------------ bad bags
def test_missing_path(tmp_path, capsys):
    rc, _, err = run(["replay", tmp_path / "nope", "--offline", "--no-progress"], capsys)
    line = error_line(err)
    assert rc != 0 and str(tmp_path / "nope") in line


def test_node_only_flags_with_offline_are_refused(tmp_path, capsys):
    rc, _, err = run(["replay", tmp_path, "--offline", "--rate", "2", "--domain-id", "7", "--no-progress"], capsys)
    line = error_line(err)
    assert rc == 2 and "--rate, --domain-id only apply to the replay into the ROS 2 node" in line


def test_directory_that_is_not_a_bag(tmp_path, capsys):
    d = tmp_path / "notabag"
    d.mkdir()
    (d / "readme.txt").write_text("hello")
    rc, _, err = run(["replay", d, "--offline", "--no-progress"], capsys)
    line = error_line(err)
    assert rc != 0 and "not a bag" in line and "readme.txt" in line


def test_file_that_is_not_a_bag(tmp_path, capsys):
    f = tmp_path / "cloud.pcd"
    f.write_text("VERSION .7\n")
    rc, _, err = run(["replay", f, "--offline", "--no-progress"], capsys)
    assert rc != 0 and "not a bag" in error_line(err)


@pytest.mark.parametrize("how", ["garbage_mcap", "garbage_with_metadata"])
def test_corrupt_bag(sim_recording, tmp_path, capsys, how):
    src = Path(sim_recording["bag"])
    if how == "garbage_mcap":
        bag = tmp_path / "bag.mcap"
        bag.write_bytes(np.random.default_rng(0).bytes(4096))
    else:
        bag = tmp_path / "bag"
        shutil.copytree(src, bag)
        for f in bag.glob("*.mcap"):
            f.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(1).bytes(4096))
    rc, _, err = run(["replay", bag, "--offline", "--no-progress"], capsys)
    line = error_line(err)
    assert rc != 0 and ("corrupt" in line or "cannot open" in line)


def test_truncated_bag_processes_what_is_readable(sim_recording, tmp_path, capsys):
    """A bag cut at 60 %: exit 0, the readable scans are processed, the summary counts what was skipped."""
    bag = tmp_path / "bag"
    shutil.copytree(sim_recording["bag"], bag)
    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "r+b") as f:
        f.truncate(int(mcap.stat().st_size * 0.6))
    js = tmp_path / "summary.json"
    rc, out, err = run(["replay", bag, "--offline", "--no-progress", "--params", sim_recording["params"],
                        "--json", js], capsys)
    assert rc == 0 and "Traceback" not in err
    s = json.loads(js.read_text())
    assert s["counters"]["bag_messages_skipped"] > 0
    waited = s["counters"]["scans_init_wait"]  # the static initialisation window has no poses
    assert 0.5 * 50 - waited < s["scans_processed"] < 0.7 * 50 - waited  # the 5 s recording has 50 scans
    assert "bag_messages_skipped=" in out  # and the printed summary says so


def test_absent_topic_lists_topics_found(sim_recording, params, capsys):
    rc, _, err = run(["replay", sim_recording["bag"], "--offline", "--no-progress", "--params", params,
                      "--lidar-topic", "/points_raw"], capsys)
    line = error_line(err)
    assert rc != 0 and "/points_raw" in line
    assert "/imu/data" in line and "/velodyne_points" in line  # the topics it did find


def test_topic_type_mismatch(params, tmp_path, capsys):
    """The LiDAR topic holds sensor_msgs/Imu messages: refused up front, naming both types."""
    from loglio2_ros.io.bags import BagWriter, imu_message

    bag = tmp_path / "bag"
    with BagWriter(bag) as w:
        for k in range(5):
            w.write("/imu/data", k * 5_000_000, imu_message(k * 0.005, np.zeros(3), [0, 0, 9.81]))
            w.write("/velodyne_points", k * 5_000_000, imu_message(k * 0.005, np.zeros(3), [0, 0, 9.81]))
    rc, _, err = run(["replay", bag, "--offline", "--no-progress", "--params", params], capsys)
    line = error_line(err)
    assert rc != 0 and "/velodyne_points" in line and "sensor_msgs/msg/Imu" in line and "PointCloud2" in line


def test_lidar_topic_same_as_imu_topic(sim_recording, params, capsys):
    """`--lidar-topic /imu/data` (the IMU topic): a type mismatch for the LiDAR stream, refused up front --
    not one warning per IMU message decoded as a cloud."""
    rc, _, err = run(["replay", sim_recording["bag"], "--offline", "--no-progress", "--params", params,
                      "--lidar-topic", "/imu/data"], capsys)
    line = error_line(err)
    assert rc != 0 and "sensor_msgs/msg/Imu" in line and "PointCloud2" in line


# ------------------------------------------------------------------------------------------------ bad parameters
@pytest.mark.parametrize("content,expect", [
    (None, "not found"),
    ("mapping: [unclosed\n", "YAML"),
    ("- 1\n- 2\n", "mapping"),
    ("/**:\n  ros__parameters:\n    mapping:\n      voxel_size: -1.0\n", "mapping.voxel_size"),
    ("/**:\n  ros__parameters:\n    mapping:\n      max_layer: 12\n", "[0, 6]"),
    ("/**:\n  ros__parameters:\n    preprocess:\n      lidar_type: lidar9000\n", "preprocess.lidar_type"),
])
def test_invalid_params_file(sim_recording, tmp_path, capsys, content, expect):
    p = tmp_path / "params.yaml"
    if content is not None:
        p.write_text(content)
    rc, _, err = run(["replay", sim_recording["bag"], "--offline", "--no-progress", "--params", p], capsys)
    line = error_line(err)
    assert rc != 0 and expect in line


@pytest.mark.parametrize("item,expect", [
    ("mapping.voxel_size=-1", "mapping.voxel_size"),
    ("mapping.max_layer=7", "[0, 6]"),
    ("mapping.extrinsic_T=[1, 2]", "3 values"),
    ("preprocess.point_filter_num=0", "preprocess.point_filter_num"),
    ("no_equals_sign", "KEY=VALUE"),
    ("odometry.mod=pvlio", "odometry.mode"),  # unknown key: the close one is suggested
])
def test_invalid_set_value(sim_recording, capsys, item, expect):
    rc, _, err = run(["replay", sim_recording["bag"], "--offline", "--no-progress", "--set", item], capsys)
    line = error_line(err)
    assert rc != 0 and expect in line


def test_eval_missing_file(tmp_path, capsys):
    rc, _, err = run(["eval", tmp_path / "gt.tum", tmp_path / "est.tum"], capsys)
    assert rc != 0 and error_line(err, "eval")


# ------------------------------------------------------------------------------------------------ entry point
def _loglio2():
    exe = Path(sys.executable).with_name("loglio2")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "loglio2_ros.cli"]


@pytest.mark.parametrize("case", ["missing", "corrupt"])
def test_entry_point_exit_code_and_one_line(tmp_path, case):
    if case == "missing":
        target = tmp_path / "missing_bag"
    else:
        target = tmp_path / "bag.mcap"
        target.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    p = subprocess.run(_loglio2() + ["replay", str(target), "--offline", "--no-progress"], capture_output=True,
                       text=True, timeout=120, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("loglio2 replay: error:")]
    assert len(lines) == 1 and lines[0] == p.stderr.strip().splitlines()[-1]


# ------------------------------------------------------------------------------------------------ the happy path
@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_sim") / "street"
    rc = main(["sim", "--scene", "street", "--seed", "4", "--duration", "3", "--out", str(out)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def replayed(sim_dir):
    est, js = sim_dir / "est.tum", sim_dir / "summary.json"
    rc = main(["replay", str(sim_dir / "bag"), "--offline", "--no-progress", "--params", str(sim_dir / "params.yaml"),
               "--gt", str(sim_dir / "groundtruth.tum"), "--out-tum", str(est), "--json", str(js)])
    return rc, est, json.loads(js.read_text())


def test_forced_time_unit_that_the_data_contradict_is_warned_once(sim_dir, caplog, capsys):
    """The simulated driver writes per-point times in seconds; preprocess.timestamp_unit = 2 (us, the reference
    m2dgr.yaml's value) is obeyed (the offsets shrink 1e6-fold: no undistortion) and said once."""
    import logging
    with caplog.at_level(logging.WARNING, logger="loglio2_ros"):
        rc, _, _ = run(["replay", sim_dir / "bag", "--offline", "--no-progress", "--params", sim_dir / "params.yaml",
                        "--set", "preprocess.timestamp_unit=2"], capsys)
    assert rc == 0
    lines = [r.getMessage() for r in caplog.records if "timestamp_unit forces" in r.getMessage()]
    assert len(lines) == 1 and "'us'" in lines[0] and "looks like 's'" in lines[0]


def test_sim_writes_bag_groundtruth_params(sim_dir):
    assert (sim_dir / "bag" / "metadata.yaml").is_file()
    gt = np.loadtxt(sim_dir / "groundtruth.tum")
    assert gt.shape[1] == 8 and np.all(np.diff(gt[:, 0]) > 0)
    np.testing.assert_allclose(np.linalg.norm(gt[:, 4:8], axis=1), 1.0, atol=1e-6)


def test_replay_summary_json_fields(replayed):
    rc, est, s = replayed
    assert rc == 0
    assert isinstance(s["scans"], int) and isinstance(s["scans_processed"], int)
    n_init = s["counters"].get("scans_skipped_init", 0)
    assert s["scans"] == 30 and 28 - n_init <= s["scans_processed"] <= s["scans"] - n_init  # 3 s at 10 Hz
    assert abs(s["duration_s"] - 3.0) < 1e-6 and s["wall_s"] > 0
    for stage in STAGES:
        st = s["timing_ms"][stage]
        assert isinstance(st["mean"], float) and isinstance(st["p95"], float) and 0 <= st["mean"] <= st["p95"] * 1.5
    assert s["timing_ms"]["total"]["mean"] >= s["timing_ms"]["ieskf"]["mean"]
    assert isinstance(s["counters"], dict) and isinstance(s["map"], dict) and s["map"]
    assert s["mode"] == "log2i"  # the default mode
    assert isinstance(s["ate_rmse_m"], float) and 0 < s["ate_rmse_m"] < 0.005  # measured 0.0023 m


def test_replay_summary_always_reports_standard_counters(replayed):
    """Zero counters are reported as 0, not left out: a reader can tell "nothing dropped" from "not tracked"."""
    _, _, s = replayed
    missing = [k for k in STANDARD_COUNTERS if k not in s["counters"]]
    assert not missing, f"summary counters lack {missing}"


def test_tum_output_and_eval_agree_with_summary(sim_dir, replayed, tmp_path, capsys):
    _, est, s = replayed
    tum = np.loadtxt(est)
    assert tum.shape == (s["scans_processed"], 8) and np.all(np.diff(tum[:, 0]) > 0)
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:8], axis=1), 1.0, atol=1e-6)
    js = tmp_path / "eval.json"
    rc, out, _ = run(["eval", sim_dir / "groundtruth.tum", est, "--json", js], capsys)
    assert rc == 0
    m = json.loads(js.read_text())
    assert abs(m["ate_rmse_m"] - s["ate_rmse_m"]) < 1e-6  # the TUM file's rounding only
    assert m["n_matched"] == s["scans_processed"]


def test_the_cli_choices_are_the_simulators_names():
    """`cli` keeps the scene and LiDAR names as literals (its `--help` must not import the simulator's numba
    code); they are the simulator's own tables."""
    from loglio2_ros import cli, sim

    assert tuple(cli.SCENES) == tuple(sim.SCENES)
    assert set(cli.LIDARS) == set(sim.LIDAR_MODELS)


def test_demo_runs_end_to_end(tmp_path, capsys):
    """`loglio2 demo` (the README's first command, shortened): simulates, runs the default mode, prints the ATE
    and writes its outputs."""
    import json

    from loglio2_ros.cli import main
    from loglio2_ros.core.config import DEFAULT_MODE

    out = tmp_path / "demo"
    assert main(["demo", "--duration", "6", "--out", str(out)]) == 0
    for name in ("estimate.tum", "summary.json", "trajectory.png", "groundtruth.tum", "params.yaml"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == DEFAULT_MODE and s["scans_processed"] == 60
    assert 0 < s["ate_rmse_m"] < 0.005  # measured 0.002 m
    assert "ATE RMSE" in capsys.readouterr().out
