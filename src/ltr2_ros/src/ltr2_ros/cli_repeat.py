"""``ltr2 repeat``: closed-loop radar-only repeat of a route on the simulator."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ltr2_core.validate import ConfigError, check_config, existing_file, number
from ltr2_ros.cli_tools import (
    ROUTE_LENGTH,
    SEED,
    TORCH_THREADS,
    ToolError,
    check_checkpoint_arg,
    checked_registration_config,
    parse_set,
    registration_methods,
    scenario_name,
)


def repeat_methods() -> tuple[str, ...]:
    """``--method`` choices: every registration method, the LiDAR-teach LiDAR-repeat and the
    radar-teach radar-repeat baselines."""
    from ltr2_ros.closed_loop import LIDAR_METHODS, RADAR_TEACH_METHODS

    return registration_methods() + tuple(LIDAR_METHODS) + tuple(RADAR_TEACH_METHODS)

DESCRIPTION = """Repeat a taught route closed loop on the simulator, radar only (or a baseline).

  ltr2 repeat --route ROUTE.db [--scenario S --seed N --length M] [--method cmr] --out DIR

The simulator runs the scenario's repeat world (parked cars moved, pedestrians, smoke,
changed buildings) with our controller driving, in lockstep with the localization.
Scenario, seed and length default to the route's teach bag. Methods: cmr, cmr-gicp (the CMR refined by GICP),
cmr-no-intensity, icp, gicp, ndt, gicp_sg, vgicp, adpgicp (cross-modal, radar to LiDAR
nodes), lidar-gicp (LiDAR-teach LiDAR-repeat), radar-gicp, radar-ndt (radar-teach
radar-repeat). Writes DIR/results.json, DIR/frames.jsonl and DIR/repeat.png, and records the
run into the route (every radar frame, for `ltr2 finetune`; --no-record to skip). The CMR uses
the route's active (fine-tuned) checkpoint unless --checkpoint is given. --supervised: the
simulator's pilot drives while the localization runs and records (a teleoperated drive)."""


def add_repeat_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("repeat", help="closed-loop repeat of a route on the simulator", description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--route", type=existing_file, required=True)
    p.add_argument("--scenario", type=scenario_name, default=None)
    p.add_argument("--seed", type=SEED, default=None, help="repeat world seed, >= 0 (default: the teach bag's)")
    p.add_argument("--length", type=ROUTE_LENGTH, default=None, help="route length, m (default: the teach bag's)")
    p.add_argument("--method", default="cmr", choices=repeat_methods(), metavar="METHOD",
                   help="registration method (see above; default cmr)")
    p.add_argument("--checkpoint", type=existing_file, default=None,
                   help="CMR checkpoint (default: the route's active one, else the shipped one)")
    p.add_argument("--no-wheel", action="store_true", help="do not fuse the wheel odometry (/odom)")
    p.add_argument("--torch-threads", type=TORCH_THREADS, default=1, metavar="N",
                   help="torch CPU threads for the frames (default 1, as the repeat node; 0: all cores)")
    p.add_argument("--max-wall", type=number(float, gt=0.0), default=None, metavar="S",
                   help="give up after S > 0 seconds of wall-clock time (default: no limit; a slow baseline in "
                        "lockstep can take hours)")
    p.add_argument("--lidar-voxel", type=number(float, ge=0.0, le=10.0), default=None, metavar="M",
                   help="lidar-gicp: voxel (m, up to 10) the sweep is thinned to (default: registration.voxel_m; "
                        "0: none)")
    p.add_argument("--supervised", action="store_true",
                   help="the simulator's pilot drives (a teleoperated drive) while the localization runs and records")
    p.add_argument("--no-record", action="store_true", help="do not record the run into the route (fine-tuning)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[], metavar="repeat.KEY=VALUE",
                   help="override a repeat setting, e.g. --set tracking.speed_mps=1.0, or a registration one "
                        "with its prefix, e.g. --set registration.cmr_plane.iterations=0")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_repeat)


def cmd_repeat(args: argparse.Namespace) -> int:
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_gtsam.route_db import RouteError
    from ltr2_ros.closed_loop import ClosedLoopConfig, ClosedLoopError, run_closed_loop
    from ltr2_ros.repeat_config import RepeatError

    check_repeat_args(args)
    cfg = ClosedLoopConfig(route=str(args.route), scenario=args.scenario, seed=args.seed, length_m=args.length,
                           method=args.method, checkpoint=args.checkpoint, overrides=dict(args.overrides),
                           use_wheel_odometry=not args.no_wheel, max_wall_s=args.max_wall,
                           torch_threads=args.torch_threads, record=not args.no_record,
                           supervised=args.supervised)
    if args.lidar_voxel is not None:
        cfg.lidar_source_voxel_m = args.lidar_voxel
    try:
        res = run_closed_loop(cfg, args.out, progress=not args.quiet)
    except (RouteError, RepeatError, ClosedLoopError, FinetuneError) as exc:
        raise ToolError(str(exc)) from exc
    keys = ("success", "failure", "checkpoint", "recorded_run",
            "route_length_m", "max_run_distance_m", "ate_m", "ate_std_m", "yae_deg",
            "yae_std_deg", "localization_error_m", "registration_hz", "latency_ms_median", "latency_ms_p95",
            "latency_ms_max")
    print(json.dumps({k: getattr(res, k) for k in keys}, indent=1))
    print(f"wrote {args.out}/results.json, frames.jsonl, repeat.png")
    return 0 if res.success else 3


def check_repeat_args(args: argparse.Namespace) -> None:
    """What argparse cannot check alone, before the route is opened: the ``--set`` values with
    the whole repeat and registration configs, and a ``--checkpoint`` the method can load."""
    from ltr2_ros.closed_loop import split_overrides
    from ltr2_ros.repeat_config import RepeatConfig, load_repeat_config

    repeat_overrides, reg_overrides = split_overrides(dict(args.overrides))
    by_key = {o[0]: o for o in args.overrides}  # keep each override's text for the message
    try:
        check_config(lambda o: load_repeat_config(None, o), [by_key[k] for k in repeat_overrides],
                     model=RepeatConfig, section="repeat", source="config config/ltr2.yaml")
    except ConfigError as exc:
        raise ToolError(str(exc)) from None
    checked_registration_config([by_key[k] for k in reg_overrides])
    if args.checkpoint is not None:  # checked whatever the method: a classical one would ignore it silently
        check_checkpoint_arg(args.checkpoint, "cmr-no-intensity" if args.method == "cmr-no-intensity" else "cmr")
