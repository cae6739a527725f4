"""``ltr2 teach`` and ``ltr2 route info|export``: build and inspect route databases."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ltr2_core.validate import ConfigError, check_config, existing_file
from ltr2_ros.cli_tools import (
    ToolError,
    check_checkpoint_arg,
    config_path,
    odometry_source,
    parse_set,
    registration_methods,
    selection_spec,
)
from ltr2_ros.route_report import plot_route

TEACH_DESCRIPTION = """Build a route database from a teach bag (LiDAR + radar + /tf_static).

  ltr2 teach --bag TEACH.bag --out ROUTE.db [--odometry kiss-icp|topic:/odom]
             [--selection adaptive|fixed:1.0,10] [--checkpoint CMR.pt] [--set teach.KEY=VALUE]

Teach odometry (kiss-icp on the LiDAR, or an odometry topic of the bag), node selection
(the paper's two stages with the CMR, or a fixed distance/yaw rule), the teach graph in
GTSAM, and the route written in transactions into .ROUTE.db.partial beside --out, renamed
onto --out when complete: an interrupted build leaves an earlier route untouched and its own
work readable there, marked incomplete; run the command again to rebuild. An existing --out
is replaced only with --overwrite (and only a route or an empty file). The effective config
is stored in the route's metadata."""


def add_route_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("teach", help="build a route database from a teach bag", description=TEACH_DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bag", type=Path, required=True, help="teach bag (LiDAR, radar, /tf_static)")
    p.add_argument("--out", type=Path, required=True, help="route database to write (.db)")
    p.add_argument("--odometry", type=odometry_source, default=None,
                   help="kiss-icp or topic:/odom_topic (default: teach.odometry.source, topic:/odom)")
    p.add_argument("--selection", type=selection_spec, default=None,
                   help="adaptive (default) or fixed:DIST_M,YAW_DEG (DIST_M > 0, 0 < YAW_DEG <= 180)")
    p.add_argument("--method", default=None, choices=registration_methods(), metavar="METHOD",
                   help=f"registration method of stage 1 (default cmr; {', '.join(registration_methods())})")
    p.add_argument("--checkpoint", type=existing_file, default=None,
                   help="CMR checkpoint (default: the shipped one)")
    p.add_argument("--config", type=config_path, default=None, help="config file (default config/ltr2.yaml)")
    p.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[], metavar="teach.KEY=VALUE",
                   help="override a teach setting, e.g. --set node_selection.stage1_stride=4")
    p.add_argument("--overwrite", action="store_true", help="replace an existing route file")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_teach)

    r = sub.add_parser("route", help="inspect or export a route database",
                       description="Inspect (info) or export (g2o, PNG) a route database.")
    rsub = r.add_subparsers(dest="route_command", required=True)
    info = rsub.add_parser("info", help="nodes, length, storage, selection of a route")
    info.add_argument("route", type=Path)
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=cmd_route_info)
    exp = rsub.add_parser("export", help="export the teach graph (g2o) or a plot of the route (PNG)")
    exp.add_argument("route", type=Path)
    exp.add_argument("--g2o", type=Path, default=None, help="write the teach graph as g2o")
    exp.add_argument("--png", type=Path, default=None, help="plot the route with its nodes and their density")
    exp.set_defaults(func=cmd_route_export)


def teach_config_from_args(args: argparse.Namespace):
    """The teach config with the flags and ``--set`` overrides, checked whole before any work
    (one line naming the override or the config file's entry), and the checkpoint of its
    registration method loaded once to prove it can be."""
    from ltr2_ros.teach import TeachConfig, load_teach_config

    overrides = list(args.overrides)
    for key, value in (("odometry.source", args.odometry), ("selection", args.selection),
                       ("registration_method", args.method), ("checkpoint", args.checkpoint)):
        if value is not None:
            overrides.append((key, str(value)))
    source = f"config {args.config}" if args.config else "config config/ltr2.yaml"
    try:
        cfg = check_config(lambda o: load_teach_config(args.config, o), overrides, model=TeachConfig, section="teach",
                           source=source)
    except ConfigError as exc:
        raise ToolError(str(exc)) from None
    flag = "--checkpoint" if args.checkpoint is not None else "teach.checkpoint"
    check_checkpoint_arg(cfg.checkpoint, cfg.registration_method, flag)
    return cfg


def cmd_teach(args: argparse.Namespace) -> int:
    from ltr2_gtsam.route_db import RouteError
    from ltr2_ros.teach import OdometryImplausible, TeachError, build_route

    cfg = teach_config_from_args(args)
    try:
        info = build_route(args.bag, args.out, cfg, overwrite=args.overwrite, progress=not args.quiet,
                           log=None if args.quiet else print)
    except OdometryImplausible as exc:  # a verdict on the data, not a usage error: exit status 1
        import sys

        print(f"ltr2: error: {exc}", file=sys.stderr)
        return 1
    except (TeachError, RouteError) as exc:
        raise ToolError(str(exc)) from exc
    print(_format_info(args.out, info))
    return 0


def _format_info(path: Path, info: dict) -> str:
    lines = [f"route {path}",
             f"  complete      {info.get('complete')}",
             f"  nodes         {info.get('nodes')} ({info.get('edges')} edges)",
             f"  length        {info.get('length_m', float('nan')):.1f} m along the nodes, "
             f"{info.get('odometry_length_m', float('nan')):.1f} m of teach odometry",
             f"  storage       {info.get('storage_mb', float('nan')):.2f} MB "
             f"({info.get('scan_mb', float('nan')):.2f} MB of scans, {info.get('mb_per_km', float('nan')):.1f} MB/km)",
             f"  selection     {info.get('selection')}"]
    rep = info.get("selection_report")
    if rep and rep.get("selection") == "adaptive":
        lines.append(f"    stage 1     {rep['stage1_nodes']} nodes from {rep['stage1_registrations']} registrations "
                     f"({rep['stage1_failures']} failed, {rep['stage1_s']:.0f} s)")
        lines.append(f"    stage 2     {rep['stage2_nodes']} nodes after {rep['refinement'].get('rounds')} rounds")
    if "build_s" in info:
        lines.append(f"  built in      {info['build_s']:.0f} s")
    return "\n".join(lines)


def cmd_route_info(args: argparse.Namespace) -> int:
    from ltr2_gtsam.route_db import Route, RouteError

    try:
        with Route.open(args.route) as route:
            info = route.info()
            meta = route.metadata
            summary = meta.get("summary") or {}  # build_route finalizes with the report in the summary
            info["selection_report"] = summary.get("selection_report")
            if "build_s" in summary:
                info["build_s"] = summary["build_s"]
            info["odometry_source"] = meta.get("odometry_source")
            info["odometry_scale_correction"] = meta.get("odometry_scale_correction")
            info["odometry_attitude_correction"] = meta.get("odometry_attitude_correction")
    except RouteError as exc:
        raise ToolError(str(exc)) from exc
    if args.json:
        print(json.dumps(info, indent=2, default=str))
    else:
        print(_format_info(args.route, info))
        print(f"  odometry      {info.get('odometry_source')}")
        sc = info.get("odometry_scale_correction")
        if sc and sc.get("status") == "applied":
            print(f"  Doppler scale {sc['global_scale']:.4f} over the route "
                  f"({sc['scale_min']:.4f}-{sc['scale_max']:.4f} per {sc['window_m']:.0f} m, "
                  f"{sc['samples']} radar frames): {sc['length_before_m']:.1f} -> {sc['length_after_m']:.1f} m")
        elif sc:
            print(f"  Doppler scale not applied: {sc['status']} ({sc['samples']} usable radar frames)")
        at = info.get("odometry_attitude_correction")
        if at and at.get("status") == "applied":
            print(f"  LiDAR attitude {at['registrations_used']} of {at['keyframes'] - 1} key-frame registrations; "
                  f"tilt between key frames median {at['tilt_between_keyframes_deg_median']:.1f} deg, "
                  f"height range {at['height_range_m']:.1f} m in the route frame (the first pose's)")
        elif at:
            print(f"  LiDAR attitude not applied: {at['status']}")
    return 0


def cmd_route_export(args: argparse.Namespace) -> int:
    from ltr2_gtsam.route_db import Route, RouteError
    from ltr2_gtsam.teach_graph import TeachGraph

    if args.g2o is None and args.png is None:
        raise ToolError("route export: give --g2o OUT.g2o and/or --png OUT.png")
    try:
        with Route.open(args.route) as route:
            poses = route.poses
            odo_t, odo_T = route.odometry()
            info = route.info()
            edges = route.edges
    except RouteError as exc:
        raise ToolError(str(exc)) from exc
    if args.g2o is not None:
        covs = np.asarray([e[3] for e in edges]) if edges else None
        graph = TeachGraph.from_odometry(poses, covs)
        args.g2o.parent.mkdir(parents=True, exist_ok=True)
        graph.write_g2o(args.g2o)
        print(f"wrote {args.g2o} ({len(poses)} poses, {len(edges)} edges)")
    if args.png is not None:
        plot_route(args.png, poses, odo_T, title=f"{args.route.name}: {info['nodes']} nodes, "
                   f"{info['storage_mb']:.1f} MB, {info.get('selection')}")
        print(f"wrote {args.png}")
    return 0

