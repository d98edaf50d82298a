"""The paper's LUFA simulation (§VII-B); same as `loglio2 bench lufa [--json F] [--plot F.png] [--seed N]`."""
import sys; from loglio2_ros.cli import main; sys.exit(main(["bench", "lufa", *sys.argv[1:]]))  # noqa: E401,E702
