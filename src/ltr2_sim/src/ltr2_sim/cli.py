"""``ltr2 sim ...`` subcommands and the stage-1 ``ltr2 demo``; registered by ``ltr2_ros.cli``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ltr2_sim.config import load_sim_config
from ltr2_sim.record import RecordError, RecordingInterrupted, git_revision, record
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
                     progress=not args.quiet)
    msgs = sum(summary.counts.values())
    print(f"wrote {args.out}: {summary.sim_seconds:.1f} s simulated in {summary.wall_seconds:.1f} s "
          f"({summary.realtime_factor:.2f}x real time), {summary.distance_m:.1f} m driven, {msgs} messages")
    return 0


# --------------------------------------------------------------------------- demo


def run_demo(out: Path, scenario: str = "smoke", seed: int = 0, length: float | None = None,
             progress: bool = True) -> Path:
    """Stage-1 demo: teach and repeat bags of the smoke scenario, a map and sensor frames."""
    import matplotlib.pyplot as plt

    from ltr2_sim.plots import draw_lidar_bev, draw_radar_bev, draw_world
    from ltr2_sim.types import GroundTruthSample, LidarScan, RadarScan

    out.mkdir(parents=True, exist_ok=True)
    cfg = load_sim_config()
    results = {}
    keep: dict[str, dict] = {}
    for phase in PHASES:
        traj: list[np.ndarray] = []
        frames: dict = {"lidar": None, "radar": None, "lidar_clear": None}

        def on_event(event, sim, traj=traj, frames=frames):
            if isinstance(event, GroundTruthSample):
                traj.append(event.T_world_base[:3, 3].copy())
            elif isinstance(event, (LidarScan, RadarScan)):
                key = "lidar" if isinstance(event, LidarScan) else "radar"
                p = sim.T_world_base[:3, 3]
                centre = sim.path.length / 2
                # Keep the frame nearest the route's middle (inside the smoke on the repeat).
                d = abs(sim.progress_m - centre)
                if frames[key] is None or d < frames[key][0]:
                    frames[key] = (d, event, p)

        bag = out / f"{scenario}_{phase}.bag"
        summary = record(scenario, seed, bag, phase, length, cfg, progress=progress, on_event=on_event)
        results[phase] = {"bag": bag.name, "sim_seconds": round(summary.sim_seconds, 1),
                          "wall_seconds": round(summary.wall_seconds, 1),
                          "realtime_factor": round(summary.realtime_factor, 2),
                          "distance_m": round(summary.distance_m, 1), "messages": summary.counts}
        keep[phase] = {"traj": np.asarray(traj), "frames": frames}
        print(f"{phase}: {bag} ({summary.sim_seconds:.0f} s simulated, {summary.realtime_factor:.2f}x real time)")

    from ltr2_sim.scenarios import build_world
    sw = build_world(scenario, seed, length, "repeat", cfg.world)
    fig, axes = plt.subplots(2, 2, figsize=(14, 12))
    draw_world(axes[0, 0], sw, {"teach drive": keep["teach"]["traj"][:, :2],
                                "repeat drive": keep["repeat"]["traj"][:, :2]})
    lidar_t = keep["teach"]["frames"]["lidar"][1]
    lidar_r = keep["repeat"]["frames"]["lidar"][1]
    draw_lidar_bev(axes[0, 1], lidar_t, title=f"teach LiDAR mid-route, clear air "
                   f"({np.isfinite(lidar_t.points[..., 0]).mean():.0%} returns)")
    draw_lidar_bev(axes[1, 0], lidar_r, title=f"repeat LiDAR mid-route, in smoke "
                   f"({np.isfinite(lidar_r.points[..., 0]).mean():.0%} returns)")
    radar_r = keep["repeat"]["frames"]["radar"][1]
    draw_radar_bev(axes[1, 1], radar_r, title=f"repeat radar mid-route, in smoke ({len(radar_r)} points)")
    fig.tight_layout()
    figure = out / "demo_overview.png"
    fig.savefig(figure, dpi=110)
    plt.close(fig)

    report = out / "report.md"
    lines = [
        f"# LTR² demo — {scenario}, seed {seed}", "",
        f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} at git {git_revision()}.", "",
        "Stage reached: simulated campus (teach and repeat drives recorded as ROS 1 bags).", "",
        f"World (repeat state): {sw.world.description}", "",
        "| phase | bag | simulated s | wall s | real-time factor | driven m |",
        "|---|---|---|---|---|---|",
    ]
    for phase, r in results.items():
        lines.append(f"| {phase} | {r['bag']} | {r['sim_seconds']} | {r['wall_seconds']} | "
                     f"{r['realtime_factor']} | {r['distance_m']} |")
    lines += ["", "![overview](demo_overview.png)", ""]
    report.write_text("\n".join(lines))
    (out / "demo.json").write_text(json.dumps({"scenario": scenario, "seed": seed, "results": results,
                                               "config": cfg.model_dump(mode="json")}, indent=1))
    print(f"report: {report}")
    return report


def cmd_demo(args: argparse.Namespace) -> int:
    run_demo(args.out, args.scenario, args.seed, args.length, progress=not args.quiet)
    return 0


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser("demo", help="run the main job on the simulated campus and write a report",
                          description="Teach and repeat drives of the smoke scenario recorded as bags, "
                                      "with a map, LiDAR and radar frames and a Markdown report.")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory")
    demo.add_argument("--scenario", default="smoke", choices=sorted(SCENARIOS))
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--length", type=float, default=None)
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=cmd_demo)


KNOWN_ERRORS = (ScenarioError, RecordError, FileNotFoundError, KeyError)


def report_error(exc: BaseException) -> int:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    print(f"ltr2: error: {msg}", file=sys.stderr)
    return 130 if isinstance(exc, RecordingInterrupted) else 2
