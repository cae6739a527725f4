"""``ltr2 bench ...`` and ``ltr2 viz ...`` subcommands (thin wrappers over library functions)."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ltr2_core.validate import ConfigError, Override, check_config, existing_file, number, override
from ltr2_sim.cli import ROUTE_LENGTH, SEED


class ToolError(RuntimeError):
    """A known failure of a tool subcommand (one-line message for the CLI)."""


def parse_set(text: str) -> Override:
    """``--set KEY=VALUE`` (repeatable): the value is YAML (numbers, lists, null), else a string
    (:func:`ltr2_core.validate.override`; the pair remembers its text for the error that refuses it)."""
    return override(text)


# ----------------------------------------------------------------------------- argparse types

#: ``--torch-threads``: torch CPU threads; 0 (documented per flag) leaves torch's default, all cores
TORCH_THREADS = number(int, ge=0, le=1024)
#: ``--stride``, ``--max-pairs``, ``--epochs`` ...: a count of at least one
COUNT = number(int, ge=1)
#: a torch device name as ``torch.device`` takes it on this project's machines
DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def device_name(text: str) -> str:
    """An argparse type: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``."""
    name = text.strip().lower()
    if not DEVICE_RE.match(name):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device (auto, cpu, cuda or cuda:N)")
    return name


def concrete_device(text: str) -> str:
    """An argparse type: ``cpu``, ``cuda`` or ``cuda:N`` (a device torch opens as named)."""
    name = device_name(text)
    if name == "auto":
        raise argparse.ArgumentTypeError(f"{text!r} is not a device here (cpu, cuda or cuda:N)")
    return name


def scenario_name(text: str) -> str:
    """An argparse type: a scenario of the simulated campus (``ltr2 sim scenarios``)."""
    from ltr2_sim.scenarios import SCENARIOS

    if text not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"unknown scenario {text!r} (known: {', '.join(SCENARIOS)})")
    return text


def existing_path(text: str) -> Path:
    """An argparse type: an existing file or directory (bags, or folders of bags)."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file or directory")
    return p


def config_path(text: str) -> Path:
    """An argparse type: an ``ltr2.yaml`` file or the directory that holds one."""
    p = Path(text)
    if p.is_dir():
        if not (p / "ltr2.yaml").is_file():
            raise argparse.ArgumentTypeError(f"{text}: the directory holds no ltr2.yaml")
        return p
    return existing_file(text)


def odometry_source(text: str) -> str:
    """An argparse type: ``kiss-icp`` or ``topic:/name`` (the teach odometry)."""
    if text != "kiss-icp" and not (text.startswith("topic:/") and len(text) > len("topic:/")):
        raise argparse.ArgumentTypeError(f"{text!r} is not an odometry source (kiss-icp or topic:/odom_topic)")
    return text


def selection_spec(text: str) -> str:
    """An argparse type: ``adaptive`` or ``fixed:DIST_M,YAW_DEG`` with finite, positive thresholds."""
    from ltr2_ros.teach import TeachError, parse_selection

    try:
        parse_selection(text)
    except TeachError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def registration_methods() -> tuple[str, ...]:
    """Every method ``ltr2_cmr.registration.build_registration`` takes (``--method`` choices)."""
    from ltr2_cmr.registration import ALL_METHODS

    return tuple(ALL_METHODS)


def method_list(text: str) -> list[str]:
    """An argparse type: comma-separated registration methods, each known, at least one."""
    methods = [m.strip() for m in text.split(",") if m.strip()]
    known = registration_methods()
    unknown = [m for m in methods if m not in known]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown method(s) {', '.join(unknown)} (known: {', '.join(known)})")
    if not methods:
        raise argparse.ArgumentTypeError("give at least one method")
    return methods


def _floats(text: str) -> list[float]:
    """Comma-separated yaw noise levels in degrees: finite, 0 to 180."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got '{text}'") from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one level, e.g. 0,15")
    bad = [v for v in values if not (math.isfinite(v) and 0.0 <= v <= 180.0)]
    if bad:
        raise argparse.ArgumentTypeError(f"{text}: every level must be a finite number >= 0 and <= 180 (degrees)")
    return values


# ----------------------------------------------------------------------------- checks before work


def check_checkpoint_arg(path: str | Path | None, method: str, flag: str = "--checkpoint") -> None:
    """Refuse a checkpoint the learned ``method`` cannot load, before any work (one line naming
    ``flag``). ``None`` checks the method's shipped checkpoint; a classical method takes none."""
    from ltr2_cmr.registration import LEARNED_METHODS

    if method not in LEARNED_METHODS:
        return
    from ltr2_cmr.cmr.checkpoint import CheckpointError, check_checkpoint
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    target = Path(path) if path else SHIPPED_CHECKPOINT.with_name(LEARNED_METHODS[method])
    what = f"{flag} {target}" if path else f"{method}'s shipped checkpoint {target}"
    if not target.is_file():
        raise ToolError(f"{what}: no such file")
    try:
        check_checkpoint(target, use_intensity=False if method == "cmr-no-intensity" else None)
    except CheckpointError as exc:
        msg = str(exc)
        raise ToolError(f"{flag} {msg}" if path else f"{method}'s shipped checkpoint {msg}") from None


def checked_registration_config(overrides: list[Any], source: str = "config config/ltr2.yaml") -> Any:
    """The registration config with ``--set`` overrides (keys relative to ``registration`` or
    with its prefix), every refusal one line naming the override."""
    from ltr2_cmr.registration import RegistrationConfig, load_registration_config

    try:
        return check_config(lambda o: load_registration_config(overrides=o), overrides, model=RegistrationConfig,
                            section="registration", source=source)
    except ConfigError as exc:
        raise ToolError(str(exc)) from None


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
    ol.add_argument("--scenario", required=True, type=scenario_name)
    ol.add_argument("--seed", type=SEED, default=100, help="benchmark seed (default 100; training uses others)")
    ol.add_argument("--length", type=ROUTE_LENGTH, default=None, help="route length in metres (default: scenario's)")
    ol.add_argument("--methods", type=method_list, default=list(DEFAULT_METHODS),
                    help="comma-separated registration methods (icp, gicp, ndt, gicp_sg, vgicp, adpgicp, cmr, "
                         "cmr-no-intensity, cmr-gicp)")
    ol.add_argument("--checkpoint", type=existing_file, default=None,
                    help="checkpoint of the cmr method (default: the shipped one)")
    ol.add_argument("--checkpoint-no-intensity", type=existing_file, default=None,
                    help="checkpoint of cmr-no-intensity (default: the shipped one)")
    ol.add_argument("--yaw-noise-deg", type=_floats, default=[0.0, 5.0, 15.0, 30.0],
                    help="extra prior yaw noise levels, degrees (default 0,5,15,30)")
    ol.add_argument("--prior-sigma-t", type=number(float, ge=0.0, le=10.0), default=0.25,
                    help="prior noise per horizontal axis, metres, 0 to 10 (default 0.25; 0 with --prior-sigma-yaw 0 "
                         "and --yaw-noise-deg 0 gives every method the exact pose)")
    ol.add_argument("--prior-sigma-yaw", type=number(float, ge=0.0, le=180.0), default=2.0,
                    help="nominal prior yaw noise, degrees, 0 to 180 (default 2)")
    ol.add_argument("--pair-ahead", type=number(float, ge=-100.0, le=100.0), nargs=2, default=None,
                    metavar=("LO", "HI"),
                    help="pair each radar frame with the teach LiDAR frame nearest to a distance drawn from LO..HI m "
                         "ahead (negative: behind), as the CMR trains, instead of the nearest one ahead")
    ol.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[],
                    metavar="registration.KEY=VALUE",
                    help="override a registration setting for every method, e.g. --set cmr_plane.iterations=0")
    ol.add_argument("--bound", action="store_true",
                    help="also compute each pair's radar-noise Cramér-Rao bound of x, y and yaw "
                         "(ltr2_cmr.noise_bound): the floor of an estimator that knew each point's teach surface")
    ol.add_argument("--torch-threads", type=TORCH_THREADS, default=1, metavar="N",
                    help="torch CPU threads for cmr (default 1, as the repeat node; 0: torch's default, all cores)")
    ol.add_argument("--stride", type=COUNT, default=5, help="evaluate every N-th repeat radar frame (default 5)")
    ol.add_argument("--max-pairs", type=COUNT, default=None, help="stop after this many pairs (>= 1)")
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
    nd.add_argument("--scenario", type=scenario_name, default="campus-long")
    nd.add_argument("--seed", type=SEED, default=100)
    nd.add_argument("--length", type=ROUTE_LENGTH, default=600.0)
    nd.add_argument("--odometry", type=odometry_source, default=None,
                    help="teach odometry source: kiss-icp or topic:/odom (default: config teach.odometry)")
    nd.add_argument("--selections", default=None, help="comma-separated list separated by ';' (default: all)")
    nd.add_argument("--stride", type=COUNT, default=10)
    nd.add_argument("--checkpoint", type=existing_file, default=None, help="CMR checkpoint (default: the shipped one)")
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
    except TeachError as exc:
        raise ToolError(f"--selections: {exc}") from None
    check_checkpoint_arg(args.checkpoint, "cmr")
    try:
        res = run_node_benchmark(cfg, args.out, progress=not args.quiet)
    except TeachError as exc:
        raise ToolError(str(exc)) from exc
    print(f"wrote {args.out / 'results.json'} and storage.png ({len(res['methods'])} selections)")
    return 0


def cmd_bench_openloop(args: argparse.Namespace) -> int:
    from ltr2_ros.openloop import OpenLoopConfig, run_openloop

    methods = list(args.methods)
    # an override naming no setting, or a value it refuses, before any bag is recorded
    checked_registration_config(args.overrides)
    if args.pair_ahead is not None and args.pair_ahead[0] >= args.pair_ahead[1]:
        raise ToolError(f"--pair-ahead: LO ({args.pair_ahead[0]:g}) must be below HI ({args.pair_ahead[1]:g})")
    # a checkpoint that cannot load fails now, not after the recordings (a given one even when
    # no method of --methods uses it: the user meant it to be used)
    for flag, path, method in (("--checkpoint", args.checkpoint, "cmr"),
                               ("--checkpoint-no-intensity", args.checkpoint_no_intensity, "cmr-no-intensity")):
        if path is not None or method in methods:
            check_checkpoint_arg(path, method, flag)
    if "cmr-gicp" in methods:  # the shipped network
        check_checkpoint_arg(None, "cmr-gicp")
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
    print(f"wrote {args.out / 'results.json'} ({result.pairs} pairs, {result.wall_seconds} s)")
    return 0


def add_viz_parser(sub: argparse._SubParsersAction) -> None:
    viz = sub.add_parser("viz", help="figures of recorded data")
    viz_sub = viz.add_subparsers(dest="viz_command", required=True)
    fr = viz_sub.add_parser(
        "frame", help="the paper's data-preprocessing figure for one LiDAR frame of a bag",
        description="Take the K-th LiDAR frame of a bag and the radar frame nearest in time, project both "
                    "cylindrically with the extrinsic prior from /tf_static, and draw the paper's 'Data "
                    "preprocessing' figure (F.png) and the 'intensity vs distance' heatmaps (F_intensity.png).")
    fr.add_argument("--bag", type=existing_file, required=True)
    fr.add_argument("--index", type=number(int), default=0, help="LiDAR message index (negative: from the end)")
    fr.add_argument("--out", type=Path, required=True)
    fr.set_defaults(func=cmd_viz_frame)


def cmd_viz_frame(args: argparse.Namespace) -> int:
    from ltr2_cmr import bagio
    from ltr2_cmr.viz import render_frame_figure
    from ltr2_core.se3 import invert
    from ltr2_core.sensors import load_sensor_config

    sensors = load_sensor_config()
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
