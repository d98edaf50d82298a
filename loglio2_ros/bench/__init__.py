"""loglio2_ros.bench: the benchmarks behind `loglio2 bench <name>`, one module each, each with `run_cli(args)`.

accuracy (ATE per recording / mode, robustness matrix with the peers), peers (ours beside DLIO, LIO-SAM,
SE3-LIO, GenZ-LIO, RKO-LIO, KISS-ICP), pipeline (per-stage timing), longrun (memory and time over a long
run), lufa (the paper's LUFA simulation), map (voxel map update / association cost), node_latency (ROS 2
node latency). They print figures and write JSON; none is a test.
"""


class BenchError(ValueError):
    """A bad benchmark option (unknown peer, mode, variation): printed as one line by the CLI."""
