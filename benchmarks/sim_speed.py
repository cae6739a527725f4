#!/usr/bin/env python3
"""Recording speed of the simulator: simulated seconds per wall second, per scenario.

Records each scenario's teach and repeat drive into a bag (then deletes the bag unless
--keep) and reports the real-time factor of the whole recording (world build, ray
casting, sensor models, serialisation and disk writes), plus the factor without the
bag writer, so the cost of each part is visible. Writes JSON and a PNG.

    scripts/env.sh python3 benchmarks/sim_speed.py --length 100 --out runs/bench/sim_speed
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ltr2_core.provenance import git_revision  # noqa: E402
from ltr2_sim.config import load_sim_config  # noqa: E402
from ltr2_sim.record import record  # noqa: E402
from ltr2_sim.scenarios import PHASES, SCENARIOS  # noqa: E402
from ltr2_sim.simulator import Simulator  # noqa: E402


def sim_only(scenario: str, seed: int, length: float, phase: str, cfg) -> tuple[float, float]:
    start = time.perf_counter()
    sim = Simulator(scenario, seed, length, phase, config=cfg)
    while not sim.finished and sim.time < length / 0.3 + 60:
        sim.advance(0.1)
    return sim.time, time.perf_counter() - start


def main() -> None:
    from ltr2_core.validate import OneLineParser
    from ltr2_sim.cli import ROUTE_LENGTH, SEED

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="campus-long,pedestrians,corridor,smoke",
                    help="comma-separated scenario names, or 'all'")
    ap.add_argument("--length", type=ROUTE_LENGTH, default=100.0, help="route length per scenario (m)")
    ap.add_argument("--seed", type=SEED, default=100)
    ap.add_argument("--compression", choices=["none", "lz4"], default="none")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/sim_speed"))
    ap.add_argument("--keep", action="store_true", help="keep the bags")
    args = ap.parse_args()
    names = list(SCENARIOS) if args.scenarios == "all" else args.scenarios.split(",")
    cfg = load_sim_config()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(dir=args.out) as tmp:
        for name in names:
            for phase in PHASES:
                bag = (args.out if args.keep else Path(tmp)) / f"{name}_{phase}.bag"
                s = record(name, args.seed, bag, phase, args.length, cfg, progress=False,
                           compression=None if args.compression == "none" else args.compression)
                size = bag.stat().st_size
                if not args.keep:
                    bag.unlink()
                sim_s, wall_s = sim_only(name, args.seed, args.length, phase, cfg)
                row = {"scenario": name, "phase": phase, "length_m": args.length,
                       "sim_seconds": round(s.sim_seconds, 2), "wall_seconds": round(s.wall_seconds, 2),
                       "realtime_factor": round(s.realtime_factor, 3),
                       "realtime_factor_without_bag": round(sim_s / wall_s, 3),
                       "bag_mb_per_sim_minute": round(size / 1e6 / (s.sim_seconds / 60), 1)}
                rows.append(row)
                print(json.dumps(row))
    factors = [r["realtime_factor"] for r in rows]
    result = {
        "benchmark": "sim_speed",
        "git_revision": git_revision(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "compression": args.compression,
        "rows": rows,
        "realtime_factor_min": min(factors),
        "realtime_factor_median": sorted(factors)[len(factors) // 2],
        "config": cfg.model_dump(mode="json"),
    }
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    fig, ax = plt.subplots(figsize=(9, 4))
    labels = [f"{r['scenario']}\n{r['phase']}" for r in rows]
    x = range(len(rows))
    ax.bar([i - 0.2 for i in x], factors, width=0.4, label="recording (with bag)")
    ax.bar([i + 0.2 for i in x], [r["realtime_factor_without_bag"] for r in rows], width=0.4, label="simulation only")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="real time")
    ax.set_xticks(list(x), labels, fontsize=7)
    ax.set_ylabel("simulated s / wall s")
    ax.set_title(f"Simulator speed on {os.cpu_count()} cores, {args.length:.0f} m routes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "sim_speed.png", dpi=110)
    print(f"wrote {args.out / 'results.json'}: real-time factor min {min(factors):.2f}")


if __name__ == "__main__":
    main()
