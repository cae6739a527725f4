"""``ltr2 sim ...`` subcommands; registered by ``ltr2_ros.cli``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from ltr2_sim.config import load_sim_config
from ltr2_sim.record import RecordError, RecordingInterrupted, record
from ltr2_sim.scenarios import PHASES, SCENARIOS, ScenarioError, validate


def _parse_overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ScenarioError(f"--set expects KEY=VALUE, got '{item}'")
        key, value = item.split("=", 1)
        out[key] = yaml.safe_load(value)
    return out


def add_sim_parser(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="simulated campus: list scenarios, record bags",
                         description="The simulated campus: scenarios A-G and more, recorded as ROS 1 "
                                     "bags with the real drivers' message layouts.")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    sc = sim_sub.add_parser("scenarios", help="list the scenarios, one line each")
    sc.set_defaults(func=cmd_scenarios)

    rec = sim_sub.add_parser("record", help="drive a scenario with the scripted pilot into a bag",
                             description="Drive a scenario with the scripted pilot and write /rslidar_points, "
                                         "/radar_enhanced_pcl(2), /odom, /tf, /tf_static and "
                                         "/ground_truth/odom to a ROS 1 bag (plus FILE.bag.meta.json).")
    rec.add_argument("--scenario", required=True, help="scenario name (see `ltr2 sim scenarios`)")
    rec.add_argument("--seed", type=int, default=0, help="world and drive seed (default 0)")
    rec.add_argument("--length", type=float, default=None, help="route length in metres (default: the "
                     "scenario's, as in the paper's table)")
    rec.add_argument("--phase", choices=PHASES, default="teach", help="world state to drive in")
    rec.add_argument("--out", required=True, type=Path, help="bag file to write")
    rec.add_argument("--compression", choices=["none", "lz4", "bz2"], default="none",
                     help="chunk compression (rosbag reads all three)")
    rec.add_argument("--config-dir", type=Path, default=None, help="config directory (default: repo config/)")
    rec.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a config value, e.g. --set radar.fading_sigma_db=6")
    rec.add_argument("--no-lidar", action="store_true",
                     help="radar, odometry and ground truth only (a repeat bag for training or open-loop tests)")
    rec.add_argument("--quiet", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_record)


def cmd_scenarios(args: argparse.Namespace) -> int:
    width = max(len(n) for n in SCENARIOS)
    for spec in SCENARIOS.values():
        print(f"{spec.name:<{width}}  {spec.tag:<11} {spec.default_length_m:7.1f} m  {spec.summary}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    validate(args.scenario, args.length, args.phase)
    cfg = load_sim_config(args.config_dir, _parse_overrides(args.set))
    summary = record(args.scenario, args.seed, args.out, args.phase, args.length, cfg,
                     compression=None if args.compression == "none" else args.compression,
                     progress=not args.quiet, lidar=not args.no_lidar)
    msgs = sum(summary.counts.values())
    print(f"wrote {args.out}: {summary.sim_seconds:.1f} s simulated in {summary.wall_seconds:.1f} s "
          f"({summary.realtime_factor:.2f}x real time), {summary.distance_m:.1f} m driven, {msgs} messages")
    return 0


KNOWN_ERRORS = (ScenarioError, RecordError, FileNotFoundError, KeyError)


def report_error(exc: BaseException) -> int:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    print(f"ltr2: error: {msg}", file=sys.stderr)
    return 130 if isinstance(exc, RecordingInterrupted) else 2
