"""How much of its prior's error a registration removes, in closed loop (issue: CMR, repeat).

Reads the per-frame logs of ``ltr2 repeat`` runs (``DIR/frames.jsonl`` with ``prior_err_*``
and ``reg_err_*``: the registration's prior and raw result against the truth, in the target
node's frame) and fits the raw registration's error on its prior's, in heading and sideways.
A slope of 0 is a registration that ignores its prior's error (removes it all); 1, one that
keeps it. Also the mean absolute errors of both.

  scripts/env.sh python3 benchmarks/registration_vs_prior.py runs/exp/diag15/riverbank_s100_cmr ... \\
      [--last-nodes N] [--out runs/bench/registration_vs_prior.json]

Writes the JSON and, beside it, a PNG of the heading errors (registration against prior, one
colour per run, with the fitted lines).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def analyse(run_dir: Path, last_nodes: int | None = None) -> dict:
    """Fit and means for one run (``last_nodes``: only frames registered to the route's last N nodes)."""
    rows = [json.loads(line) for line in (run_dir / "frames.jsonl").read_text().splitlines()]
    rows = selected_rows(run_dir, last_nodes)
    out: dict = {"run": str(run_dir), "frames": len(rows)}
    for axis, key, index, unit in (("yaw", "rpy_deg", 2, "deg"), ("lateral", "flu_m", 1, "m")):
        prior = np.array([r[f"prior_err_{key}"][index] for r in rows])
        reg = np.array([r[f"reg_err_{key}"][index] for r in rows])
        slope, offset = np.polyfit(prior, reg, 1)
        out[axis] = {"slope": round(float(slope), 3), "offset": round(float(offset), 4),
                     f"prior_mean_abs_{unit}": round(float(np.mean(np.abs(prior))), 4),
                     f"registration_mean_abs_{unit}": round(float(np.mean(np.abs(reg))), 4),
                     f"registration_max_abs_{unit}": round(float(np.max(np.abs(reg))), 4)}
    return out


def selected_rows(run_dir: Path, last_nodes: int | None) -> list[dict]:
    """The run's registered frames (with both error fields), optionally only the last nodes'."""
    rows = [json.loads(line) for line in (run_dir / "frames.jsonl").read_text().splitlines()]
    rows = [r for r in rows if "reg_err_flu_m" in r and "prior_err_flu_m" in r]
    if last_nodes is not None and rows:
        top = max(r["target_node"] for r in rows)
        rows = [r for r in rows if r["target_node"] > top - last_nodes]
    if len(rows) < 3:
        raise SystemExit(f"{run_dir}: fewer than 3 frames with prior_err_*/reg_err_* (a run before they were logged?)")
    return rows


def plot(path: Path, runs: list[Path], results: list[dict], last_nodes: int | None) -> None:
    """Heading error of the raw registration against its prior's, per run, with the fits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    lim = 0.0
    for run, res in zip(runs, results, strict=True):
        rows = selected_rows(run, last_nodes)
        prior = np.array([r["prior_err_rpy_deg"][2] for r in rows])
        reg = np.array([r["reg_err_rpy_deg"][2] for r in rows])
        dots = ax.scatter(prior, reg, s=3, alpha=0.4, label=f"{run.name}: slope {res['yaw']['slope']:.2f}")
        x = np.linspace(prior.min(), prior.max(), 2)
        ax.plot(x, res["yaw"]["slope"] * x + res["yaw"]["offset"], color=dots.get_facecolor()[0][:3], lw=1.5)
        lim = max(lim, float(np.percentile(np.abs(np.r_[prior, reg]), 99.5)))
    ax.plot([-lim, lim], [-lim, lim], "k:", lw=1, label="keeps the prior's error (slope 1)")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("prior's heading error (deg)")
    ax.set_ylabel("raw registration's heading error (deg)")
    ax.set_title("closed loop: registration against its prior, heading", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    from ltr2_core.validate import OneLineParser, number
    from ltr2_ros.cli_tools import existing_path

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=existing_path, help="ltr2 repeat --out directories")
    ap.add_argument("--last-nodes", type=number(int, ge=1), default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    results = [analyse(d, args.last_nodes) for d in args.runs]
    for r in results:
        y, lat = r["yaw"], r["lateral"]
        print(f"{r['run']}: {r['frames']} frames; yaw slope {y['slope']:.2f}, |prior| {y['prior_mean_abs_deg']:.2f} "
              f"|reg| {y['registration_mean_abs_deg']:.2f} deg; lateral slope {lat['slope']:.2f}, "
              f"|prior| {lat['prior_mean_abs_m']:.3f} |reg| {lat['registration_mean_abs_m']:.3f} m")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"benchmark": "registration_vs_prior", "last_nodes": args.last_nodes,
                                        "runs": results}, indent=2))
        plot(args.out.with_suffix(".png"), args.runs, results, args.last_nodes)


if __name__ == "__main__":
    main()
