"""Livox Avia / Mid-360 vs the 32-beam twin: ATE and ms per scan; same as `python -m loglio2_ros.bench.livox [--json F] [--duration 10]`."""
import sys; from loglio2_ros.bench.livox import main; sys.exit(main(sys.argv[1:]))  # noqa: E401,E702
