"""``ltr2 sim ...`` subcommands; registered by ``ltr2_ros.cli``."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from ltr2_core.validate import ConfigError, check_config, number, override
from ltr2_sim.config import MAX_ROUTE_LENGTH_M, MIN_ROUTE_LENGTH_M, SimConfig, load_sim_config
from ltr2_sim.record import RecordError, RecordingInterrupted, record
from ltr2_sim.scenarios import PHASES, SCENARIOS, ScenarioError, validate

#: ``--seed``: numpy's generators take seeds >= 0
SEED = number(int, ge=0, le=2**32 - 1)
#: ``--length``: the simulator's shortest and longest route
ROUTE_LENGTH = number(float, ge=MIN_ROUTE_LENGTH_M, le=MAX_ROUTE_LENGTH_M)
#: bytes per point of the radar's PointCloud2 body (the Oculii layout); the PointCloud form is about as large
_RADAR_POINT_BYTES = 68


def estimated_bag_bytes(cfg: SimConfig, length_m: float, lidar: bool = True) -> float:
    """The uncompressed size of a recording of ``length_m``: the drive's duration at the
    pilot's cruise speed plus its expected stops, times the LiDAR sweeps (columns x rings x the
    layout's point step at its rate) and the radar's two forms (its point budget at its rate).
    Odometry, tf and ground truth add under 1 %. Within 5 % of the measured size (10-20 m of
    campus-long: 13.5 MB a metre with the LiDAR)."""
    from ltr2_core.layouts import LIDAR_LAYOUTS

    pilot = cfg.pilot
    seconds = length_m / pilot.cruise_speed_mps
    seconds += pilot.stops_per_100m * length_m / 100.0 * 0.5 * sum(pilot.stop_duration_s)
    per_second = 2 * cfg.radar.rate_hz * cfg.radar.points_budget * _RADAR_POINT_BYTES
    if lidar:
        _, point_step = LIDAR_LAYOUTS[cfg.lidar.layout]
        per_second += cfg.lidar.rate_hz * cfg.lidar.columns * len(cfg.lidar.ring_elevations_deg) * point_step
    return seconds * per_second


def check_disk_space(cfg: SimConfig, length_m: float, out: Path, lidar: bool, compression: str) -> None:
    """Refuse a recording that cannot fit beside ``out`` (uncompressed bags only: the ratio of
    lz4 and bz2 depends on the scene) before the simulator starts."""
    folder = out.parent if str(out.parent) else Path(".")
    if compression != "none" or not folder.is_dir():
        return
    need = estimated_bag_bytes(cfg, length_m, lidar)
    free = shutil.disk_usage(folder).free
    if need > free:
        raise ScenarioError(f"--length {length_m:g}: the bag would take about {need / 1e9:.1f} GB and {folder} "
                            f"has {free / 1e9:.1f} GB free (shorten the route, or --compression lz4, --no-lidar)")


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
                                         "/ground_truth/odom to a ROS 1 bag (plus FILE.bag.meta.json). The bag "
                                         "is written to .FILE.bag.partial and renamed into place when the drive "
                                         "is complete; an existing --out is replaced only with --overwrite (and "
                                         "only a bag or an empty file).")
    rec.add_argument("--scenario", required=True, help="scenario name (see `ltr2 sim scenarios`)")
    rec.add_argument("--seed", type=SEED, default=0, help="world and drive seed, >= 0 (default 0)")
    rec.add_argument("--length", type=ROUTE_LENGTH, default=None,
                     help=f"route length in metres, {MIN_ROUTE_LENGTH_M:g} to {MAX_ROUTE_LENGTH_M:g} (default: "
                          "the scenario's, as in the paper's table); with the LiDAR a bag takes about 13.5 MB "
                          "a metre uncompressed")
    rec.add_argument("--phase", choices=PHASES, default="teach", help="world state to drive in")
    rec.add_argument("--out", required=True, type=Path, help="bag file to write")
    rec.add_argument("--overwrite", action="store_true",
                     help="replace an existing bag at --out (never a file that is not a bag)")
    rec.add_argument("--compression", choices=["none", "lz4", "bz2"], default="none",
                     help="chunk compression (rosbag reads all three)")
    rec.add_argument("--config-dir", type=Path, default=None, help="config directory (default: repo config/)")
    rec.add_argument("--set", action="append", type=override, default=[], metavar="KEY=VALUE",
                     help="override a config value, e.g. --set radar.fading_sigma_db=6 (checked with the whole "
                          "config before the recording starts)")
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
    _, length = validate(args.scenario, args.length, args.phase)
    source = f"config {args.config_dir / 'sim.yaml'}" if args.config_dir else "config config/sim.yaml"
    cfg = check_config(lambda o: load_sim_config(args.config_dir, o), args.set, model=SimConfig, source=source)
    check_disk_space(cfg, length, args.out, lidar=not args.no_lidar, compression=args.compression)
    summary = record(args.scenario, args.seed, args.out, args.phase, args.length, cfg,
                     compression=None if args.compression == "none" else args.compression,
                     progress=not args.quiet, lidar=not args.no_lidar, overwrite=args.overwrite)
    msgs = sum(summary.counts.values())
    print(f"wrote {args.out}: {summary.sim_seconds:.1f} s simulated in {summary.wall_seconds:.1f} s "
          f"({summary.realtime_factor:.2f}x real time), {summary.distance_m:.1f} m driven, {msgs} messages")
    return 0


KNOWN_ERRORS = (ScenarioError, RecordError, FileNotFoundError, KeyError, ConfigError)


def report_error(exc: BaseException) -> int:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    print(f"ltr2: error: {msg}", file=sys.stderr)
    return 130 if isinstance(exc, RecordingInterrupted) else 2
