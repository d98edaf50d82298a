"""Per-stage timing of the offline pipeline; same as `loglio2 bench pipeline [--json F] [--plot F.png] [--quick]`."""
import sys

from loglio2_ros.cli import main

sys.exit(main(["bench", "pipeline", *sys.argv[1:]]))
