"""Our ATE per scene / LiDAR / mode vs the issue-5 targets; same as `python -m loglio2_ros.bench.accuracy [--json F] [--duration 60]`."""
import sys; from loglio2_ros.bench.accuracy import main; sys.exit(main(sys.argv[1:]))  # noqa: E401,E702
