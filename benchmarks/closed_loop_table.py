"""Closed-loop repeat table over scenarios and methods (issue: repeat; paper Tab. "Navigation
Performance Comparison" and "ATE/YAE Across Trajectories B-G").

For each scenario: record the teach bag (lz4) unless it exists, build the route (config
teach settings, or ``--odometry``), cache the teach ground truth beside the route, then
run ``ltr2_ros.closed_loop.run_closed_loop`` for each method. Teach bags are deleted after
use unless ``--keep-bags`` (300 m of LiDAR is ~3 GB even compressed); radar-teach methods
need the bag, so they run before it goes.

  scripts/env.sh python3 benchmarks/closed_loop_table.py --scenarios smoke campus-long \\
      --methods cmr lidar-gicp gicp --seed 100 --length 300 --out runs/bench/closed_loop

Writes OUT/results.json (all runs, config, git revision), OUT/table.md and each run's
directory (results.json, frames.jsonl, repeat.png).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import sys
import time
from pathlib import Path

from ltr2_core.provenance import git_revision
from ltr2_ros.closed_loop import RADAR_TEACH_METHODS, ClosedLoopConfig, run_closed_loop, teach_ground_truth
from ltr2_ros.teach import build_route, load_teach_config
from ltr2_sim.record import record
from ltr2_sim.scenarios import validate

FIELDS = ("success", "route_length_m", "max_run_distance_m", "ate_m", "ate_std_m", "yae_deg", "yae_std_deg",
          "localization_error_m", "registration_hz", "latency_ms_median", "latency_ms_p95")


def _complete(route: Path) -> bool:
    from ltr2_gtsam.route_db import Route, RouteError

    try:
        with Route.open(route) as r:
            return r.complete
    except RouteError:
        return False


def main() -> None:
    from ltr2_core.validate import OneLineParser
    from ltr2_ros.cli_repeat import repeat_methods
    from ltr2_ros.cli_tools import odometry_source, scenario_name
    from ltr2_sim.cli import ROUTE_LENGTH, SEED

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", type=scenario_name, required=True)
    ap.add_argument("--methods", nargs="+", default=["cmr"], choices=repeat_methods())
    ap.add_argument("--seed", type=SEED, default=100)
    ap.add_argument("--length", type=ROUTE_LENGTH, default=300.0, help="route length of newly recorded teach bags, m")
    ap.add_argument("--odometry", type=odometry_source, default=None, help="teach odometry source (default: config)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/closed_loop"))
    ap.add_argument("--keep-bags", action="store_true")
    args = ap.parse_args()
    git_revision()  # cached from now: the code this process imported
    args.out.mkdir(parents=True, exist_ok=True)
    res_path = args.out / "results.json"
    runs = json.loads(res_path.read_text())["runs"] if res_path.exists() else []
    for sc in args.scenarios:
        _, length = validate(sc, args.length, "teach")
        d = args.out / sc
        d.mkdir(parents=True, exist_ok=True)
        # one invocation per scenario directory: two would record the same teach bag at once
        lock = (d / ".lock").open("w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            sys.exit(f"closed_loop_table: another invocation is working on {d} (its .lock is held)")
        bag = d / f"{sc}_s{args.seed}_teach.bag"
        route = d / "route.db"
        if not _complete(route):
            if not bag.with_name(bag.name + ".meta.json").exists():
                record(sc, args.seed, bag, "teach", length, compression="lz4", progress=False)
            over = {"odometry.source": args.odometry} if args.odometry else {}
            t0 = time.perf_counter()
            info = build_route(bag, route, load_teach_config(None, over), overwrite=True, progress=False)
            print(f"{sc}: route {info['nodes']} nodes, {info['storage_mb']:.1f} MB, {time.perf_counter() - t0:.0f} s",
                  flush=True)
            teach_ground_truth(route, bag)
        ordered = sorted(args.methods, key=lambda m: m not in RADAR_TEACH_METHODS)  # bag-needing ones first
        for m in ordered:
            # length from the teach bag's metadata (a reused bag may be longer than --length);
            # once the bag and its metadata are gone, --length (the world depends on it)
            meta = bag.with_name(bag.name + ".meta.json")
            cfg = ClosedLoopConfig(route=str(route), scenario=sc, seed=args.seed,
                                   length_m=None if meta.exists() else length, method=m)
            r = run_closed_loop(cfg, d / m, progress=False)
            row = {"scenario": sc, "method": m, **{k: getattr(r, k) for k in FIELDS}, "failure": r.failure,
                   "route_nodes": r.route_nodes, "wall_seconds": r.wall_seconds}
            print(json.dumps(row), flush=True)
            # re-read: another invocation may share OUT (one per core, different scenarios)
            runs = json.loads(res_path.read_text())["runs"] if res_path.exists() else []
            runs = [x for x in runs if not (x["scenario"] == sc and x["method"] == m)] + [row]
            res_path.write_text(json.dumps({"benchmark": "closed_loop_table", "git_revision": git_revision(),
                                            "seed": args.seed, "length_m": args.length, "runs": runs}, indent=2))
        if not args.keep_bags and bag.exists():
            for p in (bag, bag.with_name(bag.name + ".meta.json")):
                p.unlink(missing_ok=True)
        lock.close()  # releases the flock
    lines = ["| scenario | method | success | ATE m | ATE std | YAE deg | YAE std | run / route m | "
             "latency med / p95 ms |", "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        ok = "yes" if r["success"] else f"no ({r['failure']})"
        lines.append(f"| {r['scenario']} | {r['method']} | {ok} | {r['ate_m']} | {r['ate_std_m']} | {r['yae_deg']} | "
                     f"{r['yae_std_deg']} | {r['max_run_distance_m']} / {r['route_length_m']} | "
                     f"{r['latency_ms_median']} / {r['latency_ms_p95']} |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
