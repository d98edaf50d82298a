"""Front-end cost per stage and per raw point on 16- to 128-beam clouds: `python bench/bench_frontend.py [--json F]`."""
import sys; from loglio2_ros.bench.frontend import main; sys.exit(main(sys.argv[1:]))  # noqa: E401,E702
