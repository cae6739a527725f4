#!/usr/bin/env python3
"""Where a radar frame's time goes in the ``cmr`` method, on the open-loop benchmark's pairs.

    scripts/env.sh python3 benchmarks/cmr_stage_times.py --scenario smoke --seed 100 --length 300 \\
        --stride 10 --bag-dir runs/bench/openloop_bags --out runs/bench/cmr_stages_smoke [--set KEY=VALUE]

Runs ``ltr2 bench openloop`` (``--methods cmr``, yaw noise 0 only, the same pairs and priors)
with wall-clock timers around the stages of ``Registration.register`` for the CMR: the yaw
search, the network's radar branches and their sparse plan, each pose level, the radar kNN,
the projection-aware window kNN, the point-to-plane steps and the final score. Timers are
inclusive, so nested stages overlap (``window_knn`` runs inside the levels and the plane steps;
the levels, the plane steps and the radar branches inside ``forward_radar``); the table gives
each stage's mean per radar frame and per call. The timers wrap the functions the pipeline
calls (module attributes and methods, replaced for this process only). A stage the
configuration switches off (the plane steps at ``cmr_plane.iterations=0``, the search when
disabled, the grouped radar branches of a no-intensity checkpoint) is listed with no calls;
one of the stages every frame must run (``REQUIRED``) missing is an error, and
``tests/test_cmr_stage_times.py`` checks that every timed function still exists.

The open-loop run uses one torch thread (``OpenLoopConfig.torch_threads``, as the repeat node):
with two torch threads on two busy cores a frame took 2.2 s instead of 39 ms (measured beside
``make demo``; the threads wait on each other). Run it alone for timings you report.

Writes ``stages.json`` (the stages, the open-loop result's timing and accuracy, the settings)
and ``stages.png`` (a bar chart of the per-frame means) under ``--out``, beside the open-loop
run's own outputs.
"""

from __future__ import annotations

import functools
import json
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: stage name -> (module path, attribute path) of the function the pipeline calls
STAGES: dict[str, tuple[str, str]] = {
    "yaw_search": ("ltr2_cmr.registration.base", "yaw_search"),
    "score (evaluate)": ("ltr2_cmr.registration.base", "Registration.evaluate"),
    "network call (_align)": ("ltr2_cmr.registration.cmr", "CMRRegistration._align"),
    "radar record": ("ltr2_cmr.cmr.data", "radar_record"),
    "forward_radar": ("ltr2_cmr.cmr.model", "CMRNet.forward_radar"),
    "radar sparse plan": ("ltr2_cmr.cmr.model", "SwinEncoder.sparse_plan"),
    "radar branches": ("ltr2_cmr.cmr.grouped", "GroupedSparseSwin.forward_sparse"),
    "radar branch (no intensity)": ("ltr2_cmr.cmr.model", "SwinEncoder.forward_sparse"),
    "pose levels": ("ltr2_cmr.cmr.model", "AssociationLevel.forward"),
    "radar kNN": ("ltr2_cmr.cmr.model", "radar_knn"),
    "window kNN": ("ltr2_cmr.cmr.model", "window_knn"),
    "plane steps": ("ltr2_cmr.cmr.model", "plane_refine"),
}


#: stages every registered frame runs, whatever the configuration
REQUIRED = ("register (whole frame)", "network call (_align)", "forward_radar", "pose levels")


class StageTimer:
    """Wall time per call of the wrapped functions, counted only inside ``register``."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = defaultdict(list)
        self.frames = 0
        self._inside = False

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self._inside:  # target preparation and the like are not a frame's cost
                return fn(*args, **kwargs)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name].append(time.perf_counter() - t0)
        return timed

    def wrap_register(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def register(*args: Any, **kwargs: Any) -> Any:
            self._inside = True
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._inside = False
                self.frames += 1
                self.seconds["register (whole frame)"].append(time.perf_counter() - t0)
        return register


def install(timer: StageTimer) -> None:
    """Replace every stage's function by its timed wrapper (this process only)."""
    import importlib

    from ltr2_cmr.registration import base

    base.Registration.register = timer.wrap_register(base.Registration.register)
    for name, (module, attr) in STAGES.items():
        owner: Any = importlib.import_module(module)
        *parents, leaf = attr.split(".")
        for p in parents:
            owner = getattr(owner, p)
        setattr(owner, leaf, timer.wrap(name, getattr(owner, leaf)))


def summarize(timer: StageTimer) -> dict[str, dict[str, float]]:
    if timer.frames == 0:
        raise SystemExit("no radar frame was registered")
    names = ["register (whole frame)", *STAGES]
    silent = [n for n in REQUIRED if not timer.seconds.get(n)]
    if silent:
        raise SystemExit(f"stages every frame runs never ran: {', '.join(silent)}")
    out = {}
    for n in names:
        s = np.asarray(timer.seconds.get(n, []), dtype=float) * 1e3
        out[n] = {"ms_per_frame_mean": float(s.sum() / timer.frames),
                  "ms_per_call_median": float(np.median(s)) if len(s) else 0.0,
                  "calls_per_frame": len(s) / timer.frames}
    return out


def plot(stages: dict[str, dict[str, float]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(stages)[::-1]
    vals = [stages[n]["ms_per_frame_mean"] for n in names]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1.2))
    ax.barh(names, vals, color="tab:blue")
    for y, v in enumerate(vals):
        ax.text(v, y, f" {v:.1f}", va="center", fontsize=8)
    ax.set_xlabel("ms per radar frame (mean; nested stages overlap)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    from ltr2_core.validate import OneLineParser, existing_file, number
    from ltr2_ros.cli_tools import parse_set, scenario_name
    from ltr2_ros.openloop import OpenLoopConfig, run_openloop
    from ltr2_sim.cli import ROUTE_LENGTH, SEED

    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=scenario_name, default="smoke")
    ap.add_argument("--seed", type=SEED, default=100)
    ap.add_argument("--length", type=ROUTE_LENGTH, default=300.0)
    ap.add_argument("--stride", type=number(int, ge=1), default=10)
    ap.add_argument("--max-pairs", type=number(int, ge=1), default=None)
    ap.add_argument("--bag-dir", default=None, help="where the bags are recorded or reused (default OUT/bags)")
    ap.add_argument("--checkpoint", type=existing_file, default=None, help="CMR checkpoint (default: the shipped one)")
    ap.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[], metavar="KEY=VALUE",
                    help="registration override, e.g. --set cmr_plane.iterations=2")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.checkpoint = str(args.checkpoint) if args.checkpoint else None

    timer = StageTimer()
    install(timer)
    cfg = OpenLoopConfig(scenario=args.scenario, seed=args.seed, length_m=args.length, methods=["cmr"],
                         yaw_noise_deg=[0.0], stride=args.stride, max_pairs=args.max_pairs, bag_dir=args.bag_dir,
                         checkpoints={"cmr": args.checkpoint} if args.checkpoint else {},
                         registration_overrides=dict(args.overrides))
    result = run_openloop(cfg, args.out, progress=False)
    stages = summarize(timer)
    r0 = result.results["cmr"]["0"]
    report = {"benchmark": "cmr_stage_times", "scenario": args.scenario, "seed": args.seed, "length_m": args.length,
              "frames": timer.frames, "git_revision": result.git_revision, "stages": stages,
              "openloop": {k: r0[k] for k in ("ms_per_frame_median", "ms_per_frame_p95", "rte_m", "rye_deg")},
              "settings": vars(args) | {"out": str(args.out)}, "openloop_config": result.config}
    (args.out / "stages.json").write_text(json.dumps(report, indent=1, default=str))
    plot(stages, f"cmr per radar frame: {args.scenario} seed {args.seed}, {timer.frames} frames "
                 f"(median {r0['ms_per_frame_median']:.1f} ms)", args.out / "stages.png")
    for n, s in stages.items():
        if not s["calls_per_frame"]:
            print(f"{n:28s} did not run")
            continue
        print(f"{n:28s} {s['ms_per_frame_mean']:7.2f} ms a frame  ({s['calls_per_frame']:.0f} calls, "
              f"median {s['ms_per_call_median']:.2f} ms a call)")
    print(f"open loop: median {r0['ms_per_frame_median']:.1f} ms, p95 {r0['ms_per_frame_p95']:.1f} ms; "
          f"wrote {args.out / 'stages.json'}, {args.out / 'stages.png'}")


if __name__ == "__main__":
    main()
