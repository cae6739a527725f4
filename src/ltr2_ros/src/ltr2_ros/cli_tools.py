"""``ltr2 bench ...`` and ``ltr2 viz ...`` subcommands (thin wrappers over library functions)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


class ToolError(RuntimeError):
    """A known failure of a tool subcommand (one-line message for the CLI)."""


def parse_set(text: str) -> tuple[str, object]:
    """``--set KEY=VALUE`` (repeatable): the value is YAML (numbers, lists, null), else a string."""
    import yaml

    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = value
    return key.strip(), parsed


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got '{text}'") from None


def add_bench_parser(sub: argparse._SubParsersAction) -> None:
    from ltr2_ros.openloop import DEFAULT_METHODS

    bench = sub.add_parser("bench", help="benchmarks (JSON + Markdown + PNG out)",
                           description="Benchmarks that write their numbers as JSON, tables as Markdown and "
                                       "plots as PNG, with the config and git revision they ran on.")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True)
    ol = bench_sub.add_parser(
        "openloop", help="open-loop LiDAR-radar registration of every method on one scenario",
        description="Record (or reuse) a teach and a repeat bag, pair each repeat radar frame with the teach "
                    "LiDAR frame nearest ahead within 3 m, give every method the same perturbed ground-truth "
                    "prior and measure RTE, RYE, success rate and time per frame; plus the Doppler ego-speed "
                    "error. Writes DIR/results.json, DIR/tables.md and DIR/errors.png.")
    ol.add_argument("--scenario", required=True)
    ol.add_argument("--seed", type=int, default=100, help="benchmark seed (default 100; training uses others)")
    ol.add_argument("--length", type=float, default=None, help="route length in metres (default: scenario's)")
    ol.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                    help="comma-separated registration methods (icp, gicp, ndt, gicp_sg, vgicp, adpgicp, cmr, "
                         "cmr-no-intensity)")
    ol.add_argument("--checkpoint", type=Path, default=None,
                    help="checkpoint of the cmr method (default: the shipped models/cmr_small_v4.pt)")
    ol.add_argument("--checkpoint-no-intensity", type=Path, default=None,
                    help="checkpoint of cmr-no-intensity (default: models/cmr_small_v4_no_intensity.pt)")
    ol.add_argument("--yaw-noise-deg", type=_floats, default=[0.0, 5.0, 15.0, 30.0],
                    help="extra prior yaw noise levels, degrees (default 0,5,15,30)")
    ol.add_argument("--prior-sigma-t", type=float, default=0.25,
                    help="prior noise per horizontal axis, metres (default 0.25; 0 with --prior-sigma-yaw 0 and "
                         "--yaw-noise-deg 0 gives every method the exact pose)")
    ol.add_argument("--prior-sigma-yaw", type=float, default=2.0, help="nominal prior yaw noise, degrees (default 2)")
    ol.add_argument("--pair-ahead", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="pair each radar frame with the teach LiDAR frame nearest to a distance drawn from LO..HI m "
                         "ahead (negative: behind), as the CMR trains, instead of the nearest one ahead")
    ol.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[],
                    metavar="registration.KEY=VALUE",
                    help="override a registration setting for every method, e.g. --set cmr_plane.iterations=0")
    ol.add_argument("--bound", action="store_true",
                    help="also compute each pair's radar-noise Cramér-Rao bound of x, y and yaw "
                         "(ltr2_cmr.noise_bound): the floor of an estimator that knew each point's teach surface")
    ol.add_argument("--torch-threads", type=int, default=1, metavar="N",
                    help="torch CPU threads for cmr (default 1, as the repeat node; 0: torch's default, all cores)")
    ol.add_argument("--stride", type=int, default=5, help="evaluate every N-th repeat radar frame (default 5)")
    ol.add_argument("--max-pairs", type=int, default=None, help="stop after this many pairs")
    ol.add_argument("--bag-dir", type=Path, default=None, help="where bags are recorded or reused (DIR/bags)")
    ol.add_argument("--out", type=Path, required=True)
    ol.add_argument("--quiet", action="store_true")
    ol.set_defaults(func=cmd_bench_openloop)

    nd = bench_sub.add_parser(
        "nodes", help="node selection: adaptive (Alg. 1) vs fixed thresholds, storage and accuracy",
        description="Record (or reuse) a teach and a radar-only repeat bag (lz4), build one route per selection "
                    "(adaptive and 0.5 m/5 deg ... 8 m/60 deg), register every k-th repeat radar frame with the "
                    "CMR to the node the switch rule targets (openloop_* fields), repeat every route closed loop, "
                    "and report nodes, storage_mb, ate_m, yae_deg, ewa_ate, ewa_yae per selection (from the "
                    "closed-loop repeats; --open-loop-only: from the open loop). Writes DIR/results.json and "
                    "DIR/storage.png.")
    nd.add_argument("--scenario", default="campus-long")
    nd.add_argument("--seed", type=int, default=100)
    nd.add_argument("--length", type=float, default=600.0)
    nd.add_argument("--odometry", default=None, help="teach odometry source (default: config teach.odometry)")
    nd.add_argument("--selections", default=None, help="comma-separated list separated by ';' (default: all)")
    nd.add_argument("--stride", type=int, default=10)
    nd.add_argument("--checkpoint", default=None)
    nd.add_argument("--bag-dir", type=Path, default=None)
    loop = nd.add_mutually_exclusive_group()
    loop.add_argument("--closed-loop", dest="closed_loop", action="store_true", default=True,
                      help="repeat every route closed loop with the CMR; ate_m, yae_deg, ewa_* are then the "
                           "closed-loop repeat's (default)")
    loop.add_argument("--open-loop-only", dest="closed_loop", action="store_false",
                      help="no closed-loop repeats: ate_m, yae_deg, ewa_* from open-loop registration")
    nd.add_argument("--out", type=Path, required=True)
    nd.add_argument("--quiet", action="store_true")
    nd.set_defaults(func=cmd_bench_nodes)


def cmd_bench_nodes(args: argparse.Namespace) -> int:
    from ltr2_ros.bench_nodes import NodeBenchConfig, run_node_benchmark
    from ltr2_ros.teach import TeachError, parse_selection

    cfg = NodeBenchConfig(scenario=args.scenario, seed=args.seed, length_m=args.length, odometry=args.odometry,
                          stride=args.stride, checkpoint=args.checkpoint,
                          bag_dir=str(args.bag_dir) if args.bag_dir else None, closed_loop=args.closed_loop)
    if args.selections:
        cfg.selections = [s.strip() for s in args.selections.split(";") if s.strip()]
    try:
        for s in cfg.selections:
            parse_selection(s)
        res = run_node_benchmark(cfg, args.out, progress=not args.quiet)
    except TeachError as exc:
        raise ToolError(str(exc)) from exc
    print(f"wrote {args.out / 'results.json'} and storage.png ({len(res['methods'])} selections)")
    return 0


def cmd_bench_openloop(args: argparse.Namespace) -> int:
    from ltr2_cmr.registration import ALL_METHODS, load_registration_config
    from ltr2_ros.openloop import OpenLoopConfig, run_openloop

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in ALL_METHODS]
    if unknown:
        raise ToolError(f"unknown method(s) {', '.join(unknown)} (known: {', '.join(ALL_METHODS)})")
    if args.stride < 1:
        raise ToolError(f"--stride must be at least 1, got {args.stride}")
    if args.prior_sigma_t < 0 or args.prior_sigma_yaw < 0:
        raise ToolError(f"prior sigmas must be >= 0, got {args.prior_sigma_t} m and {args.prior_sigma_yaw} deg")
    if args.torch_threads < 0:
        raise ToolError(f"--torch-threads must be >= 0 (0: torch's default), got {args.torch_threads}")
    from pydantic import ValidationError

    try:  # an override naming no setting, or a value it refuses, before any bag is recorded
        load_registration_config(overrides=dict(args.overrides))
    except KeyError as exc:
        raise ToolError(f"--set: {exc.args[0] if exc.args else exc}") from exc
    except ValidationError as exc:
        raise ToolError("--set: " + "; ".join(f"registration.{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                             for e in exc.errors())) from exc
    if args.pair_ahead is not None and args.pair_ahead[0] >= args.pair_ahead[1]:
        raise ToolError(f"--pair-ahead: LO ({args.pair_ahead[0]:g}) must be below HI ({args.pair_ahead[1]:g})")
    checkpoints = {k: str(v) for k, v in (("cmr", args.checkpoint), ("cmr-no-intensity", args.checkpoint_no_intensity))
                   if v is not None}
    cfg = OpenLoopConfig(args.scenario, args.seed, args.length, methods, args.yaw_noise_deg,
                         sigma_t_m=args.prior_sigma_t, sigma_yaw_deg=args.prior_sigma_yaw,
                         pair_ahead_m=tuple(args.pair_ahead) if args.pair_ahead else None, stride=args.stride,
                         max_pairs=args.max_pairs, bag_dir=str(args.bag_dir) if args.bag_dir else None,
                         checkpoints=checkpoints, registration_overrides=dict(args.overrides), bound=args.bound,
                         torch_threads=args.torch_threads)
    result = run_openloop(cfg, args.out, progress=not args.quiet)
    print((args.out / "tables.md").read_text())
    print(f"wrote {args.out / 'results.json'} ({result['pairs']} pairs, {result['wall_seconds']} s)")
    return 0


def add_viz_parser(sub: argparse._SubParsersAction) -> None:
    viz = sub.add_parser("viz", help="figures of recorded data")
    viz_sub = viz.add_subparsers(dest="viz_command", required=True)
    fr = viz_sub.add_parser(
        "frame", help="the paper's data-preprocessing figure for one LiDAR frame of a bag",
        description="Take the K-th LiDAR frame of a bag and the radar frame nearest in time, project both "
                    "cylindrically with the extrinsic prior from /tf_static, and draw the paper's 'Data "
                    "preprocessing' figure (F.png) and the 'intensity vs distance' heatmaps (F_intensity.png).")
    fr.add_argument("--bag", type=Path, required=True)
    fr.add_argument("--index", type=int, default=0, help="LiDAR message index (negative: from the end)")
    fr.add_argument("--out", type=Path, required=True)
    fr.set_defaults(func=cmd_viz_frame)


def cmd_viz_frame(args: argparse.Namespace) -> int:
    from ltr2_cmr import bagio
    from ltr2_cmr.viz import render_frame_figure
    from ltr2_gtsam.se3 import invert
    from ltr2_sim.config import load_sim_config

    sensors = load_sim_config()
    with bagio.Bag(args.bag) as bag:
        index = bagio.bag_index(bag)
        for topic in (sensors.lidar.topic, sensors.radar.topic):
            if topic not in index or index[topic].count == 0:
                raise ToolError(f"{args.bag} has no messages on {topic}")
        n = index[sensors.lidar.topic].count
        if not -n <= args.index < n:
            raise ToolError(f"--index {args.index} is out of range: {args.bag} has {n} LiDAR frames")
        lidar = bagio.lidar_at(bag, sensors.lidar, args.index)
        radar_stamps = bagio.topic_stamps(bag, sensors.radar.topic, source="header")
        k = int(np.argmin(np.abs(radar_stamps - lidar.stamp)))
        radar = bagio.radar_at(bag, sensors.radar, k, "pcl")
        ext = bagio.read_extrinsics(bag)
    if sensors.lidar.frame_id not in ext or sensors.radar.frame_id not in ext:
        raise ToolError(f"{args.bag} has no /tf_static for {sensors.lidar.frame_id} and {sensors.radar.frame_id}")
    T_l_r = invert(ext[sensors.lidar.frame_id]) @ ext[sensors.radar.frame_id]
    paths = render_frame_figure(lidar, radar, T_l_r, args.out)
    print(f"wrote {', '.join(str(p) for p in paths)} (LiDAR frame {args.index}, radar frame {k}, "
          f"dt {abs(radar.stamp - lidar.stamp) * 1e3:.0f} ms)")
    return 0
