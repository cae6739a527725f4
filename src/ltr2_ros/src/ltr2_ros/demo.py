"""``ltr2 demo``: the main job end to end on the simulated campus.

The demo records the ``smoke`` scenario's teach and repeat drives as ROS 1 bags, builds the
route from the teach bag (teach odometry, two-stage node selection with the shipped CMR
checkpoint, the GTSAM teach graph, the route database), repeats it closed loop with the
radar alone through the smoke (``ltr2_ros.closed_loop``), runs the LiDAR-teach
LiDAR-repeat GICP baseline through the same smoke for contrast, and adds the world, the
sensor frames inside the smoke, the preprocessing figure and a short open-loop benchmark,
all summarised in ``report.md``. Fine-tuning joins when it is built.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ltr2_core.atomic import atomic_path, write_json, write_text

DEMO_METHODS = ["icp", "gicp", "adpgicp"]  #: plus "cmr" when the shipped checkpoint is there


def run_demo(out: Path, scenario: str = "smoke", seed: int = 0, length: float | None = None,
             progress: bool = True) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ltr2_cmr import bagio
    from ltr2_cmr.viz import render_frame_figure
    from ltr2_core.provenance import git_revision
    from ltr2_core.se3 import invert
    from ltr2_ros.openloop import OpenLoopConfig, bag_paths, run_openloop
    from ltr2_sim.config import load_sim_config
    from ltr2_sim.plots import draw_lidar_bev, draw_radar_bev, draw_world
    from ltr2_sim.record import record
    from ltr2_sim.scenarios import PHASES, build_world, validate
    from ltr2_sim.types import GroundTruthSample, LidarScan, RadarScan

    out.mkdir(parents=True, exist_ok=True)
    cfg = load_sim_config()
    _, route_length = validate(scenario, length, "teach")
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    methods = DEMO_METHODS + (["cmr"] if SHIPPED_CHECKPOINT.exists() else [])
    ol_cfg = OpenLoopConfig(scenario, seed, route_length, methods, [0.0, 15.0], stride=4, bag_dir=str(out))
    bags = bag_paths(ol_cfg, out, route_length)
    results, keep = {}, {}
    for phase in PHASES:
        traj: list[np.ndarray] = []
        frames: dict = {"lidar": None, "radar": None}

        def on_event(event, sim, traj=traj, frames=frames):
            if isinstance(event, GroundTruthSample):
                traj.append(event.T_world_base[:3, 3].copy())
            elif isinstance(event, (LidarScan, RadarScan)):
                key = "lidar" if isinstance(event, LidarScan) else "radar"
                d = abs(sim.progress_m - sim.path.length / 2)  # the route's middle: inside the smoke
                if frames[key] is None or d < frames[key][0]:
                    frames[key] = (d, event)

        bag = bags[phase]
        summary = record(scenario, seed, bag, phase, length, cfg, progress=progress, on_event=on_event,
                         overwrite=True)
        results[phase] = {"bag": bag.name, "sim_seconds": round(summary.sim_seconds, 1),
                          "wall_seconds": round(summary.wall_seconds, 1),
                          "realtime_factor": round(summary.realtime_factor, 2),
                          "distance_m": round(summary.distance_m, 1), "messages": summary.counts}
        keep[phase] = {"traj": np.asarray(traj), "frames": frames}
        print(f"{phase}: {bag} ({summary.sim_seconds:.0f} s simulated, {summary.realtime_factor:.2f}x real time)")

    sw = build_world(scenario, seed, length, "repeat", cfg.world)
    fig, axes = plt.subplots(2, 2, figsize=(14, 12))
    draw_world(axes[0, 0], sw, {"teach drive": keep["teach"]["traj"][:, :2],
                                "repeat drive": keep["repeat"]["traj"][:, :2]})
    lidar_t, lidar_r = keep["teach"]["frames"]["lidar"][1], keep["repeat"]["frames"]["lidar"][1]
    draw_lidar_bev(axes[0, 1], lidar_t, title=f"teach LiDAR mid-route, clear air "
                   f"({np.isfinite(lidar_t.points[..., 0]).mean():.0%} returns)")
    draw_lidar_bev(axes[1, 0], lidar_r, title=f"repeat LiDAR mid-route, in smoke "
                   f"({np.isfinite(lidar_r.points[..., 0]).mean():.0%} returns, mostly early)")
    radar_r = keep["repeat"]["frames"]["radar"][1]
    draw_radar_bev(axes[1, 1], radar_r, title=f"repeat radar mid-route, in smoke ({len(radar_r)} points)")
    fig.tight_layout()
    with atomic_path(out / "demo_overview.png", overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    # The paper's preprocessing figure: a mid-route teach LiDAR frame with its radar frame.
    teach_bag = out / results["teach"]["bag"]
    with bagio.Bag(teach_bag) as bag:
        n = bagio.bag_index(bag)[cfg.lidar.topic].count
        lidar = bagio.lidar_at(bag, cfg.lidar, n // 2)
        stamps = bagio.topic_stamps(bag, cfg.radar.topic, source="header")
        radar = bagio.radar_at(bag, cfg.radar, int(np.argmin(np.abs(stamps - lidar.stamp))), "pcl")
        ext = bagio.read_extrinsics(bag)
    render_frame_figure(lidar, radar, invert(ext[cfg.lidar.frame_id]) @ ext[cfg.radar.frame_id],
                        out / "preprocessing.png")

    # Teach: the route from the teach bag (shipped CMR checkpoint for the node selection).
    from ltr2_ros.closed_loop import ClosedLoopConfig, ClosedLoopResult, run_closed_loop
    from ltr2_ros.teach import build_route, load_teach_config

    route_path = out / "route.db"
    route_info = build_route(teach_bag, route_path, load_teach_config(), overwrite=True, progress=progress,
                             log=print)
    print(f"route: {route_path} ({route_info['nodes']} nodes, {route_info['storage_mb']:.1f} MB)")
    from ltr2_gtsam.route_db import Route
    from ltr2_ros.route_report import plot_route

    with Route.open(route_path) as route:
        plot_route(out / "route.png", route.poses, route.odometry()[1],
                   title=f"route: {route_info['nodes']} nodes, {route_info['storage_mb']:.1f} MB")

    # Repeat: closed loop, radar only, through the smoke; and the LiDAR-only baseline.
    repeats: dict[str, ClosedLoopResult] = {}
    for method in ("cmr", "lidar-gicp"):
        # the LiDAR baseline crawls through the smoke (early returns, relocalization attempts):
        # a shorter time budget keeps the demo short; its failure is the point. On 2 cores it
        # took 40 s to 18 min of wall time per metre inside the cloud, hence a wall-clock budget too
        budget = {} if method == "cmr" else {"timeout_factor": 1.2, "max_stop_s": 10.0, "max_wall_s": 600.0}
        cl = ClosedLoopConfig(route=str(route_path), scenario=scenario, seed=seed, length_m=length, method=method,
                              **budget)
        repeats[method] = run_closed_loop(cl, out / f"repeat_{method}", progress=progress)
        r = repeats[method]
        print(f"repeat {method}: success {r.success} {r.failure}, ATE {r.ate_m} m, YAE {r.yae_deg} deg")

    # Open-loop registration of the repeat radar (through the smoke) against the teach LiDAR.
    ol = run_openloop(ol_cfg, out / "openloop", progress=progress)

    lines = [
        f"# LTR² demo — {scenario}, seed {seed}", "",
        f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} at git {git_revision()}.", "",
        "Teach with LiDAR and radar, repeat with the radar alone through a smoke cloud, closed loop on the "
        "simulator (our controller drives). Fine-tuning joins the demo when it is built.", "",
        f"World (repeat state): {sw.world.description}", "",
        "| phase | bag | simulated s | wall s | real-time factor | driven m |", "|---|---|---|---|---|---|",
    ]
    for phase, r in results.items():
        lines.append(f"| {phase} | {r['bag']} | {r['sim_seconds']} | {r['wall_seconds']} | "
                     f"{r['realtime_factor']} | {r['distance_m']} |")
    lines += ["", "![overview](demo_overview.png)", "",
              "## Teach: the route", "",
              f"{route_info['nodes']} nodes over {route_info['length_m']:.1f} m, {route_info['storage_mb']:.2f} MB "
              f"({route_info['mb_per_km']:.1f} MB/km), selection {route_info.get('selection')}, teach odometry "
              f"{load_teach_config().odometry.source}.", "", "![route](route.png)", "",
              "## Repeat: closed loop through the smoke", "",
              "| method | success | ATE m | ATE std m | YAE deg | YAE std deg | run m / route m | "
              "latency median / p95 ms |", "|---|---|---|---|---|---|---|---|"]
    for method, r in repeats.items():
        lines.append(f"| {method} | {'yes' if r.success else 'no: ' + r.failure} | {r.ate_m} | "
                     f"{r.ate_std_m} | {r.yae_deg} | {r.yae_std_deg} | {r.max_run_distance_m} / "
                     f"{r.route_length_m} | {r.latency_ms_median} / {r.latency_ms_p95} |")
    lines += ["", "ATE/YAE: each repeat position (ground truth) to the nearest teach position, with the yaw "
              "difference there. cmr: radar only; lidar-gicp: LiDAR-teach LiDAR-repeat with GICP.", ""]
    lines += [f"![repeat {m}](repeat_{m}/repeat.png)" for m in repeats] + [""]
    lines += [
              "## Preprocessing (paper Sec. IV-A)", "", "![preprocessing](preprocessing.png)", "",
              "![intensity vs distance](preprocessing_intensity.png)", "",
              "## Open-loop registration of the repeat radar against the teach LiDAR", "",
              (out / "openloop" / "tables.md").read_text().split("\n", 2)[2], "",
              "![errors](openloop/errors.png)", ""]
    report = out / "report.md"
    write_text(report, "\n".join(lines))
    write_json(out / "demo.json", {"scenario": scenario, "seed": seed, "recordings": results,
                                   "openloop": ol.to_json(),
                                   "route": route_info, "repeat": {m: r.to_json() for m, r in repeats.items()},
                                   "sim_config": cfg.model_dump(mode="json")}, indent=1)
    print(f"report: {report}")
    return report


def cmd_demo(args: argparse.Namespace) -> int:
    run_demo(args.out, args.scenario, args.seed, args.length, progress=not args.quiet)
    return 0


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    from ltr2_sim.cli import ROUTE_LENGTH, SEED
    from ltr2_sim.config import MAX_ROUTE_LENGTH_M, MIN_ROUTE_LENGTH_M
    from ltr2_sim.scenarios import SCENARIOS

    demo = sub.add_parser("demo", help="run the main job on the simulated campus and write a report",
                          description="Teach and repeat drives of the smoke scenario recorded as bags, the route "
                                      "built from the teach bag, a closed-loop radar-only repeat through the smoke "
                                      "(and the LiDAR-only baseline), the preprocessing figure and an open-loop "
                                      "registration benchmark, with a Markdown report.")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory")
    demo.add_argument("--scenario", default="smoke", choices=sorted(SCENARIOS))
    demo.add_argument("--seed", type=SEED, default=0, help="world and drive seed, >= 0 (default 0)")
    demo.add_argument("--length", type=ROUTE_LENGTH, default=None,
                      help=f"route length in metres, {MIN_ROUTE_LENGTH_M:g} to {MAX_ROUTE_LENGTH_M:g} "
                           "(default: the scenario's)")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=cmd_demo)
