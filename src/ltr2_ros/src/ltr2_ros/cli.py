"""The ``ltr2`` command line: one entry point, a subcommand per job.

Each subcommand is a thin wrapper over a library function of its package; known
failures (bad scenario, unwritable path, interrupted recording, ...) end with a
one-line ``ltr2: error: ...`` and a non-zero exit, never a traceback.

Every flag and ``--set`` value is checked before any work starts: a flag that argparse
refuses (a number out of its range, an unknown method, a missing file) ends with one line
``ltr2 SUBCOMMAND: error: argument --FLAG: ...`` and exit status 2; a ``--set`` value that
the config refuses, or a checkpoint that cannot be loaded, with ``ltr2: error: ...`` and 2.
"""

from __future__ import annotations

import argparse
import sys

from ltr2_core.frames import FrameError
from ltr2_core.validate import OneLineParser
from ltr2_ros.cli_config import add_config_parser
from ltr2_ros.cli_finetune import add_finetune_parser
from ltr2_ros.cli_repeat import add_repeat_parser
from ltr2_ros.cli_route import add_route_parsers
from ltr2_ros.cli_tools import ToolError, add_bench_parser, add_viz_parser
from ltr2_ros.cli_train import add_train_parser
from ltr2_ros.demo import add_demo_parser
from ltr2_sim.cli import KNOWN_ERRORS, add_sim_parser, report_error

DESCRIPTION = """LTR² — LiDAR-teach / radar-repeat navigation.

Subcommands:
  sim scenarios   list the simulated campus scenarios
  sim record      drive a scenario with the scripted pilot and write a ROS 1 bag
  bench openloop  open-loop registration benchmark (classical methods and the CMR network)
  train           train the CMR network on bags (CPU, CUDA, torchrun/DDP)
  teach           build a route database from a teach bag (odometry, node selection, teach graph)
  route info      nodes, length, storage and selection of a route
  route export    the teach graph as g2o, the route as a PNG
  repeat          closed-loop radar-only repeat of a route on the simulator
  viz frame       the paper's preprocessing figure for one LiDAR frame of a bag
  demo            the main job on the simulated campus, with a report under runs/
  config show     the effective config (model defaults, config/ltr2.yaml, --set) as YAML
"""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="ltr2", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_sim_parser(sub)
    add_bench_parser(sub)
    add_train_parser(sub)
    add_route_parsers(sub)
    add_repeat_parser(sub)
    add_finetune_parser(sub)
    add_viz_parser(sub)
    add_demo_parser(sub)
    add_config_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (*KNOWN_ERRORS, ToolError, FrameError) as exc:
        return report_error(exc)
    except KeyboardInterrupt:
        print("ltr2: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
