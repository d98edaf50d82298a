"""launch/odom.launch.py: its arguments and nodes checked from the source (always), and the launch
description built where `launch` / `launch_ros` import (an apt/colcon ROS install; not on PyPI)."""
import ast
import importlib.util
import os
from pathlib import Path

import pytest

LAUNCH = Path(__file__).resolve().parents[1] / "launch" / "odom.launch.py"
ARGS = {"params_file", "use_sim_time", "namespace", "rviz", "rviz_config", "bag"}


def _calls(tree, name):
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == name]


def test_launch_file_declares_the_arguments_and_runs_the_node():
    from loglio2_ros.ros.odom_node import NODE_NAME

    tree = ast.parse(LAUNCH.read_text())
    declared = {c.args[0].value for c in _calls(tree, "DeclareLaunchArgument")}
    assert declared == ARGS
    used = {c.args[0].value for c in _calls(tree, "LaunchConfiguration")}
    assert used == ARGS  # every argument is used, none undeclared
    nodes = [{kw.arg: ast.unparse(kw.value) for kw in c.keywords} for c in _calls(tree, "Node")]
    ours = [n for n in nodes if n["package"] == "PACKAGE"]
    assert len(ours) == 1 and ours[0]["executable"] == "'odom_node'" and ours[0]["name"] == "NODE_NAME"
    assert ours[0]["namespace"] == "namespace" and ours[0]["parameters"] == "[params_file, sim_time]"
    rviz = [n for n in nodes if n["package"] == "'rviz2'"]
    assert len(rviz) == 1 and rviz[0]["namespace"] == "namespace" and "rviz_config" in rviz[0]["arguments"]
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign) for t in n.targets
              if isinstance(n.value, ast.Constant)}
    assert consts["NODE_NAME"] == NODE_NAME and consts["PACKAGE"] == "loglio2_ros"


def test_launch_description_builds_where_launch_imports(tmp_path, monkeypatch):
    for mod in ("launch", "launch_ros"):
        if importlib.util.find_spec(mod) is None:
            msg = f"{mod} is not importable (not on PyPI; present with an apt/colcon ROS 2 install)"
            print(msg)
            pytest.skip(msg)
    share = tmp_path / "share"
    (share / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (share / "ament_index" / "resource_index" / "packages" / "loglio2_ros").write_text("")
    (share / "loglio2_ros").mkdir()
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path) + os.pathsep + os.environ.get("AMENT_PREFIX_PATH", ""))
    spec = importlib.util.spec_from_file_location("odom_launch", LAUNCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    from launch.actions import DeclareLaunchArgument
    from launch_ros.actions import Node

    ld = mod.generate_launch_description()
    args = {e.name: e.default_value for e in ld.entities if isinstance(e, DeclareLaunchArgument)}
    assert set(args) == ARGS
    assert len([e for e in ld.entities if isinstance(e, Node)]) == 2
