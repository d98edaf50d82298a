"""RSS and per-scan time over a long run in 1-minute buckets; same as `loglio2 bench longrun [--duration S] [--json F]`."""
import sys; from loglio2_ros.cli import main; sys.exit(main(["bench", "longrun", *sys.argv[1:]]))  # noqa: E401,E702
