"""`loglio2`: the command line of loglio2_ros (demo, sim, replay, eval, bench).

Heavy imports happen inside each command so `loglio2 --help` is instant. Every command returns an exit
code; expected failures (a missing bag, a wrong topic, a bad parameter) print one line, no traceback.
"""
from __future__ import annotations

import argparse
import logging
import sys
from typing import List, Optional

EXAMPLES = """examples:
  loglio2 demo                                   simulate a short street recording, run odometry, print ATE
  loglio2 sim --scene street --duration 30 --out out/street
  loglio2 replay out/street/bag --offline --params out/street/params.yaml --gt out/street/groundtruth.tum \\
                 --out-tum est.tum --json summary.json --plot run.png
  loglio2 replay out/street/bag --params out/street/params.yaml --record outputs.mcap   (through the ROS 2 node)
  loglio2 eval out/street/groundtruth.tum est.tum
  loglio2 bench lufa --plot lufa.png             the paper's LUFA simulation (Fig. 5, 6)
  loglio2 bench pipeline --json pipeline.json    per-stage timing
  loglio2 bench peers                            DLIO, LIO-SAM, SE3-LIO, GenZ-LIO, RKO-LIO, KISS-ICP side by side
                                                 (pip install '.[bench]')
  loglio2 bench accuracy --parts matrix          scene x variation robustness matrix, ours and the peers
  loglio2 bench livox --duration 10              Livox Avia / Mid-360 against the 32-beam twin
"""

from loglio2_ros.core.config import DEFAULT_MODE, MODES

SCENES = ("street", "indoor", "campus", "tunnel")
LIDARS = ("hdl32", "vlp16", "os1-64", "hdl64", "os1-128", "avia", "mid360")
PIPELINE_COMMANDS = ("demo", "replay", "bench")  # they run the pipeline: `prepare_process` first
PEERS = "dlio, lio-sam, se3-lio, genz-lio, rko-lio, kiss-icp"


def _add_sim_args(p: argparse.ArgumentParser, duration: float) -> None:
    p.add_argument("--scene", choices=SCENES, default="street")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=duration, help="seconds (default %(default)s)")
    p.add_argument("--lidar", choices=LIDARS, default="hdl32")
    p.add_argument("--imu-in-g", dest="imu_in_g", action="store_true", help="accelerometer in g (like Livox)")


def _field_list(text: str) -> tuple:
    fields = tuple(f for f in text.split(",") if f)
    bad = [f for f in fields if f not in ("time", "ring")]
    if bad:
        raise argparse.ArgumentTypeError(f"{','.join(bad)}: only time and ring can be dropped")
    return fields


def _add_sim_variation_args(p: argparse.ArgumentParser) -> None:
    """`loglio2 sim`'s harder variations (sim.generate's keyword arguments of the same names)."""
    g = p.add_argument_group("variations")
    g.add_argument("--t-rest", dest="t_rest", type=float, default=None,
                   help="seconds at rest first (default 2, or 0 with --initial-speed)")
    g.add_argument("--initial-speed", dest="initial_speed", type=float, default=0.0,
                   help="m/s at t=0, up to 15: a moving start along a bend (no rest)")
    g.add_argument("--drop-fields", dest="drop_fields", type=_field_list, default=(), metavar="time,ring",
                   help="write the clouds without these fields")
    g.add_argument("--deskewed", action="store_true",
                   help="clouds already motion-compensated to the scan stamp, no time field (params: undistort off)")
    g.add_argument("--imu-grade", dest="imu_grade", choices=("mems", "tactical"), default="mems")
    g.add_argument("--imu-rate", dest="imu_rate", type=float, default=200.0, help="Hz (default %(default)s)")
    g.add_argument("--lidar-noise-scale", dest="lidar_noise_scale", type=float, default=1.0,
                   help="LiDAR noise standard deviations times this")
    g.add_argument("--imu-noise-scale", dest="imu_noise_scale", type=float, default=1.0,
                   help="IMU noise and bias standard deviations times this")
    g.add_argument("--range-noise-slope", dest="range_noise_slope", type=float, default=0.0,
                   help="extra ranging sigma per metre of range (m/m)")
    g.add_argument("--dropout", type=float, default=0.0, help="extra fraction of returns missing")
    g.add_argument("--time-offset", dest="time_offset", type=float, default=0.0,
                   help="s added to the LiDAR stamps against the IMU clock")
    g.add_argument("--dynamic-objects", dest="dynamic_objects", type=int, default=0,
                   help="cars and pedestrians moving through the scene")
    g.add_argument("--vegetation", action="store_true", help="bushes and tree crowns (scattered returns)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="loglio2", description="LOG-LIO2 LiDAR-inertial odometry: simulate, replay, evaluate, benchmark.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="simulate a short recording, run the odometry, print ATE and timing")
    _add_sim_args(p, duration=20.0)
    p.add_argument("--out", default="demo_out", help="output directory (default %(default)s)")
    p.add_argument("--mode", choices=MODES, default=DEFAULT_MODE)

    p = sub.add_parser("sim", help="write a synthetic recording: bag, groundtruth.tum, params.yaml")
    _add_sim_args(p, duration=30.0)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--format", choices=("mcap", "sqlite3", "ros1"), default="mcap")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording in --out")
    p.add_argument("--livox-format", dest="livox_format", choices=("pointcloud2", "custom"), default="pointcloud2",
                   help="Livox LiDARs: PointCloud2 (driver xfer_format 0) or livox_ros_driver2 CustomMsg")
    _add_sim_variation_args(p)

    p = sub.add_parser("replay", help="run a recording through the pipeline (--offline) or through the ROS 2 node")
    p.add_argument("bag", help="ROS 2 bag directory (sqlite3/mcap) or ROS 1 .bag")
    p.add_argument("--params", help="ROS 2 params YAML (default: built-in defaults)")
    p.add_argument("--offline", action="store_true", help="no ROS: feed the pipeline directly")
    p.add_argument("--out-tum", dest="out_tum", help="write the body trajectory (TUM)")
    p.add_argument("--gt", help="ground truth TUM: ATE goes into the summary")
    p.add_argument("--json", help="write the summary JSON here")
    p.add_argument("--plot", help="write a trajectory / timing PNG here")
    p.add_argument("--mode", choices=MODES, help="override odometry.mode")
    p.add_argument("--lidar-topic", dest="lidar_topic", help="override common.lid_topic")
    p.add_argument("--imu-topic", dest="imu_topic", help="override common.imu_topic")
    p.add_argument("--no-undistort", dest="no_undistort", action="store_true", help="disable motion compensation")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any parameter, e.g. --set mapping.voxel_size=1.0 (repeatable)")
    p.add_argument("--record", help="(node replay) write the node's outputs into this bag (.mcap)")
    p.add_argument("--save-map", dest="save_map", metavar="MAP.pcd",
                   help="write the accumulated map (publish.map_voxel_size leaf, odom frame) as a binary PCD")
    p.add_argument("--rate", type=float, help="(node replay) paced replay at R x real time with /clock")
    p.add_argument("--domain-id", dest="domain_id", type=int,
                   help="(node replay) ROS domain id of the in-process graph (default: ROS_DOMAIN_ID or 0)")
    p.add_argument("--no-progress", dest="no_progress", action="store_true", help="no progress bar")

    p = sub.add_parser("eval", help="ATE / relative drift of an estimate against ground truth (TUM files)")
    p.add_argument("gt")
    p.add_argument("est")
    p.add_argument("--json", help="also write the metrics here")

    p = sub.add_parser("bench", help="benchmarks printing figures and JSON")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    b = bsub.add_parser("lufa", help="LUFA vs rigorous plane covariance (paper §VII-B)")
    b.add_argument("--json")
    b.add_argument("--plot")
    b.add_argument("--seed", type=int, default=0)
    b = bsub.add_parser("pipeline", help="per-stage timing of the offline pipeline")
    b.add_argument("--json")
    b.add_argument("--plot")
    b.add_argument("--bag", help="use this recording instead of simulating one")
    b.add_argument("--params")
    b.add_argument("--duration", type=float, default=60.0)
    b.add_argument("--quick", action="store_true", help="shorter runs (smoke test)")
    b = bsub.add_parser("peers", help="ours vs DLIO, LIO-SAM, SE3-LIO, GenZ-LIO, RKO-LIO, KISS-ICP")
    b.add_argument("--json")
    b.add_argument("--runs", help="comma list of scene/lidar (default: every built-in recording)")
    b.add_argument("--duration", type=float, default=20.0)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--peers", help=f"comma list of {PEERS} (default all; 'none' for ours only)")
    b.add_argument("--modes", help="our modes, comma list (default: the configured default mode)")
    b = bsub.add_parser("accuracy", help="our ATE per recording / mode, and the robustness matrix with the peers")
    b.add_argument("--json")
    b.add_argument("--parts", default="modes,matrix", help="modes and/or matrix (default %(default)s)")
    b.add_argument("--duration", type=float, default=20.0,
                   help="seconds per recording (default %(default)s; the per-recording targets are for 60 s)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--runs", help="part modes: comma list of scene/lidar (default: every built-in recording)")
    b.add_argument("--modes", help="comma list (default loglio2,log2i,pvlio; the matrix runs the default mode if listed, else the first)")
    b.add_argument("--scenes", help="part matrix: comma list (default street,indoor,campus,tunnel)")
    b.add_argument("--variations", help="part matrix: comma list of variation names (default all)")
    b.add_argument("--peers", help=f"part matrix: comma list of {PEERS} (default all; 'none')")
    b = bsub.add_parser("map", help="voxel map update / association ms per scan, LUFA vs rigorous")
    b.add_argument("--scans", type=int, default=100)
    b.add_argument("--leaf", type=float, default=0.4, help="downsampling leaf (m)")
    b.add_argument("--assoc-calls", dest="assoc_calls", type=int, default=4,
                   help="associations per scan (iEKF iterations)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--json")
    b = bsub.add_parser("node-latency", help="ROS 2 node latency against the offline per-scan time")
    b.add_argument("--bag")
    b.add_argument("--params")
    b.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default %(default)s)")
    b.add_argument("--n-cols", dest="n_cols", type=int, default=None, help="simulated LiDAR columns")
    b.add_argument("--domain-id", dest="domain_id", type=int, default=None)
    b.add_argument("--json")
    b = bsub.add_parser("frontend", help="pre-processing cost per stage and per raw point, 16- to 128-beam clouds")
    b.add_argument("--json")
    b.add_argument("--repeats", type=int, default=7, help="runs per figure (the median is printed)")
    b = bsub.add_parser("longrun", help="RSS and per-scan time in 1-minute buckets over a long run")
    b.add_argument("--json")
    b.add_argument("--duration", type=float, default=600.0)
    b.add_argument("--scene", choices=SCENES, default="campus")
    b.add_argument("--n-cols", dest="n_cols", type=int, help="LiDAR columns (fewer: faster)")
    b.add_argument("--det-range", dest="det_range", type=float, help="override mapping.det_range")
    b.add_argument("--no-progress", dest="no_progress", action="store_true")
    b = bsub.add_parser("livox", help="Livox Avia / Mid-360 against the 32-beam twin: ATE, ms per scan")
    b.add_argument("--json")
    b.add_argument("--scenes", default="street,indoor")
    b.add_argument("--lidars", default="avia,mid360,hdl32", help="comma list of avia, mid360, hdl32")
    b.add_argument("--duration", type=float, default=10.0)
    b.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("warmup", help="compile every numba kernel into the cache (for installers and Dockerfiles)")
    p.add_argument("--no-progress", dest="no_progress", action="store_true")
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="[%(levelname)s] %(name)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in PIPELINE_COMMANDS:
        from loglio2_ros import prepare_process

        prepare_process()
    try:
        return _dispatch(args, parser)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except UserError as e:
        print(f"loglio2 {args.command}: error: {e}", file=sys.stderr)
        return 2


class UserError(Exception):
    """An expected failure: printed as one line, exit code 2."""


def _dispatch(args, parser) -> int:
    from loglio2_ros.core.config import ConfigError

    from loglio2_ros.io.bags import BagError
    from loglio2_ros.io.trajectory import TrajectoryError
    from loglio2_ros.bench import BenchError
    from loglio2_ros.ros.node_replay import ReplayError  # rclpy is imported only when a node replay starts

    expected = (ConfigError, BagError, TrajectoryError, ReplayError, BenchError)
    try:
        if args.command == "demo":
            from loglio2_ros.offline import run_demo
            return run_demo(args)
        if args.command == "sim":
            from loglio2_ros.sim import run_cli
            return run_cli(args)
        if args.command == "replay":
            if args.offline:
                node_only = [flag for flag, v in (("--record", args.record), ("--rate", args.rate),
                                                  ("--domain-id", args.domain_id)) if v is not None]
                if node_only:
                    raise UserError(f"{', '.join(node_only)} only apply to the replay into the ROS 2 node "
                                    "(drop --offline)")
                from loglio2_ros.offline import run_offline
                return run_offline(args)
            from loglio2_ros.ros.node_replay import run_node_replay
            return run_node_replay(args)
        if args.command == "eval":
            from loglio2_ros.io.trajectory import run_cli
            return run_cli(args)
        if args.command == "warmup":
            from loglio2_ros.warmup import run_cli
            return run_cli(args)
        if args.command == "bench":
            if args.bench is None:
                parser.parse_args(["bench", "--help"])
                return 2
            import importlib
            mod = importlib.import_module(f"loglio2_ros.bench.{args.bench.replace('-', '_')}")
            return mod.run_cli(args)
    except expected as e:
        raise UserError(str(e)) from None
    parser.print_help()
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
