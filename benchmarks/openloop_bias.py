"""A registration's signed error against how far ahead its LiDAR frame was (issue: CMR network).

Reads the ``pairs.npz`` that ``ltr2 bench openloop`` writes beside its results (every pair's
``T_true`` and, per method and yaw-noise level, its signed error in the true radar frame: x
forward, y left) and gives, per method and level, the forward and sideways bias (mean) and
the forward RMS in 1 m bins of the pair's offset, and a straight-line fit of the forward
error on the offset: ``err_x = bias_at_0 + slope * offset``. A slope is an error that grows
with the distance between the two frames (a registration drawn toward the LiDAR frame's
origin, or one sensor's ranges scaled against the other's); a constant is a fixed shift.
Meant for runs with ``--pair-ahead LO HI`` (offsets over metres) and the exact prior
(``--prior-sigma-t 0 --prior-sigma-yaw 0 --yaw-noise-deg 0``), where nothing else moves the
error.

  scripts/env.sh python3 benchmarks/openloop_bias.py runs/bench/ol_exact_offsets [MORE_RUN_DIRS ...] \\
      --out runs/bench/openloop_bias.json

Writes the JSON and, beside it, a PNG of the forward bias per bin.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def offsets_ahead(T_true: np.ndarray) -> np.ndarray:
    """How far ahead of each radar frame its LiDAR frame is (m): the radar sits at -x in the
    LiDAR frame when the LiDAR frame is ahead."""
    return -T_true[:, 0, 3]


def bias_by_bin(offsets: np.ndarray, err: np.ndarray, edges) -> list[dict]:
    """Signed errors (N, 3) (x forward, y left) per bin ``edges`` of the pair's offset: pairs,
    forward / sideways bias (mean) and forward RMS; empty bins left out. ``cmr_levels.py``
    bins its per-level outputs with it too."""
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (offsets >= lo) & (offsets < hi)
        if m.any():
            bins.append({"offset_m": [round(float(lo), 3), round(float(hi), 3)], "pairs": int(m.sum()),
                         "bias_x_m": round(float(err[m, 0].mean()), 4), "bias_y_m": round(float(err[m, 1].mean()), 4),
                         "rms_x_m": round(float(np.sqrt((err[m, 0] ** 2).mean())), 4)})
    return bins


def bias_table(offsets: np.ndarray, err: np.ndarray, bin_m: float = 1.0) -> dict:
    """Per ``bin_m`` bin of offset (:func:`bias_by_bin`); and the least-squares line of the
    forward error on the offset (with its slope's standard error)."""
    edges = np.arange(np.floor(offsets.min() / bin_m) * bin_m, offsets.max() + bin_m, bin_m)
    bins = bias_by_bin(offsets, err, edges)
    fit = None
    if len(offsets) >= 3 and np.ptp(offsets) > 0:
        A = np.column_stack([np.ones_like(offsets), offsets])
        coef, *_ = np.linalg.lstsq(A, err[:, 0], rcond=None)
        resid = err[:, 0] - A @ coef
        cov = np.linalg.inv(A.T @ A) * (resid @ resid) / max(len(offsets) - 2, 1)
        fit = {"bias_at_0_m": round(float(coef[0]), 4), "slope_m_per_m": round(float(coef[1]), 5),
               "slope_stderr": round(float(np.sqrt(cov[1, 1])), 5)}
    return {"pairs": int(len(offsets)), "offset_range_m": [round(float(offsets.min()), 3),
                                                          round(float(offsets.max()), 3)],
            "bins": bins, "forward_fit": fit}


def analyse(run_dir: Path) -> dict:
    """Every method and level of one ``ltr2 bench openloop`` run."""
    pairs = np.load(run_dir / "pairs.npz")
    offsets = offsets_ahead(pairs["T_true"])
    config = json.loads((run_dir / "results.json").read_text())["config"]["openloop"]
    out = {"run": str(run_dir), "scenario": config["scenario"], "seed": config["seed"],
           "pair_ahead_m": config.get("pair_ahead_m"), "checkpoints": config.get("checkpoints", {}),
           "prior_sigma_t_m": config["sigma_t_m"], "prior_sigma_yaw_deg": config["sigma_yaw_deg"], "methods": {}}
    for key in pairs.files:
        if key.endswith("/err_xyz"):
            method, level, _ = key.split("/")
            out["methods"].setdefault(method, {})[level] = bias_table(offsets, pairs[key])
    return out


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        for method, levels in r["methods"].items():
            for level, tab in levels.items():
                x = [np.mean(b["offset_m"]) for b in tab["bins"]]
                label = f"{method} @ {level}° ({Path(r['checkpoints'].get(method, '')).name or r['run']})"
                ax.plot(x, [b["bias_x_m"] for b in tab["bins"]], "o-", label=label)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("LiDAR frame ahead of the radar frame (m; negative: behind)")
    ax.set_ylabel("forward bias of the estimate (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    from ltr2_core.validate import OneLineParser
    from ltr2_ros.cli_tools import existing_path

    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=existing_path, nargs="+", help="output directories of ltr2 bench openloop")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/openloop_bias.json"))
    args = ap.parse_args()
    missing = [str(r) for r in args.runs if not (r / "pairs.npz").is_file() or not (r / "results.json").is_file()]
    if missing:
        ap.error(f"no pairs.npz and results.json in {', '.join(missing)} (run ltr2 bench openloop first)")
    results = [analyse(r) for r in args.runs]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "openloop_bias", "results": results}, indent=1))
    plot(results, args.out.with_suffix(".png"))
    for r in results:
        for method, levels in r["methods"].items():
            for level, tab in levels.items():
                name = Path(r["checkpoints"].get(method, "")).name
                fit = tab["forward_fit"]
                print(f"{r['run']}  {method}{' (' + name + ')' if name else ''} @ {level} deg: {tab['pairs']} pairs, "
                      + (f"forward error = {fit['bias_at_0_m']:+.3f} m + {fit['slope_m_per_m']:+.4f} "
                         f"(± {fit['slope_stderr']:.4f}) x offset" if fit else "no fit"))
                print("    " + "  ".join(f"{b['offset_m'][0]:+g}..{b['offset_m'][1]:+g} m ({b['pairs']}): "
                                         f"{b['bias_x_m']:+.3f}/{b['bias_y_m']:+.3f}" for b in tab["bins"]))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
