"""Ours vs KISS-ICP, RKO-LIO, GenZ-LIO on the same recordings; same as `loglio2 bench peers [--json F] [--scenes street,tunnel] [--duration 30]`.

Extra options of the module entry (`python -m loglio2_ros.bench.peers`): --lidar, --seed, --peers, --modes.
"""
import sys; from loglio2_ros.bench.peers import main; sys.exit(main(sys.argv[1:]))  # noqa: E401,E702
